"""Geometric sphere fit (iabc_ros.calibration.fitting)."""
import time

import numpy as np
import pytest

from iabc_ros.core.errors import CalibrationError
from iabc_ros.calibration.fitting import algebraic_sphere, fit_sphere


def _cap(n, center, r, cos_min=0.0, noise=0.002, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    d[:, 2] = np.abs(d[:, 2])
    d = d[d[:, 2] >= cos_min]
    return np.asarray(center) + r * d + rng.normal(scale=noise, size=d.shape)


@pytest.mark.parametrize("seed", [0, 1])
def test_free_and_known_radius_recover_sphere(seed):
    c = np.array([120.0, -45.0, 310.0])   # far from the origin on purpose
    p = _cap(40000, c, 9.9969, cos_min=0.2, noise=0.002, seed=seed)
    free = fit_sphere(p)
    known = fit_sphere(p, radius=9.9969)
    assert not free.radius_fixed and known.radius_fixed
    assert abs(free.radius - 9.9969) < 3e-4
    assert np.max(np.abs(free.center - c)) < 3e-4
    assert np.max(np.abs(known.center - c)) < 5e-5
    assert 0.0015 < known.rmse < 0.0025
    assert known.residuals.shape == (p.shape[0],) and known.n == p.shape[0]
    # residuals are orthogonal distances
    np.testing.assert_allclose(known.residuals, np.linalg.norm(p - known.center, axis=1) - 9.9969,
                               rtol=0, atol=1e-12)


def test_huber_matches_linear_on_clean_data_and_resists_spikes():
    c = np.array([1.0, 2.0, 3.0])
    p = _cap(20000, c, 10.0, seed=3)
    lin = fit_sphere(p, radius=10.0)
    hub = fit_sphere(p, radius=10.0, loss="huber", f_scale=0.005)
    assert np.max(np.abs(lin.center - hub.center)) < 2e-6
    spiky = p.copy()
    spiky[:200] += 0.5 * (p[:200] - c) / 10.0    # 1 % of the points 0.5 mm off
    bad = fit_sphere(spiky, radius=10.0)
    rob = fit_sphere(spiky, radius=10.0, loss="huber", f_scale=0.005)
    assert np.linalg.norm(rob.center - c) < 0.2 * np.linalg.norm(bad.center - c)


def test_weights_and_small_cap():
    c = np.zeros(3)
    p = _cap(30000, c, 10.0, cos_min=0.97, noise=0.001, seed=4)   # ~14° half-angle cap
    f = fit_sphere(p, radius=10.0)
    assert np.max(np.abs(f.center - c)) < 2e-3
    w = np.ones(p.shape[0])
    w[::2] = 0.0
    fw = fit_sphere(p, radius=10.0, weights=w)
    fh = fit_sphere(p[1::2], radius=10.0)
    np.testing.assert_allclose(fw.center, fh.center, atol=1e-9)
    ca, ra = algebraic_sphere(_cap(5000, c, 10.0, noise=0.0, seed=5))
    assert abs(ra - 10.0) < 1e-9 and np.max(np.abs(ca)) < 1e-9


def test_fast_on_250k_points():
    p = _cap(500000, [10.0, 20.0, 30.0], 12.7, seed=6)[:250000]
    fit_sphere(p[:1000], radius=12.7)
    t = time.perf_counter()
    f = fit_sphere(p, radius=12.7)
    dt = time.perf_counter() - t
    print(f"fit_sphere 250k known radius: {dt * 1e3:.1f} ms")
    assert f.rmse < 0.003
    assert dt < 1.0   # target 0.2 s; generous for a loaded CI machine


@pytest.mark.parametrize("kwargs, pts, match", [
    ({}, np.zeros((3, 3)), "too few"),
    ({"radius": -1.0}, np.ones((10, 3)), "radius"),
    ({}, np.full((10, 3), np.nan), "NaN"),
    ({}, np.ones((10, 2)), r"\(N, 3\)"),
])
def test_bad_input(kwargs, pts, match):
    with pytest.raises(CalibrationError, match=match):
        fit_sphere(pts, **kwargs)
