"""The IABC iteration with a small local Kernel-2 stand-in (dependency injection)."""
import threading
from types import SimpleNamespace

import numpy as np
import pytest
from sklearn.ensemble import HistGradientBoostingRegressor
from threadpoolctl import threadpool_limits

from iabc_ros.sim.errorfield import DefaultField
from iabc_ros.core.errors import CalibrationError, Cancelled
from iabc_ros.core.geometry import lds_to_workpiece
from iabc_ros.calibration.iabc import IabcConfig, make_sphere_scorer, run_iabc

from synth_lds import HE_A, HE_B, calibration_scan


class TwoHGBM:
    """Minimal (N, 4) -> (N, 2) regressor: one HistGradientBoosting per target."""

    def __init__(self, max_iter=80, l2=0.0):
        self.max_iter, self.l2 = max_iter, l2

    def fit(self, X, Y):
        self.models = [HistGradientBoostingRegressor(max_iter=self.max_iter, l2_regularization=self.l2,
                                                     random_state=1).fit(X, Y[:, i]) for i in range(2)]
        return self

    def predict(self, X):
        return np.column_stack([m.predict(X) for m in self.models])


class StandIn:
    """Kernel-2 stand-in with the assumed ``run_automl`` contract: two candidates, one
    hold-out fold scored by the caller's scorer, the winner refit on all data."""

    def __init__(self):
        self.calls = []

    def __call__(self, X, Y, scorer, *, preset="fast", cv_folds=3, seed=0, n_jobs=1,
                 progress=None, cancel=None):
        assert X.shape[1] == 4 and Y.shape[1] == 2 and np.all(np.isfinite(Y))
        rng = np.random.default_rng(seed)
        perm = rng.permutation(X.shape[0])
        val, tr = perm[: X.shape[0] // cv_folds], perm[X.shape[0] // cv_folds:]
        board = []
        with threadpool_limits(1):
            for i, (name, est) in enumerate([("hgbm_l2_0", TwoHGBM(60, 0.0)), ("hgbm_l2_0.1", TwoHGBM(30, 0.1))]):
                if cancel is not None and cancel.is_set():
                    raise Cancelled("stand-in cancelled")
                est.fit(X[tr], Y[tr])
                score = scorer(val, est.predict(X[val]))
                board.append(dict(name=name, family="hgbm", params={}, mean_rmse=score, std_rmse=0.0,
                                  fit_time_s=0.0))
                if progress is not None:
                    progress((i + 1) / 3, f"{name}: {score * 1e3:.2f} um")
            board.sort(key=lambda r: r["mean_rmse"])
            for r, row in enumerate(board):
                row["rank"] = r + 1
            best = dict(hgbm_l2_0=TwoHGBM(60, 0.0), **{"hgbm_l2_0.1": TwoHGBM(30, 0.1)})[board[0]["name"]]
            best.fit(X, Y)
        self.calls.append(dict(n=X.shape[0], preset=preset, cv_folds=cv_folds, seed=seed, n_jobs=n_jobs))
        return SimpleNamespace(best_estimator=best, leaderboard=board, best_name=board[0]["name"])


@pytest.fixture(scope="module")
def field_scan():
    return calibration_scan(HE_A, seed=3, field=DefaultField(seed=1), noise=0.0015, n_profiles=18)


def test_iabc_beats_traditional_by_more_than_60_percent(field_scan):
    s = field_scan
    events = []
    stand_in = StandIn()
    cfg = IabcConfig(radius=10.0, max_iterations=2, max_points=12000, seed=4, workers=1)
    r = run_iabc(s.x_s, s.z_s, s.tool_position, cfg, automl=stand_in,
                 progress=lambda st, f, m: events.append((st, f, m)))
    assert r.n_points_in == s.n and r.n_points_used == 12000
    assert r.iterations[0].iteration == 0 and r.iterations[0].best_model is None
    assert r.rmse_traditional == pytest.approx(r.iterations[0].rmse)
    assert r.best_iteration >= 1 and r.error_model is not None
    assert r.rmse_final <= 0.4 * r.rmse_traditional, (r.rmse_final, r.rmse_traditional)
    assert r.rmse_final == pytest.approx(r.iterations[r.best_iteration].rmse)
    # the best iteration is the one whose held-out blocks (never trained on) fit best
    assert r.rmse_heldout_final == pytest.approx(min(it.rmse_heldout for it in r.iterations))
    assert r.rmse_heldout_final <= 0.4 * r.rmse_heldout_traditional
    assert r.hand_eye is r.iterations[r.best_iteration].hand_eye
    assert r.traditional_hand_eye is r.traditional.hand_eye
    assert r.feature_ranges.shape == (4, 2) and np.all(r.feature_ranges[:, 0] < r.feature_ranges[:, 1])
    assert r.best_model_name in ("hgbm_l2_0", "hgbm_l2_0.1") and r.leaderboard[0]["rank"] == 1
    # the stopping rule: every kept iteration improved, the last one (if early) did not
    rm = [it.rmse_heldout for it in r.iterations]
    assert all(rm[i] < rm[i - 1] for i in range(1, r.best_iteration + 1))
    assert len(r.iterations) - 1 <= cfg.max_iterations
    # the per-iteration table
    tab = r.table()
    assert [row["iteration"] for row in tab] == list(range(len(r.iterations)))
    assert {"rmse_mm", "translation_mm", "angles_rad", "best_model", "times_s"} <= set(tab[1])
    assert tab[1]["times_s"]["automl_s"] > 0
    # progress: monotone fractions ending at 1.0, stages named
    fr = [f for _, f, _ in events]
    assert fr == sorted(fr) and fr[-1] == 1.0
    assert {"kernel1", "features", "automl", "compensate", "done"} <= {st for st, _, _ in events}
    assert stand_in.calls[0] == dict(n=stand_in.calls[0]["n"], preset="fast", cv_folds=3, seed=4, n_jobs=1)
    # the compensated cloud with the final model and hand-eye is as good as reported
    print("IABC table:", [(row["iteration"], round(row["rmse_mm"] * 1e3, 3)) for row in tab])


def test_iabc_on_the_simulated_cell():
    """The project's simulator: arc sweeps, dropouts, spikes, DefaultField (range errors)."""
    from iabc_ros import sim

    sc = sim.calibration_scenario(seed=2, n_layers=(3, 3))
    scan_, _, truth = sc.run()
    p = truth["per_profile"]["tool_position"][scan_.profile_index()]
    cfg = IabcConfig(radius=sim.CALIBRATION_SPHERE_RADIUS, center=tuple(sc.scene[0].center),
                     max_iterations=1, max_points=10000, seed=1)
    r = run_iabc(scan_.x_s, scan_.z_s, p, cfg, automl=StandIn())
    assert r.best_iteration == 1
    assert r.rmse_final <= 0.4 * r.rmse_traditional, (r.rmse_final, r.rmse_traditional)


def test_scorer_is_the_compensated_sphere_rmse():
    s = calibration_scan(HE_B, seed=5, field=DefaultField(), noise=0.0, n_profiles=12)
    scorer = make_sphere_scorer(s.x_s, s.z_s, s.tool_position, HE_B, 10.0)
    idx = np.arange(0, s.n, 3)
    raw = scorer(idx, np.zeros((idx.size, 2)))
    from iabc_ros.calibration.fitting import fit_sphere
    P = lds_to_workpiece(s.x_s[idx], s.z_s[idx], s.tool_position[idx], HE_B)
    assert raw == pytest.approx(fit_sphere(P, radius=10.0).rmse)
    assert raw > 0.005
    assert scorer(idx, s.delta_true[idx]) < 1e-9          # the true Δ puts them on the sphere
    assert scorer(idx, np.full((idx.size, 2), np.nan)) == float("inf")


def test_cancel_is_prompt(field_scan):
    s = field_scan
    cfg = IabcConfig(radius=10.0, max_iterations=2, max_points=5000)
    ev = threading.Event()
    ev.set()
    with pytest.raises(Cancelled):
        run_iabc(s.x_s, s.z_s, s.tool_position, cfg, automl=StandIn(), cancel=ev)
    # cancelled while Kernel 2 runs (the stand-in checks the event between candidates)
    ev2 = threading.Event()

    def progress(stage, frac, msg):
        if stage == "automl":
            ev2.set()
    with pytest.raises(Cancelled):
        run_iabc(s.x_s, s.z_s, s.tool_position, cfg, automl=StandIn(), cancel=ev2, progress=progress)


def test_zero_iterations_is_the_traditional_method(field_scan):
    s = field_scan
    r = run_iabc(s.x_s, s.z_s, s.tool_position, IabcConfig(radius=10.0, max_iterations=0, max_points=8000),
                 automl=StandIn())
    assert r.best_iteration == 0 and r.error_model is None and r.feature_ranges is None
    assert r.rmse_final == r.rmse_traditional


def test_bad_input_is_a_calibration_error(field_scan):
    s = field_scan
    with pytest.raises(CalibrationError, match="disagree"):
        run_iabc(s.x_s, s.z_s[:-1], s.tool_position, IabcConfig(radius=10.0), automl=StandIn())
    with pytest.raises(CalibrationError, match="wrong radius"):
        run_iabc(s.x_s, s.z_s, s.tool_position, IabcConfig(radius=11.0, max_points=8000), automl=StandIn())


def test_calibrate_then_compensate_a_verification_artifact():
    """End to end on the simulated cell: IABC on the sphere, then Algorithm 2 on the pin
    gauge (absolute distance to the true cylinder in W, not a refit)."""
    from iabc_ros import sim
    from iabc_ros.compensation.compensate import compensate_points

    sc = sim.calibration_scenario(seed=2, n_layers=(3, 4))
    scan_, _, truth = sc.run()
    p = truth["per_profile"]["tool_position"][scan_.profile_index()]
    cfg = IabcConfig(radius=sim.CALIBRATION_SPHERE_RADIUS, max_iterations=1, max_points=20000, seed=2)
    r = run_iabc(scan_.x_s, scan_.z_s, p, cfg, automl=StandIn())
    assert r.error_model is not None
    vs = sim.verification_scenarios(seed=1, names=["pin_gauge_pos2"])[0]
    vscan, _, vtruth = vs.run()
    vp = vtruth["per_profile"]["tool_position"][vscan.profile_index()]
    pin = vs.scene[0]
    ok = ~vtruth["per_point"]["spike"]

    def rms_to_truth(he, model):
        res = compensate_points(vscan.x_s, vscan.z_s, vp, vscan.profile_index(), vscan.pixel, he, model,
                                feature_ranges=r.feature_ranges)
        v = res.P_W[ok] - pin.axis_point
        v -= np.outer(v @ pin.axis_dir, pin.axis_dir)
        return float(np.sqrt(np.mean((np.linalg.norm(v, axis=1) - pin.radius) ** 2)))

    e_trad = rms_to_truth(r.traditional.hand_eye, None)
    e_iabc = rms_to_truth(r.hand_eye, r.error_model)
    print(f"\npin gauge: traditional {e_trad * 1e3:.2f} um, IABC {e_iabc * 1e3:.2f} um")
    assert e_iabc <= 0.5 * e_trad


# ---------------------------------------------------------------------------------------
# later iterations carry the previous iteration's finalists (IabcConfig.later_candidates)
def _cheap_candidates():
    """The nine cheap ray-constrained candidates of test_automl (3 polynomials, 6 HGBM)."""
    from test_automl import _nine_candidates

    return _nine_candidates()


class Recorder:
    """run_automl, recording the candidates and options of every call."""

    def __init__(self):
        self.calls = []

    def __call__(self, X, Y, scorer, **kw):
        from iabc_ros.calibration.automl import run_automl

        self.calls.append({"names": [c.name for c in kw["preset"]], "search": kw.get("search")})
        return run_automl(X, Y, scorer, **kw)


def test_later_iterations_compete_only_the_carried_finalists(field_scan):
    """Iteration 1 runs the whole (halving) grid; iteration 2 cross-validates only its
    finalists, on all points with the exhaustive folds: on this scan the result equals the
    run that searches the whole grid again (its iteration-2 winner is one of the finalists),
    and the best iteration's leaderboard still lists every candidate."""
    s = field_scan
    cands = _cheap_candidates()
    base = dict(radius=10.0, max_iterations=2, max_points=12000, seed=4, preset=cands, search="halving",
                min_improvement=0.0, region_top=0, cv_groups="random", trim_sigma=None,
                holdout_fraction=0.0)
    # (the carrying of finalists, by the plain CV: the scan where iteration 2 is the best)
    with threadpool_limits(1):
        rec_all, rec_fin = Recorder(), Recorder()
        r_all = run_iabc(s.x_s, s.z_s, s.tool_position, IabcConfig(**base, later_candidates="all"),
                         automl=rec_all)
        r_fin = run_iabc(s.x_s, s.z_s, s.tool_position, IabcConfig(**base, later_candidates="finalists"),
                         automl=rec_fin)
    names = [c.name for c in cands]
    assert [c["names"] for c in rec_all.calls] == [names, names]
    fin1 = r_fin.automl_results[0].finalists
    assert 2 <= len(fin1) < len(names) and fin1 == r_all.automl_results[0].finalists
    # iteration 2: only the finalists, best first, no search option (a list: exhaustive)
    assert rec_fin.calls == [{"names": names, "search": "halving"}, {"names": fin1, "search": None}]
    am2 = r_fin.automl_results[1]
    assert am2.search == "exhaustive" and sorted(r["name"] for r in am2.leaderboard) == sorted(fin1)
    assert all(r["n_points_scored"] == r_fin.iterations[2].n_train for r in am2.leaderboard)
    assert r_fin.iterations[1].kernel2 == "whole preset (9 candidates)"
    assert r_fin.iterations[2].kernel2 == f"{len(fin1)} carried finalists of iteration 1"
    # the full search's iteration-2 winner is a finalist of iteration 1, so the runs agree
    assert r_all.automl_results[1].best_name in fin1
    assert [(it.rmse, it.best_model, it.cv_rmse) for it in r_fin.iterations] == \
        [(it.rmse, it.best_model, it.cv_rmse) for it in r_all.iterations]
    assert r_fin.best_iteration == r_all.best_iteration == 2
    np.testing.assert_array_equal(r_fin.error_model.predict(np.zeros((3, 4)) + [1.0, 70.0, 0.1, 0.1]),
                                  r_all.error_model.predict(np.zeros((3, 4)) + [1.0, 70.0, 0.1, 0.1]))
    # the result's leaderboard: the carried rows of iteration 2, then everyone else
    lb = r_fin.leaderboard
    assert sorted(r["name"] for r in lb) == sorted(names) and [r["rank"] for r in lb] == list(range(1, 10))
    assert [r["name"] for r in lb[:len(fin1)]] == [r["name"] for r in am2.leaderboard]
    assert all(r["note"].startswith("not re-run in iteration 2: scores of iteration 1") for r in lb[len(fin1):])
    assert not any("not re-run" in r["note"] for r in r_fin.automl_results[0].leaderboard)  # untouched


def test_a_single_carried_finalist_is_refit_without_cv(field_scan):
    s = field_scan
    cands = _cheap_candidates()
    rec = Recorder()
    cfg = IabcConfig(radius=10.0, max_iterations=2, max_points=12000, seed=4, preset=cands, search="halving",
                     min_improvement=0.0, later_candidates="finalists", max_carried=1)
    with threadpool_limits(1):
        r = run_iabc(s.x_s, s.z_s, s.tool_position, cfg, automl=rec)
    assert len(rec.calls) == 1                       # Kernel 2 ran the grid once
    win = r.automl_results[0].best_name
    am2 = r.automl_results[1]
    assert am2.search == "carried" and am2.best_name == win == r.iterations[2].best_model
    assert am2.leaderboard[0]["note"].startswith("carried from iteration 1")
    assert am2.leaderboard[0]["mean_rmse"] == r.automl_results[0].leaderboard[0]["mean_rmse"]
    assert "refit without CV" in r.iterations[2].kernel2
    with pytest.raises(CalibrationError, match="later_candidates"):
        run_iabc(s.x_s, s.z_s, s.tool_position, IabcConfig(radius=10.0, later_candidates="top"), automl=rec)


def test_later_candidates_defaults():
    from iabc_ros.calibration.iabc import _later_candidates_mode

    assert _later_candidates_mode(IabcConfig(radius=1.0, preset="paper")) == "finalists"
    assert _later_candidates_mode(IabcConfig(radius=1.0, preset="fast")) == "finalists"
    assert _later_candidates_mode(IabcConfig(radius=1.0, preset="fast", later_candidates="all")) == "all"
    # a Kernel-2 stand-in whose names are not the preset's gets the whole preset again
    stand_in = StandIn()
    s = calibration_scan(HE_A, seed=3, field=DefaultField(seed=1), noise=0.0015, n_profiles=12)
    r = run_iabc(s.x_s, s.z_s, s.tool_position,
                 IabcConfig(radius=10.0, max_iterations=2, max_points=8000, later_candidates="finalists",
                            min_improvement=0.0), automl=stand_in)
    assert [c["preset"] for c in stand_in.calls] == ["fast"] * len(stand_in.calls)
    assert all(it.kernel2.startswith("whole preset") for it in r.iterations[1:])
