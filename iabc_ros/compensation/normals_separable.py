"""The separable path of the organised normals (``refine='separable'``, the compensation's
default): 1-D geometric fits along every profile and across the profiles (through the
neighbouring profiles' points at the centre's along-profile coordinate), both regressed
linearly to the centre with precision weights; ``n = t_along × t_across``.

:func:`normals_separable` builds the dense grid (:mod:`iabc_ros.compensation.grid`) and
evaluates the fits over row spans, with the compiled kernels
(:func:`iabc_ros.compensation.normals_jit.row_tangents`, ``separable_rows``) when Numba is
there, else in NumPy (:func:`_separable_chunk`, the reference). Points without enough
support come back NaN; the organised driver (:mod:`iabc_ros.compensation.normals`) gives
them the 2-D path, the fallback and the orientation.
"""

from __future__ import annotations

import numpy as np

from . import normals_jit as _jit
from ..core.parallel import chunk_spans, row_spans, run_spans
from .grid import EMPTY, dense_grid, dense_grid_jit

__all__ = ["normals_separable"]


#: cells per row chunk of the separable path (each chunk works on its occupied columns only)
_SEP_CHUNK_CELLS = 16384
#: Newton steps of the along-profile matching of the separable path's across neighbours (one
#: brings the clean 4.5 mm cylinder's |α| > 0.9 error from 0.07° to 0.036°, a second 0.035°;
#: the compiled kernels' copy: ``normals_jit.MATCH_NEWTON``)
_MATCH_NEWTON = 1
#: the separable normal needs this many valid along tangents (the centre's profile and the
#: matched neighbouring ones) and across tangents (the centre's and the ±k pixels'); sparser
#: windows (dropouts at grazing incidence, the scan's edges) take the 2-D path of 'all'
#: (``normals_jit.SEP_MIN_ROWS`` / ``SEP_MIN_COLS``)
_SEP_MIN_ROWS = 2
_SEP_MIN_COLS = 7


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
    # EMPTY), the row tangent (0 where invalid) and its precision (0 where invalid)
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
        q = [np.where(okv, x, EMPTY) for x in q]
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


def normals_separable(P, prof, pix, m, k, md2, g, threads=1, plane=None, origin=None):
    """:func:`_separable_chunk` over the dense grid, chunk by chunk: points ``P`` (N, 3),
    ``prof``, ``pix`` (N,) int64, window ±``k`` pixels × ±``m`` profiles, squared distance gate
    ``md2``, ``g`` (3,) the unit mean direction towards the sensor, ``plane`` (3,) the laser
    plane's normal (planar along-profile fits) or None. Returns (N, 3) unit normals (float64,
    unoriented; NaN where the separable fits are undetermined), the padded grid G and the
    points' (row, col) in it, r, c (N,) (:func:`~iabc_ros.compensation.grid.dense_grid`).
    ``origin``: the compiled grid's float32 origin (None: from ``P``, ``dense_grid_jit``)."""
    L = max(np.sqrt(md2) / 4.0, 1e-6) if np.isfinite(md2) else 1.0
    if _jit.AVAILABLE:
        G, E, r, c, n_rows, n_cols = dense_grid_jit(P, prof, pix, m, k, origin)
        return _normals_separable_jit(G, E, r, c, n_rows, n_cols, m, k, md2, L, g, threads, plane)
    G, r, c, n_rows, n_cols = dense_grid(P, prof, pix, m, k)
    E = np.zeros(G.shape[1:], bool)
    E[r + m, c + k] = True
    iL = np.float32(1.0 / L)
    md2f = np.float32(min(md2, 1e10))
    # one thread: small chunks stay in the cache; threads: larger ones (fewer GIL hand-overs)
    cells = _SEP_CHUNK_CELLS if threads <= 1 else 4 * _SEP_CHUNK_CELLS
    rc = max(1, cells // max(G.shape[2], 1))
    pl = None if plane is None else [np.float32(x) for x in np.asarray(plane, float) / np.linalg.norm(plane)]
    spans = chunk_spans(n_rows, rc)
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

    run_spans(run, spans, threads)
    out = np.stack([N[i, r, c] for i in range(3)], axis=1).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        out /= np.linalg.norm(out, axis=1)[:, None]
    out[~OK[r, c]] = np.nan
    return out, G, r, c


def _normals_separable_jit(G, E, r, c, n_rows, n_cols, m, k, md2, L, g, threads, plane):
    """:func:`normals_separable` with the compiled kernels (:mod:`iabc_ros.compensation.normals_jit`): the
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

    run_spans(rows_run, row_spans(R, Cp, threads, _SEP_CHUNK_CELLS), threads)
    N = np.zeros((3, n_rows, n_cols), np.float32)
    OK = np.zeros((n_rows, n_cols), bool)

    def sep_run(span):
        _jit.separable_rows(G, E, span[0], span[1], m, k, md2f, float(g[0]), float(g[1]), float(g[2]),
                            iL, T, PR, N, OK)

    run_spans(sep_run, row_spans(n_rows, Cp, threads, _SEP_CHUNK_CELLS), threads)
    out = np.empty((r.size, 3))
    _jit.grid_to_points(N, OK, r, c, out)
    return out, G, r, c
