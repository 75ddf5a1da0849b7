"""TrendBoostRegressor: scikit-learn API, exact on a polynomial, and the reason it exists —
smooth extrapolation off the thin part of feature space a sphere scan fills."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.ensemble import HistGradientBoostingRegressor
from sklearn.exceptions import NotFittedError

from iabc_ros.calibration.estimators import RayConstrainedRegressor
from iabc_ros.calibration.candidates import fast_candidates
from iabc_ros.sim.errorfield import DefaultField
from iabc_ros.calibration.estimators import TrendBoostRegressor
from test_automl import sphere_scan


def test_sklearn_api():
    est = TrendBoostRegressor(degree=3, max_iter=20)
    assert est.get_params()["degree"] == 3
    assert clone(est).get_params() == est.get_params()
    with pytest.raises(NotFittedError):
        est.predict(np.zeros((2, 4)))
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (500, 4))
    y = X[:, 0] ** 2 + np.sin(3 * X[:, 1])
    assert est.fit(X, y) is est
    assert est.n_features_in_ == 4 and est.trees_ is not None
    assert est.predict(X).shape == (500,)
    with pytest.raises(ValueError, match="degree must be >= 1"):
        TrendBoostRegressor(degree=0).fit(X, y)
    with pytest.raises(ValueError, match=r"need X \(n, k\) and y \(n,\)"):
        TrendBoostRegressor().fit(X, np.zeros((500, 2)))


def test_trend_alone_is_exact_on_a_polynomial():
    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, (2000, 4)) * [8.0, 8.0, 1.3, 1.3] + [0, 80, 0, 0]
    y = 0.012 - 0.16 * X[:, 2] ** 4 + 0.014 * X[:, 0] * (X[:, 1] - 80) / 64 + 0.012 * X[:, 3] * X[:, 1] / 80
    est = TrendBoostRegressor(degree=4, max_iter=0).fit(X, y)
    assert est.trees_ is None
    Xt = rng.uniform(-1, 1, (500, 4)) * [8.0, 8.0, 1.3, 1.3] + [0, 80, 0, 0]
    yt = 0.012 - 0.16 * Xt[:, 2] ** 4 + 0.014 * Xt[:, 0] * (Xt[:, 1] - 80) / 64 + 0.012 * Xt[:, 3] * Xt[:, 1] / 80
    assert np.max(np.abs(est.predict(Xt) - yt)) < 1e-8


def test_extrapolates_off_the_sphere_better_than_pure_trees():
    """Train on a sphere scan's features and targets (Algorithm 1, DefaultField), predict
    where a step gauge tilted 0.13 rad out of the laser plane puts its points (beta fixed,
    small alpha, every x_s and depth): the trend + trees model must stay close to the
    field there; pure gradient-boosted trees (piecewise constant off the sphere's part of
    the feature space) do not. Measured: 0.6 um vs 2.1 um RMS (offset removed)."""
    field = DefaultField(seed=1)
    s = sphere_scan(12000, seed=3, field=field)
    X, dz = s["X"], s["Y"][:, 1]
    rng = np.random.default_rng(5)
    m = 5000
    off = np.column_stack([rng.uniform(-7.5, 7.5, m), rng.uniform(73, 87, m),
                           rng.uniform(-0.32, -0.14, m), rng.uniform(0.12, 0.14, m)])
    truth = field.delta(*off.T)[1]
    kw = dict(max_iter=150, max_leaf_nodes=31, learning_rate=0.2, random_state=1)
    tb = TrendBoostRegressor(degree=4, **kw).fit(X, dz)
    hg = HistGradientBoostingRegressor(l2_regularization=0.1, **kw).fit(X, dz)

    def rms_um(pred):
        e = pred - truth
        return float(np.sqrt(np.mean((e - e.mean()) ** 2)) * 1e3)  # an offset is the hand-eye's

    e_tb, e_hg = rms_um(tb.predict(off)), rms_um(hg.predict(off))
    assert e_tb < 1.0 and e_tb < 0.5 * e_hg, (e_tb, e_hg)


def test_fast_preset_is_trend_plus_trees_in_the_ray_constraint():
    cands = fast_candidates()
    assert [c.family for c in cands] == ["trend_hgbm_ray"] * len(cands)
    for c in cands:
        est = c.make()
        assert isinstance(est, RayConstrainedRegressor)
        assert isinstance(est.estimator, TrendBoostRegressor)
        assert est.estimator.degree == c.params["trend_degree"]
