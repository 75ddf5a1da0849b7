"""Algorithm 2 in the turning workpiece frame W of a rotary table (DESIGN, "Rotary workpiece
axis"): every point is compensated and published in W, ``P_W = Rot(u, θ)ᵀ (P_B − a)`` with
θ the table angle at the point's profile.

The steps are :func:`~iabc_ros.compensation.compensate.compensate_points`'s, with the frame
of the normals changed: the workpiece does not move in W, so the normals are estimated on the
ideal-model points mapped into W (in B the table's turn would shear the surface between
neighbouring profiles), then rotated back into B and into the sensor frame for the features
(``n_S = R_TSᵀ Rot(u, θ) n_W``). The organised normals take the laser plane's normal as one
vector; it turns with the table in W, so they run block by block over profiles whose table
angles differ by at most ``max_block_turn`` (each block with its neighbours as context). With
a still table (a station, or a 3-axis cell at θ ≡ 0) there is one block and the result is
``compensate_points``' mapped into W. The out-of-range policy is ``compensate_points``' own
(its ``_clip_features``), so both paths treat a point alike. Lengths mm, angles rad.
"""

from __future__ import annotations

import numpy as np

from ..calibration.features import features_from_normals
from ..core.errors import IabcError
from ..core.geometry import lds_to_workpiece
from ..core.rotary import RotaryAxis, axis_rotation, rotate_vectors
from ..core.types import HandEye
from .compensate import NORMALS, POLICIES, CompensationResult, _clip_features
from .normals import laser_emitter_positions, normals_open3d, normals_organised

__all__ = ["compensate_points_turning", "turn_blocks", "DEFAULT_MAX_BLOCK_TURN"]

#: largest spread of table angles (rad) inside one block of the organised normals
DEFAULT_MAX_BLOCK_TURN = 2e-3


def turn_blocks(profile_theta: np.ndarray, max_turn: float = DEFAULT_MAX_BLOCK_TURN
                ) -> list[tuple[int, int]]:
    """[a, b) runs of consecutive profiles whose angles stay within ``max_turn`` (max − min)."""
    th = np.asarray(profile_theta, dtype=np.float64).ravel()
    out = []
    i, n = 0, th.shape[0]
    while i < n:
        lo = hi = th[i]
        j = i + 1
        while j < n:
            lo2, hi2 = min(lo, th[j]), max(hi, th[j])
            if hi2 - lo2 > max_turn:
                break
            lo, hi, j = lo2, hi2, j + 1
        out.append((i, j))
        i = j
    return out


def compensate_points_turning(x_s: np.ndarray, z_s: np.ndarray, tool_position: np.ndarray,
                              theta: np.ndarray, profile_index: np.ndarray | None,
                              pixel: np.ndarray | None, hand_eye: HandEye, axis: RotaryAxis,
                              error_model=None, *, z_l: float = 80.0, normals: str = "organised",
                              feature_ranges: np.ndarray | None = None, policy: str = "clip",
                              max_angle: float | None = None, normal_options: dict | None = None,
                              threads: int = 1,
                              max_block_turn: float = DEFAULT_MAX_BLOCK_TURN) -> CompensationResult:
    """Compensate measured points into the turning workpiece frame W.

    Args:
        x_s, z_s: (N,) measured sensor coordinates, mm; tool_position: (N, 3) p_T, mm.
        theta: (N,) table angle at each point's profile, rad.
        profile_index, pixel: (N,) organised-scan indices (``Scan.profile_index()``,
            ``Scan.pixel``), profiles consecutive exposures in order.
        hand_eye: ``tool_T_lds``; axis: the calibrated rotary axis.
        error_model, z_l, normals, feature_ranges, policy, max_angle, normal_options,
            threads: as :func:`~iabc_ros.compensation.compensate.compensate_points`.
        max_block_turn: see the module docstring, rad.
    Returns:
        :class:`~iabc_ros.compensation.compensate.CompensationResult` whose ``P_W``,
        ``P_W_ideal`` and ``normals_W`` are in the turning frame W.
    """
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    if normals not in NORMALS:
        raise ValueError(f"normals must be one of {NORMALS}, got {normals!r}")
    x_s = np.asarray(x_s, dtype=np.float64).ravel()
    z_s = np.asarray(z_s, dtype=np.float64).ravel()
    p = np.asarray(tool_position, dtype=np.float64).reshape(-1, 3)
    th = np.asarray(theta, dtype=np.float64).ravel()
    n = x_s.shape[0]
    if z_s.shape[0] != n or p.shape[0] != n or th.shape[0] != n:
        raise IabcError("compensate: x_s, z_s, tool_position and theta differ in length")
    if not np.all(np.isfinite(th)):
        raise IabcError("compensate: a table angle is not finite")
    u = axis.direction
    P_ideal = axis.to_workpiece(lds_to_workpiece(x_s, z_s, p, hand_eye), th)
    if error_model is None or n == 0:
        return CompensationResult(P_W=P_ideal.copy(), features=None, delta=np.zeros((n, 2)),
                                  out_of_range=np.zeros(n, dtype=bool), P_W_ideal=P_ideal)
    R = hand_eye.rotation
    L_W = axis.to_workpiece(laser_emitter_positions(p, hand_eye, z_l), th)
    opts = dict(normal_options or {})
    if normals == "open3d":
        n_W = normals_open3d(P_ideal, L_W, **opts)
    else:
        if profile_index is None or pixel is None:
            raise IabcError("compensate: organised normals need profile_index and pixel")
        n_W = _organised_by_block(P_ideal, np.asarray(profile_index, np.int64).ravel(),
                                  np.asarray(pixel, np.int64).ravel(), L_W, th, u, R[:, 1],
                                  normals, opts, threads, max_block_turn)
    n_S = rotate_vectors(n_W, u, th) @ R
    X = features_from_normals(x_s, z_s, n_S, z_l)
    no_normal = ~np.all(np.isfinite(X), axis=1)
    oor, Xc = _clip_features(X, feature_ranges, policy, max_angle)
    predict = ~no_normal if policy == "clip" else ~oor
    delta = np.zeros((n, 2))
    if np.any(predict):
        delta[predict] = np.asarray(error_model.predict(Xc[predict]),
                                    dtype=np.float64).reshape(-1, 2)
    P = axis.to_workpiece(lds_to_workpiece(x_s + delta[:, 0], z_s + delta[:, 1], p, hand_eye), th)
    if policy == "nan":
        P[oor] = np.nan
    Xc[no_normal] = np.nan
    return CompensationResult(P_W=P, features=Xc, delta=delta, n_out_of_range=int(oor.sum()),
                              n_no_normal=int(no_normal.sum()),
                              n_dropped=int(oor.sum()) if policy == "nan" else 0,
                              out_of_range=oor, normals_W=n_W, P_W_ideal=P_ideal)


def _organised_by_block(P_W, prof, pix, L_W, th, u, plane_b, normals, opts, threads, max_turn):
    """Organised normals in W, block by block of table angle (module docstring)."""
    opts = dict(opts)
    opts.pop("laser_plane_normal", None)  # it turns with the table: set per block below
    opts.setdefault("refine", "separable" if normals == "organised" else "all")
    opts.setdefault("threads", max(int(threads), 1))
    m = int(opts.get("half_window_profiles", 2))
    n_W = np.full(P_W.shape, np.nan)
    if prof.size == 0:
        return n_W
    p_min, p_max = int(prof.min()), int(prof.max())
    # each profile's angle (its points share one) and where its points are
    counts = np.bincount(prof - p_min, minlength=p_max - p_min + 1)
    first = np.full(counts.shape[0], -1, np.int64)
    order = np.argsort(prof, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    has = counts > 0
    first[has] = order[starts[has]]
    prof_th = np.where(has, th[np.where(has, first, 0)], np.nan)
    prof_th = _fill_nan(prof_th)
    for a, b in turn_blocks(prof_th, max_turn):
        lo, hi = a - m, b + m                       # context profiles on both sides
        ctx = (prof - p_min >= lo) & (prof - p_min < hi)
        own = (prof - p_min >= a) & (prof - p_min < b)
        if not own.any():
            continue
        mid = 0.5 * (np.nanmin(prof_th[a:b]) + np.nanmax(prof_th[a:b]))
        plane = axis_rotation(u, mid).T @ plane_b   # the laser plane's normal in W
        nb = normals_organised(P_W[ctx], prof[ctx], pix[ctx], L_W[ctx],
                               laser_plane_normal=plane, **opts)
        n_W[own] = nb[own[ctx]]
    return n_W


def _fill_nan(v: np.ndarray) -> np.ndarray:
    """Profiles without points take the angle of the nearest profile before (or after)."""
    v = v.copy()
    ok = np.isfinite(v)
    if not ok.any():
        return np.zeros_like(v)
    idx = np.where(ok, np.arange(v.shape[0]), 0)
    np.maximum.accumulate(idx, out=idx)
    v = v[idx]
    first = int(np.flatnonzero(ok)[0])
    v[:first] = v[first]
    return v
