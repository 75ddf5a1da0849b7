"""Kernel 1 — the analytical kernel: hand-eye parameters from scans of a sphere.

Model (DESIGN §1): ``P_W = p_T + t + R(a, b, c) q`` with ``q = (x_s, 0, z_s)`` and
``R = Rx(a) Ry(b) Rz(c)``; with the sphere radius r known and the centre c fixed
(default: workpiece origin — only ``t − c`` is observable), minimise ``Σ ρ(e_i)`` with

- TLS residual ``e = ‖P_W − c‖ − r`` (orthogonal distance; the default), or
- LLS residual ``e = ‖P_W − c‖² − r²``,

using ``scipy.optimize.least_squares`` with an analytic Jacobian
(``∂P/∂t = I``, ``∂P/∂θ = (∂R/∂θ) q``; TLS ``∂e = v̂·∂P``, LLS ``∂e = 2 v·∂P``).

Initial guess (deterministic, no random restarts, no truth): closed form. With
``u = t − c``, ``r1, r3`` the first and third columns of R, the sphere equation
``‖p + u + x_s r1 + z_s r3‖² = r²`` expands to

    2 p·u + 2 x_s (p·r1) + 2 z_s (p·r3) + 2 x_s k1 + 2 z_s k3 + k0 = r² − ‖p‖² − x_s² − z_s²

which is linear in the 12 unknowns (u, r1, r3, k1 = u·r1, k3 = u·r3, k0 = ‖u‖²). It is
solved by linear least squares (tool positions centred, columns scaled; a seeded subsample
and one MAD-based outlier rejection pass when N is large); ``[r1, r3 × r1, r3]`` is projected
onto the nearest rotation (SVD, det = +1). A rank-deficient system means the motion does not
excite enough directions (e.g. the axes never moved in Z) → :class:`CalibrationError`.

Bounds (TRF): the angles are bounded to ``init ± π`` — a full turn around the initial guess,
so no rotation is excluded (a truth near ±π is not fenced off by a fixed (−π, π] box); the
output angles are canonicalised (``b ∈ [−π/2, π/2]``, all in (−π, π]). The radius, when
estimated, is bounded to [0.75 r, 1.25 r] like the paper. LM runs unbounded.

Large N (two-stage path, N > ``DIRECT_MAX_POINTS``): holding the (N, 6) Jacobian and the
solver's copies costs ~455 B/point (25 M points ≈ 11 GB). Instead: stage 1 runs the
``least_squares`` solve above (same options, bounds, loss) on a seeded subsample of
``STAGE1_POINTS``; stage 2 refines on **all** points by Gauss-Newton on the normal
equations, evaluating residuals and Jacobian in chunks of ``CHUNK_POINTS`` and accumulating
only JᵀWJ (k×k) and JᵀWe (k), so the working set is O(chunk) (≈ 8 B/point for the output
residuals, plus the input). Huber loss: iteratively reweighted (W = min(1, f_scale/|e|),
the same minimiser as scipy's robust loss); linear loss W = 1. Bounds: a step that leaves
the TRF box is clipped to it (projected Gauss-Newton; the angle box is ±π wide, stage 1
already lies well inside it); LM is unbounded as above. A step that raises the cost is
halved (≤ 10 times). Stops when the step is below 1e-12 relative (scipy's ``xtol``) or the
cost changes by < 1e-15 relative, at most ``MAX_STAGE2_PASSES`` passes. The standard errors
and the condition number come from a final chunked pass at the solution that accumulates
the R factor of the Jacobian (TSQR: QR of [R; J_chunk] per chunk), i.e. the same
column-scaled QR + SVD as the direct path without the (N, k) matrix. float32 inputs are
accepted and upcast per chunk (no full float64 copy); the closed form, stage 1 and every
chunk compute in float64. The solution equals the direct path's to the solver tolerance.

Quality: standard errors from ``s² (JᵀJ)⁻¹`` (statistical only — systematic sensor errors
are not in them), the condition number of the column-scaled Jacobian, and an
``ill_conditioned`` flag with a reason. Sanity checks after the solve: TLS RMSE > 0.1 r → no
sphere in view; a free-radius refit (on a subsample) that differs from the given radius by
more than 2 % → wrong radius.

Time offset (optional seventh unknown, ``estimate_time_offset=True``): profile stamps and
encoder stamps may disagree by a constant δ (drivers that stamp a profile on receipt rather
than at exposure). Convention (the same as ``sync.tool_positions(offset_s=…)`` and
``calibration.yaml``'s ``time_offset_s``): the tool position of a profile is taken at
**stamp + δ**, so stamps that are LATE by L (stamp = exposure + L) need δ = −L. The given
``tool_position`` is p_T at stamp + ``time_offset_init``; the solver linearises
``p_T(stamp + δ) ≈ p_T + v_T (δ − time_offset_init)`` with the per-point ``tool_velocity``
v_T (mm/s, :func:`iabc_ros.calibration.timeoffset.tool_velocity`), Jacobian column ``v̂·v_T`` (TLS) or
``2 v·v_T`` (LLS). The linearisation error ``|a| (δ − δ₀)²/2`` is below 1 µm for
|δ − δ₀| ≤ 5 ms on the calibration arcs (a ≈ 32 mm/s²); the outer fixed point
:func:`iabc_ros.calibration.timeoffset.solve_hand_eye_time_offset` re-interpolates p_T exactly at the
new δ and re-solves, so its final δ carries no linearisation error. δ is observable only
when the motion reverses during the scan (with every sweep in one direction a shift along
the motion is a translation, i.e. t_TS): :func:`iabc_ros.calibration.timeoffset.check_observability`
tests the velocities first, and after the solve the multiple correlation of δ with the six
hand-eye parameters must stay below ``MAX_TIME_OFFSET_CORRELATION``. When δ is not
observable the six-parameter solve at δ = ``time_offset_init`` is returned with
``time_offset_observable = False`` and the reason in ``time_offset_reason``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from ..core.errors import CalibrationError
from ..core.geometry import euler_xyz_to_matrix, matrix_to_euler_xyz, wrap_angle
from ..core.parallel import single_thread_blas
from ..core.types import HandEye
from .kernel1_model import (
    ChunkedModel,
    Model,
    covariance,
    covariance_from_r,
    f64,
    refine_all_points,
)
from .motion import check_observability

__all__ = [
    "Kernel1Result",
    "solve_hand_eye",
    "closed_form_hand_eye",
    "MIN_POINTS",
]

#: Fewest points Kernel 1 accepts.
MIN_POINTS = 100
#: Thresholds of the ill-conditioning flag.
MAX_CONDITION = 1e8
MAX_STD_ANGLE = 1e-3      # rad
MAX_STD_TRANSLATION = 0.01  # mm
#: Relative radius mismatch (free-radius refit vs given) that is refused.
MAX_RADIUS_MISMATCH = 0.02
#: Multiple correlation of δ with the hand-eye parameters above which δ is not observable.
MAX_TIME_OFFSET_CORRELATION = 0.999
#: TRF bound of the time offset around its initial value, s (|δ − δ₀| ≤ this).
MAX_TIME_OFFSET_STEP = 0.1
#: Up to this many points the non-linear solve is one scipy ``least_squares`` call on all
#: points (the "direct" path); above it, the two-stage chunked path (module docstring).
DIRECT_MAX_POINTS = 500_000
#: Points of the stage-1 subsample of the two-stage path.
STAGE1_POINTS = 250_000
#: Points per chunk of the chunked passes (temporaries ~40 arrays x CHUNK x 8 B ≈ 10 MB).
CHUNK_POINTS = 32_768


@dataclass
class Kernel1Result:
    """Outcome of :func:`solve_hand_eye`.

    Attributes:
        hand_eye: ``tool_T_lds`` (translation mm, XYZ Euler angles rad, canonical).
        radius: sphere radius used (given, or estimated when ``estimate_radius``).
        rmse: RMS of the TLS residuals at the solution (always TLS, whatever was minimised), mm.
        residuals: (N,) TLS residuals ``‖P_W − c‖ − r``, mm.
        std_errors: (6,) [mm, mm, mm, rad, rad, rad] (+ radius, mm, when estimated).
        covariance: (6, 6) (or (7, 7)) parameter covariance ``s² (JᵀJ)⁻¹``.
        condition_number: of the column-scaled Jacobian (1 = perfect).
        ill_conditioned: True when the scan does not determine the parameters well.
        reason: why it is ill-conditioned ('' when it is not).
        nfev: residual evaluations of the non-linear solve.
        time_s: wall time of the whole call.
        init: the initial guess used.
        init_source: ``'closed_form'`` or ``'given'``.
        residual, loss, method: the options used.
        center: (3,) sphere centre used, mm.
        free_radius: free-radius refit used by the wrong-radius check (nan if not run).
        n: number of points.
        time_offset_s: δ, s — solved when ``time_offset_estimated``, else the given
            ``time_offset_init`` (tool position at profile stamp + δ).
        time_offset_std_s: standard error of δ, s (nan when not estimated).
        time_offset_estimated: δ was solved (requested and observable).
        time_offset_observable: None when not requested; else whether δ was observable.
        time_offset_reason: why δ was not estimated ('' when it was or was not requested).
        time_offset_correlation: multiple correlation of δ with the six hand-eye parameters
            (nan when not computed); ≥ ``MAX_TIME_OFFSET_CORRELATION`` → not observable.
        stage2_passes: passes over all points of the two-stage path's stage 2 (incl. the
            final covariance pass; 0 = direct path, one ``least_squares`` on all points).
        covariance / std_errors: with δ estimated the covariance is (7, 7) (or (8, 8) with
            the radius), δ last; ``std_errors`` stays the hand-eye (+ radius) part.
    """

    hand_eye: HandEye
    radius: float
    rmse: float
    residuals: np.ndarray
    std_errors: np.ndarray
    covariance: np.ndarray
    condition_number: float
    ill_conditioned: bool
    reason: str
    nfev: int
    time_s: float
    init: HandEye = field(default_factory=HandEye)
    init_source: str = "closed_form"
    residual: str = "tls"
    loss: str = "linear"
    method: str = "trf"
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    free_radius: float = float("nan")
    n: int = 0
    time_offset_s: float = 0.0
    time_offset_std_s: float = float("nan")
    time_offset_estimated: bool = False
    time_offset_observable: bool | None = None
    time_offset_reason: str = ""
    time_offset_correlation: float = float("nan")
    stage2_passes: int = 0

    def summary(self) -> dict:
        """Plain-dict summary (floats / lists) for logs, JSON and YAML."""
        return {
            "translation_mm": [float(v) for v in self.hand_eye.translation],
            "angles_rad": [float(v) for v in self.hand_eye.angles],
            "radius_mm": float(self.radius),
            "rmse_mm": float(self.rmse),
            "std_errors": [float(v) for v in self.std_errors],
            "condition_number": float(self.condition_number),
            "ill_conditioned": bool(self.ill_conditioned),
            "reason": self.reason,
            "method": f"{self.residual.upper()}-{self.loss.upper()}-{self.method.upper()}",
            "nfev": int(self.nfev),
            "time_s": float(self.time_s),
            "n_points": int(self.n),
            "time_offset_s": float(self.time_offset_s),
            "time_offset_std_s": (float(self.time_offset_std_s) if self.time_offset_estimated
                                  else None),
            "time_offset_estimated": bool(self.time_offset_estimated),
            "time_offset_observable": self.time_offset_observable,
            "time_offset_reason": self.time_offset_reason,
        }


# --------------------------------------------------------------------------- helpers


def _canonical_angles(angles: np.ndarray) -> np.ndarray:
    """Same rotation, canonical Euler triple (b in [−π/2, π/2], all wrapped to (−π, π])."""
    return matrix_to_euler_xyz(euler_xyz_to_matrix(wrap_angle(angles)))


def _as_float(a) -> np.ndarray:
    """float32 stays float32 (upcast later, per chunk or after subsampling); else float64."""
    a = np.asarray(a)
    return a if a.dtype == np.float32 else np.asarray(a, dtype=np.float64)


def _validate(x_s, z_s, tool_position, radius, center):
    x_s = _as_float(x_s).ravel()
    z_s = _as_float(z_s).ravel()
    p = _as_float(tool_position)
    if p.ndim != 2 or p.shape[1] != 3:
        raise CalibrationError(f"kernel 1: tool_position must be (N, 3), got {p.shape}")
    n = x_s.shape[0]
    if z_s.shape[0] != n or p.shape[0] != n:
        raise CalibrationError(
            f"kernel 1: x_s ({n}), z_s ({z_s.shape[0]}) and tool_position ({p.shape[0]}) differ in length")
    if n < MIN_POINTS:
        raise CalibrationError(f"kernel 1: too few points ({n} < {MIN_POINTS}) to calibrate")
    if not (np.all(np.isfinite(x_s)) and np.all(np.isfinite(z_s)) and np.all(np.isfinite(p))):
        raise CalibrationError("kernel 1: input contains NaN or Inf (drop invalid points first)")
    try:
        radius = float(radius)
    except (TypeError, ValueError):
        raise CalibrationError(f"kernel 1: sphere radius must be a number, got {radius!r}") from None
    if not np.isfinite(radius) or radius <= 0:
        raise CalibrationError(f"kernel 1: sphere radius must be > 0, got {radius}")
    c = np.asarray(center, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(c)):
        raise CalibrationError("kernel 1: sphere centre contains NaN or Inf")
    return x_s, z_s, p, radius, c


# --------------------------------------------------------------------------- closed form

@single_thread_blas
def closed_form_hand_eye(x_s: np.ndarray, z_s: np.ndarray, tool_position: np.ndarray, *,
                         radius: float, center=(0.0, 0.0, 0.0), max_points: int = 60000,
                         seed: int = 0) -> HandEye:
    """Deterministic closed-form hand-eye guess (module docstring).

    Args:
        x_s, z_s: (N,) sensor coordinates, mm.
        tool_position: (N, 3) p_T, mm.
        radius: sphere radius, mm. center: sphere centre (3,), mm.
        max_points: the linear system uses at most this many points (seeded subsample).
        seed: subsample seed (the result is deterministic for a given seed).
    Returns:
        HandEye (angles canonical).
    Raises:
        CalibrationError: the motion does not excite enough directions (rank-deficient).
    """
    x_s, z_s, p, radius, c = _validate(x_s, z_s, tool_position, radius, center)
    n = x_s.shape[0]
    if n > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False))
        x_s, z_s, p = x_s[idx], z_s[idx], p[idx]
    x_s, z_s, p = f64(x_s), f64(z_s), f64(p)
    pc = p - c
    m = pc.mean(axis=0)
    pp = pc - m                       # unknown becomes u' = t + m

    # scale of the motion in each axis: a constant axis makes the system rank-deficient
    span = np.ptp(pp, axis=0)
    fan = max(np.ptp(x_s), np.ptp(z_s), 1e-12)
    flat = [ax for ax, s in zip("XYZ", span) if s < 1e-3 * max(fan, radius)]
    if flat:
        raise CalibrationError(
            "kernel 1: the motion does not excite enough directions (the axes never moved in "
            f"{'/'.join(flat)}); scan the sphere moving all three axes, or pass an initial "
            "hand-eye (with one axis fixed the data also fit the mirrored pose)")
    if np.ptp(x_s) < 1e-6 or np.ptp(z_s) < 1e-6:
        raise CalibrationError("kernel 1: the sensor readings do not vary (x_s or z_s constant)")

    def build(xs, zs, q):
        A = np.empty((xs.shape[0], 12))
        A[:, 0:3] = 2.0 * q
        A[:, 3:6] = 2.0 * xs[:, None] * q
        A[:, 6:9] = 2.0 * zs[:, None] * q
        A[:, 9] = 2.0 * xs
        A[:, 10] = 2.0 * zs
        A[:, 11] = 1.0
        b = radius ** 2 - np.einsum("ij,ij->i", q, q) - xs * xs - zs * zs
        return A, b

    def solve(A, b):
        # normal equations of the column-scaled system (12×12; the SVD of the tall matrix is
        # ~10× slower and the scaled system is well conditioned when the motion is adequate)
        scale = np.sqrt(np.einsum("ij,ij->j", A, A) / A.shape[0])
        if np.any(scale < 1e-300):
            raise CalibrationError("kernel 1: the motion does not excite enough directions "
                                   "(closed-form system has an empty column)")
        As = A / scale
        G = As.T @ As
        w, V = np.linalg.eigh(G)
        if not w[0] > 1e-18 * w[-1]:
            ratio = np.sqrt(max(w[0], 0.0) / w[-1])
            raise CalibrationError(
                "kernel 1: the motion does not excite enough directions (closed-form system is "
                f"rank-deficient, singular value ratio {ratio:.1e}); move all three axes "
                "over the sphere at several depths, or pass an initial hand-eye")
        sol = V @ ((V.T @ (As.T @ b)) / w)
        return sol / scale

    A, b = build(x_s, z_s, pp)
    sol = solve(A, b)
    # one robust pass: drop gross algebraic outliers (spikes, stray points) and re-solve
    res = A @ sol - b
    mad = 1.4826 * np.median(np.abs(res - np.median(res)))
    if mad > 0:
        keep = np.abs(res) <= 5.0 * mad
        if MIN_POINTS <= keep.sum() < keep.size:
            sol = solve(A[keep], b[keep])
    u = sol[0:3]
    r1 = sol[3:6]
    r3 = sol[6:9]
    M = np.column_stack([r1, np.cross(r3, r1), r3])
    if not np.all(np.isfinite(M)) or np.linalg.norm(r1) < 1e-6 or np.linalg.norm(r3) < 1e-6:
        raise CalibrationError("kernel 1: closed-form initial guess failed (degenerate data)")
    Uu, _, Vv = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Uu @ Vv))])
    R = Uu @ D @ Vv
    angles = matrix_to_euler_xyz(R)
    t = u - m
    return HandEye(t, angles)


# --------------------------------------------------------------------------- solver


@single_thread_blas
def solve_hand_eye(x_s: np.ndarray, z_s: np.ndarray, tool_position: np.ndarray, *,
                   radius: float, center=(0.0, 0.0, 0.0), init: HandEye | None = None,
                   residual: str = "tls", loss: str = "linear", method: str = "trf",
                   estimate_radius: bool = False, f_scale: float = 0.01,
                   max_nfev: int | None = 200, check_radius: bool = True,
                   seed: int = 0, tool_velocity: np.ndarray | None = None,
                   estimate_time_offset: bool = False,
                   time_offset_init: float = 0.0,
                   direct_max_points: int | None = None) -> Kernel1Result:
    """Solve the hand-eye parameters from sphere scans (Kernel 1).

    Args:
        x_s, z_s: (N,) measured sensor coordinates, mm (compensated ones in later IABC iterations).
        tool_position: (N, 3) axis readings p_T at each point, mm (interpolated at profile
            stamp + ``time_offset_init``).
        radius: sphere radius, mm (known; the initial value when ``estimate_radius``).
        center: sphere centre in W, mm (default the origin).
        init: initial hand-eye; None → the deterministic closed form.
        residual: ``'tls'`` (‖v‖ − r, default) or ``'lls'`` (‖v‖² − r²).
        loss: ``'linear'`` or ``'huber'`` (not with LM).
        method: ``'trf'`` (bounded, default) or ``'lm'``.
        estimate_radius: also solve for r (bounded to [0.75 r, 1.25 r] with TRF).
        f_scale: Huber threshold as a TLS distance in mm (for LLS it is scaled by 2r).
        max_nfev: cap on residual evaluations (from the closed form a sphere scan converges
            in < 10; a scan that does not converge in 200 is not a sphere scan).
        check_radius: run the free-radius refit that detects a wrong given radius.
        seed: subsample seed for the closed form and the radius check.
        tool_velocity: (N, 3) tool velocity at each point, mm/s (needed by
            ``estimate_time_offset``; ignored otherwise).
        estimate_time_offset: also solve the time offset δ (module docstring), bounded to
            ``time_offset_init ± MAX_TIME_OFFSET_STEP`` with TRF; when δ is not observable
            the six-parameter solution at δ = ``time_offset_init`` is returned with
            ``time_offset_observable = False`` and the reason.
        time_offset_init: the offset (s) at which ``tool_position`` was interpolated.
        direct_max_points: above this many points the two-stage chunked path is used
            (module docstring); None → ``DIRECT_MAX_POINTS``.
    Returns:
        :class:`Kernel1Result`.
    Raises:
        CalibrationError: bad input (too few points, NaN, radius <= 0, a missing or
            malformed ``tool_velocity``), motion that does not excite enough directions, no
            sphere in view, or a wrong radius.
        ValueError: unknown option values.
    """
    t0 = time.perf_counter()
    if residual not in ("tls", "lls"):
        raise ValueError(f"residual must be 'tls' or 'lls', got {residual!r}")
    if loss not in ("linear", "huber"):
        raise ValueError(f"loss must be 'linear' or 'huber', got {loss!r}")
    if method not in ("trf", "lm"):
        raise ValueError(f"method must be 'trf' or 'lm', got {method!r}")
    if method == "lm" and loss != "linear":
        raise ValueError("the LM method supports only the linear loss (use method='trf' for huber)")
    x_s, z_s, p, radius, c = _validate(x_s, z_s, tool_position, radius, center)
    n = x_s.shape[0]
    dt0 = float(time_offset_init)
    if not np.isfinite(dt0):
        raise CalibrationError(f"kernel 1: time_offset_init must be finite, got {time_offset_init!r}")
    vel = None
    dt_observable: bool | None = None
    dt_reason = ""
    if estimate_time_offset:
        if tool_velocity is None:
            raise CalibrationError("kernel 1: estimate_time_offset needs the per-point tool_velocity")
        vel = _as_float(tool_velocity)
        if vel.shape != (n, 3):
            raise CalibrationError(f"kernel 1: tool_velocity must be ({n}, 3), got {vel.shape}")
        if not np.all(np.isfinite(vel)):
            raise CalibrationError("kernel 1: tool_velocity contains NaN or Inf")

        dt_observable, dt_reason = check_observability(vel)
        if not dt_observable:
            vel = None

    if init is None:
        init_he = closed_form_hand_eye(x_s, z_s, p, radius=radius, center=c, seed=seed)
        init_source = "closed_form"
    else:
        init_he = HandEye(np.asarray(init.translation, float).copy(), np.asarray(init.angles, float).copy())
        if not (np.all(np.isfinite(init_he.translation)) and np.all(np.isfinite(init_he.angles))):
            raise CalibrationError("kernel 1: the initial hand-eye contains NaN or Inf")
        init_source = "given"

    n_direct = DIRECT_MAX_POINTS if direct_max_points is None else int(direct_max_points)
    two_stage = n > n_direct
    if not two_stage:
        x_s, z_s, p = f64(x_s), f64(z_s), f64(p)
        vel = None if vel is None else f64(vel)
    k_dt = 7 if estimate_radius else 6
    f_scale_res = f_scale if residual == "tls" else f_scale * 2.0 * radius

    def canonical(x):
        # canonicalise the angles (same rotation; the covariance refers to the final triple)
        ang = _canonical_angles(x[3:6])
        x[3:6] = ang if not np.allclose(wrap_angle(ang - x[3:6]), 0.0, atol=1e-12) else wrap_angle(x[3:6])
        return x

    def least_squares_solve(model, x0):
        kw: dict = dict(jac=model.jac, method=method, x_scale="jac", max_nfev=max_nfev,
                        xtol=1e-12, ftol=1e-12, gtol=1e-12)
        lb = ub = None
        if method == "trf":
            lb = np.full(x0.size, -np.inf)
            ub = np.full(x0.size, np.inf)
            lb[3:6] = x0[3:6] - np.pi
            ub[3:6] = x0[3:6] + np.pi
            if estimate_radius:
                lb[6], ub[6] = 0.75 * radius, 1.25 * radius
            if model.est_dt:
                lb[k_dt], ub[k_dt] = dt0 - MAX_TIME_OFFSET_STEP, dt0 + MAX_TIME_OFFSET_STEP
            kw.update(bounds=(lb, ub), loss=loss, f_scale=f_scale_res)
        sol = least_squares(model.fun, x0, **kw)
        return sol, lb, ub

    def nonlinear(x_he: np.ndarray, velocity):
        """→ (x, cov, cond, nfev, TLS residuals (N,), stage-2 passes (0 = direct path))."""
        x0 = np.asarray(x_he, dtype=np.float64)
        if estimate_radius:
            x0 = np.concatenate([x0, [radius]])
        if velocity is not None:
            x0 = np.concatenate([x0, [dt0]])
        if not two_stage:
            model = Model(x_s, z_s, p, c, radius, residual, estimate_radius, velocity, dt0)
            sol, _, _ = least_squares_solve(model, x0)
            x = canonical(sol.x.copy())
            # quality: covariance from the Jacobian of the minimised residual at the solution
            cov, cond = covariance(model.jac(x), model.fun(x))
            return x, cov, cond, int(sol.nfev), model.tls(x), 0
        # stage 1: the same solve on a seeded subsample (float64 copies of STAGE1_POINTS)
        idx = np.sort(np.random.default_rng(seed + 2).choice(n, size=min(STAGE1_POINTS, n), replace=False))
        sub = Model(f64(x_s[idx]), f64(z_s[idx]), f64(p[idx]), c, radius, residual, estimate_radius,
                     None if velocity is None else f64(velocity[idx]), dt0)
        sol, lb, ub = least_squares_solve(sub, x0)
        del sub, idx
        # stage 2: Gauss-Newton on all points, chunked normal equations
        cm = ChunkedModel(x_s, z_s, p, c, radius, residual, estimate_radius, velocity, dt0,
                          chunk=CHUNK_POINTS)
        huber = f_scale_res if (method == "trf" and loss == "huber") else None
        x, passes = refine_all_points(cm, sol.x, lb, ub, huber)
        x = canonical(x)
        tls = np.empty(n)
        _, _, _, ss, Rf = cm.accumulate(x, None, tls_out=tls, qr=True)
        passes += 1
        cov, cond = covariance_from_r(Rf, ss, n)
        return x, cov, cond, int(sol.nfev) + passes, tls, passes

    x, cov, cond, nfev, tls, passes = nonlinear(init_he.params, vel)
    dt = dt0
    dt_std = float("nan")
    dt_corr = float("nan")
    if vel is not None:
        k = k_dt
        dt_corr = _multiple_correlation(cov, k, list(range(6)))
        dt_std = float(np.sqrt(max(cov[k, k], 0.0)))
        if not np.isfinite(dt_corr) or dt_corr > MAX_TIME_OFFSET_CORRELATION or not np.isfinite(dt_std):
            dt_observable = False
            dt_reason = (f"time offset not observable: correlated with the hand-eye parameters "
                         f"(multiple correlation {dt_corr:.6f} > {MAX_TIME_OFFSET_CORRELATION}); "
                         f"the motion must change direction during the scan")
            # re-solve without δ, from the 7-parameter hand-eye (a valid starting point)
            x, cov, cond, nfev2, tls, passes2 = nonlinear(x[:6], None)
            nfev += nfev2
            passes += passes2
            vel = None
            dt_std = float("nan")
        else:
            dt = float(x[k])
            dt_observable = True
            dt_reason = ""
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    std_he = std[: 6 + int(estimate_radius)]
    rmse = float(np.sqrt(np.mean(tls * tls)))
    r_used = float(x[6]) if estimate_radius else radius
    he = HandEye(x[:3].copy(), x[3:6].copy())

    # sanity: a sphere must be in view and the radius must be right
    if not np.isfinite(rmse) or rmse > 0.1 * r_used:
        raise CalibrationError(
            f"kernel 1: no sphere in view / wrong radius? (TLS RMSE {rmse:.4g} mm > 0.1 r = "
            f"{0.1 * r_used:.4g} mm)")
    free_r = float("nan")
    reasons = []
    if check_radius and not estimate_radius:
        free_r, free_std = _free_radius(x_s, z_s, p, c, radius, he, seed,
                                        velocity=vel, shift=dt - dt0)
        if np.isfinite(free_r) and free_std < 0.2 * MAX_RADIUS_MISMATCH * radius:
            if abs(free_r - radius) > MAX_RADIUS_MISMATCH * radius:
                raise CalibrationError(
                    f"kernel 1: wrong radius? the scan fits a sphere of r = {free_r:.4f} mm, the "
                    f"given radius is {radius:.4f} mm ({100 * (free_r / radius - 1):+.1f} %)")
        elif np.isfinite(free_std):
            reasons.append(f"radius not verifiable (free-radius std {free_std:.3g} mm)")

    if not np.isfinite(cond) or cond > MAX_CONDITION:
        reasons.append(f"condition number {cond:.3g} > {MAX_CONDITION:.0e}")
    if np.any(~np.isfinite(std[3:6])) or np.max(std[3:6]) > MAX_STD_ANGLE:
        k = int(np.nanargmax(np.where(np.isfinite(std[3:6]), std[3:6], np.inf)))
        reasons.append(f"std error of angle {'abc'[k]} = {std[3 + k]:.3g} rad > {MAX_STD_ANGLE:g} rad")
    if np.any(~np.isfinite(std[0:3])) or np.max(std[0:3]) > MAX_STD_TRANSLATION:
        k = int(np.nanargmax(np.where(np.isfinite(std[0:3]), std[0:3], np.inf)))
        reasons.append(f"std error of t{'xyz'[k]} = {std[k]:.3g} mm > {MAX_STD_TRANSLATION:g} mm")
    ill = any(not r.startswith("radius not verifiable") for r in reasons)
    return Kernel1Result(
        hand_eye=he, radius=r_used, rmse=rmse, residuals=tls, std_errors=std_he, covariance=cov,
        condition_number=cond, ill_conditioned=ill, reason="; ".join(reasons), nfev=nfev,
        time_s=time.perf_counter() - t0, init=init_he, init_source=init_source, residual=residual,
        loss=loss, method=method, center=c, free_radius=free_r, n=n,
        time_offset_s=float(dt), time_offset_std_s=dt_std,
        time_offset_estimated=bool(dt_observable) and estimate_time_offset,
        time_offset_observable=dt_observable, time_offset_reason=dt_reason,
        time_offset_correlation=dt_corr, stage2_passes=passes)


def _multiple_correlation(cov: np.ndarray, k: int, others: list[int]) -> float:
    """Multiple correlation of parameter k with the parameters ``others`` from a covariance.

    ρ² = 1 − 1 / (Σ_kk · (Σ_SS⁻¹)_kk) over the sub-covariance S = {k} ∪ others (nuisance
    parameters outside S, e.g. the radius, are marginalised). 1 = k is a combination of
    the others (not observable), 0 = uncorrelated."""
    idx = [k] + list(others)
    S = cov[np.ix_(idx, idx)]
    if not np.all(np.isfinite(S)):
        return float("nan")
    d = np.sqrt(np.clip(np.diag(S), 0.0, None))
    if np.any(d <= 0):
        return float("nan")
    C = S / np.outer(d, d)                     # correlation matrix
    try:
        inv00 = np.linalg.inv(C)[0, 0]
    except np.linalg.LinAlgError:
        return 1.0
    if not np.isfinite(inv00) or inv00 <= 0:
        return 1.0
    return float(np.sqrt(max(0.0, 1.0 - 1.0 / max(inv00, 1.0))))


def _free_radius(x_s, z_s, p, c, radius, he, seed, max_points=20000, velocity=None, shift=0.0):
    """Refit (t, a, b, c, r) from the solution on a subsample → (r, std of r).

    The tool positions are ``p + velocity * shift`` (the solved time offset) when given."""
    n = x_s.shape[0]
    if n > max_points:
        idx = np.random.default_rng(seed + 1).choice(n, size=max_points, replace=False)
        x_s, z_s, p = x_s[idx], z_s[idx], p[idx]
        velocity = None if velocity is None else velocity[idx]
    x_s, z_s, p = f64(x_s), f64(z_s), f64(p)
    if velocity is not None:
        p = p + f64(velocity) * shift
    model = Model(x_s, z_s, p, c, radius, "tls", True)
    x0 = np.concatenate([he.params, [radius]])
    lb = np.full(7, -np.inf)
    ub = np.full(7, np.inf)
    lb[3:6], ub[3:6] = x0[3:6] - np.pi, x0[3:6] + np.pi
    lb[6], ub[6] = 0.5 * radius, 2.0 * radius
    try:
        sol = least_squares(model.fun, x0, jac=model.jac, method="trf", bounds=(lb, ub),
                            x_scale="jac", max_nfev=50)
    except (ValueError, np.linalg.LinAlgError):  # pragma: no cover - defensive
        return float("nan"), float("nan")
    cov, _ = covariance(model.jac(sol.x), model.fun(sol.x))
    return float(sol.x[6]), float(np.sqrt(max(cov[6, 6], 0.0)))
