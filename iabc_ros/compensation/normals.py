"""Surface normals in W for the compensation of arbitrary surfaces (Algorithm 2).

Two estimators, both returning unit normals oriented towards the sensor
(``n · (L_W − P_W) > 0`` with L_W the virtual emission point of the point's profile):

``normals_organised`` (default) — profile scans are organised: a point's neighbours are the
    neighbouring pixels of its own profile and the same pixel region of the neighbouring
    profiles. Tangents along / across the profiles from mirrored-pair central differences over
    a ±k pixel × ±m profile window, then (where the incidence is steep, and at one-sided
    windows) a quadratic height-field refit in geometric coordinates; vectorised over the
    whole scan, no KD-tree. Handles gaps (missing pixels), the scan's and the sweeps' ends
    (one-sided windows), sweep jumps and spikes (distance gate), single profiles
    (in-plane fallback).

    ``refine='separable'`` (the compensation's default, ``iabc_ros.compensation.compensate``) replaces the
    2-D height-field refit by 1-D geometric fits along the profiles and across them (through
    the neighbouring profiles' points at the same along-profile coordinate), regressed to
    the centre: the same accuracy with noise, ~1.5-1.9x faster (docs/PERFORMANCE.md,
    "fourth round"); sparse windows take the 2-D path.

``normals_open3d`` — the paper's path: Open3D KD-tree normal estimation (k nearest
    neighbours, or a hybrid radius search), re-oriented per point towards the sensor.

Measured against simulator truth (noise 1.5 µm in z_s, 0.5 µm in x_s), organised
(k = 6, m = 2, refine='all') vs Open3D knn = 30:

- 800 px over ±7.5 mm, profiles 0.2 mm apart (test/synth_lds scanner), median / 95 % angle
  error of the normal: sphere r 12.7 mm 0.08° / 0.27° vs 0.37° / 1.5° (knn = 30 picks
  collinear in-profile neighbours where profiles are far apart: max error 167°), cylinder
  r 4.5 mm 0.11° / 0.35° vs 0.23° / 0.62°, plane 0.11° / 0.30° vs 0.47° / 1.85°;
  RMS α error 2.4 / 2.6 / 2.8 mrad vs 3.8 / 5.7 / 3.6 mrad.
- the bundled-bag resolution (iabc_ros.sim.scenarios verification scans, 128 px), median |α|
  error 0.26–0.33 mrad vs 1.2–2.3 mrad; RMS β error is lower for Open3D on the pin gauge
  (3.8 vs 5.8 mrad) and the step gauge (1.6 vs 2.0 mrad) — edge points dominate the RMS.

Speed (CPU time per point, 100–360 k points): organised 6–9 µs with refine='all'
(single-threaded numpy; the height-field refit is about half of it), 3.4–5.6 µs with
refine='steep', Open3D knn = 30 3.7–4.1 µs (summed over its threads). ``refine='separable'``
runs as compiled kernels (:mod:`iabc_ros.compensation.normals_jit`, Numba; NumPy without it or with
``IABC_NO_JIT=1``): 1.2–1.4 µs per point on one thread, 0.7 µs wall on two (the kernels
release the GIL), against 2.0–2.7 µs for its NumPy form (docs/PERFORMANCE.md, fifth round).

This module owns the public API and the organised driver: the spacings and the distance
gate, the gather path (index lookup, float64 pair sums), the choice of path and the finishing
steps every path shares (quadratic patches of one-sided windows, which points are refitted,
the single-profile fallback, the orientation). The estimators themselves:
:mod:`iabc_ros.compensation.normals_dense` (the 2-D pair slopes and height-field refit),
:mod:`iabc_ros.compensation.normals_separable` (the separable 1-D fits),
:mod:`iabc_ros.compensation.grid` (their dense grid), :mod:`iabc_ros.compensation.normals_jit`
(the compiled kernels); threads: :mod:`iabc_ros.core.parallel`.
Tests: ``test/compensation/test_normals.py``, ``test_normals_separable.py``,
``test_normals_jit.py``.
"""

from __future__ import annotations

import time

import numpy as np

from . import normals_jit as _jit
from ..core.parallel import chunk_spans, run_spans, single_thread_blas
from .normals_dense import (CELLS_CHUNK, cells_kernel, heightfield_refine, normals_dense,
                            normals_dense_selective, quadratic_slopes)
from .normals_separable import normals_separable

__all__ = ["normals_organised", "normals_open3d", "orient_towards", "laser_emitter_positions",
           "warm_up_kernels"]

#: points sampled (strided) for the median pixel / profile spacing
_SPACING_SAMPLE = 50_000
#: ``refine`` modes of :func:`normals_organised`
REFINE_MODES = ("all", "separable", "steep", "none")
#: grid cells above which the organised path switches from a dense lookup grid to sorted keys
_DENSE_GRID_LIMIT = 20_000_000   # int32 cells: 80 MB at most
#: incidence (rad) of the grid normal above which ``refine='all'`` refits a point with a
#: complete window (incomplete windows are always refitted). 0 = every point (the
#: estimator as before). Profiled on the 800-px verification scans: below 0.8 rad the refit
#: moves the normal by a median 0.002-0.01° (1/30 of the normals' noise), above it by
#: 0.03-0.2°; 0.8 would refit 24-35 % of the points (compensation ≈ 1.7x faster in CPU
#: time) — but on a noise-free 4.5 mm cylinder the median error rises from 0.0003° to
#: 0.06° (0.6 rad: 0.033°), a systematic bias, so the default keeps the full refit.
_REFINE_ALL_ANGLE = 0.0


def warm_up_kernels() -> float:
    """Compile (or load from Numba's on-disk cache) the kernels of :mod:`iabc_ros.compensation.normals_jit`
    on a tiny scan, so that the first real scan does not pay for it: 12-16 s the very first
    time on a machine, ~0.4 s from the cache. Returns the seconds it took (0 without Numba)."""
    if not _jit.AVAILABLE:
        return 0.0
    t0 = time.perf_counter()
    prof, pix = np.repeat(np.arange(8), 30), np.tile(np.arange(30), 8)
    P = np.c_[pix * 0.02, prof * 0.1, 0.01 * np.sin(pix * 0.3)]
    P[5] = (0.1, 0.0, 0.0)    # a far neighbour: the gated and the 2-D fallback branches too
    normals_organised(P, prof, pix, np.array([0.0, 0.0, 50.0]), refine="separable",
                      laser_plane_normal=np.array([0.0, 1.0, 0.0]))
    normals_organised(P, prof, pix, np.array([0.0, 0.0, 50.0]), refine="separable")
    return time.perf_counter() - t0


def laser_emitter_positions(tool_position: np.ndarray, hand_eye, z_l: float = 80.0) -> np.ndarray:
    """(N, 3) virtual emission point L_W = p_T + t + R (0, 0, z_L) of each point's profile."""
    R = hand_eye.rotation
    p = np.asarray(tool_position, dtype=np.float64)
    if _jit.AVAILABLE and p.ndim == 2 and p.shape[1] == 3:
        out = np.empty(p.shape)
        _jit.emitters(np.ascontiguousarray(p), np.asarray(hand_eye.translation, np.float64),
                      np.ascontiguousarray(z_l * R[:, 2]), out)   # one pass, same sums
        return out
    return p + hand_eye.translation + z_l * R[:, 2]


def orient_towards(normals: np.ndarray, points: np.ndarray, viewpoints: np.ndarray) -> np.ndarray:
    """Flip normals so that ``n · (viewpoint − point) >= 0`` (viewpoints (N, 3) or (3,))."""
    n = np.asarray(normals, dtype=np.float64)
    v = np.asarray(viewpoints, dtype=np.float64) - np.asarray(points, dtype=np.float64)
    s = np.einsum("ij,ij->i", n, np.broadcast_to(v, n.shape))
    return np.where((s < 0)[:, None], -n, n)


def _grid_lookup(prof: np.ndarray, pix: np.ndarray, m: int, k: int):
    """Return ``lookup(dp, dc) -> (N,) neighbour index or -1`` for the organised scan."""
    n = prof.shape[0]
    p0 = int(prof.min())
    pr = prof - p0
    n_prof = int(pr.max()) + 1
    width = int(pix.max()) + 1
    rows, cols = n_prof + 2 * m, width + 2 * k
    if rows * cols <= _DENSE_GRID_LIMIT:
        # padded dense grid: no bounds checks, one gather per offset
        grid = np.full(rows * cols + 1, -1, dtype=np.int32 if n < 2**31 - 1 else np.int64)
        base = (pr + m) * cols + (pix + k)
        grid[base] = np.arange(n)

        def lookup(dp, dc, sub=None):
            b = base if sub is None else base[sub]
            return grid[b + (dp * cols + dc)]
    else:  # sparse: sorted keys + searchsorted (memory O(N))
        key = pr * width + pix
        order = np.argsort(key, kind="stable")
        skey = key[order]

        def lookup(dp, dc, sub=None):
            c = pix + dc if sub is None else pix[sub] + dc
            kk = (key if sub is None else key[sub]) + dp * width + dc
            pos = np.minimum(np.searchsorted(skey, kk), n - 1)
            ok = (skey[pos] == kk) & (c >= 0) & (c < width)
            return np.where(ok, order[pos], -1)
    return lookup


@single_thread_blas
def normals_organised(points_W: np.ndarray, profile_index: np.ndarray, pixel: np.ndarray,
                      viewpoints: np.ndarray | None = None, *, half_window_pixels: int = 6,
                      half_window_profiles: int = 2, max_distance: float | None = None,
                      laser_plane_normal: np.ndarray | None = None, refine: str = "all",
                      refine_angle: float = 0.6, refine_stride: int = 1,
                      return_info: bool = False, dense: bool = True, threads: int = 1,
                      scan_stats: dict | None = None):
    """Normals from the organised profile grid: ``n = ∂P/∂u × ∂P/∂v``, refined where needed.

    The two tangents are the least-squares slopes of the points over the window of ±k pixels
    (u, along the profile) × ±m profiles (v, across), estimated from **mirrored pairs**
    ``P(+dv, +du) − P(−dv, −du)`` (central differences): terms quadratic in the grid
    coordinates cancel, so the curvature does not tilt the normal even where the window is
    very anisotropic (profile spacing ≫ pixel spacing) — which defeats a plain plane fit (PCA)
    over the window. Where mirrored pairs are missing in a direction (profile ends, sweep
    ends, gaps, the edge of the visible region) the slopes come from a quadratic patch fitted
    to every neighbour of the one-sided window; where no tangent across profiles exists at
    all (a single profile) the normal is taken in the laser plane, perpendicular to the
    profile (β = 0 assumed) if ``laser_plane_normal`` is given, else NaN.

    Refinement (default ``refine='all'``): grid slopes are biased where the grid samples the
    surface unevenly — at grazing incidence a small move of the sensor slides the hit point
    far along the surface (≈ 17 mrad in α at 60–75° incidence on a 4.5 mm cylinder), and on
    small radii at coarse pixel spacing. A quadratic height field fitted in geometric
    coordinates of the local frame (t1, t2, n) over the same window removes that bias.
    ``'steep'`` refits only where the first normal's incidence exceeds ``refine_angle`` and at
    one-sided windows (≈ 40 % faster, a little less accurate on small radii); ``'none'``
    keeps the grid normals. ``'separable'`` (needs ``viewpoints`` and the dense grid, else it
    is ``'all'``): 1-D geometric fits along every profile and across the profiles through
    the points at the centre's along-profile coordinate, both regressed linearly to the
    centre with precision weights (:mod:`~iabc_ros.compensation.normals_separable`); windows without enough support
    take the path of ``'all'``. ``laser_plane_normal`` makes the along-profile fits planar.

    Args:
        points_W: (N, 3) points in W (ideal or compensated model), mm.
        profile_index: (N,) profile of each point (``Scan.profile_index()``); consecutive
            profile numbers must be consecutive exposures.
        pixel: (N,) pixel index of the point inside its profile (``Scan.pixel``).
        viewpoints: (N, 3) (or (3,)) sensor positions for the orientation, e.g.
            :func:`laser_emitter_positions`; None → normals are not re-oriented.
        half_window_pixels, half_window_profiles: k and m of the window.
        max_distance: neighbours farther than this from the centre point are ignored (mm):
            the next sweep, the far side of an edge, spikes. None → 4 × the window's
            half-diagonal from the median pixel / profile spacings.
        laser_plane_normal: (3,) normal of the laser plane in W (``R[:, 1]``) for the
            single-profile fallback.
        refine: ``'all'`` (default), ``'separable'``, ``'steep'`` or ``'none'`` (see above).
        refine_angle: incidence (rad) above which ``'steep'`` refines (needs ``viewpoints``;
            without them every point counts as steep).
        refine_stride: use every n-th pixel offset of the window in the refit (speed).
        return_info: also return a dict (n_one_sided, n_refined, n_fallback, n_nan,
            max_distance, pixel_spacing, profile_spacing, path; n_separable with
            ``'separable'``).
        dense: evaluate the window sums on a dense float32 (profile × pixel) grid with
            shifted views, chunk by chunk (default; no per-offset gathers, ~10x faster);
            False, or a grid larger than ``_DENSE_GRID_LIMIT`` cells, uses the gather path
            (float64 pair sums). Both are the same estimator; the dense one computes the
            refit of every two-sided point without ``viewpoints``. With ``viewpoints`` (the
            compensation) complete windows (every neighbour present and within
            ``max_distance``) get their pair sums from separable linear filters and are
            refitted on gathered cells only where selected (``'steep'``: incidence >
            ``refine_angle``; ``'all'``: > ``_REFINE_ALL_ANGLE``, 0 = all), incomplete ones
            get the per-offset sums; ``'steep'`` is then ≈ 1.3x faster than ``'all'`` (CPU).
        threads: row chunks of the dense path run in this many threads (NumPy releases the
            GIL; the result does not depend on it); 1 = this thread only.
        scan_stats: the scan-wide samples of the compiled separable path taken from a larger
            scan that these points are a window of (``iabc_ros.app.scanplan``): ``origin``
            (the float32 grid's origin) and ``view_mean`` (the mean view direction before
            normalising); with ``max_distance`` of the same scan, a window with its context
            profiles gets the whole scan's normals bit for bit. None: from these points.
    Returns:
        (N, 3) unit normals (and the info dict when ``return_info``).
    """
    P = np.asarray(points_W, dtype=np.float64).reshape(-1, 3)
    n = P.shape[0]
    prof = np.asarray(profile_index, dtype=np.int64).ravel()
    pix = np.asarray(pixel, dtype=np.int64).ravel()
    if prof.shape[0] != n or pix.shape[0] != n:
        raise ValueError("normals_organised: points, profile_index and pixel differ in length")
    if refine not in REFINE_MODES:
        raise ValueError(f"refine must be one of {REFINE_MODES}, got {refine!r}")
    info = {"n_one_sided": 0, "n_refined": 0, "n_fallback": 0, "n_nan": 0, "max_distance": float("nan"),
            "pixel_spacing": float("nan"), "profile_spacing": float("nan")}
    if n == 0:
        out = np.zeros((0, 3))
        return (out, info) if return_info else out
    k = max(int(half_window_pixels), 1)
    m = max(int(half_window_profiles), 0)
    p_rows = int(prof.max() - prof.min()) + 1 + 2 * m
    p_cols = int(pix.max() - pix.min()) + 1 + 2 * k
    use_dense = dense and p_rows * p_cols <= _DENSE_GRID_LIMIT
    step = max(1, n // _SPACING_SAMPLE)
    # the compiled separable path needs no index grid and no gather copies: the spacing sample
    # is found by one forward walk through a scan in (profile, pixel) order (the same distances)
    fast = (_jit.AVAILABLE and use_dense and refine == "separable" and viewpoints is not None
            and _jit.sorted_organised(prof, pix))
    if fast:
        lookup = X = Y = Z = Xc = Yc = Zc = None
        Pc = np.ascontiguousarray(P)

        def spacing(dp, dc):
            d = np.empty(-(-n // step))
            cnt = _jit.sample_spacing(Pc, prof, pix, step, dp, dc, d)
            return float(np.median(d[:cnt])) if cnt else float("nan")
    else:
        lookup = _grid_lookup(prof, pix, m, k)
        # coordinates with a trailing dummy entry so that index -1 gathers harmlessly
        X = np.append(P[:, 0], 0.0)
        Y = np.append(P[:, 1], 0.0)
        Z = np.append(P[:, 2], 0.0)
        Xc, Yc, Zc = X[:n], Y[:n], Z[:n]
        sample = np.arange(0, n, step)     # a strided sample is enough

        def spacing(dp, dc):
            j = lookup(dp, dc, sample)
            ok = j >= 0
            if not np.any(ok):
                return float("nan")
            jj, ii = j[ok], sample[ok]
            d = np.sqrt((X[jj] - Xc[ii]) ** 2 + (Y[jj] - Yc[ii]) ** 2 + (Z[jj] - Zc[ii]) ** 2)
            return float(np.median(d))

    h_pix = spacing(0, 1)
    h_prof = spacing(1, 0) if m > 0 else 0.0
    info["pixel_spacing"], info["profile_spacing"] = h_pix, h_prof
    if max_distance is None:
        hp = h_pix if np.isfinite(h_pix) else 0.0
        hq = h_prof if np.isfinite(h_prof) else 0.0
        max_distance = 4.0 * float(np.hypot(k * hp, m * hq))
        if not max_distance > 0:
            max_distance = np.inf
    info["max_distance"] = float(max_distance)
    md2 = float(max_distance) ** 2

    info["path"] = "dense" if use_dense else "gather"
    if use_dense:
        return _organised_dense_finish(P, prof, pix, viewpoints, lookup, X, Y, Z, Xc, Yc, Zc,
                                       m, k, md2, refine, refine_angle, refine_stride,
                                       laser_plane_normal, info, return_info, threads,
                                       scan_stats)

    # mirrored-pair sums: S_uu, S_vv, S_uv and Σ u ΔP, Σ v ΔP with ΔP = P(+) − P(−)
    puu = np.zeros(n)
    pvv = np.zeros(n)
    puv = np.zeros(n)
    pU = np.zeros((3, n))
    pV = np.zeros((3, n))
    for dp in range(0, m + 1):
        for dc in range(-k, k + 1):
            if dp == 0 and dc <= 0:
                continue
            jp = lookup(dp, dc)
            jm = lookup(-dp, -dc)
            ex = X[jp] - X[jm]
            ey = Y[jp] - Y[jm]
            ez = Z[jp] - Z[jm]
            # both neighbours exist and lie within max_distance of the centre point
            fx, fy, fz = X[jp] - Xc, Y[jp] - Yc, Z[jp] - Zc
            both = (jp >= 0) & (jm >= 0) & (fx * fx + fy * fy + fz * fz <= md2)
            fx, fy, fz = ex - fx, ey - fy, ez - fz          # centre − P(−)
            both &= fx * fx + fy * fy + fz * fz <= md2
            w = both.astype(np.float64)
            if dc:
                puu += w * (dc * dc)
                wu = w * dc
                pU[0] += wu * ex; pU[1] += wu * ey; pU[2] += wu * ez
            if dp:
                pvv += w * (dp * dp)
                wv = w * dp
                pV[0] += wv * ex; pV[1] += wv * ey; pV[2] += wv * ez
                if dc:
                    puv += w * (dc * dp)

    # slopes from mirrored pairs: ΔP = 2 (u a + v b)  →  2x2 normal equations
    det_p = puu * pvv - puv * puv
    use_pairs = (puu > 0) & (pvv > 0) & (det_p > 0)
    inv_p = 1.0 / np.where(use_pairs, det_p, 1.0)
    a = ((pvv * pU - puv * pV) * inv_p).T
    b = ((puu * pV - puv * pU) * inv_p).T
    normals, good = _slopes_to_normals(a, b, use_pairs, info, lookup, X, Y, Z, Xc, Yc, Zc,
                                       m, k, md2)
    if refine != "none" and np.any(good):
        sel = _refine_selection(normals, good, use_pairs, P, viewpoints, refine, refine_angle)
        ridx = np.flatnonzero(sel)
        if ridx.size:
            normals[ridx] = heightfield_refine(ridx, normals[ridx], a[ridx], lookup, X, Y, Z,
                                                Xc, Yc, Zc, m, k, md2, max(int(refine_stride), 1))
        info["n_refined"] = int(ridx.size)
    normals = _fallback_and_orient(normals, ~good, a, P, viewpoints, laser_plane_normal, info)
    return (normals, info) if return_info else normals


def _slopes_to_normals(a, b, use_pairs, info, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2):
    """Slopes (N, 3) a (along the profile), b (across) → unit normals and the 'good' mask;
    one-sided windows (``~use_pairs``) get their slopes from a quadratic patch, which
    removes the curvature bias (a, b are updated in place)."""
    rest = np.flatnonzero(~use_pairs)
    info["n_one_sided"] = int(rest.size)
    ok_rest = np.zeros(0, dtype=bool)
    if rest.size:
        a_r, b_r, ok_rest = quadratic_slopes(rest, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2)
        a[rest] = a_r
        b[rest] = b_r
    normals = np.cross(a, b)
    ln = np.sqrt(np.einsum("ij,ij->i", normals, normals))
    good = use_pairs.copy()
    good[rest] = ok_rest
    good &= ln > 0
    return normals / np.where(good, ln, np.nan)[:, None], good


def _refine_selection(normals, good, use_pairs, P, viewpoints, refine, refine_angle):
    """Which normals the height-field refinement revisits: all good ones ('all', or no
    viewpoints), else those seen more obliquely than ``refine_angle`` or one-sided."""
    if refine in ("all", "separable") or viewpoints is None:
        return good.copy()
    view = np.asarray(viewpoints, dtype=np.float64) - P
    view = view / np.linalg.norm(view, axis=-1, keepdims=True)
    cosi = np.abs(np.einsum("ij,ij->i", normals, np.broadcast_to(view, normals.shape)))
    with np.errstate(invalid="ignore"):
        return good & ((cosi < np.cos(refine_angle)) | ~use_pairs)


def _fallback_and_orient(normals, bad, a, P, viewpoints, laser_plane_normal, info):
    """No tangent across profiles (``bad``): the normal in the laser plane, perpendicular
    to the profile; then orient towards the viewpoints and count what stays NaN."""
    if np.any(bad) and laser_plane_normal is not None:
        e = np.asarray(laser_plane_normal, dtype=np.float64).reshape(3)
        e = e / np.linalg.norm(e)
        nf = np.cross(e, a[bad])
        lf = np.linalg.norm(nf, axis=1)
        nf = nf / np.where(lf > 0, lf, np.nan)[:, None]
        normals[bad] = nf
        info["n_fallback"] = int(np.sum(np.all(np.isfinite(nf), axis=1)))
    if viewpoints is not None:
        normals = orient_towards(normals, P, viewpoints)
    info["n_nan"] = int(np.sum(~np.all(np.isfinite(normals), axis=1)))
    return normals


def _organised_dense_finish(P, prof, pix, viewpoints, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2,
                           refine, refine_angle, refine_stride, laser_plane_normal, info,
                           return_info, threads, scan_stats=None):
    """The rest of :func:`normals_organised` on the dense path (same steps and fallbacks)."""
    stride = max(int(refine_stride), 1)
    if viewpoints is not None and refine == "separable":
        return _separable_finish(P, prof, pix, viewpoints, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2,
                                 stride, laser_plane_normal, info, return_info, threads,
                                 scan_stats)
    if viewpoints is not None and refine != "none":
        # selective refit (the incidence is known): see _REFINE_ALL_ANGLE
        view = np.asarray(viewpoints, dtype=np.float64) - P
        view = view / np.linalg.norm(view, axis=-1, keepdims=True)
        view = np.broadcast_to(view, P.shape)
        ang = float(refine_angle) if refine == "steep" else _REFINE_ALL_ANGLE
        cos_thr = np.cos(ang) if ang > 0 else np.inf
        a, b, use_pairs, nr_dense, full = normals_dense_selective(
            P, prof, pix, m, k, md2, True, stride, view, cos_thr)
    else:
        a, b, use_pairs, nr_dense = normals_dense(P, prof, pix, m, k, md2, refine != "none",
                                                   stride, threads=max(int(threads), 1))
        full = None
    normals, good = _slopes_to_normals(a, b, use_pairs, info, lookup, X, Y, Z, Xc, Yc, Zc,
                                       m, k, md2)
    if refine != "none" and np.any(good):
        if full is not None and refine in ("all", "separable"):
            sel = good & (np.isfinite(nr_dense[:, 0]) | ~use_pairs)
        else:
            sel = _refine_selection(normals, good, use_pairs, P, viewpoints, refine, refine_angle)
        two = sel & use_pairs & np.isfinite(nr_dense[:, 0])
        sel &= ~use_pairs | two
        normals[two] = nr_dense[two]
        ridx = np.flatnonzero(sel & ~use_pairs)
        if ridx.size:
            normals[ridx] = heightfield_refine(ridx, normals[ridx], a[ridx], lookup, X, Y, Z,
                                                Xc, Yc, Zc, m, k, md2, stride)
        info["n_refined"] = int(sel.sum())
    bad = ~good | ~np.all(np.isfinite(normals), axis=1)
    normals = _fallback_and_orient(normals, bad, a, P, viewpoints, laser_plane_normal, info)
    return (normals, info) if return_info else normals


def _separable_finish(P, prof, pix, viewpoints, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2, stride,
                      laser_plane_normal, info, return_info, threads, scan_stats=None):
    """``refine='separable'``: :func:`normals_separable` for every point; where its fits lack
    support (sparse windows) the path of ``refine='all'`` for those points (mirrored pairs + the
    2-D height-field refit on gathered cells; the quadratic patch where pairs are missing in a
    direction), then the single-profile fallback."""
    if scan_stats is not None:
        g = np.asarray(scan_stats["view_mean"], dtype=np.float64)
    else:
        st = max(1, P.shape[0] // 4096)
        view = np.broadcast_to(np.asarray(viewpoints, dtype=np.float64), P.shape)[::st] - P[::st]
        g = np.mean(view, axis=0)
    g = g / np.linalg.norm(g)
    normals, G, r, c = normals_separable(P, prof, pix, m, k, md2, g, threads=max(int(threads), 1),
                                          plane=laser_plane_normal,
                                          origin=None if scan_stats is None else scan_stats["origin"])
    if _jit.AVAILABLE:
        normals = _separable_finish_jit(P, viewpoints, normals, G, r, c, m, k, md2, stride,
                                        laser_plane_normal, info, max(int(threads), 1))
        return (normals, info) if return_info else normals
    ridx = np.flatnonzero(~np.isfinite(normals[:, 0]))
    info["n_separable"] = int(P.shape[0] - ridx.size)
    a = np.zeros_like(P)
    n_ref = P.shape[0] - ridx.size
    one = np.zeros(0, np.int64)
    if ridx.size:
        L = max(np.sqrt(md2) / 4.0, 1e-6) if np.isfinite(md2) else 1.0
        cols = G.shape[2]
        Gf = G.reshape(3, -1)
        fpos = (r[ridx] + m) * cols + (c[ridx] + k)
        use = np.zeros(ridx.size, bool)
        nr = np.full((ridx.size, 3), np.nan)

        def fallback(span):
            sl = slice(*span)
            aa, _, uu, rr, _ = cells_kernel(Gf, fpos[sl], cols, m, k, md2, True, stride, L)
            a[ridx[sl]] = np.stack(aa, axis=1)
            use[sl] = uu
            nr[sl] = rr

        run_spans(fallback, chunk_spans(ridx.size, CELLS_CHUNK), max(int(threads), 1))
        two = use & np.isfinite(nr[:, 0])
        normals[ridx[two]] = nr[two]
        one = ridx[~use]
        normals[ridx[use & ~two]] = np.nan
        n_ref += int(two.sum())
    info["n_one_sided"] = int(one.size)
    if one.size:
        a_r, b_r, ok_r = quadratic_slopes(one, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2)
        a[one] = a_r
        nq = np.cross(a_r, b_r)
        ln = np.linalg.norm(nq, axis=1)
        ok_r &= ln > 0
        nq = nq / np.where(ok_r, ln, np.nan)[:, None]
        good = np.flatnonzero(ok_r)
        if good.size:
            nq[good] = heightfield_refine(one[good], nq[good], a_r[good], lookup, X, Y, Z, Xc, Yc,
                                           Zc, m, k, md2, stride)
        normals[one] = nq
        n_ref += good.size
    info["n_refined"] = int(n_ref)
    bad = ~np.all(np.isfinite(normals), axis=1)
    normals = _fallback_and_orient(normals, bad, a, P, viewpoints, laser_plane_normal, info)
    return (normals, info) if return_info else normals


def _separable_finish_jit(P, viewpoints, normals, G, r, c, m, k, md2, stride, laser_plane_normal,
                          info, threads):
    """The rest of :func:`_separable_finish` with the compiled kernels: the 2-D path (pairs or,
    one-sided, the quadratic patch, then the height-field refit) for the points without a
    separable normal, the single-profile fallback and the orientation."""
    n = P.shape[0]
    ridx = np.flatnonzero(np.isnan(normals[:, 0]))
    info["n_separable"] = int(n - ridx.size)
    a = np.zeros_like(P)
    n_ref = n - ridx.size
    if ridx.size:
        L = max(np.sqrt(md2) / 4.0, 1e-6) if np.isfinite(md2) else 1.0
        gr_, gc_ = r[ridx] + m, c[ridx] + k
        A = np.zeros((ridx.size, 3))
        NR = np.empty((ridx.size, 3))
        path = np.empty(ridx.size, np.int8)

        def run(span):
            sl = slice(*span)
            _jit.window_cells(G, gr_[sl], gc_[sl], m, k, float(min(md2, 1e10)), stride, 1.0 / L,
                              A[sl], NR[sl], path[sl])

        run_spans(run, chunk_spans(ridx.size, CELLS_CHUNK), threads)
        normals[ridx] = NR
        a[ridx] = A
        info["n_one_sided"] = int(np.count_nonzero(path != _jit.PATH_PAIRS))
        n_ref += int(np.count_nonzero(~np.isnan(NR[:, 0])))
    info["n_refined"] = int(n_ref)
    V = np.asarray(viewpoints, dtype=np.float64)
    if not (V.shape == P.shape and V.flags.c_contiguous and V.flags.writeable):
        V = np.array(np.broadcast_to(V, P.shape), order="C")   # one kernel signature: writable, C
    has_e = laser_plane_normal is not None
    e = (np.asarray(laser_plane_normal, dtype=np.float64).reshape(3) if has_e else np.zeros(3))
    e = e / np.linalg.norm(e) if has_e else e
    info["n_fallback"], info["n_nan"] = (int(x) for x in _jit.fallback_and_orient(
        normals, a, e, has_e, np.ascontiguousarray(P), V))
    return normals


def normals_open3d(points_W: np.ndarray, viewpoints: np.ndarray | None = None, *, knn: int = 30,
                   radius: float | None = None) -> np.ndarray:
    """Open3D KD-tree normals (the paper's path), oriented towards ``viewpoints``.

    Args:
        points_W: (N, 3) points, mm.
        viewpoints: (N, 3) or (3,) sensor positions for the orientation; None → Open3D's
            arbitrary orientation.
        knn: neighbours of the KNN search (or ``max_nn`` of the hybrid search).
        radius: if given, hybrid search (radius mm, at most ``knn`` neighbours).
    Returns:
        (N, 3) unit normals.
    """
    import open3d as o3d  # heavy import, only on this path

    P = np.ascontiguousarray(np.asarray(points_W, dtype=np.float64).reshape(-1, 3))
    if P.shape[0] == 0:
        return np.zeros((0, 3))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    if radius is not None:
        param = o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(knn))
    else:
        param = o3d.geometry.KDTreeSearchParamKNN(knn=int(knn))
    pcd.estimate_normals(search_param=param)
    nrm = np.asarray(pcd.normals).copy()
    if viewpoints is not None:
        nrm = orient_towards(nrm, P, viewpoints)
    return nrm
