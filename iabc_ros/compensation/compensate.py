"""Algorithm 2: compensation of arbitrary surfaces with a calibrated hand-eye and error model.

Pipeline per scan (vectorised):

1. ``P_W`` from the ideal model with the hand-eye;
2. normals in W from neighbouring points (:mod:`iabc_ros.compensation.normals`, organised grid or
   Open3D KD-tree), oriented towards the sensor's virtual emission point L_W;
3. normals rotated into S (``n_S = Rᵀ n_W``; the tool frame is parallel to W);
4. features ``(x_s, d_SZ, α, β)`` (:func:`iabc_ros.calibration.features.features_from_normals`) from
   the MEASURED ``x_s, z_s`` (as in training);
5. ``Δ = model.predict(features)``;
6. ``P_W`` from the compensated model ``(x_s + Δx_s, z_s + Δz_s)``.

With a tabulated model (:class:`iabc_ros.calibration.modeltable.ModelTable`, the default) and Numba,
steps 3–6 are one compiled loop per point (:mod:`iabc_ros.compensation.compensate_jit`); the NumPy steps
are the reference and give the same results.

Out-of-range policy (stated, not an accident)
---------------------------------------------
A point whose features lie outside the model's trained range (per-feature min/max stored
with the model, ``feature_ranges`` (4, 2)) or whose normal could not be estimated is
"out of range". What happens to it is ``policy``:

- ``'clip'`` (default): the features are clipped to the trained range before predicting —
  tree models (the usual winner) extrapolate flat anyway, and this keeps polynomial models
  from exploding. Points without a normal get Δ = 0 (no angle to clip).
- ``'zero'``: no compensation for those points (Δ = 0): the hand-eye-only point is output.
- ``'nan'``: the points are dropped (P_W = NaN, so they appear as invalid in the output cloud).

``max_angle`` (rad; the paper suggests 0.7) additionally treats |α| or |β| beyond it the same
way (``clip`` clips the angle to ±max_angle). Counts are returned.

Support policy (no harm off the sphere)
---------------------------------------
With ``support`` (:class:`~iabc_ros.calibration.support.FeatureSupport`, recorded at
calibration) the points whose features the calibration has not seen get ``support_policy``
(:mod:`iabc_ros.calibration.support`; default ``'profile'``: a profile mostly outside the
support is not corrected at all). Applied after the prediction, so both the compiled and
the NumPy path give the same result; counted in ``CompensationResult.support``.

``error_model=None`` gives the hand-eye-only result (the ``--traditional`` path, used with
the iteration-0 hand-eye): no normals are estimated.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from . import compensate_jit as _cjit
from ..core.errors import IabcError
from ..calibration.features import features_from_normals
from ..core.geometry import lds_to_workpiece
from ..calibration.modeltable import ModelTable
from ..calibration.support import (DEFAULT_SUPPORT_POLICY, FeatureSupport, SupportStats,
                                   support_keep, support_stats)
from .normals import laser_emitter_positions, normals_open3d, normals_organised
from .normals import warm_up_kernels as _warm_normals
from ..core.parallel import chunk_spans, run_spans
from ..core.types import HandEye

__all__ = ["CompensationResult", "compensate_points", "POLICIES", "NORMALS", "warm_up_kernels"]

POLICIES = ("clip", "zero", "nan")
#: normal estimators: the organised profile grid with separable 1-D geometric refits
#: (default, ``refine='separable'`` of :func:`~iabc_ros.compensation.normals.normals_organised`), the same
#: grid with the 2-D height-field refit (``refine='all'``, the default before; same accuracy
#: on the verification scans, ~1.4x the time), Open3D's KD-tree (the paper's path)
NORMALS = ("organised", "organised-2d", "open3d")


def _clip_features(X, feature_ranges, policy, max_angle):
    """(out-of-range mask, features as predicted) under ``policy`` (see the module docstring)."""
    oor = ~np.all(np.isfinite(X), axis=1)
    Xc = X.copy()
    if feature_ranges is not None:
        fr = np.asarray(feature_ranges, dtype=np.float64).reshape(4, 2)
        with np.errstate(invalid="ignore"):
            oor |= np.any((X < fr[:, 0]) | (X > fr[:, 1]), axis=1)
        if policy == "clip":
            Xc = np.clip(Xc, fr[:, 0], fr[:, 1])
    if max_angle is not None:
        ma = float(max_angle)
        with np.errstate(invalid="ignore"):
            oor |= (np.abs(X[:, 2]) > ma) | (np.abs(X[:, 3]) > ma)
        if policy == "clip":
            Xc[:, 2:4] = np.clip(Xc[:, 2:4], -ma, ma)
    return oor, Xc


def _fused_predict(x_s, z_s, p, n_W, hand_eye, z_l, table, feature_ranges, policy, max_angle,
                   threads=1):
    """Steps 3–6 with a :class:`ModelTable` in :func:`iabc_ros.compensation.compensate_jit.features_table_forward`
    (the same results as the NumPy steps): P_W, features as predicted, Δ, out-of-range and
    no-normal masks."""
    n = x_s.shape[0]
    has_fr = feature_ranges is not None
    fr = (np.asarray(feature_ranges, dtype=np.float64).reshape(4, 2) if has_fr else np.zeros((4, 2)))
    has_ma = max_angle is not None
    P = np.empty((n, 3))
    Xc = np.empty((n, 4))
    delta = np.empty((n, 2))
    oor = np.empty(n, bool)
    no_normal = np.empty(n, bool)
    n_W = np.ascontiguousarray(n_W, dtype=np.float64)
    t, R, fr = hand_eye.translation, hand_eye.rotation, np.ascontiguousarray(fr)
    nmax = np.asarray(table.shape, dtype=np.float64) - 1.0
    code, ma = _cjit.POLICY_CODES[policy], float(max_angle) if has_ma else 0.0

    def run(span):
        sl = slice(*span)
        _cjit.features_table_forward(
            x_s[sl], z_s[sl], p[sl], n_W[sl], t, R, float(z_l), fr, has_fr, code, ma, has_ma,
            table.lo, table.scale, nmax, table.values, bool(table.ray), int(table.x_col),
            int(table.d_col), P[sl], Xc[sl], delta[sl], oor[sl], no_normal[sl])

    step = max(-(-n // max(int(threads), 1)), 1)
    run_spans(run, chunk_spans(n, step), int(threads))
    return P, Xc, delta, oor, no_normal


def warm_up_kernels() -> float:
    """Compile (or load from Numba's cache) the compiled kernels of the compensation — the
    normals' (:func:`iabc_ros.compensation.normals.warm_up_kernels`) and the tabulated model's — so the
    first scan does not pay for it. Returns the seconds it took (0 without Numba)."""
    if not _cjit.AVAILABLE:
        return _warm_normals()
    t0 = time.perf_counter()
    _warm_normals()
    table = ModelTable(np.zeros(4), np.ones(4), np.zeros((2, 2, 2, 2, 1), np.float32), ray=True)
    n = 4
    _fused_predict(np.zeros(n), np.zeros(n), np.zeros((n, 3)), np.tile([0.0, 0.0, 1.0], (n, 1)),
                   HandEye(), 80.0, table, np.zeros((4, 2)), "clip", 0.7)
    _cjit.forward(np.zeros(n), np.zeros(n), np.zeros((n, 3)), np.zeros(3), np.eye(3), np.empty((n, 3)))
    laser_emitter_positions(np.zeros((n, 3)), HandEye())
    FeatureSupport.from_features(np.zeros((1, 4)), bins=2).contains(np.zeros((n, 4)))
    return time.perf_counter() - t0


@dataclass
class CompensationResult:
    """Outcome of :func:`compensate_points`.

    Attributes:
        P_W: (N, 3) compensated points in W, mm (NaN where dropped by the 'nan' policy).
        features: (N, 4) features used for the prediction (after clipping), or None.
        delta: (N, 2) applied Δ (x_s, z_s), mm (0 where not compensated).
        n_out_of_range: points outside the trained range / max_angle (incl. no normal).
        n_no_normal: points whose normal could not be estimated.
        n_dropped: points set to NaN (policy 'nan').
        out_of_range: (N,) bool mask of the out-of-range points.
        normals_W: (N, 3) normals used, or None.
        P_W_ideal: (N, 3) points from the ideal model (before compensation).
        timings: seconds per stage.
        support: counts under the support policy (None without a support).
        support_keep, support_inside: (N,) masks of :func:`~iabc_ros.calibration.support.support_keep`
            (None without a support); no_normal: (N,) points without a normal.
    """

    P_W: np.ndarray
    features: np.ndarray | None
    delta: np.ndarray
    n_out_of_range: int = 0
    n_no_normal: int = 0
    n_dropped: int = 0
    out_of_range: np.ndarray | None = None
    normals_W: np.ndarray | None = None
    P_W_ideal: np.ndarray | None = None
    timings: dict = field(default_factory=dict)
    support: SupportStats | None = None
    support_keep: np.ndarray | None = None
    support_inside: np.ndarray | None = None
    no_normal: np.ndarray | None = None


def compensate_points(x_s: np.ndarray, z_s: np.ndarray, tool_position: np.ndarray,
                      profile_index: np.ndarray | None, pixel: np.ndarray | None,
                      hand_eye: HandEye, error_model=None, *, z_l: float = 80.0,
                      normals: str = "organised", feature_ranges: np.ndarray | None = None,
                      policy: str = "clip", max_angle: float | None = None,
                      normal_options: dict | None = None, passes: int = 1,
                      threads: int = 1, support=None,
                      support_policy: str = DEFAULT_SUPPORT_POLICY,
                      count_select: np.ndarray | None = None) -> CompensationResult:
    """Compensate measured points of any surface (Algorithm 2).

    Args:
        x_s, z_s: (N,) measured sensor coordinates, mm.
        tool_position: (N, 3) p_T of each point, mm.
        profile_index, pixel: (N,) organised-scan indices (``Scan.profile_index()``,
            ``Scan.pixel``); needed for ``normals='organised'``.
        hand_eye: ``tool_T_lds``.
        error_model: object with ``predict(X (N, 4)) -> (N, 2)`` Δ in mm, or None (hand-eye only).
        z_l: z of the virtual emission point in S, mm.
        normals: one of :data:`NORMALS` (``'organised'``, ``'organised-2d'``, ``'open3d'``).
        feature_ranges: (4, 2) trained [min, max] per feature; None → no range check
            (``max_angle`` still applies).
        policy: ``'clip'`` | ``'zero'`` | ``'nan'`` (module docstring).
        max_angle: optional limit on |α| and |β| (rad).
        normal_options: extra keyword arguments for the normal estimator.
        passes: 1 = Algorithm 2 as in the paper (normals of the ideal-model points); n > 1
            re-estimates the normals on the points compensated by the previous pass and
            predicts again (closer to the true surface's features; not the default, see the
            README, "Two things the numbers show").
        threads: the organised normals' row spans and, with a tabulated model, the fused
            prediction run in this many threads (the compiled kernels and NumPy release the
            GIL; the result does not depend on it).
        support: the model's :class:`~iabc_ros.calibration.support.FeatureSupport`, or None
            (no support check).
        support_policy: what points outside it get (module docstring).
        count_select: (N,) bool, the points ``CompensationResult.support`` counts (default
            all; a streaming window counts its own profiles, not its context).
    Returns:
        :class:`CompensationResult`.
    """
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    if normals not in NORMALS:
        raise ValueError(f"normals must be one of {NORMALS}, got {normals!r}")
    x_s = np.asarray(x_s, dtype=np.float64).ravel()
    z_s = np.asarray(z_s, dtype=np.float64).ravel()
    p = np.asarray(tool_position, dtype=np.float64).reshape(-1, 3)
    n = x_s.shape[0]
    if z_s.shape[0] != n or p.shape[0] != n:
        raise IabcError("compensate: x_s, z_s and tool_position differ in length")
    timings: dict = {}
    t0 = time.perf_counter()
    if _cjit.AVAILABLE:
        p = np.ascontiguousarray(p)
        P_ideal = np.empty((n, 3))
        _cjit.forward(x_s, z_s, p, hand_eye.translation, hand_eye.rotation, P_ideal)
    else:
        P_ideal = lds_to_workpiece(x_s, z_s, p, hand_eye)
    timings["forward_s"] = time.perf_counter() - t0
    if error_model is None or n == 0:
        return CompensationResult(P_W=P_ideal.copy(), features=None, delta=np.zeros((n, 2)),
                                  out_of_range=np.zeros(n, dtype=bool), P_W_ideal=P_ideal,
                                  timings=timings)

    R = hand_eye.rotation
    L_W = laser_emitter_positions(p, hand_eye, z_l)
    opts = dict(normal_options or {})
    if normals in ("organised", "organised-2d"):
        if profile_index is None or pixel is None:
            raise IabcError("compensate: organised normals need profile_index and pixel")
        opts.setdefault("laser_plane_normal", R[:, 1])
        opts.setdefault("refine", "separable" if normals == "organised" else "all")
        opts.setdefault("threads", max(int(threads), 1))
    timings["normals_s"] = 0.0
    timings["predict_s"] = 0.0
    # a tabulated model: features, policy, lookup and output in one compiled loop
    fused = _cjit.AVAILABLE and isinstance(error_model, ModelTable)
    P_est = P_ideal
    n_passes = max(int(passes), 1)
    for it in range(n_passes):
        t0 = time.perf_counter()
        if normals == "open3d":
            n_W = normals_open3d(P_est, L_W, **opts)
        else:
            n_W = normals_organised(P_est, profile_index, pixel, L_W, **opts)
        timings["normals_s"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        if fused:
            P, Xc, delta, oor, no_normal = _fused_predict(x_s, z_s, p, n_W, hand_eye, z_l, error_model,
                                                          feature_ranges, policy, max_angle, threads)
        else:
            X = features_from_normals(x_s, z_s, n_W @ R, z_l)
            no_normal = ~np.all(np.isfinite(X), axis=1)
            oor, Xc = _clip_features(X, feature_ranges, policy, max_angle)
            predict = ~no_normal if policy == "clip" else ~oor
            delta = np.zeros((n, 2))
            if np.any(predict):
                delta[predict] = np.asarray(error_model.predict(Xc[predict]),
                                            dtype=np.float64).reshape(-1, 2)
        timings["predict_s"] += time.perf_counter() - t0
        if it + 1 < n_passes:
            # the next pass estimates the normals on the points compensated by this one: they
            # lie on the true surface to ~µm, the ideal-model points are off by the field
            P_est = lds_to_workpiece(x_s + delta[:, 0], z_s + delta[:, 1], p, hand_eye)
    if not fused:
        P = lds_to_workpiece(x_s + delta[:, 0], z_s + delta[:, 1], p, hand_eye)
        if policy == "nan":
            P[oor] = np.nan
        Xc[no_normal] = np.nan
    n_dropped = int(oor.sum()) if policy == "nan" else 0
    stats = keep = inside = None
    if support is not None:
        t0 = time.perf_counter()
        # the features as predicted (clipped to the trained ranges and max_angle)
        keep, inside = support_keep(support, Xc, profile_index, ~no_normal, support_policy)
        stats = support_stats(keep, inside, ~no_normal, profile_index, support_policy,
                              count_select)
        revert = ~keep
        if policy == "nan":
            revert &= ~oor
        if revert.any():
            P[revert] = P_ideal[revert]
            delta[revert] = 0.0
        timings["support_s"] = time.perf_counter() - t0
    return CompensationResult(P_W=P, features=Xc, delta=delta, n_out_of_range=int(oor.sum()),
                              n_no_normal=int(no_normal.sum()), n_dropped=n_dropped,
                              out_of_range=oor, normals_W=n_W, P_W_ideal=P_ideal,
                              timings=timings, support=stats, support_keep=keep,
                              support_inside=inside, no_normal=no_normal)
