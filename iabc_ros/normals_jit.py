"""Compiled (Numba) kernels of the organised normals' separable path.

The same estimator as :func:`iabc_ros.normals._separable_chunk` (1-D geometric tangent fits
along the profiles and across them, regressed to the centre) and as the 2-D fallback of
sparse windows (:func:`iabc_ros.normals._window_kernel` with the height-field refit), written
as one loop over grid cells in float64 scalars: no temporaries, no gathers, no GIL
(``nogil``), so row spans run truly in parallel threads. The NumPy implementation stays the
reference and the fallback where Numba is missing or ``IABC_NO_JIT=1`` is set
(:mod:`iabc_ros.jit`); the two agree to float32 rounding except at the edges of gaps
(``test/test_normals_jit.py``).

Grid layout (``normals._dense_grid``): ``G`` (3, rows + 2m, cols + 2k) float32 coordinates
relative to the scan's mean, ``E`` (rows + 2m, cols + 2k) bool, True where a point exists;
padded cells are empty.
"""

from __future__ import annotations

import numpy as np

from .jit import AVAILABLE, JIT_OPTIONS, njit

__all__ = ["AVAILABLE", "fill_grid", "sorted_organised", "sample_spacing", "emitters",
           "row_tangents", "separable_rows", "window_cells", "grid_to_points",
           "fallback_and_orient", "PATH_PAIRS", "PATH_ONE_SIDED", "PATH_NONE"]

#: Newton steps of the across neighbours' along-profile matching (normals._MATCH_NEWTON)
MATCH_NEWTON = 1
#: minimum valid along tangents / across tangents of a separable normal (normals._SEP_MIN_*)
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


@njit(**_JIT)
def _tangent_fit(dx, dy, dz, w, off, n, gx, gy, gz, planar, iL, min_pts, out):
    """Unit tangent of a quadratic space curve through the centre and its ``n`` neighbours
    (differences d, validity w in {0, 1}, signed offsets ``off``) — normals._tangent_fits for
    one cell. ``planar``: (gx, gy, gz) is the laser plane's normal and the curve is planar
    (one component), else it is the view direction (two components). Writes the tangent to
    ``out[0:3]`` and returns its slope precision (0 = invalid)."""
    cx = cy = cz = 0.0
    cnt = 1.0
    for j in range(n):
        if w[j] > 0.0:
            cx += off[j] * dx[j]
            cy += off[j] * dy[j]
            cz += off[j] * dz[j]
            cnt += 1.0
    ln = np.sqrt(cx * cx + cy * cy + cz * cz)
    out[0] = out[1] = out[2] = 0.0
    if not ln > 0.0:
        return 0.0
    tx, ty, tz = cx / ln, cy / ln, cz / ln
    if planar:
        m1x, m1y, m1z = gy * tz - gz * ty, gz * tx - gx * tz, gx * ty - gy * tx
    else:
        gt = gx * tx + gy * ty + gz * tz
        m1x, m1y, m1z = gx - gt * tx, gy - gt * ty, gz - gt * tz
    m1x, m1y, m1z = _unit(m1x, m1y, m1z)
    m2x, m2y, m2z = ty * m1z - tz * m1y, tz * m1x - tx * m1z, tx * m1y - ty * m1x
    S1 = S2 = S3 = S4 = 0.0
    a0 = a1 = a2 = b0 = b1 = b2 = 0.0
    for j in range(n):
        if w[j] > 0.0:
            s = (dx[j] * tx + dy[j] * ty + dz[j] * tz) * iL
            ss = s * s
            S1 += s
            S2 += ss
            S3 += ss * s
            S4 += ss * ss
            h = (dx[j] * m1x + dy[j] * m1y + dz[j] * m1z) * iL
            a0 += h
            a1 += h * s
            a2 += h * ss
            if not planar:
                h = (dx[j] * m2x + dy[j] * m2y + dz[j] * m2z) * iL
                b0 += h
                b1 += h * s
                b2 += h * ss
    k0 = S2 * S4 - S3 * S3
    k1 = S1 * S4 - S3 * S2
    k2 = S1 * S3 - S2 * S2
    det = cnt * k0 - S1 * k1 + S2 * k2
    if not (cnt >= min_pts and det > 1e-9 * cnt * S2 * S4):
        return 0.0
    c1 = (cnt * (a1 * S4 - S3 * a2) - a0 * k1 + S2 * (S1 * a2 - a1 * S2)) / det
    ox, oy, oz = tx + c1 * m1x, ty + c1 * m1y, tz + c1 * m1z
    if not planar:
        c2 = (cnt * (b1 * S4 - S3 * b2) - b0 * k1 + S2 * (S1 * b2 - b1 * S2)) / det
        ox += c2 * m2x
        oy += c2 * m2y
        oz += c2 * m2z
    lo = np.sqrt(ox * ox + oy * oy + oz * oz)
    if not (np.isfinite(lo) and lo > 0.0):
        return 0.0
    out[0] = ox / lo
    out[1] = oy / lo
    out[2] = oz / lo
    return det / max(cnt * S4 - S2 * S2, 1e-30)


@njit(inline="always", **_JIT)
def _row_neighbours(G, E, r, c, k, md2, dx, dy, dz, w):
    """Differences d (``dx``, ``dy``, ``dz``) of the ±k pixels of the cell's own profile
    from it (offsets −k … −1, 1 … k) and their validity ``w`` (exists and within the
    distance gate: 1, else 0)."""
    x0, y0, z0 = G[0, r, c], G[1, r, c], G[2, r, c]
    j = 0
    for dc in range(-k, k + 1):
        if dc == 0:
            continue
        ex = G[0, r, c + dc] - x0
        ey = G[1, r, c + dc] - y0
        ez = G[2, r, c + dc] - z0
        w[j] = 1.0 if (E[r, c + dc] and ex * ex + ey * ey + ez * ez <= md2) else 0.0
        dx[j] = ex
        dy[j] = ey
        dz[j] = ez
        j += 1


@njit(**_JIT)
def row_tangents(G, E, r0, r1, k, md2, gx, gy, gz, planar, iL, T, PR):
    """Along-profile tangents of the grid rows [r0, r1): ``T`` (3, R, C) float64 unit
    tangents (0 where invalid) and ``PR`` (R, C) their precision (0 where invalid or the cell
    is empty), for the real columns [k, C − k)."""
    C = G.shape[2]
    n = 2 * k
    dx = np.empty(n)
    dy = np.empty(n)
    dz = np.empty(n)
    w = np.empty(n)
    off = np.empty(n)
    out = np.empty(3)
    j = 0
    for dc in range(-k, k + 1):
        if dc != 0:
            off[j] = dc
            j += 1
    for r in range(r0, r1):
        for c in range(k, C - k):
            if not E[r, c]:
                continue
            _row_neighbours(G, E, r, c, k, md2, dx, dy, dz, w)
            p = _tangent_fit(dx, dy, dz, w, off, n, gx, gy, gz, planar, iL, 5.0, out)
            PR[r, c] = p
            T[0, r, c] = out[0]
            T[1, r, c] = out[1]
            T[2, r, c] = out[2]


@njit(**_JIT)
def _regress(t0x, t0y, t0z, w0, tx, ty, tz, wt, ddx, ddy, ddz, n, ox, oy, oz, out):
    """normals._regress_tangents for one cell: the weighted linear regression of the tangents
    (t, weights wt, offsets d) and the centre's own t0 (weight w0) on s = d·unit(o), evaluated
    at s = 0. Writes the (unnormalised) tangent to out[0:3]; returns the number of tangents
    that contributed."""
    ox, oy, oz = _unit(ox, oy, oz)
    W0 = w0
    cnt = 1 if w0 > 0.0 else 0
    Stx, Sty, Stz = t0x * w0, t0y * w0, t0z * w0
    Ws = 0.0
    Wss = 0.0
    Sx = 0.0
    Sy = 0.0
    Sz = 0.0
    for j in range(n):
        wj = wt[j]
        if wj > 0.0:
            s = ddx[j] * ox + ddy[j] * oy + ddz[j] * oz
            ws = wj * s
            W0 += wj
            cnt += 1
            Ws += ws
            Wss += ws * s
            Stx += wj * tx[j]
            Sty += wj * ty[j]
            Stz += wj * tz[j]
            Sx += ws * tx[j]
            Sy += ws * ty[j]
            Sz += ws * tz[j]
    den = W0 * Wss - Ws * Ws
    if den > 1e-6 * W0 * Wss:
        out[0] = Wss * Stx - Ws * Sx
        out[1] = Wss * Sty - Ws * Sy
        out[2] = Wss * Stz - Ws * Sz
    else:
        out[0] = Stx
        out[1] = Sty
        out[2] = Stz
    return cnt


@njit(**_JIT)
def separable_rows(G, E, r0, r1, m, k, md2, gx, gy, gz, iL, T, PR, N, OK):
    """Separable normals of the real grid rows [r0, r1) (grid rows r0 + m …) from the row
    tangents ``T``/``PR`` (:func:`row_tangents`, needed on rows r0 … r1 + 2m): across curves
    through the neighbouring profiles' points at the centre's along-profile coordinate (linear
    interpolation, ``MATCH_NEWTON`` Newton steps beyond half a pixel), then the two
    precision-weighted regressions. Writes ``N`` (3, rows, cols) float32 (unnormalised) and
    ``OK`` (rows, cols) bool (enough support; else the caller's 2-D fallback)."""
    C = G.shape[2]
    n_cols = C - 2 * k
    na = 2 * m
    # per-row buffers: across tangents and their precision-weights of every column
    TC = np.zeros((3, C))
    WC = np.zeros(C)
    # matched neighbours of every column: t (3), weight, d (3)
    MT = np.zeros((C, na, 7))
    qx = np.empty(na)
    qy = np.empty(na)
    qz = np.empty(na)
    qw = np.empty(na)
    qo = np.empty(na)
    qp = np.empty(na)
    rtx = np.empty(2 * k)
    rty = np.empty(2 * k)
    rtz = np.empty(2 * k)
    rw = np.empty(2 * k)
    rdx = np.empty(2 * k)
    rdy = np.empty(2 * k)
    rdz = np.empty(2 * k)
    ttx = np.empty(na)
    tty = np.empty(na)
    ttz = np.empty(na)
    tw = np.empty(na)
    out = np.empty(3)
    ta = np.empty(3)
    tb = np.empty(3)
    for rr in range(r0, r1):
        r = rr + m
        for c in range(C):
            TC[0, c] = 0.0
            TC[1, c] = 0.0
            TC[2, c] = 0.0
            WC[c] = 0.0
        # pass 1: matched across neighbours and the across tangent of every column
        for c in range(k, C - k):
            if not E[r, c]:
                continue
            x0, y0, z0 = G[0, r, c], G[1, r, c], G[2, r, c]
            okt = PR[r, c] > 0.0
            tcx, tcy, tcz = T[0, r, c], T[1, r, c], T[2, r, c]
            j = 0
            for dp in range(-m, m + 1):
                if dp == 0:
                    continue
                pr = r + dp
                qo[j] = dp
                qw[j] = 0.0
                qp[j] = 0.0
                MT[c, j, 0] = 0.0
                MT[c, j, 1] = 0.0
                MT[c, j, 2] = 0.0
                c0 = c
                c1 = c
                f = 0.0
                uu = 0.0
                st = 1.0
                delta = 0.0
                ok = okt and E[pr, c] and E[pr, c + 1] and E[pr, c - 1]
                if ok:
                    u = ((G[0, pr, c] - x0) * tcx + (G[1, pr, c] - y0) * tcy
                         + (G[2, pr, c] - z0) * tcz)
                    st = 0.5 * ((G[0, pr, c + 1] - G[0, pr, c - 1]) * tcx
                                + (G[1, pr, c + 1] - G[1, pr, c - 1]) * tcy
                                + (G[2, pr, c + 1] - G[2, pr, c - 1]) * tcz)
                    delta = -u / st
                    ok = abs(delta) <= n_cols           # False for NaN
                if ok:
                    if abs(delta) < 0.5:
                        c0 = c
                        c1 = c + 1 if delta >= 0.0 else c - 1
                        f = abs(delta)
                    else:
                        dl = delta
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
                        if ok:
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
                if ok:
                    ex = G[0, pr, c0] + (G[0, pr, c1] - G[0, pr, c0]) * f - x0
                    ey = G[1, pr, c0] + (G[1, pr, c1] - G[1, pr, c0]) * f - y0
                    ez = G[2, pr, c0] + (G[2, pr, c1] - G[2, pr, c0]) * f - z0
                    if ex * ex + ey * ey + ez * ez <= md2:
                        qx[j] = ex
                        qy[j] = ey
                        qz[j] = ez
                        qw[j] = 1.0
                        p0 = PR[pr, c0]
                        p1 = PR[pr, c1]
                        if p0 > 0.0 and p1 > 0.0:
                            qp[j] = p0 + (p1 - p0) * f
                        MT[c, j, 0] = T[0, pr, c0] + (T[0, pr, c1] - T[0, pr, c0]) * f
                        MT[c, j, 1] = T[1, pr, c0] + (T[1, pr, c1] - T[1, pr, c0]) * f
                        MT[c, j, 2] = T[2, pr, c0] + (T[2, pr, c1] - T[2, pr, c0]) * f
                if qw[j] == 0.0:
                    qx[j] = 0.0
                    qy[j] = 0.0
                    qz[j] = 0.0
                MT[c, j, 3] = qp[j] * qw[j]
                MT[c, j, 4] = qx[j]
                MT[c, j, 5] = qy[j]
                MT[c, j, 6] = qz[j]
                j += 1
            p = _tangent_fit(qx, qy, qz, qw, qo, na, gx, gy, gz, False, iL, 3.0, out)
            TC[0, c] = out[0]
            TC[1, c] = out[1]
            TC[2, c] = out[2]
            WC[c] = p
        # pass 2: the two regressions and the normal
        for c in range(k, C - k):
            cc = c - k
            OK[rr, cc] = False
            if not E[r, c]:
                continue
            # the ±k neighbours along the profile (distance-gated): their across tangents
            _row_neighbours(G, E, r, c, k, md2, rdx, rdy, rdz, rw)
            bx, by, bz = TC[0, c], TC[1, c], TC[2, c]
            j = 0
            for dc in range(-k, k + 1):
                if dc == 0:
                    continue
                wr = rw[j]
                wj = wr * WC[c + dc]
                rw[j] = wj
                rtx[j] = TC[0, c + dc]
                rty[j] = TC[1, c + dc]
                rtz[j] = TC[2, c + dc]
                rdx[j] *= wr
                rdy[j] *= wr
                rdz[j] *= wr
                bx += rtx[j] * wj
                by += rty[j] * wj
                bz += rtz[j] * wj
                j += 1
            for j in range(na):
                ttx[j] = MT[c, j, 0]
                tty[j] = MT[c, j, 1]
                ttz[j] = MT[c, j, 2]
                tw[j] = MT[c, j, 3]
                qx[j] = MT[c, j, 4]
                qy[j] = MT[c, j, 5]
                qz[j] = MT[c, j, 6]
            n_a = _regress(T[0, r, c], T[1, r, c], T[2, r, c], PR[r, c], ttx, tty, ttz, tw,
                           qx, qy, qz, na, bx, by, bz, ta)
            n_b = _regress(TC[0, c], TC[1, c], TC[2, c], WC[c], rtx, rty, rtz, rw,
                           rdx, rdy, rdz, 2 * k, ta[0], ta[1], ta[2], tb)
            N[0, rr, cc] = ta[1] * tb[2] - ta[2] * tb[1]
            N[1, rr, cc] = ta[2] * tb[0] - ta[0] * tb[2]
            N[2, rr, cc] = ta[0] * tb[1] - ta[1] * tb[0]
            OK[rr, cc] = n_a >= SEP_MIN_ROWS and n_b >= SEP_MIN_COLS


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
    """Mirrored-pair slopes of the cell (normals._window_kernel): ``ab[0:3]`` = a (along the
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
    the window in grid coordinates (normals._quadratic_slopes, the one-sided windows): ``ab``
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
    the window (normals._window_refit / _heightfield_refine) → ``out`` (3): the refined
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
    # moment sums of the quadratic height fit h ~ (1, u, v, u², uv, v²) (normals._add_moments)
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
    """normals._dense_grid's scatter: ``G[:, r + m, c + k] = P − o`` (float32) and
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
