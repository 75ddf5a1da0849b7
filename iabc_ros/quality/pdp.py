"""Partial dependence and ICE of an error model (paper Figs. 10–12), computed here.

Owns the sweeps behind the report's PDP / ICE plots: one or two of the four Algorithm-1
features ``[x_s mm, d_SZ mm, α rad, β rad]`` are swept over a grid on a seeded subsample of
rows and the model predicts ``(Δx_s, Δz_s)`` for every grid point. It works for any estimator
with ``predict(X (n, 4)) -> (n, 2)`` (sklearn's ``partial_dependence`` refuses estimators that
are not recognised regressors/classifiers). Also :func:`_predict`, the chunked
single-threaded ``model.predict`` the residuals use too.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..calibration.features import FEATURE_NAMES

__all__ = ["partial_dependence_ice", "partial_dependence_2d"]


def _sample_rows(X: np.ndarray, n: int, seed: int) -> np.ndarray:
    """The finite rows of ``X`` (N, 4); a seeded subsample of ``n`` of them when there are more."""
    X = X[np.all(np.isfinite(X), axis=1)]
    if X.shape[0] > n:
        X = X[np.random.default_rng(seed).choice(X.shape[0], size=n, replace=False)]
    return X


def _grid(col: np.ndarray, n: int, q: float = 0.01) -> np.ndarray:
    """``n`` grid values (n,) over the q … 1 − q quantiles of ``col`` (M,)."""
    lo, hi = np.quantile(col, [q, 1.0 - q])
    if not hi > lo:
        lo, hi = float(col.min()), float(col.max()) + 1e-9
    return np.linspace(lo, hi, n)


def _single_thread():
    """Limit OpenMP / BLAS pools to one thread: HistGradientBoosting's OpenMP threads only
    contend for these small batches (on a loaded 2-core machine, by an order of magnitude)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a scikit-learn dependency
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(limits=1)


def _predict(model: Any, X: np.ndarray, chunk: int = 100_000) -> np.ndarray:
    """model.predict of ``X`` (n, 4) in chunks, single-threaded; (n, 2) float64."""
    parts = []
    with _single_thread():
        for i in range(0, X.shape[0], chunk):
            parts.append(np.asarray(model.predict(X[i:i + chunk]), dtype=np.float64).reshape(-1, 2))
    return np.concatenate(parts) if parts else np.zeros((0, 2))


def partial_dependence_ice(model: Any, X: np.ndarray, *, n_samples: int = 500, n_grid: int = 20,
                           n_ice: int = 40, seed: int = 0) -> list[dict]:
    """Single-feature PDP + ICE for each of the 4 features of ``X`` (N, 4).

    Each sample row is repeated over a grid of one feature (1 … 99 % quantiles of it), the
    model predicts (Δx_s, Δz_s); the ICE curves are the per-row predictions, the PDP
    their mean. Returns [{feature, grid (G,), pdp (G, 2), ice (G, n_ice, 2), deciles}] (mm).
    """
    Xs = _sample_rows(np.asarray(X, dtype=np.float64), n_samples, seed)
    n = Xs.shape[0]
    out = []
    for j in range(4):
        g = _grid(Xs[:, j], n_grid)
        Xr = np.repeat(Xs[None, :, :], g.shape[0], axis=0)
        Xr[:, :, j] = g[:, None]
        pred = _predict(model, Xr.reshape(-1, 4)).reshape(g.shape[0], n, 2)
        out.append({"feature": FEATURE_NAMES[j], "grid": g, "pdp": pred.mean(axis=1),
                    "ice": pred[:, :min(n_ice, n), :],
                    "deciles": np.quantile(Xs[:, j], np.linspace(0.1, 0.9, 9))})
    return out


def partial_dependence_2d(model: Any, X: np.ndarray, pairs: Sequence[tuple[int, int]] | None = None, *,
                          n_samples: int = 100, n_grid: int = 12, seed: int = 0) -> list[dict]:
    """Two-feature PDPs (paper Figs. 11–12) of ``X`` (N, 4) for each pair (default: all six).
    Returns [{pair (i, j), grid_i (Gi,), grid_j (Gj,), pdp (Gi, Gj, 2) mm}]."""
    Xs = _sample_rows(np.asarray(X, dtype=np.float64), n_samples, seed)
    n = Xs.shape[0]
    pairs = pairs or [(i, j) for i in range(4) for j in range(i + 1, 4)]
    out = []
    for i, j in pairs:
        gi, gj = _grid(Xs[:, i], n_grid), _grid(Xs[:, j], n_grid)
        A, B = np.meshgrid(gi, gj, indexing="ij")
        Xr = np.repeat(Xs[None, :, :], A.size, axis=0)
        Xr[:, :, i] = A.reshape(-1)[:, None]
        Xr[:, :, j] = B.reshape(-1)[:, None]
        pred = _predict(model, Xr.reshape(-1, 4)).reshape(A.size, n, 2)
        out.append({"pair": (i, j), "grid_i": gi, "grid_j": gj,
                    "pdp": pred.mean(axis=1).reshape(gi.shape[0], gj.shape[0], 2)})
    return out
