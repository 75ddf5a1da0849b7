"""Compiled (Numba) kernels of the organised normals' separable path.

The same estimator as :func:`iabc_ros.compensation.normals_separable._separable_chunk` (1-D
geometric tangent fits along the profiles and across them, regressed to the centre) and as
the 2-D fallback of sparse windows (:func:`iabc_ros.compensation.normals_dense._window_kernel`
with the height-field refit), in float64 scalars: no temporaries, no gathers, no GIL
(``nogil``), so row spans run truly in parallel threads. The NumPy implementation stays the
reference and the fallback where Numba is missing or ``IABC_NO_JIT=1`` is set
(:mod:`iabc_ros.core.jit`); the two agree to float32 rounding except at the edges of gaps
(``test/compensation/test_normals_jit.py``).

The tangent fits and the regressions (:func:`row_tangents`, :func:`separable_rows`) run
column-wise over tiles of ``TILE`` columns of a grid row: per-column accumulators, one
branch-free loop over contiguous columns per neighbour (selects instead of ``if``), which
LLVM turns into SIMD, and unsigned column indices (a signed index costs a negative-index
test on every load, which kept these loops scalar). Each cell's sums are formed in the same
order as the cell-by-cell form they replaced, so the results are the same bits. Only the
across matches beyond half a pixel (Newton steps on data-dependent columns) run cell by
cell.

Grid layout (``grid.dense_grid``): ``G`` (3, rows + 2m, cols + 2k) float32 coordinates
relative to the scan's mean, ``E`` (rows + 2m, cols + 2k) bool, True where a point exists;
padded cells are empty.

One module on purpose: the entry kernels call the helpers here, all ``cache=True``, and
Numba's cache notices only edits of the caller's own source file — a helper edited in another
module would leave the callers' cached machine code stale (checked with Numba 0.68: an
entry kernel kept returning the old helper's result after the helper's file changed). Split
across files, every helper edit would need a manual cache purge.
"""

from __future__ import annotations

import numpy as np

from ..core.jit import AVAILABLE, JIT_OPTIONS, njit

__all__ = ["AVAILABLE", "fill_grid", "sorted_organised", "sample_spacing", "emitters",
           "row_tangents", "separable_rows", "window_cells", "grid_to_points",
           "fallback_and_orient", "PATH_PAIRS", "PATH_ONE_SIDED", "PATH_NONE"]

#: Newton steps of the across neighbours' along-profile matching (normals_separable._MATCH_NEWTON)
MATCH_NEWTON = 1
#: minimum valid along tangents / across tangents of a separable normal
#: (normals_separable._SEP_MIN_*)
SEP_MIN_ROWS = 2
SEP_MIN_COLS = 7

_JIT = JIT_OPTIONS


@njit(inline="always", **_JIT)
def _unit(x, y, z):
    """(x, y, z) / its length; unchanged (zero) where the length is 0."""
    ln = np.sqrt(x * x + y * y + z * z)
    if ln == 0.0:
        return x, y, z
    return x / ln, y / ln, z / ln


#: columns per tile of the column-wise kernels (their per-column accumulators stay in L1)
TILE = 64
#: rows of a tile's accumulators (``_fit_*``): the first moments c (3) and the count, the
#: tangent t and the frame m1, m2 (9), the moments S1 … S4, a0 … a2, b0 … b2 (10), and the
#: results (tangent (3), precision)
FIT_ROWS = 27


@njit(inline="always", **_JIT)
def _row_diff(Xr, Yr, Zr, Er, c, q, md2):
    """Pixel q of a grid row relative to pixel c (float32, as the grid), and whether it
    counts: it exists and is within the distance gate."""
    ex = Xr[q] - Xr[c]
    ey = Yr[q] - Yr[c]
    ez = Zr[q] - Zr[c]
    return ex, ey, ez, Er[q] & (ex * ex + ey * ey + ez * ez <= md2)


@njit(inline="always", **_JIT)
def _row_weight(Xr, Yr, Zr, Er, WC, c, q, md2):
    """:func:`_row_diff` of pixels c, q (as float64), its validity ``wr`` (1/0) and the
    weight ``wr · WC[q]`` of pixel q's across tangent (``separable_rows``' pass 2)."""
    ex, ey, ez, ok = _row_diff(Xr, Yr, Zr, Er, c, q, md2)
    wr = 1.0 if ok else 0.0
    return ex * wr, ey * wr, ez * wr, wr * WC[q]


@njit(inline="always", **_JIT)
def _lerp_side(row, c, cp, cm, up, f):
    """row[c] + (row[c ± 1] − row[c])·f, the side ``up`` (+1) or not (−1); both sides are
    loaded, then one selected: a load inside a conditional expression is a branch, which
    keeps a column-wise loop scalar."""
    a, b, v = row[cp], row[cm], row[c]
    return v + ((a if up else b) - v) * f


@njit(**_JIT)
def _fit_start(A, L):
    """Clears stage 1 of the column-wise tangent fit (rows 0-3 of ``A``; the count starts at
    1, the cell itself)."""
    for i in range(L):
        A[0, i] = 0.0
        A[1, i] = 0.0
        A[2, i] = 0.0
        A[3, i] = 1.0


@njit(inline="always", **_JIT)
def _fit_first(A, i, ok, off, ex, ey, ez):
    """Stage 1 of the column-wise tangent fit, one neighbour (offset ``off``, difference e)
    of cell i: Σ off·d and the count (rows 0-3 of ``A``) where ``ok``."""
    A[0, i] += off * ex if ok else 0.0
    A[1, i] += off * ey if ok else 0.0
    A[2, i] += off * ez if ok else 0.0
    A[3, i] += 1.0 if ok else 0.0


@njit(inline="always", **_JIT)
def _fit_moments(A, i, ok, ex, ey, ez, iL):
    """Stage 3 of the column-wise tangent fit, one neighbour of cell i: its moments in the
    frame of stage 2 (rows 13-22 of ``A``, see :func:`_fit_frame`) where ``ok``."""
    s = (ex * A[4, i] + ey * A[5, i] + ez * A[6, i]) * iL
    ss = s * s
    h = (ex * A[7, i] + ey * A[8, i] + ez * A[9, i]) * iL
    g = (ex * A[10, i] + ey * A[11, i] + ez * A[12, i]) * iL
    A[13, i] += s if ok else 0.0
    A[14, i] += ss if ok else 0.0
    A[15, i] += ss * s if ok else 0.0
    A[16, i] += ss * ss if ok else 0.0
    A[17, i] += h if ok else 0.0
    A[18, i] += h * s if ok else 0.0
    A[19, i] += h * ss if ok else 0.0
    A[20, i] += g if ok else 0.0
    A[21, i] += g * s if ok else 0.0
    A[22, i] += g * ss if ok else 0.0


@njit(**_JIT)
def _fit_frame(A, L, gx, gy, gz, planar):
    """Stage 2 of the column-wise tangent fit (``normals_separable._tangent_fits``: a
    quadratic space curve through a cell and its neighbours) of ``L`` cells. ``A`` (FIT_ROWS,
    TILE): rows 0-3 hold the first moments Σ off·d and the count (stage 1, the caller's
    neighbour loop). Writes the chord direction t and the frame m1, m2 (rows 4-12): m1 ⟂ t in
    the laser plane (``planar``: (gx, gy, gz) is the plane's normal) or towards the view
    direction g; zeroes the moments of stage 3 (rows 13-22: with s = d·t/L, h = d·m1/L, g =
    d·m2/L, S1 … S4 = Σ s … s⁴, a0 … a2 = Σ h, h·s, h·s², b0 … b2 likewise of g)."""
    for i in range(L):
        cx = A[0, i]
        cy = A[1, i]
        cz = A[2, i]
        ln = np.sqrt(cx * cx + cy * cy + cz * cz)
        ux = cx / ln
        uy = cy / ln
        uz = cz / ln
        if planar:
            vx, vy, vz = gy * uz - gz * uy, gz * ux - gx * uz, gx * uy - gy * ux
        else:
            gt = gx * ux + gy * uy + gz * uz
            vx, vy, vz = gx - gt * ux, gy - gt * uy, gz - gt * uz
        lv = np.sqrt(vx * vx + vy * vy + vz * vz)
        zl = lv == 0.0
        vx = vx if zl else vx / lv
        vy = vy if zl else vy / lv
        vz = vz if zl else vz / lv
        A[4, i] = ux
        A[5, i] = uy
        A[6, i] = uz
        A[7, i] = vx
        A[8, i] = vy
        A[9, i] = vz
        A[10, i] = uy * vz - uz * vy
        A[11, i] = uz * vx - ux * vz
        A[12, i] = ux * vy - uy * vx
        for q in range(13, 23):
            A[q, i] = 0.0


@njit(**_JIT)
def _fit_solve(A, L, planar, min_pts):
    """Stage 4 of the column-wise tangent fit (rows 13-22 of ``A`` hold the moments): the
    quadratic fit's unit tangent at the centre to rows 23-25 and its slope precision to row 26
    (0 where there are fewer than ``min_pts`` points, the fit is singular or not finite)."""
    for i in range(L):
        s1 = A[13, i]
        s2 = A[14, i]
        s3 = A[15, i]
        s4 = A[16, i]
        n0 = A[3, i]
        k0 = s2 * s4 - s3 * s3
        k1 = s1 * s4 - s3 * s2
        k2 = s1 * s3 - s2 * s2
        det = n0 * k0 - s1 * k1 + s2 * k2
        a0, a1, a2 = A[17, i], A[18, i], A[19, i]
        c1 = (n0 * (a1 * s4 - s3 * a2) - a0 * k1 + s2 * (s1 * a2 - a1 * s2)) / det
        ox = A[4, i] + c1 * A[7, i]
        oy = A[5, i] + c1 * A[8, i]
        oz = A[6, i] + c1 * A[9, i]
        if not planar:
            b0, b1, b2 = A[20, i], A[21, i], A[22, i]
            c2 = (n0 * (b1 * s4 - s3 * b2) - b0 * k1 + s2 * (s1 * b2 - b1 * s2)) / det
            ox += c2 * A[10, i]
            oy += c2 * A[11, i]
            oz += c2 * A[12, i]
        lo = np.sqrt(ox * ox + oy * oy + oz * oz)
        cx, cy, cz = A[0, i], A[1, i], A[2, i]
        good = ((cx * cx + cy * cy + cz * cz > 0.0) & (n0 >= min_pts)
                & (det > 1e-9 * n0 * s2 * s4) & np.isfinite(lo) & (lo > 0.0))
        A[26, i] = det / max(n0 * s4 - s2 * s2, 1e-30) if good else 0.0
        A[23, i] = ox / lo if good else 0.0
        A[24, i] = oy / lo if good else 0.0
        A[25, i] = oz / lo if good else 0.0


@njit(**_JIT)
def row_tangents(G, E, r0, r1, k, md2, gx, gy, gz, planar, iL, T, PR):
    """Along-profile tangents of the grid rows [r0, r1): ``T`` (3, R, C) float64 unit
    tangents (0 where invalid) and ``PR`` (R, C) their precision (0 where invalid or the cell
    is empty), for the real columns [k, C − k).

    The tangent fit of each cell's ±k pixels (distance-gated), column-wise over tiles of
    ``TILE`` columns (:func:`_fit_frame`, :func:`_fit_solve`). The neighbours' differences are
    recomputed from the float32 grid in both moment loops: storing them was ~20 ns per cell
    slower."""
    C = G.shape[2]
    A = np.empty((FIT_ROWS, TILE))
    for r in range(r0, r1):
        Xr = G[0, r]
        Yr = G[1, r]
        Zr = G[2, r]
        Er = E[r]
        for cs in range(k, C - k, TILE):
            L = min(TILE, C - k - cs)
            _fit_start(A, L)
            for dc in range(-k, k + 1):
                if dc == 0:
                    continue
                off = float(dc)
                for i in range(L):
                    c = np.uintp(cs + i)             # unsigned: no wraparound test
                    q = np.uintp(cs + i + dc)
                    ex, ey, ez, ok = _row_diff(Xr, Yr, Zr, Er, c, q, md2)
                    _fit_first(A, i, ok, off, ex, ey, ez)
            _fit_frame(A, L, gx, gy, gz, planar)
            for dc in range(-k, k + 1):
                if dc == 0:
                    continue
                for i in range(L):
                    c = np.uintp(cs + i)
                    q = np.uintp(cs + i + dc)
                    ex, ey, ez, ok = _row_diff(Xr, Yr, Zr, Er, c, q, md2)
                    _fit_moments(A, i, ok, ex, ey, ez, iL)
            _fit_solve(A, L, planar, 5.0)
            for i in range(L):
                c = cs + i
                if Er[c]:
                    PR[r, c] = A[26, i]
                    T[0, r, c] = A[23, i]
                    T[1, r, c] = A[24, i]
                    T[2, r, c] = A[25, i]


#: rows of a tile's regression sums (``_regress_*``): the tangent (3), the number of
#: contributions, W0, St (3), Ws, Wss, S (3)
REG_ROWS = 13


@njit(**_JIT)
def _regress_start(R, L, t0x, t0y, t0z, w0, o, DIR):
    """Stage 1 of the column-wise regression of tangents on their offsets
    (``normals_separable._regress_tangents``) of ``L`` cells: ``DIR`` (3, TILE) the directions,
    made unit (unchanged where 0) in place; cell i's own tangent ``t0*[o + i]`` with weight
    ``w0[o + i]`` starts the sums in ``R`` (REG_ROWS, TILE) rows 3-12. The caller adds the
    neighbours (tangent t, weight w > 0, offset d; s = d·DIR): W0 += w, count += 1, Ws += w·s,
    Wss += w·s², St += w·t, S += w·s·t."""
    for i in range(L):
        c = np.uintp(o + i)
        ux, uy, uz = _unit(DIR[0, i], DIR[1, i], DIR[2, i])
        DIR[0, i] = ux
        DIR[1, i] = uy
        DIR[2, i] = uz
        wc = w0[c]
        R[3, i] = 1.0 if wc > 0.0 else 0.0
        R[4, i] = wc
        R[5, i] = t0x[c] * wc
        R[6, i] = t0y[c] * wc
        R[7, i] = t0z[c] * wc
        for q in range(8, REG_ROWS):
            R[q, i] = 0.0


@njit(inline="always", **_JIT)
def _regress_add(R, i, ok, w, s, tx, ty, tz):
    """Stage 2 of the column-wise regression, one neighbour of cell i (weight ``w``, offset
    along the direction ``s``, tangent t) where ``ok``: the sums of :func:`_regress_start`."""
    ws = w * s
    R[3, i] += 1.0 if ok else 0.0
    R[4, i] += w if ok else 0.0
    R[5, i] += w * tx if ok else 0.0
    R[6, i] += w * ty if ok else 0.0
    R[7, i] += w * tz if ok else 0.0
    R[8, i] += ws if ok else 0.0
    R[9, i] += ws * s if ok else 0.0
    R[10, i] += ws * tx if ok else 0.0
    R[11, i] += ws * ty if ok else 0.0
    R[12, i] += ws * tz if ok else 0.0


@njit(**_JIT)
def _regress_end(R, L):
    """Stage 3 of the column-wise regression: the regressed tangent at s = 0 (unnormalised; the
    weighted mean where the offsets do not spread) to ``R`` rows 0-2."""
    for i in range(L):
        W0, Ws, Wss = R[4, i], R[8, i], R[9, i]
        lin = W0 * Wss - Ws * Ws > 1e-6 * W0 * Wss
        R[0, i] = Wss * R[5, i] - Ws * R[10, i] if lin else R[5, i]
        R[1, i] = Wss * R[6, i] - Ws * R[11, i] if lin else R[6, i]
        R[2, i] = Wss * R[7, i] - Ws * R[12, i] if lin else R[7, i]


@njit(inline="always", **_JIT)
def _match_newton(G, E, pr, c, x0, y0, z0, tcx, tcy, tcz, delta, n_cols):
    """The match of cell c (centre (x0, y0, z0), row tangent t) on grid row ``pr`` where the
    first estimate ``delta`` (pixels along the row) is beyond half a pixel: ``MATCH_NEWTON``
    Newton steps on the linear interpolation, stopping at the edge of a gap. Returns
    (ok, c0, c1, f): the matched point is G[:, pr, c0] + (G[:, pr, c1] − G[:, pr, c0])·f."""
    C = G.shape[2]
    c0 = c
    c1 = c
    f = 0.0
    uu = 0.0
    st = 1.0
    dl = delta
    ok = True
    for it in range(MATCH_NEWTON + 1):
        ok = abs(dl) <= n_cols
        if not ok:
            break
        j0 = int(np.floor(dl))
        c0 = c + j0
        if c0 < 0 or c0 + 1 >= C:
            ok = False
            break
        c1 = c0 + 1
        f = dl - j0
        vx = G[0, pr, c0] + (G[0, pr, c1] - G[0, pr, c0]) * f
        vy = G[1, pr, c0] + (G[1, pr, c1] - G[1, pr, c0]) * f
        vz = G[2, pr, c0] + (G[2, pr, c1] - G[2, pr, c0]) * f
        uu = (vx - x0) * tcx + (vy - y0) * tcy + (vz - z0) * tcz
        st = ((G[0, pr, c1] - G[0, pr, c0]) * tcx + (G[1, pr, c1] - G[1, pr, c0]) * tcy
              + (G[2, pr, c1] - G[2, pr, c0]) * tcz)
        if it < MATCH_NEWTON:
            if E[pr, c0] and E[pr, c1]:
                dl = dl - uu / st
            elif E[pr, c0]:          # a gap ahead: stop at its edge
                dl = float(j0)
            elif E[pr, c1]:
                dl = float(j0 + 1)
            else:
                ok = False
                break
    if not ok:
        return False, c0, c1, f
    # on a pixel to rounding (the edge of a gap): that pixel alone
    tol = 1e-6 * (1.0 + abs(dl))
    if f > 1.0 - tol:
        c0 = c1
        f = 0.0
    elif f < tol:
        c1 = c0
        f = 0.0
    if c1 == c0 and E[pr, c0]:
        uu = ((G[0, pr, c0] - x0) * tcx + (G[1, pr, c0] - y0) * tcy
              + (G[2, pr, c0] - z0) * tcz)
        cb = c0 + 1 if (c0 + 1 < C and E[pr, c0 + 1]) else c0 - 1
        st = ((G[0, pr, cb] - G[0, pr, c0]) * tcx + (G[1, pr, cb] - G[1, pr, c0]) * tcy
              + (G[2, pr, cb] - G[2, pr, c0]) * tcz)
        ok = cb >= 0 and E[pr, cb] and abs(uu) <= 0.5 * abs(st)
    else:
        ok = E[pr, c0] and E[pr, c1] and abs(uu) <= 0.5 * abs(st)
    return ok, c0, c1, f


@njit(inline="always", **_JIT)
def _match_point(G, T, PR, pr, c0, c1, f, x0, y0, z0, md2, Q, j, c):
    """Writes the matched neighbour j of cell c (:func:`_match_newton`) to ``Q[:, j, c]`` if
    it is within the distance gate: its row tangent and precision (interpolated; the
    precision 0 unless both ends have one), its offset from the centre and validity 1."""
    ex = G[0, pr, c0] + (G[0, pr, c1] - G[0, pr, c0]) * f - x0
    ey = G[1, pr, c0] + (G[1, pr, c1] - G[1, pr, c0]) * f - y0
    ez = G[2, pr, c0] + (G[2, pr, c1] - G[2, pr, c0]) * f - z0
    if not ex * ex + ey * ey + ez * ez <= md2:
        return
    p0 = PR[pr, c0]
    p1 = PR[pr, c1]
    Q[0, j, c] = T[0, pr, c0] + (T[0, pr, c1] - T[0, pr, c0]) * f
    Q[1, j, c] = T[1, pr, c0] + (T[1, pr, c1] - T[1, pr, c0]) * f
    Q[2, j, c] = T[2, pr, c0] + (T[2, pr, c1] - T[2, pr, c0]) * f
    Q[3, j, c] = p0 + (p1 - p0) * f if (p0 > 0.0 and p1 > 0.0) else 0.0
    Q[4, j, c] = ex
    Q[5, j, c] = ey
    Q[6, j, c] = ez
    Q[7, j, c] = 1.0


@njit(**_JIT)
def separable_rows(G, E, r0, r1, m, k, md2, gx, gy, gz, iL, T, PR, N, OK):
    """Separable normals of the real grid rows [r0, r1) (grid rows r0 + m …) from the row
    tangents ``T``/``PR`` (:func:`row_tangents`, needed on rows r0 … r1 + 2m): across curves
    through the neighbouring profiles' points at the centre's along-profile coordinate (linear
    interpolation, ``MATCH_NEWTON`` Newton steps beyond half a pixel), then the two
    precision-weighted regressions. Writes ``N`` (3, rows, cols) float32 (unnormalised) and
    ``OK`` (rows, cols) bool (enough support; else the caller's 2-D fallback).

    The matching runs cell by cell into the row buffer ``Q``; the across fits and the two
    regressions run over tiles of ``TILE`` columns (:func:`_fit_frame`/:func:`_fit_solve`,
    :func:`_regress_start`/:func:`_regress_end` around the neighbour loops)."""
    C = G.shape[2]
    n_cols = C - 2 * k
    na = 2 * m
    # per-row buffers: across tangents and their precision-weights of every column
    TC = np.zeros((3, C))
    WC = np.zeros(C)
    # matched across neighbours of every column: row tangent t (3), its weight, offset d (3),
    # validity, the first estimate of the match (pixels along the row), Newton needed
    Q = np.zeros((10, na, C))
    A = np.empty((FIT_ROWS, TILE))
    DIR = np.empty((3, TILE))
    RA = np.empty((REG_ROWS, TILE))
    RB = np.empty((REG_ROWS, TILE))
    qo = np.empty(na)
    j = 0
    for dp in range(-m, m + 1):
        if dp != 0:
            qo[j] = dp
            j += 1
    for rr in range(r0, r1):
        r = rr + m
        Er = E[r]
        Xr = G[0, r]
        Yr = G[1, r]
        Zr = G[2, r]
        Tr0 = T[0, r]
        Tr1 = T[1, r]
        Tr2 = T[2, r]
        PRr = PR[r]
        for c in range(C):
            TC[0, c] = 0.0
            TC[1, c] = 0.0
            TC[2, c] = 0.0
            WC[c] = 0.0
        # pass 1: the matched across neighbours of every column (Q). The first estimate and
        # the matches within half a pixel of the cell's own column column-wise, in three
        # short branch-free loops (as one loop, LLVM left it scalar); the matches beyond
        # (Q row 9) by Newton steps, cell by cell
        for cs in range(k, C - k, TILE):
            L = min(TILE, C - k - cs)
            for j in range(na):
                pr = r + int(qo[j])
                Xp = G[0, pr]
                Yp = G[1, pr]
                Zp = G[2, pr]
                Ep = E[pr]
                Pp = PR[pr]
                Tp0 = T[0, pr]
                Tp1 = T[1, pr]
                Tp2 = T[2, pr]
                for i in range(L):
                    c = np.uintp(cs + i)
                    cp = np.uintp(cs + i + 1)
                    cm = np.uintp(cs + i - 1)
                    x0 = Xr[c]
                    y0 = Yr[c]
                    z0 = Zr[c]
                    tcx = Tr0[c]
                    tcy = Tr1[c]
                    tcz = Tr2[c]
                    ok = Er[c] & (PRr[c] > 0.0) & Ep[c] & Ep[cp] & Ep[cm]
                    u = (Xp[c] - x0) * tcx + (Yp[c] - y0) * tcy + (Zp[c] - z0) * tcz
                    st = 0.5 * ((Xp[cp] - Xp[cm]) * tcx + (Yp[cp] - Yp[cm]) * tcy
                                + (Zp[cp] - Zp[cm]) * tcz)
                    delta = -u / st
                    f = abs(delta)
                    Q[8, j, c] = delta
                    Q[9, j, c] = 1.0 if ok & (f >= 0.5) & (f <= n_cols) else 0.0  # not NaN
                    Q[7, j, c] = 1.0 if ok & (f < 0.5) else 0.0
                # the matches within half a pixel: their offsets, distance-gated
                for i in range(L):
                    c = np.uintp(cs + i)
                    cp = np.uintp(cs + i + 1)
                    cm = np.uintp(cs + i - 1)
                    x0 = Xr[c]
                    y0 = Yr[c]
                    z0 = Zr[c]
                    delta = Q[8, j, c]
                    f = abs(delta)
                    up = delta >= 0.0
                    ex = _lerp_side(Xp, c, cp, cm, up, f) - x0
                    ey = _lerp_side(Yp, c, cp, cm, up, f) - y0
                    ez = _lerp_side(Zp, c, cp, cm, up, f) - z0
                    hit = (Q[7, j, c] > 0.0) & (ex * ex + ey * ey + ez * ez <= md2)
                    Q[4, j, c] = ex if hit else 0.0
                    Q[5, j, c] = ey if hit else 0.0
                    Q[6, j, c] = ez if hit else 0.0
                    Q[7, j, c] = 1.0 if hit else 0.0
                # their row tangents and precisions
                for i in range(L):
                    c = np.uintp(cs + i)
                    cp = np.uintp(cs + i + 1)
                    cm = np.uintp(cs + i - 1)
                    delta = Q[8, j, c]
                    f = abs(delta)
                    up = delta >= 0.0
                    hit = Q[7, j, c] > 0.0
                    p0, pa, pb = Pp[c], Pp[cp], Pp[cm]
                    p1 = pa if up else pb
                    qp = p0 + (p1 - p0) * f if (p0 > 0.0) & (p1 > 0.0) else 0.0
                    mx = _lerp_side(Tp0, c, cp, cm, up, f)
                    my = _lerp_side(Tp1, c, cp, cm, up, f)
                    mz = _lerp_side(Tp2, c, cp, cm, up, f)
                    Q[0, j, c] = mx if hit else 0.0
                    Q[1, j, c] = my if hit else 0.0
                    Q[2, j, c] = mz if hit else 0.0
                    Q[3, j, c] = qp if hit else 0.0
            for j in range(na):
                pr = r + int(qo[j])
                for i in range(L):
                    c = cs + i
                    if Q[9, j, c] > 0.0:
                        ok, c0, c1, f = _match_newton(G, E, pr, c, Xr[c], Yr[c], Zr[c], Tr0[c],
                                                      Tr1[c], Tr2[c], Q[8, j, c], n_cols)
                        if ok:
                            _match_point(G, T, PR, pr, c0, c1, f, Xr[c], Yr[c], Zr[c], md2,
                                         Q, j, c)
        # the across tangents of every column: the column-wise tangent fit (as in
        # row_tangents) of the matched neighbours
        for cs in range(k, C - k, TILE):
            L = min(TILE, C - k - cs)
            _fit_start(A, L)
            for j in range(na):
                off = qo[j]
                for i in range(L):
                    q = np.uintp(cs + i)
                    ok = Q[7, j, q] > 0.0
                    _fit_first(A, i, ok, off, Q[4, j, q], Q[5, j, q], Q[6, j, q])
            _fit_frame(A, L, gx, gy, gz, False)
            for j in range(na):
                for i in range(L):
                    q = np.uintp(cs + i)
                    ok = Q[7, j, q] > 0.0
                    ex = Q[4, j, q]
                    ey = Q[5, j, q]
                    ez = Q[6, j, q]
                    _fit_moments(A, i, ok, ex, ey, ez, iL)
            _fit_solve(A, L, False, 3.0)
            for i in range(L):
                c = cs + i
                e = Er[c]
                TC[0, c] = A[23, i] if e else 0.0
                TC[1, c] = A[24, i] if e else 0.0
                TC[2, c] = A[25, i] if e else 0.0
                WC[c] = A[26, i] if e else 0.0
        # pass 2: the two regressions and the normal
        for cs in range(k, C - k, TILE):
            L = min(TILE, C - k - cs)
            for i in range(L):
                c = np.uintp(cs + i)
                DIR[0, i] = TC[0, c]
                DIR[1, i] = TC[1, c]
                DIR[2, i] = TC[2, c]
            # the ±k neighbours along the profile (distance-gated): their across tangents
            dx_ = DIR[0]
            dy_ = DIR[1]
            dz_ = DIR[2]
            for dc in range(-k, k + 1):
                if dc == 0:
                    continue
                for i in range(L):
                    c = np.uintp(cs + i)
                    q = np.uintp(cs + i + dc)
                    _, _, _, wj = _row_weight(Xr, Yr, Zr, Er, WC, c, q, md2)
                    dx_[i] += TC[0, q] * wj
                    dy_[i] += TC[1, q] * wj
                    dz_[i] += TC[2, q] * wj
            # regression A: the matched neighbours' row tangents, along the across direction
            _regress_start(RA, L, T[0, r], T[1, r], T[2, r], PR[r], cs, DIR)
            for j in range(na):
                for i in range(L):
                    q = np.uintp(cs + i)
                    wj = Q[3, j, q]
                    ok = wj > 0.0
                    s = Q[4, j, q] * dx_[i] + Q[5, j, q] * dy_[i] + Q[6, j, q] * dz_[i]
                    _regress_add(RA, i, ok, wj, s, Q[0, j, q], Q[1, j, q], Q[2, j, q])
            _regress_end(RA, L)
            # regression B: the row neighbours' across tangents, along the regressed A
            for i in range(L):
                dx_[i] = RA[0, i]
                dy_[i] = RA[1, i]
                dz_[i] = RA[2, i]
            _regress_start(RB, L, TC[0], TC[1], TC[2], WC, cs, DIR)
            for dc in range(-k, k + 1):
                if dc == 0:
                    continue
                for i in range(L):
                    c = np.uintp(cs + i)
                    q = np.uintp(cs + i + dc)
                    ex, ey, ez, wj = _row_weight(Xr, Yr, Zr, Er, WC, c, q, md2)
                    s = ex * dx_[i] + ey * dy_[i] + ez * dz_[i]
                    ok = wj > 0.0
                    _regress_add(RB, i, ok, wj, s, TC[0, q], TC[1, q], TC[2, q])
            _regress_end(RB, L)
            for i in range(L):
                c = cs + i
                cc = c - k
                if not Er[c]:
                    OK[rr, cc] = False
                    continue
                ax, ay, az = RA[0, i], RA[1, i], RA[2, i]
                bx, by, bz = RB[0, i], RB[1, i], RB[2, i]
                N[0, rr, cc] = ay * bz - az * by
                N[1, rr, cc] = az * bx - ax * bz
                N[2, rr, cc] = ax * by - ay * bx
                OK[rr, cc] = RA[3, i] >= SEP_MIN_ROWS and RB[3, i] >= SEP_MIN_COLS


@njit(**_JIT)
def _solve6m(A, B, X, nrhs):
    """Gaussian elimination without pivoting of the 6 x 6 SPD system A X = B (``nrhs``
    columns; A and B are overwritten); False where a pivot is not positive and finite."""
    for kk in range(6):
        piv = A[kk, kk]
        if not (piv > 0.0 and np.isfinite(piv)):
            return False
        inv = 1.0 / piv
        for i in range(kk + 1, 6):
            f = A[i, kk] * inv
            for j in range(kk + 1, 6):
                A[i, j] -= f * A[kk, j]
            for q in range(nrhs):
                B[i, q] -= f * B[kk, q]
    for q in range(nrhs):
        for i in range(5, -1, -1):
            acc = B[i, q]
            for j in range(i + 1, 6):
                acc -= A[i, j] * X[j, q]
            X[i, q] = acc / A[i, i]
    return True


@njit(**_JIT)
def _pair_slopes(G, r, c, m, k, md2, ab):
    """Mirrored-pair slopes of the cell (normals_dense._window_kernel): ``ab[0:3]`` = a (along the
    profile), ``ab[3:6]`` = b (across); False where pairs are missing in a direction."""
    x0, y0, z0 = G[0, r, c], G[1, r, c], G[2, r, c]
    puu = 0.0
    pvv = 0.0
    puv = 0.0
    ux = 0.0
    uy = 0.0
    uz = 0.0
    vx = 0.0
    vy = 0.0
    vz = 0.0
    for dp in range(0, m + 1):
        for dc in range(-k, k + 1):
            if dp == 0 and dc <= 0:
                continue
            fx = G[0, r + dp, c + dc] - x0
            fy = G[1, r + dp, c + dc] - y0
            fz = G[2, r + dp, c + dc] - z0
            hx = x0 - G[0, r - dp, c - dc]
            hy = y0 - G[1, r - dp, c - dc]
            hz = z0 - G[2, r - dp, c - dc]
            if fx * fx + fy * fy + fz * fz <= md2 and hx * hx + hy * hy + hz * hz <= md2:
                tx, ty, tz = fx + hx, fy + hy, fz + hz
                if dc != 0:
                    puu += dc * dc
                    ux += dc * tx
                    uy += dc * ty
                    uz += dc * tz
                if dp != 0:
                    pvv += dp * dp
                    vx += dp * tx
                    vy += dp * ty
                    vz += dp * tz
                    if dc != 0:
                        puv += dc * dp
    det = puu * pvv - puv * puv
    if not (puu > 0 and pvv > 0 and det > 0):
        return False
    ab[0] = (pvv * ux - puv * vx) / det
    ab[1] = (pvv * uy - puv * vy) / det
    ab[2] = (pvv * uz - puv * vz) / det
    ab[3] = (puu * vx - puv * ux) / det
    ab[4] = (puu * vy - puv * uy) / det
    ab[5] = (puu * vz - puv * uz) / det
    return True


@njit(**_JIT)
def _patch_slopes(G, r, c, m, k, md2, ab, A, B, X):
    """Slopes of a quadratic patch P(u, v) = c0 + a u + b v + c_uu u² + c_vv v² + c_uv uv over
    the window in grid coordinates (normals_dense.quadratic_slopes, the one-sided windows): ``ab``
    as in :func:`_pair_slopes`; False where the used grid positions are collinear."""
    x0, y0, z0 = G[0, r, c], G[1, r, c], G[2, r, c]
    for p in range(6):
        for q in range(6):
            A[p, q] = 0.0
        for q in range(3):
            B[p, q] = 0.0
    cnt = 0.0
    su = 0.0
    sv = 0.0
    suu = 0.0
    svv = 0.0
    suv = 0.0
    for dp in range(-m, m + 1):
        for dc in range(-k, k + 1):
            ex = G[0, r + dp, c + dc] - x0
            ey = G[1, r + dp, c + dc] - y0
            ez = G[2, r + dp, c + dc] - z0
            if not ex * ex + ey * ey + ez * ez <= md2:
                continue
            u = float(dc)
            v = float(dp)
            phi = (1.0, u, v, u * u, v * v, u * v)
            for p in range(6):
                for q in range(p, 6):
                    A[p, q] += phi[p] * phi[q]
                B[p, 0] += phi[p] * ex
                B[p, 1] += phi[p] * ey
                B[p, 2] += phi[p] * ez
            cnt += 1.0
            su += u
            sv += v
            suu += u * u
            svv += v * v
            suv += u * v
    for p in range(6):
        for q in range(p):
            A[p, q] = A[q, p]
    A[1, 1] += 1e-9
    A[2, 2] += 1e-9
    A[3, 3] += 1e-6
    A[4, 4] += 1e-6
    A[5, 5] += 1e-6
    if not _solve6m(A, B, X, 3):
        for q in range(6):
            ab[q] = 0.0
        return False
    for q in range(3):
        ab[q] = X[1, q]
        ab[3 + q] = X[2, q]
    mu = su / cnt
    mv = sv / cnt
    cuu = suu - cnt * mu * mu
    cvv = svv - cnt * mv * mv
    cuv = suv - cnt * mu * mv
    return cnt >= 3 and cuu > 0 and cvv > 0 and cuu * cvv - cuv * cuv > 1e-9 * cuu * cvv


@njit(**_JIT)
def _refit(G, r, c, m, k, md2, stride, iL, ab, A, B, X, out):
    """The quadratic height field in the frame (unit(a), n0 × unit(a), n0 = unit(a × b)) over
    the window (normals_dense._window_refit / heightfield_refine) → ``out`` (3): the refined
    normal, n0 where fewer than 8 points or a singular fit, NaN where a × b vanishes."""
    ax, ay, az, bx, by, bz = ab[0], ab[1], ab[2], ab[3], ab[4], ab[5]
    out[0] = np.nan
    out[1] = np.nan
    out[2] = np.nan
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    ln = np.sqrt(nx * nx + ny * ny + nz * nz)
    if not ln > 0.0:
        return
    nx /= ln
    ny /= ln
    nz /= ln
    la = np.sqrt(ax * ax + ay * ay + az * az)
    ia = 1.0 / la if la > 0.0 else 0.0
    t1x, t1y, t1z = ax * ia, ay * ia, az * ia
    t2x, t2y, t2z = ny * t1z - nz * t1y, nz * t1x - nx * t1z, nx * t1y - ny * t1x
    # moment sums of the quadratic height fit h ~ (1, u, v, u², uv, v²)
    # (normals_dense._add_moments)
    cnt = 1.0                        # the point itself: s = 0, h = 0
    Su = Sv = Suu = Suv = Svv = 0.0
    Suuu = Suuv = Suvv = Svvv = 0.0
    Suuuu = Suuuv = Suuvv = Suvvv = Svvvv = 0.0
    Sh = Suh = Svh = Suuh = Suvh = Svvh = 0.0
    x0, y0, z0 = G[0, r, c], G[1, r, c], G[2, r, c]
    for dp in range(-m, m + 1):
        for dc in range(-k, k + 1, stride):
            if dp == 0 and dc == 0:
                continue
            ex = G[0, r + dp, c + dc] - x0
            ey = G[1, r + dp, c + dc] - y0
            ez = G[2, r + dp, c + dc] - z0
            if not ex * ex + ey * ey + ez * ez <= md2:
                continue
            u = (ex * t1x + ey * t1y + ez * t1z) * iL
            v = (ex * t2x + ey * t2y + ez * t2z) * iL
            h = (ex * nx + ey * ny + ez * nz) * iL
            uu = u * u
            uv = u * v
            vv = v * v
            cnt += 1.0
            Su += u
            Sv += v
            Suu += uu
            Suv += uv
            Svv += vv
            Suuu += uu * u
            Suuv += uu * v
            Suvv += uv * v
            Svvv += vv * v
            Suuuu += uu * uu
            Suuuv += uu * uv
            Suuvv += uu * vv
            Suvvv += uv * vv
            Svvvv += vv * vv
            Sh += h
            Suh += u * h
            Svh += v * h
            Suuh += uu * h
            Suvh += uv * h
            Svvh += vv * h
    A[0, 0], A[0, 1], A[0, 2], A[0, 3], A[0, 4], A[0, 5] = cnt, Su, Sv, Suu, Suv, Svv
    A[1, 1], A[1, 2], A[1, 3], A[1, 4], A[1, 5] = Suu + 1e-9, Suv, Suuu, Suuv, Suvv
    A[2, 2], A[2, 3], A[2, 4], A[2, 5] = Svv + 1e-9, Suuv, Suvv, Svvv
    A[3, 3], A[3, 4], A[3, 5] = Suuuu + 1e-6, Suuuv, Suuvv
    A[4, 4], A[4, 5] = Suuvv + 1e-6, Suvvv
    A[5, 5] = Svvvv + 1e-6
    for p in range(6):
        for q in range(p):
            A[p, q] = A[q, p]
    B[0, 0], B[1, 0], B[2, 0], B[3, 0], B[4, 0], B[5, 0] = Sh, Suh, Svh, Suuh, Suvh, Svvh
    out[0] = nx
    out[1] = ny
    out[2] = nz
    if cnt >= 8 and _solve6m(A, B, X, 1):
        sx = nx - X[1, 0] * t1x - X[2, 0] * t2x
        sy = ny - X[1, 0] * t1y - X[2, 0] * t2y
        sz = nz - X[1, 0] * t1z - X[2, 0] * t2z
        ls = np.sqrt(sx * sx + sy * sy + sz * sz)
        if np.isfinite(ls) and ls > 0.0:
            out[0] = sx / ls
            out[1] = sy / ls
            out[2] = sz / ls


#: :func:`window_cells` paths
PATH_PAIRS, PATH_ONE_SIDED, PATH_NONE = 0, 1, 2


@njit(**_JIT)
def window_cells(G, rows, cols, m, k, md2, stride, iL, A_out, N_out, path_out):
    """The 2-D path for the padded grid cells (rows[i], cols[i]): mirrored-pair slopes over
    the ±k × ±m window, or where pairs are missing in a direction (one-sided windows) a
    quadratic patch in grid coordinates, then the height-field refit (:func:`_refit`).
    ``A_out`` (n, 3) the along-profile slope (for the laser-plane fallback), ``N_out`` (n, 3)
    the normal (NaN where undetermined), ``path_out`` PATH_PAIRS / PATH_ONE_SIDED / PATH_NONE
    (a one-sided window whose patch is degenerate)."""
    A = np.empty((6, 6))
    B = np.empty((6, 3))
    X = np.empty((6, 3))
    ab = np.empty(6)
    out = np.empty(3)
    for i in range(rows.shape[0]):
        r = rows[i]
        c = cols[i]
        if _pair_slopes(G, r, c, m, k, md2, ab):
            path = PATH_PAIRS
        elif _patch_slopes(G, r, c, m, k, md2, ab, A, B, X):
            path = PATH_ONE_SIDED
        else:
            path = PATH_NONE
        path_out[i] = path
        A_out[i, 0] = ab[0]
        A_out[i, 1] = ab[1]
        A_out[i, 2] = ab[2]
        if path == PATH_NONE:
            N_out[i, 0] = np.nan
            N_out[i, 1] = np.nan
            N_out[i, 2] = np.nan
            continue
        _refit(G, r, c, m, k, md2, stride, iL, ab, A, B, X, out)
        N_out[i, 0] = out[0]
        N_out[i, 1] = out[1]
        N_out[i, 2] = out[2]


@njit(**_JIT)
def grid_to_points(N, OK, r, c, out):
    """The unit normals of the points' cells (r[i], c[i]) of ``N`` (3, rows, cols) → ``out``
    (n, 3); NaN where ``OK`` is False or the normal vanishes."""
    for i in range(r.shape[0]):
        x = np.float64(N[0, r[i], c[i]])
        y = np.float64(N[1, r[i], c[i]])
        z = np.float64(N[2, r[i], c[i]])
        ln = np.sqrt(x * x + y * y + z * z)
        if OK[r[i], c[i]] and ln > 0.0:
            out[i, 0] = x / ln
            out[i, 1] = y / ln
            out[i, 2] = z / ln
        else:
            out[i, 0] = np.nan
            out[i, 1] = np.nan
            out[i, 2] = np.nan


@njit(**_JIT)
def fallback_and_orient(normals, a, e, has_e, P, V):
    """normals._fallback_and_orient in place for per-point viewpoints ``V`` (n, 3): a
    non-finite normal becomes unit(e × a) in the laser plane (``has_e``), then every normal
    is flipped towards V − P. Returns (fallback normals set, normals left NaN)."""
    n_fb = 0
    n_nan = 0
    for i in range(normals.shape[0]):
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        if not (np.isfinite(nx) and np.isfinite(ny) and np.isfinite(nz)):
            if has_e:
                fx = e[1] * a[i, 2] - e[2] * a[i, 1]
                fy = e[2] * a[i, 0] - e[0] * a[i, 2]
                fz = e[0] * a[i, 1] - e[1] * a[i, 0]
                lf = np.sqrt(fx * fx + fy * fy + fz * fz)
                if lf > 0.0 and np.isfinite(lf):
                    nx, ny, nz = fx / lf, fy / lf, fz / lf
                    n_fb += 1
                else:
                    nx, ny, nz = np.nan, np.nan, np.nan
            else:
                nx, ny, nz = np.nan, np.nan, np.nan
        s = nx * (V[i, 0] - P[i, 0]) + ny * (V[i, 1] - P[i, 1]) + nz * (V[i, 2] - P[i, 2])
        if s < 0.0:
            nx, ny, nz = -nx, -ny, -nz
        if not (np.isfinite(nx) and np.isfinite(ny) and np.isfinite(nz)):
            n_nan += 1
        normals[i, 0] = nx
        normals[i, 1] = ny
        normals[i, 2] = nz
    return n_fb, n_nan


@njit(**_JIT)
def fill_grid(P, r, c, m, k, o, G, E):
    """grid.dense_grid's scatter: ``G[:, r + m, c + k] = P − o`` (float32) and
    ``E[r + m, c + k] = True`` (G pre-filled with the empty sentinel, E with False)."""
    for i in range(P.shape[0]):
        rr = r[i] + m
        cc = c[i] + k
        G[0, rr, cc] = P[i, 0] - o[0]
        G[1, rr, cc] = P[i, 1] - o[1]
        G[2, rr, cc] = P[i, 2] - o[2]
        E[rr, cc] = True


@njit(**_JIT)
def sorted_organised(prof, pix):
    """True if (prof, pix) increase strictly, lexicographically (scan order, no duplicates)."""
    for i in range(1, prof.shape[0]):
        if prof[i] < prof[i - 1] or (prof[i] == prof[i - 1] and pix[i] <= pix[i - 1]):
            return False
    return True


@njit(**_JIT)
def sample_spacing(P, prof, pix, step, dp, dc, out):
    """Distances from the points 0, step, 2 step, … to their (profile + dp, pixel + dc)
    neighbours where these exist, written to ``out`` in sample order; returns their count.
    The scan must be in strict (profile, pixel) order (:func:`sorted_organised`): the targets
    then increase with the sample, so one forward walk finds them all (O(N), sequential).
    normals_organised's spacing sample without the index grid."""
    n = prof.shape[0]
    cnt = 0
    j = 0
    for i in range(0, n, step):
        tp = prof[i] + dp
        tc = pix[i] + dc
        while j < n and (prof[j] < tp or (prof[j] == tp and pix[j] < tc)):
            j += 1
        if j < n and prof[j] == tp and pix[j] == tc:
            dx = P[j, 0] - P[i, 0]
            dy = P[j, 1] - P[i, 1]
            dz = P[j, 2] - P[i, 2]
            out[cnt] = np.sqrt(dx * dx + dy * dy + dz * dz)
            cnt += 1
    return cnt


@njit(**_JIT)
def emitters(p, t, v, out):
    """normals.laser_emitter_positions: ``out = (p + t) + v`` row by row ((N, 3) p, (3,) t, v),
    the additions in NumPy's order."""
    for i in range(p.shape[0]):
        for j in range(3):
            out[i, j] = (p[i, j] + t[j]) + v[j]
