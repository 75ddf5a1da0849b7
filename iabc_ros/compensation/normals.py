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
Tests: ``test/test_normals.py``, ``test/test_normals_jit.py``.
"""

from __future__ import annotations

import os
import threading

import numpy as np

from . import normals_jit as _jit
from ..calibration.fitting import single_thread_blas

__all__ = ["normals_organised", "normals_open3d", "orient_towards", "laser_emitter_positions",
           "warm_up_kernels"]

#: points sampled (strided) for the median pixel / profile spacing
_SPACING_SAMPLE = 50_000
#: ``refine`` modes of :func:`normals_organised`
REFINE_MODES = ("all", "separable", "steep", "none")
#: grid cells above which the organised path switches from a dense lookup grid to sorted keys
_DENSE_GRID_LIMIT = 20_000_000   # int32 cells: 80 MB at most


def warm_up_kernels() -> float:
    """Compile (or load from Numba's on-disk cache) the kernels of :mod:`iabc_ros.compensation.normals_jit`
    on a tiny scan, so that the first real scan does not pay for it: 12-16 s the very first
    time on a machine, ~0.4 s from the cache. Returns the seconds it took (0 without Numba)."""
    if not _jit.AVAILABLE:
        return 0.0
    import time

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


#: Moment names of the 6x6 normal matrix of the quadratic height fit (row by row).
_MOMENT_ROWS = (("1", "u", "v", "uu", "uv", "vv"),
                ("u", "uu", "uv", "uuu", "uuv", "uvv"),
                ("v", "uv", "vv", "uuv", "uvv", "vvv"),
                ("uu", "uuu", "uuv", "uuuu", "uuuv", "uuvv"),
                ("uv", "uuv", "uvv", "uuuv", "uuvv", "uvvv"),
                ("vv", "uvv", "vvv", "uuvv", "uvvv", "vvvv"))


def _add_moments(S: dict, u, v, h, w) -> None:
    """Add one neighbour's terms to the moment sums of a weighted quadratic height fit
    h ~ c0 + c1 u + c2 v + c3 u^2 + c4 uv + c5 v^2 (u, v, h already weighted by w)."""
    uu, uv, vv = u * u, u * v, v * v
    S["1"] += w
    S["u"] += u; S["v"] += v
    S["uu"] += uu; S["uv"] += uv; S["vv"] += vv
    S["uuu"] += uu * u; S["uuv"] += uu * v; S["uvv"] += uv * v; S["vvv"] += vv * v
    S["uuuu"] += uu * uu; S["uuuv"] += uu * uv; S["uuvv"] += uu * vv
    S["uvvv"] += uv * vv; S["vvvv"] += vv * vv
    S["h"] += h; S["uh"] += u * h; S["vh"] += v * h
    S["uuh"] += uu * h; S["uvh"] += uv * h; S["vvh"] += vv * h


def _quadratic_slopes(idx, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2, chunk=20000):
    """Slopes ∂P/∂u, ∂P/∂v at the point of a quadratic patch
    ``P(u, v) = c0 + a u + b v + c_uu u² + c_vv v² + c_uv u v`` fitted over the window of the
    points ``idx`` (vectorised over the points: the design is shared, only the masks differ).
    A tiny ridge keeps under-determined patches solvable (they reduce to the linear fit).

    Returns (a (n, 3), b (n, 3), ok (n,) — the window spans both grid directions)."""
    offs = [(dp, dc) for dp in range(-m, m + 1) for dc in range(-k, k + 1)]
    u = np.array([dc for _, dc in offs], dtype=np.float64)
    v = np.array([dp for dp, _ in offs], dtype=np.float64)
    Phi = np.stack([np.ones_like(u), u, v, u * u, v * v, u * v], axis=1)        # (K, 6)
    Phi2 = (Phi[:, :, None] * Phi[:, None, :]).reshape(len(offs), 36)          # (K, 36)
    ridge = np.diag([0.0, 1e-9, 1e-9, 1e-6, 1e-6, 1e-6])
    a_out = np.empty((idx.size, 3))
    b_out = np.empty((idx.size, 3))
    ok_out = np.empty(idx.size, dtype=bool)
    for s0 in range(0, idx.size, chunk):
        sub = idx[s0:s0 + chunk]
        ns = sub.size
        W = np.empty((ns, len(offs)))
        D = np.empty((3, ns, len(offs)))
        for o, (dp, dc) in enumerate(offs):
            j = lookup(dp, dc, sub)
            d0 = X[j] - Xc[sub]
            d1 = Y[j] - Yc[sub]
            d2 = Z[j] - Zc[sub]
            ok = (j >= 0) & (d0 * d0 + d1 * d1 + d2 * d2 <= md2)
            W[:, o] = ok
            D[0, :, o], D[1, :, o], D[2, :, o] = d0 * ok, d1 * ok, d2 * ok
        G = (W @ Phi2).reshape(ns, 6, 6) + ridge
        B = np.stack([D[i] @ Phi for i in range(3)], axis=2)                 # (ns, 6, 3)
        try:
            C = np.linalg.solve(G, B)
        except np.linalg.LinAlgError:
            C = np.stack([np.linalg.lstsq(G[i], B[i], rcond=None)[0] for i in range(ns)])
        a_out[s0:s0 + ns] = C[:, 1, :]
        b_out[s0:s0 + ns] = C[:, 2, :]
        # the linear part is determined when the used grid positions are not collinear
        cnt = W.sum(axis=1)
        mu = (W @ u) / cnt
        mv = (W @ v) / cnt
        cuu = W @ (u * u) - cnt * mu * mu
        cvv = W @ (v * v) - cnt * mv * mv
        cuv = W @ (u * v) - cnt * mu * mv
        ok_out[s0:s0 + ns] = (cnt >= 3) & (cuu > 0) & (cvv > 0) & \
            (cuu * cvv - cuv * cuv > 1e-9 * cuu * cvv)
    return a_out, b_out, ok_out


def _heightfield_refine(idx, n0, t0, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2, stride=1):
    """Refine normals ``n0`` of the points ``idx`` by a quadratic height field fitted in the
    local frame (t1, t2, n0) over the grid window: ``h = c0 + c1 s1 + c2 s2 + c3 s1² + c4 s1 s2
    + c5 s2²`` → ``n ∝ n0 − c1 t1 − c2 t2``. Geometric coordinates make the fit independent of
    how unevenly the pixels / profiles sample the surface (grazing incidence). Returns (n, 3)."""
    ns = idx.size
    nn = n0
    t1 = t0 - np.einsum("ij,ij->i", t0, nn)[:, None] * nn
    t1 /= np.linalg.norm(t1, axis=1)[:, None]
    t2 = np.cross(nn, t1)
    L = max(np.sqrt(md2) / 4.0, 1e-6) if np.isfinite(md2) else 1.0
    # float32 arithmetic (2x less memory traffic): coordinates relative to the scan's centre
    # (±tens of mm → nm resolution), frames scaled by 1/L so that s1, s2, h are O(1)
    f32 = np.float32
    o = (float(np.mean(Xc)), float(np.mean(Yc)), float(np.mean(Zc)))
    Xs, Ys, Zs = (X - o[0]).astype(f32), (Y - o[1]).astype(f32), (Z - o[2]).astype(f32)
    xc, yc, zc = Xs[idx], Ys[idx], Zs[idx]
    a0, a1, a2 = (t1[:, i].astype(f32) / f32(L) for i in range(3))
    b0, b1, b2 = (t2[:, i].astype(f32) / f32(L) for i in range(3))
    c0_, c1_, c2_ = (nn[:, i].astype(f32) / f32(L) for i in range(3))
    md2f = f32(md2) if np.isfinite(md2) else f32(np.inf)
    # sums of the 6×6 normal equations (φ = 1, s1, s2, s1², s1 s2, s2²) and of φ·h
    names = ("1", "u", "v", "uu", "uv", "vv", "uuu", "uuv", "uvv", "vvv",
             "uuuu", "uuuv", "uuvv", "uvvv", "vvvv", "h", "uh", "vh", "uuh", "uvh", "vvh")
    S = {nm: np.zeros(ns, dtype=f32) for nm in names}
    S["1"] += 1.0   # the point itself: s = 0, h = 0
    for dp in range(-m, m + 1):
        for dc in range(-k, k + 1, stride):
            if dp == 0 and dc == 0:
                continue
            j = lookup(dp, dc, idx)
            d0 = Xs[j] - xc
            d1 = Ys[j] - yc
            d2 = Zs[j] - zc
            w = ((j >= 0) & (d0 * d0 + d1 * d1 + d2 * d2 <= md2f)).astype(f32)
            u = (d0 * a0 + d1 * a1 + d2 * a2) * w
            v = (d0 * b0 + d1 * b1 + d2 * b2) * w
            h = (d0 * c0_ + d1 * c1_ + d2 * c2_) * w
            _add_moments(S, u, v, h, w)
    G = np.empty((ns, 6, 6))
    rows = _MOMENT_ROWS
    for i in range(6):
        for jj in range(6):
            G[:, i, jj] = S[rows[i][jj]]
    G += np.diag([0.0, 1e-9, 1e-9, 1e-6, 1e-6, 1e-6])
    g = np.stack([S["h"], S["uh"], S["vh"], S["uuh"], S["uvh"], S["vvh"]], axis=1)[:, :, None]
    try:
        c = np.linalg.solve(G, g)[:, :, 0]
    except np.linalg.LinAlgError:
        c = np.stack([np.linalg.lstsq(G[i], g[i, :, 0], rcond=None)[0] for i in range(ns)])
    nr = nn - c[:, 1:2] * t1 - c[:, 2:3] * t2
    nr /= np.linalg.norm(nr, axis=1)[:, None]
    few = ~(S["1"] >= 8) | ~np.all(np.isfinite(nr), axis=1)   # too few points to trust the refit
    nr[few] = nn[few]
    return nr


#: sentinel coordinate of an empty grid cell (float32): every distance gate fails on it
_EMPTY = np.float32(1e6)
#: grid cells per chunk of the dense path (float32 temporaries stay in the L2 cache)
_CHUNK_CELLS = 24576


def _solve_spd6(G: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Solve the (n, 6, 6) symmetric positive (semi-)definite systems G c = g (n, 6) by
    vectorised Gaussian elimination without pivoting (SPD: stable); singular rows give
    non-finite values (the caller falls back). float64, ~0.1 µs per system."""
    A = [[G[:, i, j].copy() for j in range(6)] for i in range(6)]
    r = [g[:, i].copy() for i in range(6)]
    with np.errstate(divide="ignore", invalid="ignore"):
        for kk in range(6):
            inv = 1.0 / A[kk][kk]
            for i in range(kk + 1, 6):
                f = A[i][kk] * inv
                for j in range(kk + 1, 6):
                    A[i][j] -= f * A[kk][j]
                r[i] -= f * r[kk]
        c = [None] * 6
        for i in range(5, -1, -1):
            acc = r[i].copy()
            for j in range(i + 1, 6):
                acc -= A[i][j] * c[j]
            c[i] = acc / A[i][i]
    return np.stack(c, axis=1)


def _run_spans(run, spans, threads: int) -> None:
    """``run(span)`` for every row span, in ``threads`` threads when > 1 (NumPy and the
    compiled kernels release the GIL; the spans write disjoint rows, so the result does not
    depend on it). The worker threads are kept for the next call (:func:`_span_pool`)."""
    if threads > 1 and len(spans) > 1:
        list(_span_pool(threads).map(run, spans))
    else:
        for sp in spans:
            run(sp)


_POOLS: dict = {}
_POOLS_LOCK = threading.Lock()


def _forget_pools_after_fork() -> None:
    """A forked child has none of the parent's worker threads: it makes its own pools."""
    global _POOLS_LOCK
    _POOLS.clear()
    _POOLS_LOCK = threading.Lock()


os.register_at_fork(after_in_child=_forget_pools_after_fork)


def _span_pool(threads: int):
    """A process-wide pool of ``threads`` workers (made once: starting threads per call cost
    the streaming node ~1 ms per block)."""
    with _POOLS_LOCK:
        pool = _POOLS.get(threads)
        if pool is None:
            from concurrent.futures import ThreadPoolExecutor

            pool = _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="iabc-spans")
        return pool


def _dense_grid(P: np.ndarray, prof: np.ndarray, pix: np.ndarray, m: int, k: int):
    """Padded dense (3, rows, cols) float32 grid of the points relative to their mean
    (empty cells = :data:`_EMPTY`), and each point's (row, col) in the unpadded grid."""
    o = P.mean(axis=0)
    r = prof - int(prof.min())
    c = pix - int(pix.min())
    n_rows, n_cols = int(r.max()) + 1, int(c.max()) + 1
    G = np.full((3, n_rows + 2 * m, n_cols + 2 * k), _EMPTY, dtype=np.float32)
    for i in range(3):
        G[i, r + m, c + k] = P[:, i] - o[i]
    return G, r, c, n_rows, n_cols


def _dense_grid_jit(P: np.ndarray, prof: np.ndarray, pix: np.ndarray, m: int, k: int):
    """:func:`_dense_grid`'s layout with the compiled scatter, plus the existence mask E of
    the padded grid; the origin is the mean of a strided sample (float32 coordinates relative
    to it, so the grid differs from :func:`_dense_grid`'s by rounding only)."""
    o = P[:: max(1, P.shape[0] // 4096)].mean(axis=0)     # any origin near the scan will do
    p0, c0 = int(prof.min()), int(pix.min())
    r = prof - p0
    c = pix - c0
    n_rows, n_cols = int(prof.max()) - p0 + 1, int(pix.max()) - c0 + 1
    G = np.full((3, n_rows + 2 * m, n_cols + 2 * k), _EMPTY, dtype=np.float32)
    E = np.zeros(G.shape[1:], bool)
    _jit.fill_grid(np.ascontiguousarray(P), r, c, m, k, o, G, E)
    return G, E, r, c, n_rows, n_cols


def _dense_chunk(G, r0, r1, n_cols, m, k, md2, refine, stride, L):
    """Mirrored-pair slopes and (optionally) the height-field refit for the grid rows
    [r0, r1) — the same estimator as the gather path, on shifted views of the dense grid
    in float32 (no gathers). Returns float32 arrays of shape (rows, cols): a (3), b (3),
    use_pairs, and the refined normal (3) + its validity (or None without refine)."""
    rs, re_ = m + r0, m + r1
    C = [np.ascontiguousarray(G[i, rs:re_, k:k + n_cols]) for i in range(3)]

    def view(i, dp, dc):
        return G[i, rs + dp:re_ + dp, k + dc:k + dc + n_cols]

    return _window_kernel(view, C, m, k, md2, refine, stride, L)


def _cells_kernel(Gf, fi, cols, m, k, md2, refine, stride, L, ab=None):
    """:func:`_window_kernel` on the cells ``fi`` (flat indices into the padded grid
    ``Gf`` (3, rows * cols)): the window offsets are gathers instead of shifted views.
    With ``ab`` the cells must have complete windows (refit only, no gate test)."""
    C = [Gf[i].take(fi) for i in range(3)]

    def view(i, dp, dc):
        return Gf[i].take(fi + (dp * cols + dc))

    return _window_kernel(view, C, m, k, md2, refine, stride, L, ab)


def _window_kernel(view, C, m, k, md2, refine, stride, L, ab=None):
    """The per-offset window sums of the dense path: ``view(i, dp, dc)`` gives coordinate i
    of the neighbour at (dp, dc) of every cell of ``C`` (3 float32 arrays). Mirrored-pair
    slopes (or the given ``ab`` = (a, b), lists of 3 float32 arrays) and, with ``refine``,
    the height-field refit. Returns a (3), b (3), use_pairs, refined normals (shape + (3,),
    float64, NaN where not refined) + their validity (or None, None)."""
    f32 = np.float32
    shp = C[0].shape
    md2f = f32(min(md2, 1e10))
    if ab is not None:
        a, b = ab
        use = np.ones(shp, bool)
        return _window_refit(view, C, a, b, use, m, k, md2f, stride, L, complete=True)

    puu = np.zeros(shp, f32)
    pvv = np.zeros(shp, f32)
    puv = np.zeros(shp, f32)
    pU = [np.zeros(shp, f32) for _ in range(3)]
    pV = [np.zeros(shp, f32) for _ in range(3)]
    t = np.empty(shp, f32)
    for dp in range(0, m + 1):
        for dc in range(-k, k + 1):
            if dp == 0 and dc <= 0:
                continue
            fp = [view(i, dp, dc) - C[i] for i in range(3)]
            fm = [C[i] - view(i, -dp, -dc) for i in range(3)]
            dp2 = fp[0] * fp[0]
            dp2 += fp[1] * fp[1]
            dp2 += fp[2] * fp[2]
            dm2 = fm[0] * fm[0]
            dm2 += fm[1] * fm[1]
            dm2 += fm[2] * fm[2]
            w = ((dp2 <= md2f) & (dm2 <= md2f)).astype(f32)
            if dc:
                puu += w * f32(dc * dc)
                wu = w * f32(dc)
            if dp:
                pvv += w * f32(dp * dp)
                wv = w * f32(dp)
                if dc:
                    puv += w * f32(dc * dp)
            for i in range(3):
                np.add(fp[i], fm[i], out=t)       # ΔP = P(+) − P(−)
                if dc:
                    pU[i] += wu * t
                if dp:
                    pV[i] += wv * t
    det = puu * pvv - puv * puv
    use = (puu > 0) & (pvv > 0) & (det > 0)
    inv = f32(1.0) / np.where(use, det, f32(1.0))
    a = [(pvv * pU[i] - puv * pV[i]) * inv for i in range(3)]
    b = [(puu * pV[i] - puv * pU[i]) * inv for i in range(3)]
    if not refine:
        return a, b, use, None, None
    return _window_refit(view, C, a, b, use, m, k, md2f, stride, L)


def _window_refit(view, C, a, b, use, m, k, md2f, stride, L, complete=False):
    """Height-field refit of :func:`_window_kernel` (float32 sums, float64 6 x 6 solves);
    ``complete``: every neighbour is known to exist within the gate (no per-offset test)."""
    f32 = np.float32
    shp = C[0].shape
    # first normal n0 = a x b (unit), frame t1 = unit(a − (a·n0) n0) = unit(a), t2 = n0 x t1
    n0 = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    with np.errstate(divide="ignore", invalid="ignore"):
        ln = np.sqrt(n0[0] * n0[0] + n0[1] * n0[1] + n0[2] * n0[2])
        ok0 = use & (ln > 0)
        il = np.where(ok0, f32(1.0) / ln, f32(0.0))
        n0 = [x * il for x in n0]
        la = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        ia = np.where(la > 0, f32(1.0) / la, f32(0.0))
    t1 = [x * ia for x in a]
    t2 = [n0[1] * t1[2] - n0[2] * t1[1], n0[2] * t1[0] - n0[0] * t1[2], n0[0] * t1[1] - n0[1] * t1[0]]
    iL = f32(1.0 / L)
    A_ = [x * iL for x in t1]
    B_ = [x * iL for x in t2]
    N_ = [x * iL for x in n0]
    names = ("1", "u", "v", "uu", "uv", "vv", "uuu", "uuv", "uvv", "vvv",
             "uuuu", "uuuv", "uuvv", "uvvv", "vvvv", "h", "uh", "vh", "uuh", "uvh", "vvh")
    S = {nm: np.zeros(shp, f32) for nm in names}
    S["1"] += 1.0
    d = [np.empty(shp, f32) for _ in range(3)]
    for dp in range(-m, m + 1):
        for dc in range(-k, k + 1, stride):
            if dp == 0 and dc == 0:
                continue
            for i in range(3):
                np.subtract(view(i, dp, dc), C[i], out=d[i])
            if complete:
                w = f32(1.0)
            else:
                d2 = d[0] * d[0]
                d2 += d[1] * d[1]
                d2 += d[2] * d[2]
                w = (d2 <= md2f).astype(f32)
                for i in range(3):
                    d[i] *= w
            u = d[0] * A_[0]
            u += d[1] * A_[1]
            u += d[2] * A_[2]
            v = d[0] * B_[0]
            v += d[1] * B_[1]
            v += d[2] * B_[2]
            h = d[0] * N_[0]
            h += d[1] * N_[1]
            h += d[2] * N_[2]
            _add_moments(S, u, v, h, w)
    sel = ok0.ravel()
    nsel = int(sel.sum())
    rows = _MOMENT_ROWS
    Gm = np.empty((nsel, 6, 6))
    flat = {nm: S[nm].ravel()[sel].astype(np.float64) for nm in names}
    for i in range(6):
        for jj in range(6):
            Gm[:, i, jj] = flat[rows[i][jj]]
    Gm += np.diag([0.0, 1e-9, 1e-9, 1e-6, 1e-6, 1e-6])
    g = np.stack([flat[x] for x in ("h", "uh", "vh", "uuh", "uvh", "vvh")], axis=1)
    c = _solve_spd6(Gm, g)
    nn = np.stack([x.ravel()[sel] for x in n0], axis=1).astype(np.float64)
    T1 = np.stack([x.ravel()[sel] for x in t1], axis=1).astype(np.float64)
    T2 = np.stack([x.ravel()[sel] for x in t2], axis=1).astype(np.float64)
    nr = nn - c[:, 1:2] * T1 - c[:, 2:3] * T2
    with np.errstate(invalid="ignore", divide="ignore"):
        nr /= np.linalg.norm(nr, axis=1)[:, None]
    few = ~(flat["1"] >= 8) | ~np.all(np.isfinite(nr), axis=1)
    nr[few] = nn[few]
    out = np.full((int(np.prod(shp)), 3), np.nan)
    out[sel] = nr
    return a, b, use, out.reshape(shp + (3,)), ok0


def _normals_dense(P, prof, pix, m, k, md2, refine, stride, threads=1):
    """Dense-grid evaluation of the mirrored-pair slopes (and the refit of every point with a
    two-sided window) chunk by chunk. Returns per point: a (N, 3), b (N, 3), use_pairs (N,),
    refined normals (N, 3) (NaN where not refined) or None."""
    G, r, c, n_rows, n_cols = _dense_grid(P, prof, pix, m, k)
    L = max(np.sqrt(md2) / 4.0, 1e-6) if np.isfinite(md2) else 1.0
    rc = max(1, _CHUNK_CELLS // max(n_cols, 1))
    spans = [(r0, min(r0 + rc, n_rows)) for r0 in range(0, n_rows, rc)]
    A = np.empty((3, n_rows, n_cols), np.float32)
    B = np.empty((3, n_rows, n_cols), np.float32)
    U = np.empty((n_rows, n_cols), bool)
    NR = np.empty((n_rows, n_cols, 3)) if refine else None

    def run(span):
        r0, r1 = span
        a, b, use, nr, _ = _dense_chunk(G, r0, r1, n_cols, m, k, md2, refine, stride, L)
        for i in range(3):
            A[i, r0:r1] = a[i]
            B[i, r0:r1] = b[i]
        U[r0:r1] = use
        if refine:
            NR[r0:r1] = nr

    _run_spans(run, spans, threads)
    a = np.stack([A[i, r, c] for i in range(3)], axis=1).astype(np.float64)
    b = np.stack([B[i, r, c] for i in range(3)], axis=1).astype(np.float64)
    return a, b, U[r, c], (NR[r, c] if refine else None)


#: incidence (rad) of the grid normal above which ``refine='all'`` refits a point with a
#: complete window (incomplete windows are always refitted). 0 = every point (the
#: estimator as before). Profiled on the 800-px verification scans: below 0.8 rad the refit
#: moves the normal by a median 0.002-0.01° (1/30 of the normals' noise), above it by
#: 0.03-0.2°; 0.8 would refit 24-35 % of the points (compensation ≈ 1.7x faster in CPU
#: time) — but on a noise-free 4.5 mm cylinder the median error rises from 0.0003° to
#: 0.06° (0.6 rad: 0.033°), a systematic bias, so the default keeps the full refit.
_REFINE_ALL_ANGLE = 0.0
#: cells per chunk of the gathered (refit) cells
_CELLS_CHUNK = 8192


def _slide_max(x: np.ndarray, n: int, axis: int) -> np.ndarray:
    """Maximum over every run of ``n`` consecutive entries along ``axis`` (length − n + 1),
    by doubling (log2 n passes)."""
    def sl(a, s, e):
        idx = [slice(None)] * a.ndim
        idx[axis] = slice(s, e)
        return a[tuple(idx)]

    if n <= 1:
        return x
    cur, w = x, 1
    while 2 * w <= n:
        ln = cur.shape[axis]
        cur = np.maximum(sl(cur, 0, ln - w), sl(cur, w, ln))
        w *= 2
    if w < n:
        ln = cur.shape[axis]
        cur = np.maximum(sl(cur, 0, ln - (n - w)), sl(cur, n - w, ln))
    return cur


def _complete_windows(G, r, c, n_rows, n_cols, m, k, max_distance):
    """Points whose whole ±k × ±m window exists and lies within ``max_distance`` of them —
    there every mirrored pair counts and the pair sums are linear filters of the grid.
    Conservative test along grid paths: ``k·max|pixel step| + m·max|profile step|`` over
    the window (triangle inequality; a step to an empty cell is ≈ 1e6)."""
    dh = G[:, m:m + n_rows, 1:] - G[:, m:m + n_rows, :-1]                # (3, n_rows, Cp-1)
    sh = dh[0] * dh[0]
    sh += dh[1] * dh[1]
    sh += dh[2] * dh[2]
    hmax = _slide_max(sh, 2 * k, 1)                                       # (n_rows, n_cols)
    dv = G[:, 1:, :] - G[:, :-1, :]                                       # (3, Rp-1, Cp)
    sv = dv[0] * dv[0]
    sv += dv[1] * dv[1]
    sv += dv[2] * dv[2]
    vmax = _slide_max(_slide_max(sv, 2 * m, 0), 2 * k + 1, 1)           # (n_rows, n_cols)
    bound = 0.999 * min(float(max_distance), 1e5)
    hm = np.sqrt(hmax[r, c].astype(np.float64))
    vm = np.sqrt(vmax[r, c].astype(np.float64))
    return k * hm + m * vm <= bound


def _pair_slopes_filter(G, r, c, n_rows, n_cols, m, k):
    """Mirrored-pair slopes of complete windows as separable linear filters of the grid:
    ``Σ_pairs dc ΔP = Σ_window dc P``, ``Σ_pairs dc² = (2m+1) Σ dc²``, ``Σ_pairs dc dp = 0``.
    Returns a, b (N, 3) float64 (meaningful where the window is complete)."""
    rows = slice(m, m + n_rows)
    Bm = G[:, 0:n_rows].astype(np.float64)                 # box over the 2m+1 profiles
    for dp in range(1, 2 * m + 1):
        Bm += G[:, dp:dp + n_rows]
    pU = np.zeros((3, n_rows, n_cols))
    for dc in range(1, k + 1):
        pU += dc * (Bm[:, :, k + dc:k + dc + n_cols] - Bm[:, :, k - dc:k - dc + n_cols])
    Bk = G[:, :, 0:n_cols].astype(np.float64)              # box over the 2k+1 pixels
    for dc in range(1, 2 * k + 1):
        Bk += G[:, :, dc:dc + n_cols]
    pV = np.zeros((3, n_rows, n_cols))
    for dp in range(1, m + 1):
        pV += dp * (Bk[:, m + dp:m + dp + n_rows] - Bk[:, m - dp:m - dp + n_rows])
    s_k = k * (k + 1) * (2 * k + 1) / 6.0
    s_m = m * (m + 1) * (2 * m + 1) / 6.0
    puu = (2 * m + 1) * s_k
    pvv = (2 * k + 1) * s_m
    del rows
    return (pU[:, r, c] / puu).T, (pV[:, r, c] / pvv).T




def _tangent_fits(nbrs, offs, C, md2f, g, iL, min_pts, plane=None):
    """Unit tangents of the curves through every cell along one grid direction, from 1-D
    geometric fits: the neighbours ``nbrs`` (list of 3 float32 arrays, offsets ``offs`` ≠ 0)
    within ``md2f`` (squared distance) of the cell ``C`` give a chord ``Σ w·off·d`` (frame
    t = unit(chord), μ1 = unit(g − (g·t) t), μ2 = t × μ1); a quadratic space curve
    ``d⊥(s) = c0 + c1 s + c2 s²`` (two components) is fitted in the geometric coordinate
    ``s = d·t`` — independent of how evenly the pixels / profiles sample the curve — and the
    tangent is unit(t + c1). Returns (tangent (3 arrays), validity, per-offset weights w and
    weighted offsets d (lists, for the caller's regressions))."""
    f32 = np.float32
    shp = C[0].shape
    chord = [np.zeros(shp, f32) for _ in range(3)]
    cnt = np.ones(shp, f32)
    ds, ws = [], []
    tmp = np.empty(shp, f32)
    for nb, o in zip(nbrs, offs):
        d = [nb[i] - C[i] for i in range(3)]
        d2 = d[0] * d[0]
        d2 += np.multiply(d[1], d[1], out=tmp)
        d2 += np.multiply(d[2], d[2], out=tmp)
        w = (d2 <= md2f).astype(f32)
        for i in range(3):
            d[i] *= w
            chord[i] += np.multiply(d[i], f32(o), out=tmp)
        cnt += w
        ds.append(d)
        ws.append(w)
    ln = np.sqrt(chord[0] * chord[0] + chord[1] * chord[1] + chord[2] * chord[2])
    ok = ln > 0
    ln[~ok] = f32(1.0)
    t = [x / ln for x in chord]
    if plane is not None:
        # a planar curve (a profile lies in the laser plane): one component, μ1 = e × t
        e = plane
        m1 = [e[1] * t[2] - e[2] * t[1], e[2] * t[0] - e[0] * t[2], e[0] * t[1] - e[1] * t[0]]
    else:
        gt = g[0] * t[0] + g[1] * t[1] + g[2] * t[2]
        m1 = [g[i] - gt * t[i] for i in range(3)]
    l1 = np.sqrt(m1[0] * m1[0] + m1[1] * m1[1] + m1[2] * m1[2])
    l1[l1 == 0] = f32(1.0)
    m1 = [x / l1 for x in m1]
    T = [x * iL for x in t]
    mus = [m1]
    if plane is None:
        mus.append([t[1] * m1[2] - t[2] * m1[1], t[2] * m1[0] - t[0] * m1[2],
                    t[0] * m1[1] - t[1] * m1[0]])
    comps = [([x * iL for x in mu], np.zeros(shp, f32), np.zeros(shp, f32), np.zeros(shp, f32))
             for mu in mus]
    S1, S2, S3, S4 = (np.zeros(shp, f32) for _ in range(4))
    s, ss, h = (np.empty(shp, f32) for _ in range(3))
    for d in ds:
        np.multiply(d[0], T[0], out=s)
        s += np.multiply(d[1], T[1], out=tmp)
        s += np.multiply(d[2], T[2], out=tmp)
        np.multiply(s, s, out=ss)
        S1 += s
        S2 += ss
        S3 += np.multiply(ss, s, out=tmp)
        S4 += np.multiply(ss, ss, out=tmp)
        for M, H0, H1, H2 in comps:
            np.multiply(d[0], M[0], out=h)
            h += np.multiply(d[1], M[1], out=tmp)
            h += np.multiply(d[2], M[2], out=tmp)
            H0 += h
            H1 += np.multiply(h, s, out=tmp)
            H2 += np.multiply(h, ss, out=tmp)
    n = cnt.astype(np.float64)
    S1, S2, S3, S4 = (x.astype(np.float64) for x in (S1, S2, S3, S4))
    # c1 of [[n, S1, S2], [S1, S2, S3], [S2, S3, S4]] c = [H0, H1, H2] by Cramer's rule
    k0 = S2 * S4 - S3 * S3
    k1 = S1 * S4 - S3 * S2
    k2 = S1 * S3 - S2 * S2
    det = n * k0 - S1 * k1 + S2 * k2
    ok &= (cnt >= min_pts) & (det > 1e-9 * n * S2 * S4)
    idet = 1.0 / np.where(ok, det, 1.0)
    out = [x.copy() for x in t]
    for mu, (_, H0, H1, H2) in zip(mus, comps):
        h0, h1, h2 = (x.astype(np.float64) for x in (H0, H1, H2))
        c1 = ((n * (h1 * S4 - S3 * h2) - h0 * k1 + S2 * (S1 * h2 - h1 * S2)) * idet).astype(f32)
        for i in range(3):
            out[i] += c1 * mu[i]
    lo = np.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
    ok &= np.isfinite(lo)
    lo[~ok] = f32(1.0)
    w_ok = ok.astype(f32)
    # precision of the slope c1 (1 / (G⁻¹)₁₁, L units): the weight of this tangent in the
    # regressions, so that a 3-point fit at a gap does not count as much as a full one
    prec = np.where(ok, det / np.maximum(n * S4 - S2 * S2, 1e-30), 0.0).astype(f32)
    return [x * (w_ok / lo) for x in out], ok, ws, ds, prec


def _separable_chunk(G, E, r0, r1, n_cols, m, k, md2f, g, iL, plane=None):
    """Normals of the grid rows [r0, r1) from two families of 1-D geometric fits
    (:func:`_tangent_fits`):

    - along-profile curves: every row's tangent from its ±k pixels;
    - across curves: through each point, the points of the ±m neighbouring profiles at the
      same along-profile coordinate (``(Q − P)·t_along = 0``, linear interpolation between
      the two bracketing pixels). Not the same pixel: at grazing incidence a move across slides
      the hit point far along the profile, and same-pixel neighbours would make a curve almost
      parallel to the profile (24° apart at |α| > 0.9 on a 4.5 mm cylinder).

    The centre's along tangent is the weighted linear regression of the neighbouring profiles'
    tangents (at the matched points) on their across coordinate, evaluated at the centre; the
    across tangent likewise over the ±k neighbouring pixels' across tangents (a plain average
    is biased where the neighbours sample the surface unevenly or lie on one side). n =
    t_along × t_across. Neighbours beyond the distance gate or missing (``E`` False) are left
    out. Returns normals (3, rows, cols) float32 (unoriented, 0 where undetermined) and the
    existence mask of the rows' cells."""
    f32 = np.float32
    nr = r1 - r0
    Cp = G.shape[2]
    gr = [f32(x) for x in g]
    # row (along-profile) fits: padded rows [r0, r1 + 2m), cols [k, k + n_cols)
    ra, rb = r0, r1 + 2 * m
    nrr = rb - ra
    Cr = [G[i, ra:rb, k:k + n_cols] for i in range(3)]
    offs = [dc for dc in range(-k, k + 1) if dc]
    nbr = [[G[i, ra:rb, k + dc:k + dc + n_cols] for i in range(3)] for dc in offs]
    trow, okr, w_r, d_r, prow = _tangent_fits(nbr, offs, Cr, md2f, gr, iL, 5, plane)
    okr &= E[ra:rb, k:k + n_cols]
    # the rows [ra, rb) packed for the gathers of the matching: x, y, z (the grid, empty =
    # _EMPTY), the row tangent (0 where invalid) and its precision (0 where invalid)
    PK = np.zeros((7, nrr, Cp), f32)
    PK[0:3] = G[:, ra:rb]
    for i in range(3):
        PK[3 + i, :, k:k + n_cols] = trow[i]
    PK[6, :, k:k + n_cols] = np.where(okr, prow, f32(0.0))
    PKf = PK.reshape(7, -1)
    ca, cb = r0 + m, r1 + m
    C = [G[i, ca:cb, k:k + n_cols] for i in range(3)]
    tc = [trow[i][m:m + nr] for i in range(3)]             # centre along tangents (unit or 0)
    okt = okr[m:m + nr]
    offs_c = [dp for dp in range(-m, m + 1) if dp]
    nbc, tmatch, wmatch = [], [], []
    big = f32(1e5)
    for dp in offs_c:
        pr = ca + dp
        # first guess from the same pixel and its pixel step (views)
        same = [G[i, pr:pr + nr, k:k + n_cols] for i in range(3)]
        nxt = [G[i, pr:pr + nr, k + 1:k + 1 + n_cols] for i in range(3)]
        prv = [G[i, pr:pr + nr, k - 1:k - 1 + n_cols] for i in range(3)]
        ok = okt & E[pr:pr + nr, k:k + n_cols] & E[pr:pr + nr, k + 1:k + 1 + n_cols] \
            & E[pr:pr + nr, k - 1:k - 1 + n_cols]
        u = sum((same[i] - C[i]) * tc[i] for i in range(3))
        step = sum((nxt[i] - prv[i]) * tc[i] for i in range(3)) * f32(0.5)
        with np.errstate(all="ignore"):
            delta = np.where(ok, -u / step, f32(0.0))
        ok &= np.abs(delta) <= n_cols                           # False for NaN
        delta = np.where(ok, delta, f32(0.0))
        # within half a pixel: interpolate towards the neighbouring pixel on shifted views
        # (no gathers); farther (grazing incidence): Newton steps on gathered pairs
        near = np.abs(delta) < f32(0.5)
        fwd = delta >= 0
        a_ = np.abs(delta)
        pr_rows = slice(m + dp, m + dp + nr)
        tr0 = [PK[3 + i, pr_rows, k:k + n_cols] for i in range(3)]
        trn = [np.where(fwd, PK[3 + i, pr_rows, k + 1:k + 1 + n_cols],
                        PK[3 + i, pr_rows, k - 1:k - 1 + n_cols]) for i in range(3)]
        p0_ = PK[6, pr_rows, k:k + n_cols]
        pn_ = np.where(fwd, PK[6, pr_rows, k + 1:k + 1 + n_cols], PK[6, pr_rows, k - 1:k - 1 + n_cols])
        q = [same[i] + a_ * (np.where(fwd, nxt[i], prv[i]) - same[i]) for i in range(3)]
        t = [tr0[i] + a_ * (trn[i] - tr0[i]) for i in range(3)]
        pm = np.where((p0_ > 0) & (pn_ > 0), p0_ + a_ * (pn_ - p0_), f32(0.0))
        okv = ok.copy()
        far = np.flatnonzero(ok & ~near)
        if far.size:
            dl = delta.ravel()[far]
            okf = np.ones(far.size, bool)
            rowbase = ((m + dp + far // n_cols) * Cp + k + far % n_cols)
            Cf = [x.ravel()[far] for x in C]
            tcf = [x.ravel()[far] for x in tc]
            for it in range(_MATCH_NEWTON + 1):
                okf &= np.abs(dl) <= n_cols
                j0 = np.floor(np.where(okf, dl, f32(0.0))).astype(np.intp)
                idx = rowbase + j0
                okf &= (idx >= 0) & (idx < PKf.shape[1] - 1)
                idx = np.where(okf, idx, 0)
                f = np.where(okf, dl - j0, f32(0.0)).astype(f32)
                rows_ = slice(0, 3) if it < _MATCH_NEWTON else slice(0, 7)
                v0 = PKf[rows_].take(idx, axis=1)
                v1 = PKf[rows_].take(idx + 1, axis=1)
                qf = [v0[i] + (v1[i] - v0[i]) * f for i in range(3)]
                uu = sum((qf[i] - Cf[i]) * tcf[i] for i in range(3))
                st = sum((v1[i] - v0[i]) * tcf[i] for i in range(3))
                if it < _MATCH_NEWTON:
                    with np.errstate(all="ignore"):
                        dl = dl - uu / st
            okf &= (v0[0] < big) & (v1[0] < big)                # both bracketing pixels exist
            okf &= np.abs(uu) <= f32(0.5) * np.abs(st)         # converged onto the centre's plane
            for i in range(3):
                q[i].ravel()[far] = qf[i]
                t[i].ravel()[far] = v0[3 + i] + (v1[3 + i] - v0[3 + i]) * f
            pm.ravel()[far] = np.where(okf & (v0[6] > 0) & (v1[6] > 0), v0[6] + (v1[6] - v0[6]) * f,
                                       f32(0.0))
            okv.ravel()[far] = okf
        # the near path: both pixels exist (the same pixel and the one towards δ)
        okv &= ~near | (same[0] < big) & (np.where(fwd, nxt[0], prv[0]) < big)
        q = [np.where(okv, x, _EMPTY) for x in q]
        pm = np.where(okv, pm, f32(0.0))
        nbc.append(q)
        tmatch.append(t)
        wmatch.append(pm)
    tcol, okc, w_c, d_c, pcol = _tangent_fits(nbc, offs_c, C, md2f, gr, iL, 3)
    okc &= E[ca:cb, k:k + n_cols]
    wcol = np.where(okc, pcol, f32(0.0))                   # precision-weighted
    TC = np.zeros((3, nr, Cp), f32)
    WC = np.zeros((nr, Cp), f32)
    for i in range(3):
        TC[i, :, k:k + n_cols] = tcol[i]
    WC[:, k:k + n_cols] = wcol
    # the across direction for the coordinates s: the plain mean of the ±k across tangents
    tb0 = [tcol[i].copy() for i in range(3)]
    for j, dc in enumerate(offs):
        wj = w_r[j][m:m + nr] * WC[:, k + dc:k + dc + n_cols]
        for i in range(3):
            tb0[i] += TC[i, :, k + dc:k + dc + n_cols] * wj
    # along tangent: the profiles' tangents at the matched points on s = d·t_across
    ta, na_ = _regress_tangents(tc, np.where(okt, prow[m:m + nr], f32(0.0)), tmatch,
                           [wmatch[j] * w_c[j] for j in range(len(offs_c))], d_c, tb0)
    # across tangent: the ±k pixels' across tangents on u = d·t_along
    tb, nb_ = _regress_tangents(tcol, wcol,
                           [[TC[i, :, k + dc:k + dc + n_cols] for i in range(3)] for dc in offs],
                           [w_r[j][m:m + nr] * WC[:, k + dc:k + dc + n_cols] for j, dc in enumerate(offs)],
                           [[d_r[j][i][m:m + nr] for i in range(3)] for j in range(len(offs))], ta)
    nrm = np.stack([ta[1] * tb[2] - ta[2] * tb[1], ta[2] * tb[0] - ta[0] * tb[2],
                    ta[0] * tb[1] - ta[1] * tb[0]])
    # enough support in both directions, else the caller's 2-D fallback (sparse windows)
    ok = E[ca:cb, k:k + n_cols] & (na_ >= _SEP_MIN_ROWS) & (nb_ >= _SEP_MIN_COLS)
    return nrm, ok


def _regress_tangents(t0, w0, ts, ws, ds, other):
    """Weighted linear regression of neighbouring tangents ``ts`` (weights ``ws``, offsets ``ds``
    from the centre, 3 arrays each) and the centre's own ``t0`` (weight ``w0``) on the coordinate
    ``s = d·unit(other)``, intercept at s = 0 (the plain weighted mean where the coordinates do
    not spread). Returns 3 float32 arrays (unnormalised; 0 where nothing is valid) and the
    number of tangents that contributed."""
    f32 = np.float32
    lo = np.sqrt(other[0] * other[0] + other[1] * other[1] + other[2] * other[2])
    lo[lo == 0] = f32(1.0)
    o = [x / lo for x in other]
    W0 = w0.copy()
    cnt = (w0 > 0).astype(f32)
    St = [t0[i] * w0 for i in range(3)]
    Ws = np.zeros_like(W0)
    Wss = np.zeros_like(W0)
    Sst = [np.zeros_like(W0) for _ in range(3)]
    for t, w, d in zip(ts, ws, ds):
        s = d[0] * o[0] + d[1] * o[1] + d[2] * o[2]
        ws_ = w * s
        W0 += w
        cnt += w > 0
        Ws += ws_
        Wss += ws_ * s
        for i in range(3):
            St[i] += w * t[i]
            Sst[i] += ws_ * t[i]
    den = W0 * Wss - Ws * Ws
    reg = den > f32(1e-6) * W0 * Wss
    return [np.where(reg, Wss * St[i] - Ws * Sst[i], St[i]) for i in range(3)], cnt


#: cells per row chunk of the separable path (each chunk works on its occupied columns only)
_SEP_CHUNK_CELLS = 16384
#: Newton steps of the along-profile matching of the separable path's across neighbours (one
#: brings the clean 4.5 mm cylinder's |α| > 0.9 error from 0.07° to 0.036°, a second 0.035°)
_MATCH_NEWTON = 1
#: the separable normal needs this many valid along tangents (the centre's profile and the
#: matched neighbouring ones) and across tangents (the centre's and the ±k pixels'); sparser
#: windows (dropouts at grazing incidence, the scan's edges) take the 2-D path of 'all'
_SEP_MIN_ROWS = 2
_SEP_MIN_COLS = 7


def _normals_separable(P, prof, pix, m, k, md2, g, threads=1, plane=None):
    """:func:`_separable_chunk` over the dense grid, chunk by chunk. Returns (N, 3) unit normals
    (float64, unoriented; NaN where the separable fits are undetermined), the padded grid and
    the points' (row, col) in it (:func:`_dense_grid`)."""
    L = max(np.sqrt(md2) / 4.0, 1e-6) if np.isfinite(md2) else 1.0
    if _jit.AVAILABLE:
        G, E, r, c, n_rows, n_cols = _dense_grid_jit(P, prof, pix, m, k)
        return _normals_separable_jit(G, E, r, c, n_rows, n_cols, m, k, md2, L, g, threads, plane)
    G, r, c, n_rows, n_cols = _dense_grid(P, prof, pix, m, k)
    E = np.zeros(G.shape[1:], bool)
    E[r + m, c + k] = True
    iL = np.float32(1.0 / L)
    md2f = np.float32(min(md2, 1e10))
    # one thread: small chunks stay in the cache; threads: larger ones (fewer GIL hand-overs)
    cells = _SEP_CHUNK_CELLS if threads <= 1 else 4 * _SEP_CHUNK_CELLS
    rc = max(1, cells // max(G.shape[2], 1))
    pl = None if plane is None else [np.float32(x) for x in np.asarray(plane, float) / np.linalg.norm(plane)]
    spans = [(r0, min(r0 + rc, n_rows)) for r0 in range(0, n_rows, rc)]
    N = np.zeros((3, n_rows, n_cols), np.float32)
    OK = np.zeros((n_rows, n_cols), bool)
    # occupied columns of every row: each chunk works on the columns its rows (± m) use
    row_lo = np.full(G.shape[1], G.shape[2], np.int64)
    row_hi = np.full(G.shape[1], -1, np.int64)
    np.minimum.at(row_lo, r + m, c + k)
    np.maximum.at(row_hi, r + m, c + k)

    def run(span):
        r0, r1 = span
        lo = int(row_lo[r0:r1 + 2 * m].min())
        hi = int(row_hi[r0:r1 + 2 * m].max())
        if hi < lo:
            return
        c0 = max(lo - k, 0)                   # real columns [c0, c1) (padded: + k)
        c1 = min(hi - k + 1, n_cols)
        Gs = G[:, :, c0:c1 + 2 * k]
        Es = E[:, c0:c1 + 2 * k]
        with np.errstate(all="ignore"):
            N[:, r0:r1, c0:c1], OK[r0:r1, c0:c1] = _separable_chunk(Gs, Es, r0, r1, c1 - c0, m, k,
                                                                    md2f, g, iL, pl)

    _run_spans(run, spans, threads)
    out = np.stack([N[i, r, c] for i in range(3)], axis=1).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        out /= np.linalg.norm(out, axis=1)[:, None]
    out[~OK[r, c]] = np.nan
    return out, G, r, c


def _row_spans(n_rows: int, n_cols: int, threads: int) -> list:
    """Row spans of about ``_SEP_CHUNK_CELLS`` cells (one per thread at least)."""
    rc = max(1, _SEP_CHUNK_CELLS // max(n_cols, 1))
    if threads > 1:
        rc = min(rc, max(1, -(-n_rows // threads)))
    return [(r0, min(r0 + rc, n_rows)) for r0 in range(0, n_rows, rc)]


def _normals_separable_jit(G, E, r, c, n_rows, n_cols, m, k, md2, L, g, threads, plane):
    """:func:`_normals_separable` with the compiled kernels (:mod:`iabc_ros.compensation.normals_jit`): the
    row tangents of every grid row, then the separable normals of every row span (both
    release the GIL, so ``threads`` run in parallel)."""
    md2f = float(min(md2, 1e10))
    R, Cp = G.shape[1:]
    T = np.zeros((3, R, Cp))
    PR = np.zeros((R, Cp))
    if plane is not None:
        e = np.asarray(plane, float) / np.linalg.norm(plane)
        vec, planar = e, True
    else:
        vec, planar = np.asarray(g, float), False
    iL = 1.0 / L

    def rows_run(span):
        _jit.row_tangents(G, E, span[0], span[1], k, md2f, vec[0], vec[1], vec[2], planar, iL, T, PR)

    _run_spans(rows_run, _row_spans(R, Cp, threads), threads)
    N = np.zeros((3, n_rows, n_cols), np.float32)
    OK = np.zeros((n_rows, n_cols), bool)

    def sep_run(span):
        _jit.separable_rows(G, E, span[0], span[1], m, k, md2f, float(g[0]), float(g[1]), float(g[2]),
                            iL, T, PR, N, OK)

    _run_spans(sep_run, _row_spans(n_rows, Cp, threads), threads)
    out = np.empty((r.size, 3))
    _jit.grid_to_points(N, OK, r, c, out)
    return out, G, r, c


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

        _run_spans(run, [(s0, min(s0 + _CELLS_CHUNK, ridx.size))
                         for s0 in range(0, ridx.size, _CELLS_CHUNK)], threads)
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


def _normals_dense_selective(P, prof, pix, m, k, md2, refine, stride, view_dir, cos_thr):
    """Dense path with the refit only where it matters: complete windows get their slopes
    from linear filters and are refitted only if ``|n0 · view_dir| < cos_thr``; incomplete
    windows (gaps, the gate, the scan / profile ends) get the per-offset pair sums and the
    refit on gathered cells. Returns a, b, use_pairs, refined normals (NaN where not
    refined) or None, and the complete-window mask."""
    G, r, c, n_rows, n_cols = _dense_grid(P, prof, pix, m, k)
    n = P.shape[0]
    L = max(np.sqrt(md2) / 4.0, 1e-6) if np.isfinite(md2) else 1.0
    md = np.sqrt(md2) if np.isfinite(md2) else np.inf
    if m > 0:
        full = _complete_windows(G, r, c, n_rows, n_cols, m, k, md)
    else:
        full = np.zeros(n, bool)
    a = np.empty((n, 3))
    b = np.empty((n, 3))
    use = np.zeros(n, bool)
    if np.any(full):
        af, bf = _pair_slopes_filter(G, r, c, n_rows, n_cols, m, k)
        a[full], b[full] = af[full], bf[full]
        use[full] = True
        del af, bf
    nr = np.full((n, 3), np.nan) if refine else None
    cols = G.shape[2]
    Gf = G.reshape(3, -1)
    fpos = (r + m) * cols + (c + k)
    part = np.flatnonzero(~full)
    for s0 in range(0, part.size, _CELLS_CHUNK):
        ii = part[s0:s0 + _CELLS_CHUNK]
        aa, bb, uu, rr, _ = _cells_kernel(Gf, fpos[ii], cols, m, k, md2, refine, stride, L)
        a[ii] = np.stack(aa, axis=1)
        b[ii] = np.stack(bb, axis=1)
        use[ii] = uu
        if refine:
            nr[ii] = rr
    if refine and np.any(full):
        fi = np.flatnonzero(full)
        n0 = np.cross(a[fi], b[fi])
        with np.errstate(invalid="ignore", divide="ignore"):
            cosi = np.abs(np.einsum("ij,ij->i", n0, view_dir[fi])) / np.linalg.norm(n0, axis=1)
        fi = fi[~(cosi >= cos_thr)]
        f32 = np.float32
        for s0 in range(0, fi.size, _CELLS_CHUNK):
            ii = fi[s0:s0 + _CELLS_CHUNK]
            ab = ([a[ii, j].astype(f32) for j in range(3)], [b[ii, j].astype(f32) for j in range(3)])
            _, _, _, rr, _ = _cells_kernel(Gf, fpos[ii], cols, m, k, md2, True, stride, L, ab)
            nr[ii] = rr
    return a, b, use, nr, full


@single_thread_blas
def normals_organised(points_W: np.ndarray, profile_index: np.ndarray, pixel: np.ndarray,
                      viewpoints: np.ndarray | None = None, *, half_window_pixels: int = 6,
                      half_window_profiles: int = 2, max_distance: float | None = None,
                      laser_plane_normal: np.ndarray | None = None, refine: str = "all",
                      refine_angle: float = 0.6, refine_stride: int = 1,
                      return_info: bool = False, dense: bool = True, threads: int = 1):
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
    centre with precision weights (:func:`_separable_chunk`); windows without enough support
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
                                       laser_plane_normal, info, return_info, threads)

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
            normals[ridx] = _heightfield_refine(ridx, normals[ridx], a[ridx], lookup, X, Y, Z,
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
        a_r, b_r, ok_rest = _quadratic_slopes(rest, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2)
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
                           return_info, threads):
    """The rest of :func:`normals_organised` on the dense path (same steps and fallbacks)."""
    stride = max(int(refine_stride), 1)
    if viewpoints is not None and refine == "separable":
        return _separable_finish(P, prof, pix, viewpoints, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2,
                                 stride, laser_plane_normal, info, return_info, threads)
    if viewpoints is not None and refine != "none":
        # selective refit (the incidence is known): see _REFINE_ALL_ANGLE
        view = np.asarray(viewpoints, dtype=np.float64) - P
        view = view / np.linalg.norm(view, axis=-1, keepdims=True)
        view = np.broadcast_to(view, P.shape)
        ang = float(refine_angle) if refine == "steep" else _REFINE_ALL_ANGLE
        cos_thr = np.cos(ang) if ang > 0 else np.inf
        a, b, use_pairs, nr_dense, full = _normals_dense_selective(
            P, prof, pix, m, k, md2, True, stride, view, cos_thr)
    else:
        a, b, use_pairs, nr_dense = _normals_dense(P, prof, pix, m, k, md2, refine != "none",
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
            normals[ridx] = _heightfield_refine(ridx, normals[ridx], a[ridx], lookup, X, Y, Z,
                                                Xc, Yc, Zc, m, k, md2, stride)
        info["n_refined"] = int(sel.sum())
    bad = ~good | ~np.all(np.isfinite(normals), axis=1)
    normals = _fallback_and_orient(normals, bad, a, P, viewpoints, laser_plane_normal, info)
    return (normals, info) if return_info else normals


def _separable_finish(P, prof, pix, viewpoints, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2, stride,
                      laser_plane_normal, info, return_info, threads):
    """``refine='separable'``: :func:`_normals_separable` for every point; where its fits lack
    support (sparse windows) the path of ``refine='all'`` for those points (mirrored pairs + the
    2-D height-field refit on gathered cells; the quadratic patch where pairs are missing in a
    direction), then the single-profile fallback."""
    st = max(1, P.shape[0] // 4096)
    view = np.broadcast_to(np.asarray(viewpoints, dtype=np.float64), P.shape)[::st] - P[::st]
    g = np.mean(view, axis=0)
    g = g / np.linalg.norm(g)
    normals, G, r, c = _normals_separable(P, prof, pix, m, k, md2, g, threads=max(int(threads), 1),
                                          plane=laser_plane_normal)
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
            aa, _, uu, rr, _ = _cells_kernel(Gf, fpos[sl], cols, m, k, md2, True, stride, L)
            a[ridx[sl]] = np.stack(aa, axis=1)
            use[sl] = uu
            nr[sl] = rr

        _run_spans(fallback, [(s0, min(s0 + _CELLS_CHUNK, ridx.size))
                              for s0 in range(0, ridx.size, _CELLS_CHUNK)], max(int(threads), 1))
        two = use & np.isfinite(nr[:, 0])
        normals[ridx[two]] = nr[two]
        one = ridx[~use]
        normals[ridx[use & ~two]] = np.nan
        n_ref += int(two.sum())
    info["n_one_sided"] = int(one.size)
    if one.size:
        a_r, b_r, ok_r = _quadratic_slopes(one, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2)
        a[one] = a_r
        nq = np.cross(a_r, b_r)
        ln = np.linalg.norm(nq, axis=1)
        ok_r &= ln > 0
        nq = nq / np.where(ok_r, ln, np.nan)[:, None]
        good = np.flatnonzero(ok_r)
        if good.size:
            nq[good] = _heightfield_refine(one[good], nq[good], a_r[good], lookup, X, Y, Z, Xc, Yc,
                                           Zc, m, k, md2, stride)
        normals[one] = nq
        n_ref += good.size
    info["n_refined"] = int(n_ref)
    bad = ~np.all(np.isfinite(normals), axis=1)
    normals = _fallback_and_orient(normals, bad, a, P, viewpoints, laser_plane_normal, info)
    return (normals, info) if return_info else normals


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
