"""Geometric artifact fits: sizes recovered from noisy partial scans; bad input refused."""

import numpy as np
import pytest

from iabc_ros.quality.verify import (
    VerificationError,
    _perp_basis,
    parse_artifact,
    verify_points,
)


def _sphere_cap(rng, c, r, n=20000, noise=0.002):
    th = rng.uniform(0, 1.0, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    d = np.c_[np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)]
    return c + r * d + rng.normal(0, noise, (n, 3))


def test_parse_artifact_metres_and_errors():
    assert parse_artifact("sphere:0.0127075").nominal_mm == pytest.approx(12.7075)
    assert parse_artifact("cylinder:0.009").kind == "cylinder"
    with pytest.raises(VerificationError, match="millimetres"):
        parse_artifact("sphere:12.7075")
    with pytest.raises(VerificationError, match="unknown artifact kind"):
        parse_artifact("cone:0.01")
    with pytest.raises(VerificationError, match="bad artifact"):
        parse_artifact("sphere")


@pytest.mark.parametrize("seed", [0, 1])
def test_sphere_radius_with_spikes(seed):
    rng = np.random.default_rng(seed)
    P = _sphere_cap(rng, np.array([30.0, -20, 5]), 12.7075)
    P[:20] += rng.normal(0, 0.5, (20, 3))  # spikes are trimmed, not fitted
    res = verify_points(P, parse_artifact("sphere:0.0127075"))
    assert abs(res.deviation_mm) < 0.0005
    assert res.rmse_mm == pytest.approx(0.002 * np.sqrt(1), rel=0.2)
    assert res.n_used < res.n_points


def test_cylinder_diameter_tilted_axis():
    rng = np.random.default_rng(3)
    d = np.array([np.cos(0.5), np.sin(0.5), 0.2])
    d /= np.linalg.norm(d)
    up = np.array([0, 0, 1.0]) - d[2] * d
    up /= np.linalg.norm(up)
    side = np.cross(d, up)
    s = rng.uniform(-10, 10, 20000)
    a = rng.uniform(-1.2, 1.2, 20000)
    Q = (np.array([5.0, 3, -2]) + np.outer(s, d) + 4.5 * (np.outer(np.cos(a), up) + np.outer(np.sin(a), side))
         + rng.normal(0, 0.002, (20000, 3)))
    res = verify_points(Q, parse_artifact("cylinder:0.009"))
    assert abs(res.deviation_mm) < 0.001
    assert abs(abs(np.dot(res.details["axis_dir"], d)) - 1) < 1e-5


def test_step_height_two_parallel_planes():
    rng = np.random.default_rng(4)
    n = np.array([0.1, 0.05, 1])
    n /= np.linalg.norm(n)
    u, v = _perp_basis(n)
    A = np.outer(rng.uniform(-10, 0, 10000), u) + np.outer(rng.uniform(-10, 10, 10000), v)
    B = np.outer(rng.uniform(0.5, 10, 10000), u) + np.outer(rng.uniform(-10, 10, 10000), v) + 10 * n
    face = np.outer(np.full(500, 0.25), u) + np.outer(rng.uniform(-10, 10, 500), v) + np.outer(rng.uniform(0, 10, 500), n)
    W = np.vstack([A, B, face]) + rng.normal(0, 0.002, (20500, 3))
    res = verify_points(W, parse_artifact("step:0.010"))
    assert abs(res.deviation_mm) < 0.0005
    assert res.rmse_mm < 0.003


def test_step_without_second_plane_is_refused():
    rng = np.random.default_rng(5)
    P = np.c_[rng.uniform(-10, 10, (5000, 2)), rng.normal(0, 0.002, 5000)]
    with pytest.raises(VerificationError, match="no second plane"):
        verify_points(P, parse_artifact("step:0.010"))


def test_too_few_points():
    with pytest.raises(VerificationError, match="only 3 points"):
        verify_points(np.zeros((3, 3)), parse_artifact("sphere:0.01"))


def test_plane_form_offset_and_tilt_against_a_true_plane():
    from iabc_ros.quality.verify import verify_plane

    rng = np.random.default_rng(7)
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    u, v = _perp_basis(n)
    p0 = np.array([10.0, -4.0, 2.0])
    s, t = rng.uniform(-10, 10, (2, 20000))
    P = p0 + np.outer(s, u) + np.outer(t, v) + np.outer(0.004 + 1e-4 * s + rng.normal(0, 0.002, 20000), n)
    P[:30] += 0.3 * n                                 # spikes: trimmed
    res = verify_plane(P, p0, n)
    assert res.kind == "plane"
    assert res.deviation_mm == pytest.approx(0.004, abs=2e-4)
    assert res.details["tilt_rad"] == pytest.approx(1e-4, abs=2e-5)
    assert res.rmse_mm == pytest.approx(0.002, rel=0.1)
    assert res.n_used <= 20000 - 30
    assert 0.008 < res.details["flatness_mm"] < 0.02
    # the sign follows the given normal
    assert verify_plane(P, p0, -n).deviation_mm == pytest.approx(-0.004, abs=2e-4)
