"""Kernel 2 (AutoML): candidate grid, CV scored by a sphere fit, determinism, parallelism,
cancellation, failures, and the ray-constrained estimator."""

from __future__ import annotations

import csv
import threading
import warnings
from collections import Counter

import numpy as np
import pytest
from sklearn.base import BaseEstimator, RegressorMixin, clone
from sklearn.ensemble import HistGradientBoostingRegressor
from sklearn.linear_model import LinearRegression
from sklearn.neural_network import MLPRegressor
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import PolynomialFeatures

from iabc_ros.calibration import automl
from iabc_ros.calibration.candidates import Candidate, get_preset, paper_candidates
from iabc_ros.calibration.estimators import RayConstrainedRegressor
from iabc_ros.calibration.automl import make_folds, run_automl
from iabc_ros.sim.errorfield import DefaultField
from iabc_ros.core.errors import CalibrationError, Cancelled
from iabc_ros.calibration.fitting import fit_sphere

Z_L = 80.0
R = 10.0


# ---------------------------------------------------------------------------------------
# A small sphere scan in the sensor frame with a known error field (features and
# targets as Algorithm 1 builds them from the ideal sphere), and a sphere-fit scorer.
def sphere_scan(n_points: int, seed: int = 0, field=None, noise: float = 0.001,
                n_rays: int = 160) -> dict:
    rng = np.random.default_rng(seed)
    u = np.linspace(-8.0, 8.0, n_rays)
    d = np.stack([u, np.zeros_like(u), -np.full_like(u, Z_L)], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    L = np.array([0.0, 0.0, Z_L])
    parts: dict = {k: [] for k in ("X", "Y", "P", "C", "profile")}
    n, prof0 = 0, 0
    while n < n_points:
        m = 200  # profiles per batch: the sphere centre in S moves from profile to profile
        cy = rng.uniform(-0.9 * R, 0.9 * R, m)
        zt = rng.uniform(-7.0, 7.0, m)
        C = np.stack([rng.uniform(-6.0, 6.0, m), cy, zt - np.sqrt(R * R - cy * cy)], axis=1)
        LC = L - C
        b = LC @ d.T
        disc = b * b - (np.sum(LC * LC, axis=1)[:, None] - R * R)
        ok = disc > 0
        t = -b - np.sqrt(np.where(ok, disc, 0.0))
        pi, ri = np.nonzero(ok & (t > 0))
        Q = L + t[pi, ri][:, None] * d[ri]
        nrm = (Q - C[pi]) / R
        keep = (-np.sum(d[ri] * nrm, axis=1) > np.cos(1.3)) & (np.abs(Q[:, 2]) <= 8.0)
        pi, ri, Q, nrm = pi[keep], ri[keep], Q[keep], nrm[keep]
        Cp = C[pi]
        if field is None:
            dx = dz = np.zeros(len(Q))
        else:
            dx, dz = field(*_features(Q, nrm).T)
        # measured = true - delta, plus range noise along the ray
        P = Q - np.stack([dx, np.zeros_like(dx), dz], axis=1) + rng.normal(0, noise, len(Q))[:, None] * d[ri]
        nP = (P - Cp) / np.linalg.norm(P - Cp, axis=1, keepdims=True)
        e = (P - L) / np.linalg.norm(P - L, axis=1, keepdims=True)
        bb = np.sum(e * (L - Cp), axis=1)
        tt = -bb - np.sqrt(np.maximum(bb * bb - (np.sum((L - Cp) ** 2, axis=1) - R * R), 0.0))
        parts["X"].append(_features(P, nP))
        parts["Y"].append((L + tt[:, None] * e - P)[:, [0, 2]])
        parts["P"].append(P)
        parts["C"].append(Cp)
        parts["profile"].append(pi + prof0)
        prof0 += m
        n += len(P)
    return {k: np.concatenate(v)[:n_points] for k, v in parts.items()}


def _features(P, n):
    I = np.stack([-P[:, 0], Z_L - P[:, 2]], axis=1)
    nxz = n[:, [0, 2]]
    alpha = np.arctan2(I[:, 0] * nxz[:, 1] - I[:, 1] * nxz[:, 0], np.sum(I * nxz, axis=1))
    return np.stack([P[:, 0], Z_L - P[:, 2], alpha, np.arctan2(-n[:, 1], n[:, 2])], axis=1)


class SphereScorer:
    """Compensate the validation points, fit a sphere of known radius, return its RMSE (mm)."""

    def __init__(self, P, C):
        self.P, self.C = P, C
        self.calls = 0

    def __call__(self, idx, Y_pred):
        self.calls += 1
        p = self.P[idx].copy()
        p[:, 0] += Y_pred[:, 0]
        p[:, 2] += Y_pred[:, 1]
        return fit_sphere(p - self.C[idx], radius=R).rmse


@pytest.fixture(autouse=True, scope="module")
def _one_openmp_thread():
    """Small fits: one OpenMP thread is as fast and immune to a busy shared machine."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="openmp"):
        yield


@pytest.fixture(scope="module")
def scan():
    return sphere_scan(8_000, seed=3, field=DefaultField())


def _cheap_preset():
    """Three quick candidates with distinct scores (for the mechanics tests)."""
    def ray_poly(d):
        return RayConstrainedRegressor(Pipeline([("poly", PolynomialFeatures(d)),
                                                 ("reg", LinearRegression())]))
    return [Candidate("ray_poly1", "linear_ray", lambda: ray_poly(1), {"degree": 1}),
            Candidate("ray_poly3", "linear_ray", lambda: ray_poly(3), {"degree": 3}),
            Candidate("ray_hgbm20", "hgbm_ray", lambda: RayConstrainedRegressor(
                HistGradientBoostingRegressor(max_iter=20, early_stopping=False, random_state=1)),
                {"max_iter": 20})]


def _key(res):
    return [(r["name"], r["fold_rmse"], r["mean_regression_rmse"]) for r in res.leaderboard]


# ---------------------------------------------------------------------------------------
def test_paper_preset_is_the_108_candidate_grid():
    cands = get_preset("paper")
    assert len(cands) == 108
    assert len({c.name for c in cands}) == 108
    assert Counter(c.family for c in cands) == {"linear": 24, "elasticnet": 36, "svr": 4,
                                                "mlp": 8, "hgbm": 36}
    params = {f: [c.params for c in cands if c.family == f] for f in {c.family for c in cands}}
    poly = {(d, io, b) for d in (1, 2, 3) for io in (True, False) for b in (True, False)}

    def grid(f, key):
        return Counter((p["degree"], p["interaction_only"], p["include_bias"], p[key]) for p in params[f])

    assert grid("linear", "fit_intercept") == Counter({(*p, fi): 1 for p in poly for fi in (True, False)})
    assert grid("elasticnet", "l1_ratio") == Counter({(*p, v): 1 for p in poly for v in (0.1, 0.5, 0.8)})
    assert grid("hgbm", "l2_regularization") == Counter({(*p, v): 1 for p in poly for v in (0.0, 0.01, 0.1)})
    assert sorted((p["C"], p["epsilon"]) for p in params["svr"]) == [(0.1, 0.01), (0.1, 0.1), (1, 0.01), (1, 0.1)]
    assert sorted((p["hidden_layer_sizes"][0], p["max_iter"]) for p in params["mlp"]) == \
        [(h, it) for h in (10, 50, 100, 200) for it in (500, 1000)]

    # the estimators really are built with those parameters
    for c in cands:
        est = c.make()
        assert isinstance(est, Pipeline)
        p = est.get_params()
        steps = dict(est.steps)
        if c.family in ("svr", "mlp"):
            assert "poly" not in steps and "scaler" in steps  # raw (scaled) features
        else:
            assert (p["poly__degree"], p["poly__interaction_only"], p["poly__include_bias"]) == \
                (c.params["degree"], c.params["interaction_only"], c.params["include_bias"])
        rs = {k: v for k, v in p.items() if k.endswith("random_state")}
        assert all(v == 1 for v in rs.values())
        if c.family == "hgbm":
            assert p["reg__estimator__l2_regularization"] == c.params["l2_regularization"]
            assert rs
        elif c.family == "mlp":
            assert p["reg__estimator__hidden_layer_sizes"] == tuple(c.params["hidden_layer_sizes"])
            assert p["reg__estimator__max_iter"] == c.params["max_iter"]
        elif c.family == "svr":
            assert (p["reg__estimator__C"], p["reg__estimator__epsilon"]) == (c.params["C"], c.params["epsilon"])
        elif c.family == "elasticnet":
            assert p["reg__l1_ratio"] == c.params["l1_ratio"]
        elif c.family == "linear":
            assert p["reg__fit_intercept"] == c.params["fit_intercept"]
    assert cands[0].make() is not cands[0].make()  # fresh estimator per call
    assert [c.params["paper_id"] for c in cands] == list(range(108))
    assert cands[107].params == {"degree": 3, "interaction_only": False, "include_bias": False,
                                 "l2_regularization": 0.1, "paper_id": 107}  # the paper's winner


def test_presets_and_errors():
    fast = get_preset("fast")
    assert 1 <= len(fast) <= 4 and all(isinstance(c.make(), RayConstrainedRegressor) for c in fast)
    with pytest.raises(ValueError, match="unknown AutoML preset"):
        get_preset("slow")
    with pytest.raises(ValueError, match="duplicate"):
        get_preset(_cheap_preset() + _cheap_preset()[:1])


def test_fast_preset_on_sphere_scan_reduces_rmse_and_is_deterministic(scan):
    X, Y = scan["X"], scan["Y"]
    scorer = SphereScorer(scan["P"], scan["C"])
    n = len(X)
    baseline = scorer(np.arange(n), np.zeros((n, 2)))
    perfect = scorer(np.arange(n), Y)
    assert baseline > 0.010 and perfect < 1e-9  # the field is tens of um; targets are exact
    calls = []
    res = run_automl(X, Y, scorer, preset="fast", seed=7, progress=lambda f, m: calls.append((f, m)))
    k = len(get_preset("fast")) * 3
    assert len(calls) == k + 1 and calls[-1][0] == 1.0
    assert [f for f, _ in calls] == sorted(f for f, _ in calls)
    assert scorer.calls == k + 2  # + the two reference calls above
    best = res.leaderboard[0]
    assert res.best_name == best["name"] and best["rank"] == 1
    # every fold of the winner: better than 1/5 of the uncompensated RMSE (measured: ~1/12)
    assert max(best["fold_rmse"]) < baseline / 5
    # ranked by the CV, except a winner the region holdout moved to the front
    lb = res.leaderboard[1:] if "region holdout" in res.leaderboard[0]["note"] else res.leaderboard
    assert [r["mean_rmse"] for r in lb] == sorted(r["mean_rmse"] for r in lb)
    assert best["mean_regression_rmse"] < 0.004 and best["fit_time_s"] > 0
    pred = res.best_estimator.predict(X)
    assert pred.shape == (n, 2)
    assert scorer(np.arange(n), pred) < baseline / 5

    # same seed -> identical leaderboard, bit for bit (on a subset to keep the test short)
    sub = np.arange(3000)
    sc4 = SphereScorer(scan["P"][sub], scan["C"][sub])
    a = run_automl(X[sub], Y[sub], sc4, preset="fast", seed=7)
    b = run_automl(X[sub], Y[sub], sc4, preset="fast", seed=7)
    assert _key(a) == _key(b)
    np.testing.assert_array_equal(a.best_estimator.predict(X), b.best_estimator.predict(X))
    c7 = run_automl(X, Y, scorer, preset=_cheap_preset(), seed=7)
    c8 = run_automl(X, Y, scorer, preset=_cheap_preset(), seed=8)
    assert [r["fold_rmse"] for r in c7.leaderboard] != [r["fold_rmse"] for r in c8.leaderboard]
    assert [r["name"] for r in c7.leaderboard] == ["ray_hgbm20", "ray_poly3", "ray_poly1"]


def test_n_jobs_2_gives_the_same_leaderboard(scan):
    X, Y = scan["X"][:6000], scan["Y"][:6000]
    scorer = SphereScorer(scan["P"][:6000], scan["C"][:6000])
    one = run_automl(X, Y, scorer, preset=_cheap_preset(), seed=1, n_jobs=1)
    fracs = []
    two = run_automl(X, Y, scorer, preset=_cheap_preset(), seed=1, n_jobs=2,
                     progress=lambda f, m: fracs.append(f))
    assert [r["name"] for r in one.leaderboard] == [r["name"] for r in two.leaderboard]
    for r1, r2 in zip(one.leaderboard, two.leaderboard):
        np.testing.assert_allclose(r1["fold_rmse"], r2["fold_rmse"], rtol=1e-9)
        np.testing.assert_allclose(r1["mean_regression_rmse"], r2["mean_regression_rmse"], rtol=1e-9)
    assert len(fracs) == 10 and fracs[-1] == 1.0
    # scoring inside the workers (picklable scorer) gives the same numbers
    three = run_automl(X, Y, scorer, preset=_cheap_preset(), seed=1, n_jobs=2, score_in_workers=True)
    for r1, r3 in zip(one.leaderboard, three.leaderboard):
        np.testing.assert_allclose(r1["fold_rmse"], r3["fold_rmse"], rtol=1e-9)


def test_cancel(scan):
    X, Y = scan["X"][:3000], scan["Y"][:3000]
    scorer = SphereScorer(scan["P"][:3000], scan["C"][:3000])
    ev = threading.Event()
    seen = []

    def prog(f, m):
        seen.append(m)
        ev.set()

    with pytest.raises(Cancelled):
        run_automl(X, Y, scorer, preset=_cheap_preset(), progress=prog, cancel=ev)
    assert len(seen) == 1  # stopped right after the first fit
    ev2 = threading.Event()
    ev2.set()
    with pytest.raises(Cancelled):
        run_automl(X, Y, scorer, preset=_cheap_preset(), n_jobs=2, cancel=ev2)
    seen.clear()
    ev3 = threading.Event()
    with pytest.raises(Cancelled):
        run_automl(X, Y, scorer, preset=_cheap_preset(), n_jobs=2, cancel=ev3,
                   progress=lambda f, m: (seen.append(m), ev3.set()))
    assert 1 <= len(seen) <= 2  # the parallel run stops at the first result it sees


class _Broken(RegressorMixin, BaseEstimator):
    def __init__(self, when="fit"):
        self.when = when

    def fit(self, X, y):
        if self.when == "fit":
            raise RuntimeError("cannot fit this")
        self.fitted_ = True
        return self

    def predict(self, X):
        return np.full((len(X), 3), np.nan)  # wrong shape


def test_failing_candidates_do_not_crash_the_run(scan):
    X, Y = scan["X"][:3000], scan["Y"][:3000]
    scorer = SphereScorer(scan["P"][:3000], scan["C"][:3000])

    def picky_scorer(idx, yp):
        if np.all(yp == 0):
            raise ValueError("sphere fit diverged")
        return scorer(idx, yp)

    preset = _cheap_preset()[:1] + [
        Candidate("broken_fit", "x", lambda: _Broken("fit")),
        Candidate("broken_predict", "x", lambda: _Broken("predict")),
        Candidate("mlp_1iter", "x", lambda: RayConstrainedRegressor(
            Pipeline([("m", MLPRegressor(hidden_layer_sizes=(2,), max_iter=1, random_state=1))]))),
    ]
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        res = run_automl(X, Y, picky_scorer, preset=preset, region_top=0)  # the CV alone
    assert not [w for w in rec if "Convergence" in w.category.__name__]  # suppressed ...
    lb = {r["name"]: r for r in res.leaderboard}
    assert res.best_name == "ray_poly1" and res.leaderboard[0]["name"] == "ray_poly1"
    assert lb["broken_fit"]["mean_rmse"] == np.inf and "cannot fit this" in lb["broken_fit"]["note"]
    assert lb["broken_predict"]["mean_rmse"] == np.inf and "shape" in lb["broken_predict"]["note"]
    mlp = lb["mlp_1iter"]
    assert mlp["n_warnings"] >= 3 and mlp["warnings"].get("ConvergenceWarning", 0) >= 3  # ... counted
    assert np.isfinite(mlp["mean_rmse"]) and "ConvergenceWarning" in mlp["note"]
    assert res.warnings.get("ConvergenceWarning", 0) >= 3
    assert [r["rank"] for r in res.leaderboard] == [1, 2, 3, 4]
    # a scorer exception is a failed fold, not a crash
    res2 = run_automl(X, Y, picky_scorer, preset=[Candidate("zero", "x", lambda: _Zero()),
                                                  _cheap_preset()[0]])
    assert res2.leaderboard[1]["name"] == "zero" and "sphere fit diverged" in res2.leaderboard[1]["note"]
    with pytest.raises(CalibrationError, match="every AutoML candidate failed"):
        run_automl(X, Y, scorer, preset=preset[1:3])


class _Zero(RegressorMixin, BaseEstimator):
    def fit(self, X, y):
        self.n_ = 1
        return self

    def predict(self, X):
        return np.zeros((len(X), 2))


def test_input_validation():
    with pytest.raises(ValueError, match=r"X must be \(N, 4\)"):
        run_automl(np.zeros((50, 3)), np.zeros((50, 2)), lambda i, y: 0.0)
    with pytest.raises(ValueError, match="finite"):
        X = np.zeros((50, 4))
        X[3, 1] = np.nan
        run_automl(X, np.zeros((50, 2)), lambda i, y: 0.0)
    with pytest.raises(CalibrationError, match="at least"):
        run_automl(np.zeros((10, 4)), np.zeros((10, 2)), lambda i, y: 0.0)


def test_folds_seeded_and_grouped():
    a = make_folds(1000, 3, seed=1)
    b = make_folds(1000, 3, seed=1)
    assert all(np.array_equal(x[1], y[1]) for x, y in zip(a, b))
    assert not np.array_equal(a[0][1], make_folds(1000, 3, seed=2)[0][1])
    assert np.array_equal(np.sort(np.concatenate([v for _, v in a])), np.arange(1000))
    groups = np.repeat(np.arange(50), 20)
    g = make_folds(1000, 3, seed=1, groups=groups)
    for tr, va in g:
        assert not set(groups[tr]) & set(groups[va])
        assert 250 <= len(va) <= 420
    with pytest.raises(CalibrationError):
        make_folds(10, 3, groups=np.array([0, 0, 0, 0, 0, 1, 1, 1, 1, 1]))


def test_grouped_cv_run(scan):
    X, Y = scan["X"][:3000], scan["Y"][:3000]
    scorer = SphereScorer(scan["P"][:3000], scan["C"][:3000])
    res = run_automl(X, Y, scorer, preset=_cheap_preset()[:2], groups=scan["profile"][:3000])
    assert res.leaderboard[0]["name"] == "ray_poly3"


def test_ray_constrained_regressor_is_an_honest_estimator():
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-8, 8, 400), rng.uniform(72, 88, 400),
                         rng.uniform(-1, 1, 400), rng.uniform(-1, 1, 400)])
    dz = 0.01 * X[:, 2] ** 2 + 0.001 * X[:, 0]
    Y = np.column_stack([-X[:, 0] / X[:, 1] * dz, dz])
    est = RayConstrainedRegressor(Pipeline([("p", PolynomialFeatures(2)), ("r", LinearRegression())]))
    assert est.get_params()["estimator__p__degree"] == 2
    assert not hasattr(est, "estimator_")
    c = clone(est)
    assert c.fit(X, Y) is c and hasattr(c, "estimator_") and c.n_features_in_ == 4
    p = c.predict(X)
    np.testing.assert_allclose(p[:, 1], dz, atol=1e-12)
    np.testing.assert_allclose(p[:, 0], -X[:, 0] / X[:, 1] * p[:, 1], rtol=1e-12)
    with pytest.raises(ValueError):
        clone(est).fit(X, dz)
    # standardisation is undone exactly; without it the same fit
    c2 = RayConstrainedRegressor(est.estimator, standardize_target=False).fit(X, Y)
    np.testing.assert_allclose(c2.predict(X), p, atol=1e-12)


def test_leaderboard_csv(tmp_path, scan):
    X, Y = scan["X"][:2000], scan["Y"][:2000]
    scorer = SphereScorer(scan["P"][:2000], scan["C"][:2000])
    res = run_automl(X, Y, scorer, preset=_cheap_preset()[:2] + [Candidate("bad", "x", lambda: _Broken())])
    res.leaderboard_csv(tmp_path / "lb.csv")
    res.leaderboard_csv(tmp_path / "lb_mm.csv", units="mm")
    rows = list(csv.DictReader(open(tmp_path / "lb.csv")))
    rows_mm = list(csv.DictReader(open(tmp_path / "lb_mm.csv")))
    assert [r["name"] for r in rows] == [r["name"] for r in res.leaderboard]
    assert float(rows[0]["mean_rmse_m"]) == pytest.approx(res.leaderboard[0]["mean_rmse"] / 1000, rel=1e-12)
    assert float(rows_mm[0]["mean_rmse_mm"]) == res.leaderboard[0]["mean_rmse"]
    assert rows[-1]["mean_rmse_m"] == "inf" and "cannot fit" in rows[-1]["note"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lb.csv", "lb_mm.csv"]


@pytest.mark.slow
def test_paper_preset_runs_end_to_end(scan):
    """All 108 candidates fit (warnings allowed, no exceptions); HGBM wins as in the paper."""
    X, Y = scan["X"][:3000], scan["Y"][:3000]
    scorer = SphereScorer(scan["P"][:3000], scan["C"][:3000])
    res = run_automl(X, Y, scorer, preset="paper", seed=0)
    lb = res.leaderboard
    assert len(lb) == 108 and all(np.isfinite(r["mean_rmse"]) for r in lb)
    assert not [r["note"] for r in lb if "Error" in r["note"]]
    assert lb[0]["family"] == "hgbm"
    assert lb[0]["mean_rmse"] < scorer(np.arange(3000), np.zeros((3000, 2))) / 5


# ---------------------------------------------------------------------------------------
# successive halving
def _nine_candidates():
    def ray_poly(d):
        return RayConstrainedRegressor(Pipeline([("poly", PolynomialFeatures(d)),
                                                 ("reg", LinearRegression())]))

    def ray_hgbm(it, leaves):
        return RayConstrainedRegressor(HistGradientBoostingRegressor(
            max_iter=it, max_leaf_nodes=leaves, early_stopping=False, random_state=1))

    out = [Candidate(f"ray_poly{d}", "linear_ray", (lambda d=d: ray_poly(d)), {"degree": d}) for d in (1, 2, 3)]
    out += [Candidate(f"ray_hgbm{it}_{lv}", "hgbm_ray", (lambda it=it, lv=lv: ray_hgbm(it, lv)),
                      {"max_iter": it, "leaves": lv}) for it in (5, 20, 40) for lv in (7, 31)]
    return out


def test_halving_schedule():
    assert automl.halving_schedule(247_000, 108) == [(9149, 108), (27446, 36), (82336, 12), (247000, 4)]
    assert automl.halving_schedule(5000, 108) == [(5000, 108)]       # too few points: one round
    assert automl.halving_schedule(247_000, 3) == [(247_000, 3)]     # few candidates: one round
    s = automl.halving_schedule(8000, 9, factor=3, min_points=1000, final_candidates=2)
    assert s == [(1000, 9), (2828, 3), (8000, 2)]
    with pytest.raises(ValueError):
        automl.halving_schedule(1000, 9, factor=1)


def test_halving_finalists_equal_the_exhaustive_rows_and_winner(scan):
    X, Y = scan["X"], scan["Y"]
    scorer = SphereScorer(scan["P"], scan["C"])
    cands = _nine_candidates()
    kw = dict(preset=cands, seed=3, halving_min_points=1000, halving_final=2)
    ex = run_automl(X, Y, scorer, search="exhaustive", **kw)
    calls = []
    hv = run_automl(X, Y, scorer, search="halving", progress=lambda f, m: calls.append((f, m)), **kw)
    assert ex.search == "exhaustive" and hv.search == "halving"
    # 9 -> 3 survivors; a round on 2828 points (3 x 2828) would cost more than the one extra
    # finalist on all points ((3 - 2) x 8000): straight to the final round with 3
    assert [r["n_points"] for r in hv.rounds[:-1]] == [1000, 8000] and hv.rounds[-1]["round"] == "refit"
    assert hv.best_name == ex.best_name
    assert sorted(r["name"] for r in hv.leaderboard) == sorted(c.name for c in cands)
    assert [r["rank"] for r in hv.leaderboard] == list(range(1, 10))
    ex_rows = {r["name"]: r for r in ex.leaderboard}
    finalists = [r for r in hv.leaderboard if r["search_round"] == 2]
    assert len(finalists) == 3 and hv.leaderboard[:3] == finalists
    # what IABC carries into its later iterations: the final round's candidates, best first
    assert hv.finalists == [r["name"] for r in finalists] == automl.finalists(hv)
    assert automl.finalists(hv, 2) == hv.finalists[:2]
    assert ex.finalists == [r["name"] for r in ex.leaderboard]      # exhaustive: everyone
    for r in finalists:   # scored on all points with the exhaustive folds: identical
        assert r["fold_rmse"] == ex_rows[r["name"]]["fold_rmse"] and r["n_points_scored"] == 8000
    out = [r for r in hv.leaderboard if r["search_round"] < 2]
    assert all("halving: eliminated after round" in r["note"] for r in out)
    assert [r["search_round"] for r in out] == sorted((r["search_round"] for r in out), reverse=True)
    assert len(calls) == (9 + 3) * 3 + 1 and calls[-1][0] == 1.0
    assert [(r["n_candidates"], r["n_duplicates"]) for r in hv.rounds[:-1]] == [(9, 0), (3, 0)]
    assert all(b[0] >= a[0] for a, b in zip(calls, calls[1:]))
    np.testing.assert_allclose(hv.best_estimator.predict(X[:50]), ex.best_estimator.predict(X[:50]))
    # seeded: the same leaderboard again, and with workers
    again = run_automl(X, Y, scorer, search="halving", **kw)
    assert _key(again) == _key(hv)
    par = run_automl(X, Y, scorer, search="halving", n_jobs=2, threads=1, **kw)
    assert _key(par) == _key(hv)


def test_search_option_and_defaults(scan):
    X, Y = scan["X"][:3000], scan["Y"][:3000]
    scorer = SphereScorer(scan["P"][:3000], scan["C"][:3000])
    with pytest.raises(ValueError, match="search must be"):
        run_automl(X, Y, scorer, preset=_cheap_preset(), search="grid")
    assert automl.DEFAULT_SEARCH == {"paper": "halving", "fast": "halving"}
    r = run_automl(X, Y, scorer, preset=_cheap_preset())        # a list: exhaustive
    assert r.search == "exhaustive" and len(r.rounds) == 2
    assert all(row["search_round"] == 1 and row["n_points_scored"] == 3000 for row in r.leaderboard)


def test_halving_drops_functional_duplicates(scan):
    """A candidate whose validation predictions equal an earlier one's bit for bit is a
    duplicate: not fitted beyond fold 1, listed with its twin's scores and a note."""
    X, Y = scan["X"], scan["Y"]
    scorer = SphereScorer(scan["P"], scan["C"])
    cands = _nine_candidates()
    twin = Candidate("ray_hgbm40_31_twin", "hgbm_ray", cands[-1].make, {"twin": True})
    cands = cands[:5] + [twin] + cands[5:]     # the twin comes BEFORE its original: it is kept
    hv = run_automl(X, Y, scorer, preset=cands, search="halving", seed=3, halving_min_points=1000,
                    halving_final=2)
    assert hv.rounds[0]["n_duplicates"] == 1
    row = next(r for r in hv.leaderboard if r["name"] == "ray_hgbm40_31")
    assert "duplicate of ray_hgbm40_31_twin" in row["note"] and row["search_round"] == 1
    twin_row = next(r for r in hv.leaderboard if r["name"] == "ray_hgbm40_31_twin")
    assert "duplicate" not in twin_row["note"]
    assert len(hv.leaderboard) == 10 and [r["rank"] for r in hv.leaderboard] == list(range(1, 11))
    ex = run_automl(X, Y, scorer, preset=cands, search="exhaustive", seed=3)
    assert hv.best_name == ex.best_name


def test_halving_single_finalist_without_full_cv(scan):
    X, Y = scan["X"], scan["Y"]
    scorer = SphereScorer(scan["P"], scan["C"])
    cands = _nine_candidates()
    kw = dict(preset=cands, search="halving", seed=3, halving_min_points=1000, halving_final=1)
    cv = run_automl(X, Y, scorer, halving_final_cv=True, **kw)
    quick = run_automl(X, Y, scorer, halving_final_cv=False, **kw)
    assert quick.best_name == quick.leaderboard[0]["name"]
    assert "single finalist" in quick.leaderboard[0]["note"]
    assert quick.leaderboard[0]["n_points_scored"] < 8000
    assert all(r["n_points"] < 8000 for r in quick.rounds[:-1]) and quick.rounds[-1]["round"] == "refit"
    assert cv.rounds[-2]["n_points"] == 8000 and cv.rounds[-2]["n_candidates"] == 1
    assert quick.best_name == cv.best_name     # the same choice, one full-data CV less
    assert quick.finalists == [quick.best_name] and cv.finalists == [cv.best_name]
    assert sorted(r["name"] for r in quick.leaderboard) == sorted(c.name for c in cands)
    # the fast preset's default: one finalist, refit at once
    assert automl.HALVING_DEFAULTS["fast"][2:] == (1, False)


def test_refit_carried_is_a_competition_of_one(scan):
    """A single carried finalist is refit on all points without CV; its row keeps the
    previous scores, with a note; the model equals a plain refit of the candidate."""
    X, Y = scan["X"][:3000], scan["Y"][:3000]
    cand = _cheap_preset()[2]
    prev = {"name": cand.name, "family": cand.family, "params": {}, "mean_rmse": 0.002, "std_rmse": 0.0,
            "fold_rmse": [0.002] * 3, "note": "old note", "search_round": 2, "n_points_scored": 8000}
    res = automl.refit_carried(X, Y, cand, prev, note="carried")
    assert res.search == "carried" and res.best_name == cand.name and res.finalists == [cand.name]
    assert res.leaderboard == [{**prev, "rank": 1, "note": "carried; old note"}]
    assert prev["note"] == "old note"                       # the caller's row is not modified
    np.testing.assert_array_equal(res.best_estimator.predict(X[:100]), cand.make().fit(X, Y).predict(X[:100]))
    assert [r["round"] for r in res.rounds] == ["refit"]
    assert automl.LATER_CANDIDATES_DEFAULT == {"paper": "finalists", "fast": "finalists"}


def test_declared_structural_duplicates_are_not_fitted_by_halving(scan):
    """A candidate with ``same_as`` is listed as its twin's duplicate without a single fit in
    the halving search; the exhaustive search still fits it (with the twin's scores)."""
    X, Y = scan["X"], scan["Y"]
    scorer = SphereScorer(scan["P"], scan["C"])
    cands = _nine_candidates()
    made = Counter()

    def counting(make, name):
        def f():
            made[name] += 1
            return make()
        return f

    twin = Candidate("ray_hgbm40_31_declared", "hgbm_ray", counting(cands[-1].make, "declared"), {},
                     same_as="ray_hgbm40_31")
    cands = cands + [twin]
    kw = dict(preset=cands, seed=3, halving_min_points=1000, halving_final=2)
    hv = run_automl(X, Y, scorer, search="halving", **kw)
    assert made["declared"] == 0 and hv.rounds[0]["n_duplicates"] == 1
    row = next(r for r in hv.leaderboard if r["name"] == twin.name)
    orig = next(r for r in hv.leaderboard if r["name"] == "ray_hgbm40_31")
    assert "structural duplicate of ray_hgbm40_31" in row["note"] and row["fit_time_s"] == 0.0
    assert row["search_round"] == 1 and (row["fold_rmse"] == orig["fold_rmse"] or orig["search_round"] > 1)
    plain = run_automl(X, Y, scorer, search="halving", **{**kw, "preset": cands[:-1]})
    assert plain.best_name == hv.best_name and plain.finalists == hv.finalists
    ex = run_automl(X, Y, scorer, search="exhaustive", **kw)
    assert made["declared"] == 3
    exr = {r["name"]: r for r in ex.leaderboard}
    assert exr[twin.name]["fold_rmse"] == exr["ray_hgbm40_31"]["fold_rmse"]


def test_paper_grid_declared_duplicates_are_bitwise_duplicates(scan):
    """The paper grid's ``same_as`` declarations (degree-1 interaction_only; HGBM bias column)
    hold: identical predictions, bit for bit, on a sphere scan."""
    cands = {c.name: c for c in paper_candidates()}
    decl = {n: c.same_as for n, c in cands.items() if c.same_as}
    assert len(decl) == 31 and sum(n.startswith("hgbm") for n in decl) == 21
    names = list(cands)
    assert all(names.index(v) < names.index(k) and cands[v].same_as is None for k, v in decl.items())
    X, Y = scan["X"][:1500], scan["Y"][:1500]
    Xt = scan["X"][1500:2500]
    ref = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for k, v in decl.items():
            if v not in ref:
                ref[v] = cands[v].make().fit(X, Y).predict(Xt)
            np.testing.assert_array_equal(cands[k].make().fit(X, Y).predict(Xt), ref[v], err_msg=k)
