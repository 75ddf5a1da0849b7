"""Error-model estimators of our own (scikit-learn API), used by the AutoML presets.

:class:`RayConstrainedRegressor` — dz_s from any regressor, dx_s from the laser ray (the
error of a triangulation point is along its ray, as are Algorithm 1's targets).

:class:`TrendBoostRegressor` — a smooth polynomial trend plus boosted trees on what the
trend leaves. Why it exists (issue #3, measured on the project's simulator):

A sphere scan cannot tell some error-field terms from a small rotation of the sensor:
a Δz proportional to β·(d_SZ − z_L) moves the points of *any* surface, to first order,
like a rotation about the sensor's X axis (the normal shift of a rotation ε is
−ε·z_s·n_y, a function of the four features). Kernel 1 therefore keeps ~1 mrad of the
traditional angle error and the error model has to carry the equivalent correction. On the
sphere every model does; on other surfaces only a model that *extrapolates smoothly* across
the feature space does, because the sphere's points fill only a thin, curved part of it
(β is tied to the position of the profile on the sphere, α to the position on the line).
Pure gradient-boosted trees are piecewise constant off that part: on a step gauge tilted
0.13 rad out of the laser plane they left −1.9 µm of a −5.2 µm traditional deviation
(seed-1 mounting, laser line along machine Y), while a degree-4 polynomial trend with
trees on the residual left +0.1 µm, at a calibration sphere RMSE 1-3 % above the pure trees.

The trend is a ridge regression on the degree-``degree`` polynomial of the standardised
features (all interactions); the trees (``HistGradientBoostingRegressor``) fit the residual,
so they only have to learn the small, local rest of the field.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin, clone
from sklearn.ensemble import HistGradientBoostingRegressor
from sklearn.linear_model import Ridge
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import PolynomialFeatures, StandardScaler
from sklearn.utils.validation import check_is_fitted

__all__ = ["TrendBoostRegressor", "RayConstrainedRegressor", "RANDOM_STATE"]


#: random_state of every stochastic estimator (the paper: "all the random states were set as 1").
RANDOM_STATE = 1


class TrendBoostRegressor(RegressorMixin, BaseEstimator):
    """Polynomial ridge trend + HistGradientBoosting on its residual (single output).

    Parameters:
        degree: degree of the polynomial trend (>= 1).
        alpha: ridge penalty of the trend, on standardised polynomial terms.
        max_iter, max_leaf_nodes, learning_rate, l2_regularization, early_stopping,
        validation_fraction, n_iter_no_change: of the residual trees (0 ``max_iter`` = trend only).
        random_state: of the trees.

    Attributes (after fit): ``trend_`` (Pipeline), ``trees_`` (or None), ``n_features_in_``.
    """

    def __init__(self, degree: int = 4, alpha: float = 1e-6, max_iter: int = 300,
                 max_leaf_nodes: int = 31, learning_rate: float = 0.1,
                 l2_regularization: float = 0.1, early_stopping: bool = True,
                 validation_fraction: float = 0.1, n_iter_no_change: int = 10,
                 random_state: int = 1):
        self.degree = degree
        self.alpha = alpha
        self.max_iter = max_iter
        self.max_leaf_nodes = max_leaf_nodes
        self.learning_rate = learning_rate
        self.l2_regularization = l2_regularization
        self.early_stopping = early_stopping
        self.validation_fraction = validation_fraction
        self.n_iter_no_change = n_iter_no_change
        self.random_state = random_state

    def fit(self, X, y):
        X = np.asarray(X, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if X.ndim != 2 or y.ndim != 1 or y.shape[0] != X.shape[0]:
            raise ValueError("TrendBoostRegressor: need X (n, k) and y (n,)")
        if int(self.degree) < 1:
            raise ValueError(f"TrendBoostRegressor: degree must be >= 1, got {self.degree!r}")
        self.trend_ = Pipeline([("scale", StandardScaler()),
                                ("poly", PolynomialFeatures(int(self.degree), include_bias=False)),
                                ("ridge", Ridge(alpha=float(self.alpha)))]).fit(X, y)
        self.trees_ = None
        if int(self.max_iter) > 0:
            r = y - self.trend_.predict(X)
            self.trees_ = HistGradientBoostingRegressor(
                max_iter=int(self.max_iter), max_leaf_nodes=int(self.max_leaf_nodes),
                learning_rate=float(self.learning_rate),
                l2_regularization=float(self.l2_regularization),
                early_stopping=bool(self.early_stopping),
                validation_fraction=self.validation_fraction,
                n_iter_no_change=int(self.n_iter_no_change),
                random_state=self.random_state).fit(X, r)
        self.n_features_in_ = X.shape[1]
        return self

    def predict(self, X):
        check_is_fitted(self, "trend_")
        X = np.asarray(X, dtype=np.float64)
        out = np.asarray(self.trend_.predict(X), dtype=np.float64)
        if self.trees_ is not None:
            out = out + self.trees_.predict(X)
        return out


class RayConstrainedRegressor(RegressorMixin, BaseEstimator):
    """Predict dz_s with ``estimator`` and derive dx_s so that the correction lies on the ray.

    A laser-triangulation point is measured somewhere along the ray from the virtual
    emission point L_S = (0, 0, z_L) through the pixel's line of sight, so its error is
    (to first order) along that ray: (dx_s, dz_s) = t * (x_s, z_s - z_L) = t * (x_s, -d_SZ),
    hence ``dx_s = -x_s / d_SZ * dz_s``. The training targets of Algorithm 1 are exactly on
    the ray (Q_S is the intersection of the line L_S -> P_S with the sphere), so this model
    loses nothing on them and fits one target instead of two.

    Parameters:
        estimator: single-output regressor for dz_s (cloned at fit).
        x_col, d_col: columns of X holding x_s and d_SZ (both mm).
        standardize_target: fit the estimator on dz_s / std(dz_s) and scale back, which
            makes tolerance-based stopping rules independent of the target's unit.

    Attributes (after fit): ``estimator_``, ``target_scale_``, ``n_features_in_``.
    """

    #: the correction lies on the laser ray (what :mod:`.modeltable` tabulates: dz_s only)
    ray_constrained = True

    def __init__(self, estimator=None, x_col: int = 0, d_col: int = 1,
                 standardize_target: bool = True):
        self.estimator = estimator
        self.x_col = x_col
        self.d_col = d_col
        self.standardize_target = standardize_target

    def fit(self, X, y):
        X = np.asarray(X, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if X.ndim != 2 or y.ndim != 2 or y.shape[1] != 2 or y.shape[0] != X.shape[0]:
            raise ValueError("RayConstrainedRegressor: need X (n, k) and y (n, 2) = (dx_s, dz_s)")
        base = self.estimator if self.estimator is not None else HistGradientBoostingRegressor(
            random_state=RANDOM_STATE)
        dz = y[:, 1]
        scale = float(np.std(dz)) if self.standardize_target else 1.0
        if not np.isfinite(scale) or scale <= 0.0:
            scale = 1.0
        self.target_scale_ = scale
        self.estimator_ = clone(base).fit(X, dz / scale)
        self.n_features_in_ = X.shape[1]
        return self

    def predict(self, X):
        check_is_fitted(self, "estimator_")
        X = np.asarray(X, dtype=np.float64)
        dz = np.asarray(self.estimator_.predict(X), dtype=np.float64).reshape(-1) * self.target_scale_
        d = X[:, self.d_col]
        dx = np.divide(-X[:, self.x_col] * dz, d, out=np.zeros_like(dz), where=d != 0.0)
        return np.column_stack([dx, dz])
