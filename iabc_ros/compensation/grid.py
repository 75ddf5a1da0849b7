"""The dense (profile × pixel) grid of an organised scan, shared by the dense 2-D path
(:mod:`iabc_ros.compensation.normals_dense`) and the separable path
(:mod:`iabc_ros.compensation.normals_separable`).

Layout: ``G`` (3, rows + 2m, cols + 2k) float32 coordinates relative to an origin near the
scan, one row per profile (``profile_index − min``), one column per pixel (``pixel − min``),
padded by m rows and k columns on each side; empty cells hold :data:`EMPTY`. ``E``
(rows + 2m, cols + 2k) bool, True where a point exists (the compiled path's scatter).
``r``, ``c`` (N,): each point's (row, col) in the unpadded grid (add m, k for ``G``).
"""

from __future__ import annotations

import numpy as np

from . import normals_jit as _jit

__all__ = ["EMPTY", "dense_grid", "dense_grid_jit"]

#: sentinel coordinate of an empty grid cell (float32): every distance gate fails on it
EMPTY = np.float32(1e6)


def dense_grid(P: np.ndarray, prof: np.ndarray, pix: np.ndarray, m: int, k: int):
    """Padded dense (3, rows, cols) float32 grid of the points ``P`` (N, 3) relative to their
    mean (empty cells = :data:`EMPTY`), and each point's (row, col) in the unpadded grid.
    Returns G (3, n_rows + 2m, n_cols + 2k), r (N,), c (N,), n_rows, n_cols."""
    o = P.mean(axis=0)
    r = prof - int(prof.min())
    c = pix - int(pix.min())
    n_rows, n_cols = int(r.max()) + 1, int(c.max()) + 1
    G = np.full((3, n_rows + 2 * m, n_cols + 2 * k), EMPTY, dtype=np.float32)
    for i in range(3):
        G[i, r + m, c + k] = P[:, i] - o[i]
    return G, r, c, n_rows, n_cols


def dense_grid_jit(P: np.ndarray, prof: np.ndarray, pix: np.ndarray, m: int, k: int,
                   origin: np.ndarray | None = None):
    """:func:`dense_grid`'s layout with the compiled scatter, plus the existence mask E of
    the padded grid; the origin is the mean of a strided sample (float32 coordinates relative
    to it, so the grid differs from :func:`dense_grid`'s by rounding only; ``origin``
    replaces it: the one of a larger scan these points are a window of). Returns G, E
    (n_rows + 2m, n_cols + 2k) bool, r, c, n_rows, n_cols."""
    o = (P[:: max(1, P.shape[0] // 4096)].mean(axis=0) if origin is None   # any origin near
         else np.asarray(origin, dtype=np.float64))                         # the scan will do
    p0, c0 = int(prof.min()), int(pix.min())
    r = prof - p0
    c = pix - c0
    n_rows, n_cols = int(prof.max()) - p0 + 1, int(pix.max()) - c0 + 1
    G = np.full((3, n_rows + 2 * m, n_cols + 2 * k), EMPTY, dtype=np.float32)
    E = np.zeros(G.shape[1:], bool)
    _jit.fill_grid(np.ascontiguousarray(P), r, c, m, k, o, G, E)
    return G, E, r, c, n_rows, n_cols
