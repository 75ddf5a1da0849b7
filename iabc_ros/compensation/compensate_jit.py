"""Compiled (Numba) per-point stages of Algorithm 2 with a tabulated model.

One loop over the points does steps 3–6 of :mod:`iabc_ros.compensation.compensate` — normal into S,
features (:func:`iabc_ros.calibration.features.features_from_normals`), the out-of-range policy
(``compensate._clip_features``), the multilinear table lookup
(:meth:`iabc_ros.calibration.modeltable.ModelTable.predict`) and the compensated forward model
(:func:`iabc_ros.core.geometry.lds_to_workpiece`) — without the (N, 4) temporaries of the NumPy
path (~470 → ~40 ns per point). The NumPy path stays the reference and the fallback
(Numba missing, ``IABC_NO_JIT=1``, a model that is not a table); the two agree to float32
rounding of the table (``test/test_compensate_jit.py``).
"""

from __future__ import annotations

import numpy as np

from ..core.jit import AVAILABLE, JIT_OPTIONS, njit

__all__ = ["AVAILABLE", "POLICY_CODES", "forward", "features_table_forward"]

#: policy names → the kernel's codes
POLICY_CODES = {"clip": 0, "zero": 1, "nan": 2}


@njit(**JIT_OPTIONS)
def forward(x_s, z_s, p, t, R, out):
    """The ideal forward model (paper Eq. 1) into ``out`` (N, 3): p + t + x_s R[:, 0] + z_s R[:, 2]."""
    for i in range(x_s.shape[0]):
        x = x_s[i]
        z = z_s[i]
        for j in range(3):
            out[i, j] = p[i, j] + t[j] + x * R[j, 0] + z * R[j, 2]


@njit(inline="always", **JIT_OPTIONS)
def _cell(x, lo, scale, nmax):
    """Grid cell index and fraction of one feature, clamped to the grid (ModelTable.predict)."""
    t = (x - lo) * scale
    if t < 0.0:
        t = 0.0
    if t > nmax:
        t = nmax
    i = int(t)
    if i > nmax - 1:
        i = int(nmax) - 1
    return i, t - i


@njit(inline="always", **JIT_OPTIONS)
def _table_value(values, tg, i0, i1, i2, i3, w0, w1, w2, w3):
    """Multilinear interpolation of target ``tg`` of the (n0, n1, n2, n3, T) table in the
    cell (i0..i3) at the fractions (w0..w3)."""
    acc = 0.0
    for a in range(2):
        wa = w0 if a else 1.0 - w0
        for b in range(2):
            wb = wa * (w1 if b else 1.0 - w1)
            for c in range(2):
                wc = wb * (w2 if c else 1.0 - w2)
                v0 = values[i0 + a, i1 + b, i2 + c, i3, tg]
                v1 = values[i0 + a, i1 + b, i2 + c, i3 + 1, tg]
                acc += wc * (v0 + w3 * (v1 - v0))
    return acc


@njit(**JIT_OPTIONS)
def features_table_forward(x_s, z_s, p, n_W, t, R, z_l, fr, has_fr, policy, max_angle, has_ma,
                           lo, scale, nmax, values, ray, x_col, d_col,
                           P_out, X_out, delta_out, oor_out, nonormal_out):
    """Steps 3–6 of Algorithm 2 per point (see the module docstring). ``fr`` (4, 2) trained
    ranges (``has_fr``), ``policy`` a :data:`POLICY_CODES` value, ``max_angle`` (``has_ma``).
    Writes P_W (N, 3; NaN where the 'nan' policy drops), the features as predicted (N, 4;
    NaN where there is no normal), Δ (N, 2), out-of-range and no-normal masks."""
    Xi = np.empty(4)
    for i in range(x_s.shape[0]):
        x = x_s[i]
        z = z_s[i]
        nx = R[0, 0] * n_W[i, 0] + R[1, 0] * n_W[i, 1] + R[2, 0] * n_W[i, 2]
        ny = R[0, 1] * n_W[i, 0] + R[1, 1] * n_W[i, 1] + R[2, 1] * n_W[i, 2]
        nz = R[0, 2] * n_W[i, 0] + R[1, 2] * n_W[i, 1] + R[2, 2] * n_W[i, 2]
        Ix = -x
        Iz = z_l - z
        dot = Ix * nx + Iz * nz
        if dot < 0.0:
            nx, ny, nz, dot = -nx, -ny, -nz, -dot
        Xi[0] = x
        Xi[1] = Iz
        Xi[2] = np.arctan2(Iz * nx - Ix * nz, dot)
        Xi[3] = np.arctan2(-ny, nz)
        finite = True
        for d in range(4):
            if not np.isfinite(Xi[d]):
                finite = False
        oor = not finite
        if finite:
            # out of range on the unclipped features, then clipped ('clip')
            if has_fr:
                for d in range(4):
                    if Xi[d] < fr[d, 0] or Xi[d] > fr[d, 1]:
                        oor = True
            if has_ma and (abs(Xi[2]) > max_angle or abs(Xi[3]) > max_angle):
                oor = True
            if policy == 0:
                if has_fr:
                    for d in range(4):
                        Xi[d] = min(max(Xi[d], fr[d, 0]), fr[d, 1])
                if has_ma:
                    for d in range(2, 4):
                        Xi[d] = min(max(Xi[d], -max_angle), max_angle)
        oor_out[i] = oor
        nonormal_out[i] = not finite
        predict = finite if policy == 0 else not oor
        dx = 0.0
        dz = 0.0
        if predict:
            i0, w0 = _cell(Xi[0], lo[0], scale[0], nmax[0])
            i1, w1 = _cell(Xi[1], lo[1], scale[1], nmax[1])
            i2, w2 = _cell(Xi[2], lo[2], scale[2], nmax[2])
            i3, w3 = _cell(Xi[3], lo[3], scale[3], nmax[3])
            v = _table_value(values, 0, i0, i1, i2, i3, w0, w1, w2, w3)
            if ray:
                dz = v
                dd = Xi[d_col]
                dx = -Xi[x_col] * dz / dd if dd != 0.0 else 0.0
            else:
                dx = v
                dz = _table_value(values, 1, i0, i1, i2, i3, w0, w1, w2, w3)
        delta_out[i, 0] = dx
        delta_out[i, 1] = dz
        for d in range(4):
            X_out[i, d] = Xi[d] if finite else np.nan
        if policy == 2 and oor:
            for j in range(3):
                P_out[i, j] = np.nan
        else:
            xc = x + dx
            zc = z + dz
            for j in range(3):
                P_out[i, j] = p[i, j] + t[j] + xc * R[j, 0] + zc * R[j, 2]
