"""The rotary axis fit: where the table's axis is in the base frame B, from a sphere fixed on
the table and scanned at several table angles (DESIGN, "Rotary workpiece axis").

1. **Stations** (:func:`find_stations`): runs of the rotary joint's samples during which the
   table stands still; the profiles inside a run belong to that station, profiles while the
   table turns to none.
2. **Station centres** (:func:`fit_station`): the station's points in B (compensated with the
   hand-eye calibration's hand-eye and error model by the caller, who sits above this
   layer) → :func:`~iabc_ros.calibration.fitting.fit_sphere` with the known radius, trimmed
   of outliers; a free-radius fit checks that the radius fits.
3. **The axis** (:func:`fit_axis`): the centres c_k lie on a circle about the axis,
   ``c_k = p + Rot(u, θ_k) (c_0 − p)`` for any point p of the axis and the known table angles
   θ_k. Cold start in closed form (u = the normal of the centres' plane, its sign from the
   turning sense; then p, c_0 linear for that u), refined by least squares over
   (u, p, c_0); standard errors from the Jacobian and the residual. W's origin a is the foot of
   c_0 on the axis, so ``c_0 − a ⟂ u`` (the sphere's centre in W at height 0).

Refusals (:class:`RotaryAxisError`, one line): fewer than three usable stations, stations
that barely turn (their spread cannot give the stated precision), an axis joint that is
constant (``io.rotary``), a radius that does not fit, centres that do not lie on one circle
for the joint's readings (a joint not in radians, a sphere that moved on the table).
Lengths mm, angles rad.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.errors import CalibrationError
from ..core.rotary import angular_coverage, axis_rotation, unit_vector
from .fitting import SphereFit, fit_sphere

__all__ = ["RotaryAxisError", "Station", "StationFit", "AxisFit", "AxisFitConfig",
           "find_stations", "fit_station", "fit_axis"]


class RotaryAxisError(CalibrationError):
    """The rotary axis cannot be calibrated from these stations (one-line reason)."""


@dataclass
class Station:
    """A run of rotary samples with the table still.

    Attributes:
        theta: the table angle (median of the run's samples), rad.
        t_start_ns, t_end_ns: first and last sample stamps of the run.
        n_samples: rotary samples in the run.
    """

    theta: float
    t_start_ns: int
    t_end_ns: int
    n_samples: int

    @property
    def duration_s(self) -> float:
        return (self.t_end_ns - self.t_start_ns) * 1e-9


@dataclass
class StationFit:
    """The sphere measured at one station (B, mm).

    Attributes:
        theta: table angle, rad; center: (3,) fitted centre (known radius).
        rmse: RMS of the known-radius fit; radius_free: the free-radius fit's radius.
        n_points: points of the station; n_used: after trimming.
        residual: (3,) c_k − model of the axis fit (set by :func:`fit_axis`).
    """

    theta: float
    center: np.ndarray
    rmse: float
    radius_free: float
    n_points: int
    n_used: int
    residual: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))


@dataclass
class AxisFitConfig:
    """Limits of the axis fit (mm, rad).

    Attributes:
        min_stations: usable stations needed (≥ 3: two centres do not fix a circle).
        min_coverage: the stations must span at least this arc of the turn.
        prior_sigma: the stated precision of a station centre (mm): with it, the stations'
            geometry must give u to ``max_direction_std`` and a to ``max_origin_std``.
        max_direction_std: rad; max_origin_std: mm.
        max_residual: RMS station residual (mm) above which the centres do not lie on one
            circle for the joint's readings.
    """

    min_stations: int = 3
    min_coverage: float = np.deg2rad(20.0)
    prior_sigma: float = 0.001
    max_direction_std: float = 1e-4
    max_origin_std: float = 0.01
    max_residual: float = 0.05


@dataclass
class AxisFit:
    """The fitted axis (B, mm, rad).

    Attributes:
        direction: (3,) unit u; origin: (3,) a (foot of the sphere centre on the axis).
        center_w: (3,) the sphere centre in W (⟂ u); circle_radius: |center_w|.
        std_direction: (3,) standard errors of u's components (rad); std_origin: (3,) mm;
            std_tilt: the RMS angle of u's uncertainty (rad), sqrt(trace cov(u)).
        prior_std_tilt, prior_std_origin: the same from ``prior_sigma`` (what the stations'
            geometry allows; the refusal uses them).
        residuals: (K, 3) c_k − model; rms: RMS over the K·3 residuals; dof: K·3 − 7.
        coverage: the arc of the turn the stations span, rad.
        cold_start: {direction, origin} of the closed form.
        nfev: evaluations of the refinement.
    """

    direction: np.ndarray
    origin: np.ndarray
    center_w: np.ndarray
    circle_radius: float
    std_direction: np.ndarray
    std_origin: np.ndarray
    std_tilt: float
    prior_std_tilt: float
    prior_std_origin: float
    residuals: np.ndarray
    rms: float
    dof: int
    coverage: float
    cold_start: dict
    nfev: int = 0


# --------------------------------------------------------------------------- stations
def find_stations(stamp_ns: np.ndarray, theta: np.ndarray, *, still_tol: float = 2e-5,
                  min_duration_s: float = 0.1) -> list[Station]:
    """Runs of samples with the table still: consecutive samples whose angles stay within
    ``still_tol`` (rad) of each other (max − min), lasting at least ``min_duration_s``.

    Args:
        stamp_ns: (M,) increasing sample stamps; theta: (M,) angles, rad.
    Returns:
        the stations in time order.
    """
    t = np.asarray(stamp_ns, dtype=np.int64).ravel()
    th = np.asarray(theta, dtype=np.float64).ravel()
    out: list[Station] = []
    n = th.shape[0]
    i = 0
    while i < n:
        lo = hi = th[i]
        j = i + 1
        while j < n:
            v = th[j]
            lo2, hi2 = min(lo, v), max(hi, v)
            if hi2 - lo2 > still_tol:
                break
            lo, hi = lo2, hi2
            j += 1
        if j - i >= 2 and (t[j - 1] - t[i]) * 1e-9 >= min_duration_s:
            out.append(Station(float(np.median(th[i:j])), int(t[i]), int(t[j - 1]), j - i))
        i = j
    return out


def fit_station(points: np.ndarray, radius: float, theta: float, *, trim_sigma: float = 5.0,
                max_trims: int = 3) -> StationFit:
    """The sphere centre of one station: known-radius fit, trimmed, and a free-radius fit.

    Trimming: points farther than ``trim_sigma`` robust sigmas (MAD of the residuals, at least
    1 µm) from the fitted sphere are dropped and the fit repeated (spikes, stray surfaces).

    Args:
        points: (N, 3) the station's points in B, mm (non-finite rows ignored).
        radius: the sphere's known radius, mm.
        theta: the station's table angle (recorded), rad.
    Raises:
        CalibrationError: too few points for a sphere.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    P = P[np.all(np.isfinite(P), axis=1)]
    n = P.shape[0]
    keep = np.ones(n, dtype=bool)
    fit: SphereFit = fit_sphere(P, radius=radius)
    for _ in range(max_trims):
        res = np.linalg.norm(P - fit.center, axis=1) - radius
        sigma = max(1.4826 * float(np.median(np.abs(res[keep] - np.median(res[keep])))), 1e-3)
        new = np.abs(res) <= trim_sigma * sigma
        if new.sum() < 10 or np.array_equal(new, keep):
            break
        keep = new
        fit = fit_sphere(P[keep], radius=radius, center0=fit.center)
    free = fit_sphere(P[keep], center0=fit.center)
    return StationFit(float(theta), fit.center, fit.rmse, free.radius, n, int(keep.sum()))


# --------------------------------------------------------------------------- the axis
def _basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing u to a right-handed orthonormal frame."""
    k = int(np.argmin(np.abs(u)))
    e1 = np.cross(u, np.eye(3)[k])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1)


def _linear_given_u(C: np.ndarray, th: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For a fixed u: c_k = (I − R_k) p + R_k c_0 is linear in (p, c_0); least squares with
    p ⟂ u (the axis point nearest B's origin)."""
    R = axis_rotation(u, th)                            # (K, 3, 3)
    A = np.concatenate([np.eye(3)[None] - R, R], axis=2).reshape(-1, 6)
    A = np.vstack([A, np.concatenate([u, np.zeros(3)])[None]])   # p · u = 0
    b = np.concatenate([C.reshape(-1), [0.0]])
    sol = np.linalg.lstsq(A, b, rcond=None)[0]
    return sol[:3], sol[3:]


def _cold_start(C: np.ndarray, th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """u from the centres' plane (its sign from the turning sense), then p, c_0 for that u."""
    m = C.mean(axis=0)
    _, _, vt = np.linalg.svd(C - m)
    u = vt[2]
    s = 0.0
    for k in range(len(th)):
        for j in range(k + 1, len(th)):
            s += np.sin(th[j] - th[k]) * float(u @ np.cross(C[k] - m, C[j] - m))
    if s < 0:
        u = -u
    p, c0 = _linear_given_u(C, th, u)
    return u, p, c0


class _Model:
    """Parameters x = (δu (2), δp (2), c_0 (3)) about a reference (u_0, p_0)."""

    def __init__(self, u0: np.ndarray, p0: np.ndarray, th: np.ndarray) -> None:
        self.u0, self.p0, self.th = u0, p0, th
        self.e1, self.e2 = _basis(u0)

    def unpack(self, x: np.ndarray):
        u = unit_vector(self.u0 + x[0] * self.e1 + x[1] * self.e2)
        p = self.p0 + x[2] * self.e1 + x[3] * self.e2
        return u, p, x[4:7]

    def centres(self, x: np.ndarray) -> np.ndarray:
        u, p, c0 = self.unpack(x)
        return p + (axis_rotation(u, self.th) @ (c0 - p))

    def derived(self, x: np.ndarray) -> np.ndarray:
        """(6,) u and a = the foot of c_0 on the axis."""
        u, p, c0 = self.unpack(x)
        return np.concatenate([u, p + ((c0 - p) @ u) * u])


def _jacobian(f, x: np.ndarray, h: np.ndarray) -> np.ndarray:
    cols = []
    for i in range(x.shape[0]):
        d = np.zeros_like(x)
        d[i] = h[i]
        cols.append((f(x + d) - f(x - d)).ravel() / (2 * h[i]))
    return np.column_stack(cols)


def fit_axis(stations: list[StationFit], config: AxisFitConfig | None = None) -> AxisFit:
    """u and a from the station centres and their table angles (module docstring).

    Raises:
        RotaryAxisError: fewer than ``min_stations`` stations, a spread too small for the
            stated precision, or centres that do not lie on one circle.
    """
    # deferred: scipy.optimize costs ~0.5 s to import
    from scipy.optimize import least_squares

    cfg = config or AxisFitConfig()
    K = len(stations)
    if K < cfg.min_stations:
        raise RotaryAxisError(f"{K} usable station(s); the axis needs at least {cfg.min_stations} "
                              "table angles with the sphere scanned while the table stands still")
    C = np.array([s.center for s in stations], dtype=np.float64)
    th = np.array([s.theta for s in stations], dtype=np.float64)
    cover = angular_coverage(th)
    if cover < cfg.min_coverage:
        raise RotaryAxisError(
            f"the stations span only {np.rad2deg(cover):.2f} deg of the table's turn (at least "
            f"{np.rad2deg(cfg.min_coverage):.0f} deg needed): turn the table further between stations")
    u0, p0, c00 = _cold_start(C, th)
    cold = {"direction": u0.copy(), "origin": p0 + ((c00 - p0) @ u0) * u0}
    model = _Model(u0, p0, th)
    x0 = np.concatenate([np.zeros(4), c00])

    def fun(x):
        return (model.centres(x) - C).ravel()

    scale = max(float(np.linalg.norm(C - C.mean(axis=0), axis=1).max()), 1.0)
    h = np.array([1e-7, 1e-7, 1e-6 * scale, 1e-6 * scale, 1e-6 * scale, 1e-6 * scale, 1e-6 * scale])
    sol = least_squares(fun, x0, jac=lambda x: _jacobian(fun, x, h), method="lm",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
    x = sol.x
    # re-centre on the solution so the reported u, a and their errors are at the minimum
    u, p, c0 = model.unpack(x)
    model = _Model(u, p, th)
    x = np.concatenate([np.zeros(4), c0])
    r = fun(x)
    J = _jacobian(fun, x, h)
    G = _jacobian(model.derived, x, h)
    dof = 3 * K - 7
    rss = float(r @ r)
    JtJ_inv = np.linalg.pinv(J.T @ J)
    s2 = rss / dof if dof > 0 else 0.0
    cov = G @ (s2 * JtJ_inv) @ G.T
    prior = G @ ((cfg.prior_sigma ** 2) * JtJ_inv) @ G.T
    der = model.derived(x)
    u, a = der[:3], der[3:]
    center_w = c0 - a
    rms = float(np.sqrt(rss / r.size))
    fit = AxisFit(direction=u, origin=a, center_w=center_w,
                  circle_radius=float(np.linalg.norm(center_w)),
                  std_direction=np.sqrt(np.clip(np.diag(cov)[:3], 0, None)),
                  std_origin=np.sqrt(np.clip(np.diag(cov)[3:], 0, None)),
                  std_tilt=float(np.sqrt(max(np.trace(cov[:3, :3]), 0.0))),
                  prior_std_tilt=float(np.sqrt(max(np.trace(prior[:3, :3]), 0.0))),
                  prior_std_origin=float(np.sqrt(max(np.trace(prior[3:, 3:]), 0.0))),
                  residuals=r.reshape(K, 3), rms=rms, dof=dof, coverage=cover,
                  cold_start=cold, nfev=int(sol.nfev))
    for s, res in zip(stations, fit.residuals):
        s.residual = res.copy()
    if fit.prior_std_tilt > cfg.max_direction_std or fit.prior_std_origin > cfg.max_origin_std:
        raise RotaryAxisError(
            f"the stations barely turn: over {np.rad2deg(cover):.1f} deg of the turn with the "
            f"sphere {fit.circle_radius:.1f} mm from the axis, {cfg.prior_sigma * 1e3:g} um per "
            f"centre gives the axis direction to {fit.prior_std_tilt * 1e6:.0f} urad and its "
            f"position to {fit.prior_std_origin * 1e3:.1f} um (limits "
            f"{cfg.max_direction_std * 1e6:.0f} urad, {cfg.max_origin_std * 1e3:g} um): spread "
            "the stations over the turn or put the sphere farther from the axis")
    if rms > cfg.max_residual:
        raise RotaryAxisError(
            f"the station centres do not lie on one circle about an axis for the joint's "
            f"readings (residual {rms * 1e3:.1f} um rms, limit {cfg.max_residual * 1e3:g} um): "
            "is the joint in radians, right-handed, and was the sphere fixed on the table?")
    return fit
