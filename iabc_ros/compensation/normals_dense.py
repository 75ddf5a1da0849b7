"""The 2-D path of the organised normals: mirrored-pair slopes and the quadratic height-field
refit over the ±k pixel × ±m profile window (``refine='all'`` / ``'steep'``, and the
fallback of the separable path for sparse windows).

Two forms of the same estimator:

- on gathered neighbours through an index lookup (``lookup(dp, dc, sub) -> (n,)`` index or
  −1, :func:`iabc_ros.compensation.normals._grid_lookup`; coordinates ``X, Y, Z`` (N + 1,)
  with a dummy last entry): :func:`quadratic_slopes` (the quadratic patch of one-sided
  windows) and :func:`heightfield_refine` (float64 / float32 sums);
- on the dense float32 grid (:mod:`iabc_ros.compensation.grid`), shifted views or gathered
  cells: :func:`normals_dense` (every two-sided point refitted), :func:`normals_dense_selective`
  (complete windows from linear filters, refitted only where selected) and
  :func:`cells_kernel` (the window sums of chosen cells).

Slopes are per point ``a = ∂P/∂u`` (along the profile) and ``b = ∂P/∂v`` (across), (N, 3).
The organised driver (:mod:`iabc_ros.compensation.normals`) turns them into normals.
"""

from __future__ import annotations

import numpy as np

from ..core.parallel import chunk_spans, run_spans
from .grid import dense_grid

__all__ = ["quadratic_slopes", "heightfield_refine", "cells_kernel", "normals_dense",
           "normals_dense_selective", "CELLS_CHUNK"]

#: grid cells per chunk of the dense path (float32 temporaries stay in the L2 cache)
_CHUNK_CELLS = 24576
#: cells per chunk of the gathered (refit) cells
CELLS_CHUNK = 8192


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


def quadratic_slopes(idx, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2, chunk=20000):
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


def heightfield_refine(idx, n0, t0, lookup, X, Y, Z, Xc, Yc, Zc, m, k, md2, stride=1):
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


def cells_kernel(Gf, fi, cols, m, k, md2, refine, stride, L, ab=None):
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


def normals_dense(P, prof, pix, m, k, md2, refine, stride, threads=1):
    """Dense-grid evaluation of the mirrored-pair slopes (and the refit of every point with a
    two-sided window) chunk by chunk. Returns per point: a (N, 3), b (N, 3), use_pairs (N,),
    refined normals (N, 3) (NaN where not refined) or None."""
    G, r, c, n_rows, n_cols = dense_grid(P, prof, pix, m, k)
    L = max(np.sqrt(md2) / 4.0, 1e-6) if np.isfinite(md2) else 1.0
    rc = max(1, _CHUNK_CELLS // max(n_cols, 1))
    spans = chunk_spans(n_rows, rc)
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

    run_spans(run, spans, threads)
    a = np.stack([A[i, r, c] for i in range(3)], axis=1).astype(np.float64)
    b = np.stack([B[i, r, c] for i in range(3)], axis=1).astype(np.float64)
    return a, b, U[r, c], (NR[r, c] if refine else None)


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


def normals_dense_selective(P, prof, pix, m, k, md2, refine, stride, view_dir, cos_thr):
    """Dense path with the refit only where it matters: complete windows get their slopes
    from linear filters and are refitted only if ``|n0 · view_dir| < cos_thr``; incomplete
    windows (gaps, the gate, the scan / profile ends) get the per-offset pair sums and the
    refit on gathered cells. Returns a, b, use_pairs, refined normals (NaN where not
    refined) or None, and the complete-window mask."""
    G, r, c, n_rows, n_cols = dense_grid(P, prof, pix, m, k)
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
    for s0 in range(0, part.size, CELLS_CHUNK):
        ii = part[s0:s0 + CELLS_CHUNK]
        aa, bb, uu, rr, _ = cells_kernel(Gf, fpos[ii], cols, m, k, md2, refine, stride, L)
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
        for s0 in range(0, fi.size, CELLS_CHUNK):
            ii = fi[s0:s0 + CELLS_CHUNK]
            ab = ([a[ii, j].astype(f32) for j in range(3)], [b[ii, j].astype(f32) for j in range(3)])
            _, _, _, rr, _ = cells_kernel(Gf, fpos[ii], cols, m, k, md2, True, stride, L, ab)
            nr[ii] = rr
    return a, b, use, nr, full
