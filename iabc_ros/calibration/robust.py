"""Robust trimming of Kernel-2 training targets (spikes, edge artefacts, multiple reflections).

Algorithm 1's target of a point is its along-ray distance to the ideal sphere, so a spike
(a point displaced along its ray by 0.05–0.5 mm) or a multiple reflection becomes a target
of that size, and a model that fits it carries a local bump onto every surface. The sphere
fit of Kernel 1 is robust to a few of them; Kernel 2's candidates (least squares, boosted
trees on squared loss) are not.

:func:`trim_targets` removes them before Kernel 2: a quick, low-capacity model of Δz_s
(HistGradientBoosting, ``max_iter`` 50, on a seeded subsample for the fit, predicted on all
points) takes the smooth field out, and a point whose residual is more than ``k`` robust
sigmas (1.4826 · MAD) from the median is dropped. The field itself is not trimmed (the
residual of a smooth model is small even at −150 µm grazing-angle targets); what is
removed is counted and reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.ensemble import HistGradientBoostingRegressor

__all__ = ["TrimResult", "trim_targets"]


@dataclass
class TrimResult:
    """keep (N,) bool; n_trimmed; sigma_mm (robust sigma of the residual); threshold_mm."""

    keep: np.ndarray
    n_trimmed: int
    sigma_mm: float
    threshold_mm: float

    def as_dict(self) -> dict:
        return {"n_trimmed": int(self.n_trimmed), "sigma_m": self.sigma_mm * 1e-3,
                "threshold_m": self.threshold_mm * 1e-3}


def trim_targets(X: np.ndarray, Y: np.ndarray, k: float = 6.0, *, max_fit_points: int = 60000,
                 seed: int = 0, min_sigma_mm: float = 0.0005) -> TrimResult:
    """Mask of the targets to keep (module docstring).

    Args:
        X: (N, 4) features; Y: (N, 2) targets (dz_s = column 1 is tested), mm.
        k: threshold in robust sigmas (6: a Gaussian point is dropped with p ≈ 2e-9).
        max_fit_points: the quick model is fitted on at most this many points.
        min_sigma_mm: floor of the robust sigma (a noise-free simulation would trim
            every point that is not exactly on the model).
    """
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(Y, dtype=np.float64).reshape(-1, 2)[:, 1]
    n = X.shape[0]
    if n < 100:
        return TrimResult(np.ones(n, bool), 0, float("nan"), float("nan"))
    fit = np.arange(n)
    if n > max_fit_points:
        fit = np.sort(np.random.default_rng(seed).choice(n, max_fit_points, replace=False))
    # squared loss would chase the spikes; absolute error is as fast and ignores them
    m = HistGradientBoostingRegressor(loss="absolute_error", max_iter=50, max_leaf_nodes=31,
                                      learning_rate=0.2, early_stopping=False, random_state=1)
    m.fit(X[fit], y[fit])
    r = y - m.predict(X)
    med = float(np.median(r))
    sigma = max(1.4826 * float(np.median(np.abs(r - med))), float(min_sigma_mm))
    keep = np.abs(r - med) <= k * sigma
    return TrimResult(keep, int((~keep).sum()), sigma, k * sigma)
