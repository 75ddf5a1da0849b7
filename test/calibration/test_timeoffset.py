"""Time offset between profile and encoder stamps (issue #8): iabc_ros.calibration.timeoffset, the
seventh Kernel-1 unknown, and the time offset inside the IABC iterations.

Sign convention: the tool position is taken at profile stamp + δ; the simulator's
``stamp_latency_s = L`` makes stamps LATE by L (stamp = exposure + L), so δ_true = −L.

Kernel 2 is a one-candidate HistGradientBoosting stand-in (dependency injection, as in
test_iabc.py), fitted single-threaded.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from sklearn.ensemble import HistGradientBoostingRegressor
from threadpoolctl import threadpool_limits

from iabc_ros import sim
from iabc_ros.calibration import kernel1
from iabc_ros.compensation.compensate import compensate_points
from iabc_ros.sim.errorfield import NoError
from iabc_ros.core.errors import CalibrationError
from iabc_ros.calibration.iabc import IabcConfig, run_iabc
from iabc_ros.calibration.kernel1 import _multiple_correlation, solve_hand_eye
from iabc_ros.core.sync import synchronise
from iabc_ros.core.sync import central_velocity, interpolate_positions, tool_positions
from iabc_ros.calibration.timeoffset import (PointMotion, solve_hand_eye_time_offset,
    tool_velocity, velocity_from_positions)
from iabc_ros.calibration.motion import check_observability
from iabc_ros.core.types import EncoderTrack
from iabc_ros.quality.verify import parse_artifact, verify_points

MS = 1e-3
US = 1e-6
EPOCH = 1_700_000_000_000_000_000
DELTAS = [-5 * MS, +3 * MS]  # the δ to recover; the simulator's latency is −δ


# --------------------------------------------------------------------------- helpers

class _TwoHGBM:
    def __init__(self, max_iter=60):
        self.max_iter = max_iter

    def fit(self, X, Y):
        self.models = [HistGradientBoostingRegressor(max_iter=self.max_iter, random_state=1).fit(X, Y[:, i])
                       for i in range(2)]
        return self

    def predict(self, X):
        return np.column_stack([m.predict(X) for m in self.models])


def lean_automl(X, Y, scorer, *, preset="fast", cv_folds=3, seed=0, n_jobs=1, progress=None, cancel=None):
    """One-candidate Kernel-2 stand-in: fit on 2/3, score the hold-out third, refit on all."""
    perm = np.random.default_rng(seed).permutation(X.shape[0])
    val, tr = perm[: X.shape[0] // cv_folds], perm[X.shape[0] // cv_folds:]
    with threadpool_limits(1):
        score = scorer(val, _TwoHGBM().fit(X[tr], Y[tr]).predict(X[val]))
        best = _TwoHGBM().fit(X, Y)
    board = [dict(name="hgbm", family="hgbm", params={}, mean_rmse=score, std_rmse=0.0, fit_time_s=0.0, rank=1)]
    return SimpleNamespace(best_estimator=best, leaderboard=board, best_name="hgbm")


_CELLS: dict = {}


def cell(delta: float, *, field: str = "none", layers=(3, 3), unidirectional: bool = False,
         noise: float = 0.002, seed: int = 2):
    """Simulated calibration scan with stamps late by −δ → (points, motion, truth, scenario)."""
    key = (round(delta, 9), field, layers, unidirectional, noise, seed)
    if key not in _CELLS:
        kw = dict(error_field=NoError(), noise_mm=noise) if field == "none" else {}
        sc = sim.calibration_scenario(seed=seed, n_layers=layers, stamp_latency_s=-delta,
                                      unidirectional=unidirectional, **kw)
        scan, enc, truth = sc.run()
        pts = synchronise(scan, enc)
        assert pts.n_dropped == 0
        _CELLS[key] = (pts, PointMotion.from_scan(pts.scan, enc), truth, sc)
    return _CELLS[key]


def he_errors(he, truth):
    t = truth["hand_eye"]
    return np.abs(he.translation - t.translation).max(), np.abs(he.angles - t.angles).max()


_VSCANS: dict = {}
_VERIFIED: dict = {}


def verification(result, delta_true: float, delta_used: float | None = None):
    """Big-sphere verification scans (turntable positions 1 and 2) with stamps late by
    −δ_true, synchronised at the calibrated δ (or ``delta_used``), compensated with the
    result's hand-eye and model → [(radius deviation mm, fit RMSE mm), ...] (cached)."""
    d = result.time_offset_s if delta_used is None else delta_used
    vkey = (id(result), round(delta_true, 9), d)
    if vkey in _VERIFIED:
        return _VERIFIED[vkey][1]
    out = []
    for name in ("big_sphere_pos1", "big_sphere_pos2"):
        key = (name, round(delta_true, 9))
        if key not in _VSCANS:
            vs = sim.verification_scenarios(seed=5, names=[name], stamp_latency_s=-delta_true)[0]
            _VSCANS[key] = vs.run()[:2]
        scan, enc = _VSCANS[key]
        pts = synchronise(scan, enc, time_offset_s=d)
        with threadpool_limits(1):
            comp = compensate_points(pts.x_s, pts.z_s, pts.tool_position, pts.scan.profile_index(),
                                     pts.scan.pixel, result.hand_eye, result.error_model,
                                     feature_ranges=result.feature_ranges)
        v = verify_points(comp.P_W, parse_artifact(f"sphere:{sim.BIG_SPHERE_RADIUS * 1e-3}"))
        out.append((v.deviation_mm, v.rmse_mm))
    _VERIFIED[vkey] = (result, out)  # keep the result alive: id() stays unique
    return out


_RUNS: dict = {}


def field_iabc(delta: float, estimate: bool):
    """Small IABC on the default calibration path (5 × 5 arcs, DefaultField), 30 k points."""
    key = (round(delta, 9), estimate)
    if key not in _RUNS:
        pts, motion, truth, sc = cell(delta, field="default", layers=(5, 5))
        cfg = IabcConfig(radius=sim.CALIBRATION_SPHERE_RADIUS, center=tuple(sc.scene[0].center),
                         max_iterations=2, max_points=30_000, seed=1, estimate_time_offset=estimate)
        msgs = []
        with threadpool_limits(1):
            r = run_iabc(pts.x_s, pts.z_s, pts.tool_position, cfg, automl=lean_automl,
                         positions_at=motion if estimate else None,
                         progress=lambda st, f, m: msgs.append(m))
        _RUNS[key] = (r, msgs, truth)
    return _RUNS[key]


# --------------------------------------------------------------------------- sync / motion

def test_simulator_latency_means_late_stamps_so_delta_is_minus_latency():
    """stamp = exposure + L in the simulator: the exact tool position is at stamp − L."""
    sc = sim.calibration_scenario(seed=6, n_layers=(2, 1), stamp_latency_s=0.004)
    scan, enc, truth = sc.run()
    np.testing.assert_array_equal(scan.stamp_ns - truth["per_profile"]["exposure_ns"], 4_000_000)
    exact = truth["per_profile"]["tool_position"]
    m = PointMotion.from_scan(scan, enc)
    assert np.abs(m.profile_positions_at(-0.004) - exact).max() < 1e-4  # interpolation only
    assert np.abs(m.profile_positions_at(0.0) - exact).max() > 0.05     # 4 ms at 20 mm/s = 80 µm


def test_interpolate_positions_is_tool_positions_without_drops():
    t = EPOCH + np.arange(2001, dtype=np.int64) * 1_000_000
    pos = np.column_stack([np.sin(np.arange(2001) * 1e-3), np.arange(2001) * 0.01, np.zeros(2001)])
    enc = EncoderTrack(t, pos)
    stamps = EPOCH + 137_913 + np.arange(1500, dtype=np.int64) * 1_333_331
    for off in (0.0, 0.0031, -0.0047):
        ref = tool_positions(stamps, enc, offset_s=off)
        got = interpolate_positions(stamps, enc, offset_s=off)
        np.testing.assert_allclose(got[ref.ok], ref.position[ref.ok], atol=1e-12)
    # outside the record: the first / last sample is held (never NaN)
    out = interpolate_positions(np.array([EPOCH - 10**9, EPOCH + 10**12]), enc)
    np.testing.assert_array_equal(out, pos[[0, -1]])


def test_central_velocity_line_and_arc():
    t = EPOCH + np.arange(3001, dtype=np.int64) * 2_000_000  # 500 Hz
    ts = (t - EPOCH) * 1e-9
    d = np.array([0.6, -0.8, 0.0]) * 10.0
    line = EncoderTrack(t, np.array([1.0, 2.0, 3.0]) + ts[:, None] * d)
    stamps = EPOCH + 50_000_000 + np.arange(1000, dtype=np.int64) * 5_000_017
    np.testing.assert_allclose(central_velocity(stamps, line), np.tile(d, (1000, 1)), atol=1e-9)
    # arc of radius 12.5 mm at 20 mm/s (the calibration arcs): |v| and its direction
    w = 20.0 / 12.5
    arc = EncoderTrack(t, np.column_stack([12.5 * np.cos(w * ts), np.zeros_like(ts), 12.5 * np.sin(w * ts)]))
    v = central_velocity(stamps, arc)
    tp = (stamps - EPOCH) * 1e-9
    exact = np.column_stack([-20.0 * np.sin(w * tp), np.zeros_like(tp), 20.0 * np.cos(w * tp)])
    assert np.abs(v - exact).max() < 1e-3  # mm/s (chord error ~ v (wh)²/6)
    # at the ends of the record the difference is one-sided, not halved
    vend = central_velocity(np.array([t[0], t[-1]]), line)
    np.testing.assert_allclose(vend, np.tile(d, (2, 1)), atol=1e-9)
    with pytest.raises(ValueError):
        central_velocity(stamps, line, half_window_s=0.0)


def test_point_motion_is_synchronise_at_any_offset_and_per_point():
    pts, m, truth, sc = cell(0.0)
    assert m.n_points == pts.n_points
    np.testing.assert_array_equal(m(0.0), m.positions_at(0.0))
    assert np.abs(m(0.0) - pts.tool_position).max() < 1e-9
    enc = m.encoders
    for off in (0.002, -0.0035):
        ref = synchronise(pts.scan, enc, time_offset_s=off)
        assert ref.n_dropped == 0
        assert np.abs(m(off) - ref.tool_position).max() < 1e-9
    v = m.velocity_at(0.0)
    np.testing.assert_allclose(v, tool_velocity(pts.scan, enc), atol=0)
    speed = np.linalg.norm(v, axis=1)
    assert np.median(speed) == pytest.approx(20.0, rel=1e-3)  # the sweep speed, mm/s
    # the generic central difference of any positions_at callable agrees
    np.testing.assert_allclose(velocity_from_positions(m, 0.0, 0.004), v, atol=1e-6)  # h = 2 encoder periods


def test_linearisation_error_is_negligible_on_the_calibration_arcs():
    """p(δ) − p(0) − v δ over every recorded point: |a| δ²/2 with a = v²/R = 32 mm/s²."""
    pts, m, _, _ = cell(0.0, layers=(5, 5))
    v = m.velocity_at(0.0)
    p0 = m(0.0)
    err = {d: np.linalg.norm(m(d) - p0 - v * d, axis=1).max() for d in (0.005, 0.02)}
    assert err[0.005] < 1e-3      # < 1 µm at 5 ms (0.4 µm expected)
    assert err[0.02] < 1e-2       # < 10 µm at 20 ms (6.4 µm expected) — the fixed point removes it
    print("max linearisation error (um):", {k: round(e * 1e3, 3) for k, e in err.items()})


# --------------------------------------------------------------------------- observability

def test_check_observability_from_velocity_directions():
    rng = np.random.default_rng(0)
    n = 4000
    base = np.array([0.0, 20.0, 0.0])
    wobble = rng.normal(0, 2.0, (n, 3))
    sign = np.where(np.arange(n) % 1000 < 500, 1.0, -1.0)[:, None]
    ok, why = check_observability(sign * base + wobble)           # serpentine
    assert ok and why == ""
    ok, why = check_observability(base + wobble)                  # every sweep one way
    assert not ok and "not observable" in why and "reverse" in why
    few = np.where(np.arange(n)[:, None] < 200, -base, base) + wobble  # 5 % back: not enough
    assert not check_observability(few)[0]
    assert check_observability(few, min_fraction=0.04)[0]
    ok, why = check_observability(np.zeros((n, 3)))               # standing still
    assert not ok and "hardly moves" in why
    # the simulated paths
    assert check_observability(cell(0.0)[1].velocity_at(0.0))[0]
    ok, why = check_observability(cell(0.0, unidirectional=True)[1].velocity_at(0.0))
    assert not ok and "100 %" in why


def test_multiple_correlation_of_a_covariance():
    C = np.eye(3)
    assert _multiple_correlation(C, 0, [1, 2]) == pytest.approx(0.0)
    C = np.array([[1.0, 0.6, 0.0], [0.6, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert _multiple_correlation(C, 0, [1, 2]) == pytest.approx(0.6)
    C = np.array([[1.0, 1.0], [1.0, 1.0]])  # singular: fully correlated
    assert _multiple_correlation(C, 0, [1]) > 0.999


# --------------------------------------------------------------------------- Kernel 1

@pytest.mark.parametrize("delta", DELTAS, ids=["-5ms", "+3ms"])
def test_kernel1_recovers_the_time_offset_without_error_field(delta):
    """No error field, noise 2 µm: δ within 0.1 ms, hand-eye within 2 µm and 20 µrad."""
    pts, m, truth, sc = cell(delta)
    c, r = sc.scene[0].center, sc.scene[0].radius
    plain = solve_hand_eye(pts.x_s, pts.z_s, pts.tool_position, radius=r, center=c)
    assert he_errors(plain.hand_eye, truth)[1] > 20 * US       # the offset does harm
    assert plain.time_offset_observable is None and not plain.time_offset_estimated
    # linearised only (velocity at δ₀ = 0) is already close ...
    lin = solve_hand_eye(pts.x_s, pts.z_s, pts.tool_position, radius=r, center=c,
                         tool_velocity=m.velocity_at(0.0), estimate_time_offset=True)
    assert lin.time_offset_estimated and lin.time_offset_observable
    assert abs(lin.time_offset_s - delta) < 5 * US
    assert lin.covariance.shape == (7, 7) and lin.std_errors.shape == (6,)
    # ... and the fixed point re-interpolates exactly
    res, p = solve_hand_eye_time_offset(pts.x_s, pts.z_s, m, radius=r, center=c)
    err_dt = res.time_offset_s - delta
    dt_t, dt_a = he_errors(res.hand_eye, truth)
    print(f"delta {delta * 1e3:+.0f} ms: error {err_dt * 1e6:+.3f} us (std {res.time_offset_std_s * 1e6:.2f} us, "
          f"corr {res.time_offset_correlation:.3f}), hand-eye {dt_t * 1e3:.3f} um / {dt_a * 1e6:.2f} urad")
    assert abs(err_dt) < 0.1 * MS
    assert abs(err_dt) < max(3 * res.time_offset_std_s, 1 * US)
    assert 0 < res.time_offset_std_s < 20 * US
    assert res.time_offset_correlation < 0.5
    assert dt_t < 2e-3 and dt_a < 20 * US
    np.testing.assert_allclose(p, m(res.time_offset_s))
    assert res.init_source == "closed_form" and not res.ill_conditioned
    s = res.summary()
    assert s["time_offset_s"] == pytest.approx(res.time_offset_s) and s["time_offset_estimated"] is True


def test_kernel1_unidirectional_offset_is_not_observable():
    pts, m, truth, sc = cell(-5 * MS, unidirectional=True)
    c, r = sc.scene[0].center, sc.scene[0].radius
    res = solve_hand_eye(pts.x_s, pts.z_s, pts.tool_position, radius=r, center=c,
                         tool_velocity=m.velocity_at(0.0), estimate_time_offset=True,
                         time_offset_init=0.0)
    assert res.time_offset_observable is False and not res.time_offset_estimated
    assert "not observable" in res.time_offset_reason and "one direction" in res.time_offset_reason
    assert res.time_offset_s == 0.0 and np.isnan(res.time_offset_std_s)
    assert res.covariance.shape == (6, 6)
    plain = solve_hand_eye(pts.x_s, pts.z_s, pts.tool_position, radius=r, center=c)
    np.testing.assert_allclose(res.hand_eye.params, plain.hand_eye.params, atol=1e-9)
    # the fixed-point solver stops at once and keeps δ₀
    res2, p = solve_hand_eye_time_offset(pts.x_s, pts.z_s, m, radius=r, center=c, time_offset_init=0.0)
    assert not res2.time_offset_estimated and res2.time_offset_s == 0.0
    np.testing.assert_allclose(p, pts.tool_position, rtol=0, atol=1e-12)


def test_kernel1_jacobian_check_catches_an_offset_correlated_with_translation(monkeypatch):
    """Velocity test bypassed: a constant velocity makes the δ column a combination of the
    translation columns → multiple correlation ≈ 1 → not observable, six-parameter result."""
    pts, m, truth, sc = cell(0.0)
    c, r = sc.scene[0].center, sc.scene[0].radius
    monkeypatch.setattr(kernel1, "check_observability", lambda v, **kw: (True, ""))
    v = np.tile([0.0, 20.0, 0.0], (pts.n_points, 1))
    res = solve_hand_eye(pts.x_s, pts.z_s, pts.tool_position, radius=r, center=c, tool_velocity=v,
                         estimate_time_offset=True)
    assert res.time_offset_observable is False and not res.time_offset_estimated
    assert "correlated" in res.time_offset_reason and res.time_offset_correlation > 0.999
    assert res.covariance.shape == (6, 6) and he_errors(res.hand_eye, truth)[0] < 2e-3


def test_kernel1_time_offset_input_errors():
    pts, m, _, sc = cell(0.0)
    kw = dict(radius=sc.scene[0].radius, center=sc.scene[0].center, estimate_time_offset=True)
    with pytest.raises(CalibrationError, match="tool_velocity"):
        solve_hand_eye(pts.x_s, pts.z_s, pts.tool_position, **kw)
    with pytest.raises(CalibrationError, match="tool_velocity"):
        solve_hand_eye(pts.x_s, pts.z_s, pts.tool_position, tool_velocity=np.zeros((3, 3)), **kw)
    bad = m.velocity_at(0.0)
    bad[0, 0] = np.nan
    with pytest.raises(CalibrationError, match="NaN"):
        solve_hand_eye(pts.x_s, pts.z_s, pts.tool_position, tool_velocity=bad, **kw)


# --------------------------------------------------------------------------- IABC

@pytest.mark.parametrize("delta", DELTAS, ids=["-5ms", "+3ms"])
def test_iabc_recovers_the_time_offset_with_the_default_error_field(delta):
    """DefaultField: δ within 0.1 ms after the IABC iterations; the hand-eye is judged by
    geometry — verification of the big sphere (two turntable positions), scanned with the
    same late stamps and synchronised at the calibrated δ."""
    r, msgs, truth = field_iabc(delta, True)
    ref, _, _ = field_iabc(0.0, False)      # the same scan with correct stamps, no estimation
    ref_est, _, _ = field_iabc(0.0, True)   # ... and with estimation
    assert r.time_offset_estimated and r.time_offset_warning == ""
    assert abs(r.time_offset_s - delta) < 0.1 * MS
    assert 0 < r.time_offset_std_s < 20 * US
    assert r.best_iteration >= 1 and r.rmse_final < 0.3 * r.rmse_traditional
    assert abs(r.rmse_final - ref.rmse_final) <= 0.05 * ref.rmse_final
    ver = verification(r, delta)
    ver_ref = verification(ref, 0.0)
    ver_ref_est = verification(ref_est, 0.0)
    oracle = verification(r, delta, delta_used=delta)  # same calibration, the true δ
    print(f"delta {delta * 1e3:+.0f} ms: error {(r.time_offset_s - delta) * 1e6:+.2f} us "
          f"(std {r.time_offset_std_s * 1e6:.2f} us); verification dev/rmse um "
          f"{[(round(a * 1e3, 3), round(b * 1e3, 3)) for a, b in ver]} vs delta=0 "
          f"{[(round(a * 1e3, 3), round(b * 1e3, 3)) for a, b in ver_ref]} (estimating: "
          f"{[(round(a * 1e3, 3), round(b * 1e3, 3)) for a, b in ver_ref_est]}), oracle "
          f"{[(round(a * 1e3, 3), round(b * 1e3, 3)) for a, b in oracle]}")
    for (dev, rms), (dev0, rms0), (dev0e, rms0e), (devo, rmso) in zip(ver, ver_ref, ver_ref_est, oracle):
        # within 10 % of the δ = 0 scenario (same pipeline) ...
        assert abs(dev - dev0e) <= 0.10 * abs(dev0e) and abs(rms - rms0e) <= 0.10 * rms0e
        # ... and no worse than 10 % vs the δ = 0 scenario calibrated without estimating δ
        assert abs(dev) <= 1.10 * abs(dev0) and rms <= 1.10 * rms0
        # the recovered δ is as good as the true one for the same calibration
        assert abs(dev - devo) <= 0.10 * abs(devo) and abs(rms - rmso) <= 0.02 * rmso
    # the per-iteration table and the progress lines carry δ
    tab = r.table()
    assert all("time_offset_s" in row and row["time_offset_std_s"] is not None for row in tab)
    assert tab[r.best_iteration]["time_offset_s"] == pytest.approx(r.time_offset_s)
    assert any("time offset" in m for m in msgs)


def test_iabc_without_a_time_offset_estimating_it_costs_no_accuracy():
    ref, _, _ = field_iabc(0.0, False)
    est, _, _ = field_iabc(0.0, True)
    assert ref.time_offset_s == 0.0 and ref.time_offset_std_s is None and not ref.time_offset_estimated
    assert est.time_offset_estimated and abs(est.time_offset_s) < 0.1 * MS
    assert est.rmse_final <= 1.05 * ref.rmse_final
    for (dev, rms), (dev0, rms0) in zip(verification(est, 0.0), verification(ref, 0.0)):
        # within 5 % or 0.2 µm (a tenth of the simulated noise)
        assert abs(dev) <= 1.05 * abs(dev0) + 2e-4 and rms <= 1.05 * rms0 + 2e-4


def test_iabc_unidirectional_reports_not_observable_and_proceeds():
    pts, m, truth, sc = cell(-5 * MS, unidirectional=True)
    cfg = IabcConfig(radius=sc.scene[0].radius, center=tuple(sc.scene[0].center), max_iterations=1,
                     max_points=20_000, seed=1, estimate_time_offset=True)
    msgs = []
    r = run_iabc(pts.x_s, pts.z_s, pts.tool_position, cfg, automl=lean_automl, positions_at=m,
                 progress=lambda st, f, msg: msgs.append(msg))
    assert not r.time_offset_estimated and r.time_offset_std_s is None
    assert r.time_offset_s == 0.0  # the fixed (user) offset
    assert "not observable" in r.time_offset_warning
    assert any(msg.startswith("warning: time offset not observable") for msg in msgs)
    assert len(r.iterations) == 2 and all(it.time_offset_std_s is None for it in r.iterations)
    ref = run_iabc(pts.x_s, pts.z_s, pts.tool_position, IabcConfig(**{**cfg.__dict__, "estimate_time_offset": False}),
                   automl=lean_automl)
    np.testing.assert_allclose(r.hand_eye.params, ref.hand_eye.params, atol=1e-12)


def test_iabc_keeps_a_fixed_user_offset_as_the_starting_point():
    """Positions synchronised at the user's --time-offset: δ starts there and is absolute."""
    delta = -5 * MS
    pts, m, truth, sc = cell(delta)
    user = -4 * MS
    p_user = m(user)
    cfg = IabcConfig(radius=sc.scene[0].radius, center=tuple(sc.scene[0].center), max_iterations=0,
                     max_points=20_000, seed=1, estimate_time_offset=True, time_offset_s=user)
    r = run_iabc(pts.x_s, pts.z_s, p_user, cfg, automl=lean_automl, positions_at=m)
    assert abs(r.time_offset_s - delta) < 10 * US
    with pytest.raises(CalibrationError, match="disagrees"):
        run_iabc(pts.x_s, pts.z_s, pts.tool_position, cfg, automl=lean_automl, positions_at=m)


def test_iabc_linear_model_with_velocity_only():
    """No positions_at: the linearised model p + v (δ − δ₀) stands in (|δ| ≤ 5 ms: < 1 µm)."""
    delta = 3 * MS
    pts, m, truth, sc = cell(delta)
    cfg = IabcConfig(radius=sc.scene[0].radius, center=tuple(sc.scene[0].center), max_iterations=0,
                     max_points=20_000, seed=1, estimate_time_offset=True)
    r = run_iabc(pts.x_s, pts.z_s, pts.tool_position, cfg, automl=lean_automl,
                 tool_velocity=m.velocity_at(0.0))
    assert r.time_offset_estimated and abs(r.time_offset_s - delta) < 10 * US
    t_err, a_err = he_errors(r.hand_eye, truth)
    assert t_err < 2e-3 and a_err < 20 * US
    with pytest.raises(CalibrationError, match="tool_velocity or positions_at"):
        run_iabc(pts.x_s, pts.z_s, pts.tool_position, cfg, automl=lean_automl)
    with pytest.raises(CalibrationError, match="tool_velocity"):
        run_iabc(pts.x_s, pts.z_s, pts.tool_position, cfg, automl=lean_automl, tool_velocity=np.zeros((5, 3)))
