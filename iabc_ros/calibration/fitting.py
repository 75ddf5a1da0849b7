"""Geometric fits used inside the calibration (mm).

``fit_sphere`` minimises orthogonal distances ``‖P − c‖ − r`` (not the algebraic residual):
an algebraic (linear) fit gives the initial guess, then a least-squares refinement with the
analytic Jacobian. With a known radius only the centre is solved for.

The refinement with the linear loss is a damped Gauss–Newton (Levenberg–Marquardt) on the
3×3 / 4×4 normal equations, written out here because it is the inner loop of the AutoML
scorer (hundreds of fits per calibration) — it is several times faster than a generic solver
on 250 k points. The Huber loss uses ``scipy.optimize.least_squares`` (TRF). Both minimise
the same objective; tests check they agree on clean data.

(Verification fits of other artifacts — cylinder, step — live in :mod:`iabc_ros.quality.verify`.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.errors import CalibrationError
from ..core.parallel import single_thread_blas

__all__ = ["SphereFit", "fit_sphere", "algebraic_sphere"]


@dataclass
class SphereFit:
    """Result of :func:`fit_sphere`.

    Attributes:
        center: (3,) sphere centre, mm.
        radius: radius, mm (the given one when it was fixed).
        rmse: RMS of the orthogonal residuals, mm (weighted RMS when weights were given).
        residuals: (N,) signed orthogonal residuals ``‖P − c‖ − r``, mm.
        n: number of points used.
        radius_fixed: True when the radius was given, not fitted.
        nfev: residual evaluations of the geometric refinement.
    """

    center: np.ndarray
    radius: float
    rmse: float
    residuals: np.ndarray
    n: int
    radius_fixed: bool = True
    nfev: int = 0


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """Vector dot product without BLAS: a multi-threaded BLAS ddot on a loaded machine is
    ~50× slower than this single-threaded loop, and these fits run in tight loops."""
    return float(np.einsum("i,i->", a, b))


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise CalibrationError(f"sphere fit: points must be (N, 3), got {p.shape}")
    return p


def _algebraic_soa(x, y, z, w=None):
    """Algebraic sphere on centred coordinates via 4x4 normal equations → (c (3,), r or nan)."""
    # rows [2x, 2y, 2z, 1] · [cx, cy, cz, k] = x²+y²+z²
    cols = (x, y, z)
    b = x * x + y * y + z * z
    M = np.empty((4, 4))
    v = np.empty(4)
    wt = np.ones_like(x) if w is None else w
    for i in range(3):
        wi = wt * cols[i]
        for j in range(i, 3):
            M[i, j] = M[j, i] = 4.0 * _dot(wi, cols[j])
        M[i, 3] = M[3, i] = 2.0 * wi.sum()
        v[i] = 2.0 * _dot(wi, b)
    M[3, 3] = wt.sum()
    v[3] = _dot(wt, b)
    try:
        sol = np.linalg.solve(M, v)
    except np.linalg.LinAlgError:
        return np.zeros(3), float("nan")
    if not np.all(np.isfinite(sol)):
        return np.zeros(3), float("nan")
    c = sol[:3]
    r2 = sol[3] + c @ c
    # a (near) planar set gives a huge, meaningless radius
    if not (r2 > 0) or np.linalg.cond(M) > 1e14:
        return c, float("nan")
    return c, float(np.sqrt(r2))


def algebraic_sphere(points: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Linear least-squares sphere ``‖P‖² = 2 P·c + k`` (points centred first for conditioning).

    Returns ``(center (3,), radius)``; the radius is ``nan`` for a degenerate (planar) set.
    """
    p = _as_points(points)
    m = p.mean(axis=0)
    w = None if weights is None else np.asarray(weights, dtype=np.float64)
    c, r = _algebraic_soa(p[:, 0] - m[0], p[:, 1] - m[1], p[:, 2] - m[2], w)
    return c + m, r


def _lm_sphere(x, y, z, c0, r0, fixed, w, max_iter):
    """Levenberg–Marquardt on orthogonal sphere residuals (SoA, centred coordinates)."""
    npar = 3 if fixed else 4
    par = np.concatenate([c0, [] if fixed else [r0]]).astype(np.float64)
    r_fixed = r0

    def eval_(pr):
        dx = x - pr[0]
        dy = y - pr[1]
        dz = z - pr[2]
        d = np.sqrt(dx * dx + dy * dy + dz * dz)
        e = d - (r_fixed if fixed else pr[3])
        cost = _dot(e * e, w) if w is not None else _dot(e, e)
        return dx, dy, dz, d, e, cost

    dx, dy, dz, d, e, cost = eval_(par)
    nfev = 1
    lam = 1e-6
    for _ in range(max_iter):
        dd = np.where(d > 0, d, 1.0)
        ux, uy, uz = dx / dd, dy / dd, dz / dd   # J = -[ux, uy, uz, (1)]
        cols = [ux, uy, uz] + ([] if fixed else [np.ones_like(ux)])
        wc = cols if w is None else [c * w for c in cols]
        A = np.empty((npar, npar))
        g = np.empty(npar)
        for i in range(npar):
            for j in range(i, npar):
                A[i, j] = A[j, i] = _dot(wc[i], cols[j])
            g[i] = _dot(wc[i], e)          # -J^T e
        accepted = False
        for _inner in range(12):
            Ad = A + lam * np.diag(np.diag(A))
            try:
                step = np.linalg.solve(Ad, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            trial = par + step
            tdx, tdy, tdz, td, te, tcost = eval_(trial)
            nfev += 1
            if tcost <= cost:
                par = trial
                dx, dy, dz, d, e = tdx, tdy, tdz, td, te
                # converged: the step is below a picometre or the cost no longer falls
                converged = (cost - tcost) <= 1e-12 * max(cost, 1e-300) or \
                    np.linalg.norm(step) <= 1e-9
                cost = tcost
                lam = max(lam / 10.0, 1e-12)
                accepted = True
                break
            lam *= 10.0
        if not accepted or converged:
            break
    return par, nfev


@single_thread_blas
def fit_sphere(points: np.ndarray, radius: float | None = None, weights: np.ndarray | None = None,
               loss: str = "linear", f_scale: float = 0.01, center0: np.ndarray | None = None,
               max_nfev: int | None = None) -> SphereFit:
    """Geometric (orthogonal-distance) sphere fit.

    Args:
        points: (N, 3) points, mm (N >= 4, or >= 3 with a known radius).
        radius: known radius (mm) → only the centre is fitted; None → radius fitted too.
        weights: optional (N,) non-negative weights of the squared residuals.
        loss: ``'linear'`` (least squares) or ``'huber'`` (robust, soft threshold ``f_scale`` mm).
        f_scale: Huber soft threshold in mm.
        center0: optional initial centre (otherwise the algebraic fit).
        max_nfev: cap on refinement iterations (default 50).
    Returns:
        :class:`SphereFit`.
    Raises:
        CalibrationError: too few or non-finite points, or a non-positive radius.
    """
    p = _as_points(points)
    n = p.shape[0]
    fixed = radius is not None
    if fixed:
        radius = float(radius)
        if not np.isfinite(radius) or radius <= 0:
            raise CalibrationError(f"sphere fit: radius must be > 0, got {radius}")
    if n < (3 if fixed else 4):
        raise CalibrationError(f"sphere fit: too few points ({n})")
    if not np.all(np.isfinite(p)):
        raise CalibrationError("sphere fit: points contain NaN or Inf")
    if loss not in ("linear", "huber"):
        raise ValueError(f"fit_sphere: loss must be 'linear' or 'huber', got {loss!r}")
    w = None
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64).reshape(n)
        if np.any(w < 0) or not np.all(np.isfinite(w)):
            raise CalibrationError("sphere fit: weights must be finite and >= 0")

    # Work relative to the centroid (structure of arrays): conditioning and speed.
    m = p.mean(axis=0)
    x = p[:, 0] - m[0]
    y = p[:, 1] - m[1]
    z = p[:, 2] - m[2]
    if center0 is not None:
        c0 = np.asarray(center0, dtype=np.float64).reshape(3) - m
        r0 = float(np.sqrt(np.mean((x - c0[0]) ** 2 + (y - c0[1]) ** 2 + (z - c0[2]) ** 2)))
    else:
        c0, r0 = _algebraic_soa(x, y, z, w)
        if not np.isfinite(r0):  # (near) planar set: start one radius off the best plane
            step = max(1, n // 5000)
            q = np.column_stack([x[::step], y[::step], z[::step]])
            _, _, vt = np.linalg.svd(q, full_matrices=False)
            c0 = vt[2] * (radius if fixed else 1.0)
            r0 = radius if fixed else 1.0
    if fixed:
        # keep the algebraic direction (the side of the curvature) but the known radius:
        # the centroid of a cap lies within one radius of the centre
        nd = np.linalg.norm(c0)
        if nd > 0 and nd > 1.05 * radius:
            c0 = c0 / nd * radius
        r0 = radius

    max_iter = 50 if max_nfev is None else int(max_nfev)
    if loss == "linear":
        par, nfev = _lm_sphere(x, y, z, c0, r0, fixed, w, max_iter)
    else:
        q = np.column_stack([x, y, z])
        sw = None if w is None else np.sqrt(w)

        def fun(pr):
            d = np.sqrt(np.sum((q - pr[:3]) ** 2, axis=1))
            res = d - (radius if fixed else pr[3])
            return res if sw is None else res * sw

        def jac(pr):
            v = q - pr[:3]
            d = np.sqrt(np.sum(v * v, axis=1))
            d = np.where(d > 0, d, 1.0)
            J = np.empty((n, 3 if fixed else 4))
            J[:, :3] = -v / d[:, None]
            if not fixed:
                J[:, 3] = -1.0
            return J if sw is None else J * sw[:, None]

        x0 = c0 if fixed else np.concatenate([c0, [r0]])
        from scipy.optimize import least_squares  # deferred: scipy.optimize costs ~0.5 s to import

        sol = least_squares(fun, x0, jac=jac, method="trf", loss="huber", f_scale=f_scale,
                            x_scale="jac", max_nfev=max_iter * 4, xtol=1e-12, ftol=1e-12,
                            gtol=1e-12)
        par, nfev = sol.x, int(sol.nfev)

    center = par[:3] + m
    r = radius if fixed else float(par[3])
    res = np.sqrt((x - par[0]) ** 2 + (y - par[1]) ** 2 + (z - par[2]) ** 2) - r
    if w is None:
        rmse = float(np.sqrt(np.mean(res * res)))
    else:
        rmse = float(np.sqrt(np.sum(w * res * res) / max(np.sum(w), 1e-300)))
    return SphereFit(center=center, radius=float(r), rmse=rmse, residuals=res, n=n,
                     radius_fixed=fixed, nfev=int(nfev))
