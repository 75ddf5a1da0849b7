"""Kernel 1: closed-form initial guess + TRF/LM hand-eye solve, std errors, bad input."""
import time

import numpy as np
import pytest

from iabc_ros import sim
from iabc_ros.sim.errorfield import NoError
from iabc_ros.core.errors import CalibrationError
from iabc_ros.core.geometry import euler_xyz_to_matrix, wrap_angle
from iabc_ros.calibration.kernel1_model import rotation_derivatives
from iabc_ros.calibration.kernel1 import solve_hand_eye
from iabc_ros.core.types import HandEye

from synth_lds import HE_A, HE_B, HE_C, Plane, Sphere, calibration_scan, scan, sphere_path

UM = 1e-3
URAD = 1e-6


def _angle_err(a, b):
    """Angle of the rotation between two Euler triples (rad)."""
    Rd = euler_xyz_to_matrix(a).T @ euler_xyz_to_matrix(b)
    return float(np.arccos(np.clip((np.trace(Rd) - 1) / 2, -1, 1)))


def test_rotation_derivatives_match_finite_differences():
    ang = np.array([0.3, -1.1, 2.9])
    R, dR = rotation_derivatives(ang)
    np.testing.assert_allclose(R, euler_xyz_to_matrix(ang), atol=1e-15)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (euler_xyz_to_matrix(ang + e) - euler_xyz_to_matrix(ang - e)) / (2 * h)
        np.testing.assert_allclose(dR[k], fd, atol=1e-9)


@pytest.mark.parametrize("he", [HE_A, HE_B, HE_C], ids=["c=pi/2", "tilt-3deg", "c~pi"])
@pytest.mark.parametrize("seed", [1, 2])
def test_cold_start_recovers_truth_own_scanner(he, seed):
    s = calibration_scan(he, seed=seed, noise=0.002, n_profiles=30)
    r = solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.0)
    assert r.init_source == "closed_form"
    assert np.max(np.abs(r.hand_eye.translation - he.translation)) < 2 * UM
    assert _angle_err(r.hand_eye.angles, he.angles) < 20 * URAD
    assert np.max(np.abs(wrap_angle(r.hand_eye.angles - he.angles))) < 20 * URAD
    assert not r.ill_conditioned, r.reason
    assert r.rmse < 0.0025
    # the closed form alone is already close (a few µm / µrad on clean data)
    assert np.max(np.abs(r.init.translation - he.translation)) < 20 * UM
    assert _angle_err(r.init.angles, he.angles) < 200 * URAD


@pytest.mark.parametrize("seed, he", [(0, None), (3, HandEye([-20.0, 35.0, -140.0], [0.05, 0.03, np.pi / 2]))])
def test_cold_start_recovers_truth_simulator(seed, he):
    sc = sim.calibration_scenario(seed=seed, n_layers=(3, 4), error_field=NoError(), hand_eye=he,
                                  sphere_center=(5.0, -3.0, 2.0))
    scan_, _, truth = sc.run()
    p = truth["per_profile"]["tool_position"][scan_.profile_index()]
    he_true = truth["hand_eye"]
    r = solve_hand_eye(scan_.x_s, scan_.z_s, p, radius=sim.CALIBRATION_SPHERE_RADIUS,
                       center=(5.0, -3.0, 2.0))
    assert np.max(np.abs(r.hand_eye.translation - he_true.translation)) < 2 * UM
    assert _angle_err(r.hand_eye.angles, he_true.angles) < 20 * URAD
    assert not r.ill_conditioned, r.reason


@pytest.fixture(scope="module")
def clean_scan():
    return calibration_scan(HE_B, seed=7, noise=0.002, n_profiles=30)


@pytest.mark.parametrize("opts", [dict(residual="lls"), dict(loss="huber", f_scale=0.005),
                                  dict(method="lm"), dict(residual="lls", method="lm")])
def test_options_agree_with_default(clean_scan, opts):
    s = clean_scan
    ref = solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.0)
    r = solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.0, **opts)
    assert np.max(np.abs(r.hand_eye.translation - ref.hand_eye.translation)) < 0.5 * UM
    assert _angle_err(r.hand_eye.angles, ref.hand_eye.angles) < 5 * URAD
    assert abs(r.rmse - ref.rmse) < 0.05 * UM      # rmse is always the TLS one
    assert r.residual == opts.get("residual", "tls")


def test_unknown_radius_is_recovered(clean_scan):
    s = clean_scan
    for method in ("trf", "lm"):
        r = solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.3, estimate_radius=True,
                           method=method)
        assert abs(r.radius - 10.0) < 1 * UM
        assert r.std_errors.shape == (7,) and r.covariance.shape == (7, 7)
        assert np.max(np.abs(r.hand_eye.translation - HE_B.translation)) < 3 * UM


def test_truth_within_4_sigma_of_estimate():
    worst = 0.0
    for he, seed in [(HE_A, 11), (HE_B, 12), (HE_C, 13)]:
        s = calibration_scan(he, seed=seed, noise=0.002, n_profiles=24)
        r = solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.0)
        err = np.concatenate([r.hand_eye.translation - he.translation,
                              wrap_angle(r.hand_eye.angles - he.angles)])
        z = np.abs(err) / r.std_errors
        worst = max(worst, float(z.max()))
        assert np.all(r.std_errors > 0)
        assert 1.0 <= r.condition_number < 100
    assert worst < 4.0, worst


def test_angles_near_pi_are_not_fenced_off():
    he = HandEye([1.0, 2.0, -100.0], [0.01, -0.02, -np.pi + 2e-3])
    s = calibration_scan(he, seed=5, noise=0.002, n_profiles=24)
    init = HandEye(he.translation + 0.5, [0.0, 0.0, np.pi - 0.05])   # on the other side of ±π
    r = solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.0, init=init)
    assert r.init_source == "given"
    assert _angle_err(r.hand_eye.angles, he.angles) < 20 * URAD
    assert np.all(np.abs(r.hand_eye.angles) <= np.pi) and abs(r.hand_eye.angles[1]) <= np.pi / 2


def test_tiny_patch_is_flagged_ill_conditioned():
    he = HE_A
    p = sphere_path(he, offsets=(-0.5, 0.0, 0.5), n_profiles=30, extent=0.6, heights=(-3, -1, 1, 3))
    s = scan(Sphere(), p, he, n_pixels=100, noise=0.002, seed=3)
    s = s.subset(np.abs(s.x_s) < 0.6)
    r = solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.0)
    assert r.ill_conditioned
    assert "std error" in r.reason or "condition" in r.reason


def test_z_never_moved_is_refused_from_cold_start_but_solves_with_init():
    s = calibration_scan(HE_A, seed=1, noise=0.002, n_profiles=30, move_z=False)
    assert np.ptp(s.tool_position[:, 2]) == 0.0
    with pytest.raises(CalibrationError, match="excite enough directions"):
        solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.0)
    # with an initial guess the local problem is well posed (the mirrored pose is far away)
    init = HandEye(HE_A.translation + 0.2, HE_A.angles + 0.01)
    r = solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.0, init=init)
    assert np.max(np.abs(r.hand_eye.translation - HE_A.translation)) < 2 * UM


def test_performance_250k_points():
    s = calibration_scan(HE_A, seed=1, noise=0.002, n_profiles=208)
    n = min(s.n, 250_000)
    x, z, p = s.x_s[:n], s.z_s[:n], s.tool_position[:n]
    w = np.random.default_rng(0).choice(n, 5000, replace=False)
    solve_hand_eye(x[w], z[w], p[w], radius=10.0)   # warm-up
    t = time.perf_counter()
    r = solve_hand_eye(x, z, p, radius=10.0)
    dt = time.perf_counter() - t
    print(f"kernel 1, {n} points: {dt:.3f} s (nfev {r.nfev})")
    assert np.max(np.abs(r.hand_eye.translation - HE_A.translation)) < 0.5 * UM
    assert dt < 3.0      # target <= 1 s (measured 0.35-0.5 s on a loaded 2-core machine)


# ---------------------------------------------------------------- bad input

def test_bad_input_messages(clean_scan):
    s = clean_scan
    with pytest.raises(CalibrationError, match="too few points"):
        solve_hand_eye(s.x_s[:50], s.z_s[:50], s.tool_position[:50], radius=10.0)
    x = s.x_s.copy()
    x[10] = np.nan
    with pytest.raises(CalibrationError, match="NaN"):
        solve_hand_eye(x, s.z_s, s.tool_position, radius=10.0)
    for bad_r in (0.0, -10.0, float("nan")):
        with pytest.raises(CalibrationError, match="radius must be > 0"):
            solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=bad_r)
    with pytest.raises(CalibrationError, match="differ in length"):
        solve_hand_eye(s.x_s, s.z_s[:-1], s.tool_position, radius=10.0)
    with pytest.raises(ValueError):
        solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.0, method="lm", loss="huber")


@pytest.mark.parametrize("given", [9.5, 10.5, 12.7])
def test_wrong_radius_is_detected(clean_scan, given):
    s = clean_scan
    with pytest.raises(CalibrationError, match="wrong radius"):
        solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=given)


def test_correct_radius_within_tolerance_passes(clean_scan):
    s = clean_scan
    r = solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.05)   # 0.5 % off: accepted
    assert abs(r.free_radius - 10.0) < 1e-3


def test_no_sphere_in_view():
    p = sphere_path(HE_A, n_profiles=15)
    s = scan(Plane((0, 0, 5), (0, 0.1, 1)), p, HE_A, n_pixels=60, noise=0.002)
    with pytest.raises(CalibrationError, match="no sphere in view"):
        solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.0)


# ---------------------------------------------------------------- two-stage (large N) path

@pytest.fixture
def small_stages(monkeypatch):
    """Make the two-stage path run on a test-sized scan: stage 1 on 2000 points, chunks of 1000."""
    from iabc_ros.calibration import kernel1

    monkeypatch.setattr(kernel1, "STAGE1_POINTS", 2000)
    monkeypatch.setattr(kernel1, "CHUNK_POINTS", 1000)


@pytest.mark.parametrize("opts", [dict(), dict(residual="lls"), dict(loss="huber", f_scale=0.005),
                                  dict(method="lm"), dict(residual="lls", method="lm"),
                                  dict(estimate_radius=True, radius=10.3),
                                  dict(estimate_radius=True, radius=10.3, method="lm")],
                         ids=["tls", "lls", "huber", "lm", "lls-lm", "radius", "radius-lm"])
def test_two_stage_path_equals_the_direct_solve(clean_scan, small_stages, opts):
    s = clean_scan
    kw = {"radius": 10.0, **opts}
    a = solve_hand_eye(s.x_s, s.z_s, s.tool_position, **kw)
    b = solve_hand_eye(s.x_s, s.z_s, s.tool_position, direct_max_points=1000, **kw)
    assert a.stage2_passes == 0 and b.stage2_passes >= 2
    np.testing.assert_allclose(b.hand_eye.params, a.hand_eye.params, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.std_errors, a.std_errors, rtol=1e-8)
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-7, atol=1e-20)
    assert b.condition_number == pytest.approx(a.condition_number, rel=1e-8)
    assert b.rmse == pytest.approx(a.rmse, rel=1e-9)
    np.testing.assert_allclose(b.residuals, a.residuals, rtol=0, atol=1e-9)
    assert b.radius == pytest.approx(a.radius, abs=1e-9) and b.ill_conditioned == a.ill_conditioned


def test_two_stage_path_float32_input_and_checks(clean_scan, small_stages):
    s = clean_scan
    ref = solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.0)
    f32 = [np.asarray(v, dtype=np.float32) for v in (s.x_s, s.z_s, s.tool_position)]
    r = solve_hand_eye(*f32, radius=10.0, direct_max_points=1000)
    assert r.stage2_passes >= 2 and r.residuals.dtype == np.float64
    # float32 quantisation of ~100 mm tool positions is ~4 nm; the solution moves < 1 nm
    np.testing.assert_allclose(r.hand_eye.params, ref.hand_eye.params, rtol=0, atol=1e-6)
    np.testing.assert_allclose(r.std_errors, ref.std_errors, rtol=1e-3)
    with pytest.raises(CalibrationError, match="wrong radius"):
        solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.5, direct_max_points=1000)
    tiny = solve_hand_eye(s.x_s, s.z_s, s.tool_position, radius=10.0, direct_max_points=1000,
                          check_radius=False, init=HandEye(HE_B.translation + 0.3, HE_B.angles + 0.02))
    np.testing.assert_allclose(tiny.hand_eye.params, ref.hand_eye.params, rtol=0, atol=1e-9)


def test_two_stage_path_with_time_offset(small_stages):
    from test_timeoffset import MS, cell

    pts, m, truth, sc = cell(-5 * MS)
    c, r = sc.scene[0].center, sc.scene[0].radius
    kw = dict(radius=r, center=c, tool_velocity=m.velocity_at(0.0), estimate_time_offset=True)
    a = solve_hand_eye(pts.x_s, pts.z_s, pts.tool_position, **kw)
    b = solve_hand_eye(pts.x_s, pts.z_s, pts.tool_position, direct_max_points=1000, **kw)
    assert a.time_offset_estimated and b.time_offset_estimated and b.stage2_passes >= 2
    assert b.time_offset_s == pytest.approx(a.time_offset_s, abs=1e-10)
    assert b.time_offset_std_s == pytest.approx(a.time_offset_std_s, rel=1e-6)
    np.testing.assert_allclose(b.hand_eye.params, a.hand_eye.params, rtol=0, atol=1e-8)
    assert b.time_offset_correlation == pytest.approx(a.time_offset_correlation, abs=1e-8)
