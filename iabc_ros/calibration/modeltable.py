"""The error model tabulated on a regular 4-D grid, interpolated multilinearly (fast Algorithm 2).

After calibration the Kernel-2 winner (any estimator: ``predict((N, 4)) -> (N, 2)`` mm) is
evaluated once on a regular grid over its trained feature ranges ``(x_s, d_SZ, α, β)``;
at run time :meth:`ModelTable.predict` interpolates the grid multilinearly (16 table
values per point, vectorised numpy in float32, chunked to stay in cache). Prediction then
costs ~0.1 µs per point whatever the winning model is (a 300-tree HistGradientBoosting
model costs ~20 µs per point on one thread).

Ray-constrained models (:class:`iabc_ros.calibration.automl.RayConstrainedRegressor`, the ``fast``
winners) predict dz_s and derive ``dx_s = −x_s / d_SZ · dz_s``; their table holds dz_s only
and the same formula is applied to the interpolated dz_s, so the table keeps the model's
physics exactly (one table instead of two). Other models get one table per target.

Out of range: the grid spans exactly the trained ranges; :meth:`predict` clamps features
to the grid (flat extrapolation). The out-of-range *policy* (clip / zero / nan,
``max_angle``) is applied by :func:`iabc_ros.compensation.compensate.compensate_points` before any
prediction, so it is identical for the table and the raw model.

Accuracy (``tabulation_error``): table vs model on the training features; the default
grid (:data:`DEFAULT_SHAPE`) was chosen by measurement (docs/PERFORMANCE.md).

File format (``error_table.npz`` in the calibration directory, plain arrays, loaded with
``allow_pickle=False``; its sha256 is stored in ``calibration.yaml`` like the model's):
``schema`` (int), ``lo`` / ``hi`` (4,) float64 grid bounds (library units: mm, mm, rad,
rad), ``values`` (n0, n1, n2, n3, T) float32 (T = 1 ray / 2 generic, mm), ``ray`` (bool),
``x_col`` / ``d_col`` (int).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .support import pair_occupancy

__all__ = ["ModelTable", "tabulate_model", "tabulation_error", "fill_unseen_along_line",
           "fill_between_layers", "LAYER_BOX", "LAYER_MAX_GAP_MM",
           "DEFAULT_SHAPE", "TABLE_SCHEMA", "TableError", "UNSEEN_FILLS", "DEFAULT_UNSEEN_FILL",
           "UNSEEN_ALPHA_MAX", "UNSEEN_MIN_COUNT"]

#: grid points per feature (x_s, d_SZ, α, β); chosen by measurement (docs/PERFORMANCE.md)
DEFAULT_SHAPE = (64, 32, 24, 24)
TABLE_SCHEMA = 1
_CHUNK = 32768
#: what the table holds at (x_s, α) cells near normal incidence that the calibration did not
#: show (:func:`fill_unseen_along_line`): 'line' = interpolated along the laser line between
#: the cells it showed, 'layers' = that, then the nodes between the path's depth layers
#: interpolated along d_SZ (:func:`fill_between_layers`), 'model' = the model's own value;
#: chosen by measurement (docs/NO_HARM.md)
UNSEEN_FILLS = ("line", "layers", "model")
DEFAULT_UNSEEN_FILL = "layers"
#: |α| (rad) up to which unseen cells are filled: near normal incidence, where arcs across
#: the line show each α at a few places only and a real sensor's field is least smooth
UNSEEN_ALPHA_MAX = 0.2
#: a table cell (x_s, α) is seen with at least this many of the scan's points
UNSEEN_MIN_COUNT = 10
#: :func:`fill_between_layers`: a node has data with points within this many nodes in
#: (x_s, α, β) (a box centred on it, one node along d_SZ) ...
LAYER_BOX = (3, 3, 3)
#: ... and nodes between two such nodes of a d_SZ column are interpolated over gaps up to
#: this long (the path's depth layers are ~3 mm apart)
LAYER_MAX_GAP_MM = 4.0


class TableError(ValueError):
    """A table file or array that is not a valid model table."""


def _is_ray(model) -> tuple[bool, int, int]:
    """(ray-constrained?, x column, d column) of a model (duck-typed: no scikit-learn import)."""
    if getattr(model, "ray_constrained", False):
        return True, int(model.x_col), int(model.d_col)
    return False, 0, 1


@dataclass
class ModelTable:
    """A tabulated error model; ``predict(X (N, 4)) -> (N, 2)`` mm like the model itself.

    Attributes:
        lo, hi: (4,) grid bounds per feature (library units).
        values: (n0, n1, n2, n3, T) float32 grid values, mm (T = 1: dz_s of a ray model).
        ray: dx_s = −x_s / d_SZ · dz_s (columns ``x_col`` / ``d_col`` of X).
        info: free metadata (e.g. the measured tabulation error), not used for predicting.
    """

    lo: np.ndarray
    hi: np.ndarray
    values: np.ndarray
    ray: bool = False
    x_col: int = 0
    d_col: int = 1
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.lo = np.asarray(self.lo, dtype=np.float64).reshape(-1)
        self.hi = np.asarray(self.hi, dtype=np.float64).reshape(-1)
        v = np.asarray(self.values)
        if v.ndim == 4:
            v = v[..., None]
        if (v.ndim != 5 or self.lo.shape != (4,) or self.hi.shape != (4,)
                or v.shape[4] != (1 if self.ray else 2) or min(v.shape[:4]) < 2):
            raise TableError(f"model table: bad shapes (lo {self.lo.shape}, hi {self.hi.shape}, "
                             f"values {v.shape}, ray {self.ray})")
        if not (np.all(np.isfinite(self.lo)) and np.all(np.isfinite(self.hi))
                and np.all(self.hi > self.lo)):
            raise TableError("model table: bounds must be finite with hi > lo")
        v = np.ascontiguousarray(v, dtype=np.float32)
        if not np.all(np.isfinite(v)):
            raise TableError("model table: non-finite values")
        self.values = v
        self._prepare()

    # ------------------------------------------------------------------ layout
    @property
    def shape(self) -> tuple[int, int, int, int]:
        return tuple(int(s) for s in self.values.shape[:4])

    @property
    def n_targets(self) -> int:
        return int(self.values.shape[4])

    @property
    def nbytes(self) -> int:
        return int(self.values.nbytes + sum(p.nbytes for p in self._pairs))

    @property
    def scale(self) -> np.ndarray:
        """(4,) grid steps per feature unit, ``(shape − 1) / (hi − lo)``: the cell coordinate
        of feature d is ``(X[:, d] − lo[d]) · scale[d]`` (the compiled lookup's input)."""
        return self._scale

    def _prepare(self) -> None:
        n = self.shape
        self._scale = ((np.asarray(n, dtype=np.float64) - 1.0) / (self.hi - self.lo))
        # pairs along the last axis packed into one 8-byte element (complex64 = 2 x float32):
        # one gather fetches both values of a corner pair -> 8 gathers per point, not 16
        self._pairs = []
        for t in range(self.n_targets):
            v = self.values[..., t]
            pr = np.empty(n[:3] + (n[3], 2), dtype=np.float32)
            pr[..., 0] = v
            pr[..., :-1, 1] = v[..., 1:]
            pr[..., -1, 1] = v[..., -1]
            self._pairs.append(pr.reshape(-1).view(np.complex64))
        self._strides = np.array([n[1] * n[2] * n[3], n[2] * n[3], n[3], 1], dtype=np.int64)

    # ------------------------------------------------------------------ predict
    def predict(self, X: np.ndarray) -> np.ndarray:
        """Δ (N, 2) = (dx_s, dz_s) mm at the features X (N, 4), clamped to the grid."""
        X = np.asarray(X)
        if X.ndim != 2 or X.shape[1] != 4:
            raise ValueError(f"ModelTable.predict: X must be (N, 4), got {X.shape}")
        n = X.shape[0]
        out = np.empty((n, 2), dtype=np.float64)
        for s in range(0, n, _CHUNK):
            out[s:s + _CHUNK] = self._predict_chunk(X[s:s + _CHUNK])
        return out

    def _predict_chunk(self, X: np.ndarray) -> np.ndarray:
        m = X.shape[0]
        f32 = np.float32
        nmax = np.asarray(self.shape, dtype=np.float64) - 1.0
        base = np.zeros(m, dtype=np.int64)
        fr = []
        for d in range(4):
            t = (X[:, d] - self.lo[d]) * self._scale[d]
            np.clip(t, 0.0, nmax[d], out=t)
            i = np.minimum(t.astype(np.int64), int(nmax[d]) - 1 if d < 3 else int(nmax[d]))
            # (the last axis is read as (v[i], v[i+1]) pairs, so i = n-1 with w = 0 is fine)
            w = (t - i).astype(f32)
            base += i * self._strides[d]
            fr.append(w)
        w0, w1, w2, w3 = fr
        res = []
        offs = [(a * self._strides[0] + b * self._strides[1] + c * self._strides[2])
                for a in (0, 1) for b in (0, 1) for c in (0, 1)]
        for pr in self._pairs:
            acc = []
            for o in offs:
                g = pr[base + o] if o else pr[base]
                lo_, hi_ = g.real, g.imag
                acc.append(lo_ + w3 * (hi_ - lo_))          # along β
            # along α, d_SZ, x_s
            c = [acc[k] + w2 * (acc[k + 1] - acc[k]) for k in range(0, 8, 2)]
            c = [c[k] + w1 * (c[k + 1] - c[k]) for k in range(0, 4, 2)]
            res.append(c[0] + w0 * (c[1] - c[0]))
        out = np.empty((m, 2), dtype=np.float64)
        if self.ray:
            dz = res[0].astype(np.float64)
            d = np.asarray(X[:, self.d_col], dtype=np.float64)
            xs = np.asarray(X[:, self.x_col], dtype=np.float64)
            out[:, 0] = np.divide(-xs * dz, d, out=np.zeros_like(dz), where=d != 0.0)
            out[:, 1] = dz
        else:
            out[:, 0] = res[0]
            out[:, 1] = res[1]
        return out

    # ------------------------------------------------------------------ I/O
    def to_arrays(self) -> dict:
        return {"schema": np.int64(TABLE_SCHEMA), "lo": self.lo, "hi": self.hi,
                "values": self.values, "ray": np.bool_(self.ray), "x_col": np.int64(self.x_col),
                "d_col": np.int64(self.d_col)}

    def save(self, path: "str | os.PathLike") -> None:
        """Write the plain arrays (``np.savez``, no pickle) to ``path`` (fsync'ed)."""
        with open(path, "wb") as f:
            np.savez(f, **self.to_arrays())
            f.flush()
            os.fsync(f.fileno())

    @classmethod
    def load(cls, path: "str | os.PathLike") -> "ModelTable":
        """Read a table written by :meth:`save` (``allow_pickle=False``)."""
        try:
            with np.load(path, allow_pickle=False) as d:
                keys = set(d.files)
                need = {"schema", "lo", "hi", "values", "ray"}
                if not need <= keys:
                    raise TableError(f"model table {path}: missing arrays {sorted(need - keys)}")
                schema = int(d["schema"])
                if schema > TABLE_SCHEMA or schema < 1:
                    raise TableError(f"model table {path}: unsupported schema {schema}")
                return cls(d["lo"], d["hi"], d["values"], ray=bool(d["ray"]),
                           x_col=int(d["x_col"]) if "x_col" in keys else 0,
                           d_col=int(d["d_col"]) if "d_col" in keys else 1)
        except TableError:
            raise
        except Exception as e:  # noqa: BLE001 - zip / npy errors, object arrays refused
            raise TableError(f"model table {path} cannot be read ({type(e).__name__}: {e})"
                             .splitlines()[0]) from None


def tabulate_model(model: Any, ranges: np.ndarray, shape=DEFAULT_SHAPE, *,
                   chunk: int = 262144) -> ModelTable:
    """Evaluate ``model`` on a regular grid over ``ranges`` (4, 2) [min, max] per feature.

    A degenerate range (min == max) is widened by a tiny amount so the grid stays valid
    (the table is then constant along that feature, like the clipped model).
    """
    r = np.asarray(ranges, dtype=np.float64).reshape(4, 2)
    if not np.all(np.isfinite(r)):
        raise TableError("tabulate_model: ranges must be finite")
    lo = r[:, 0].copy()
    hi = r[:, 1].copy()
    flat = ~(hi > lo)
    hi[flat] = lo[flat] + np.maximum(1e-9, 1e-9 * np.abs(lo[flat]))
    shape = tuple(int(s) for s in shape)
    if len(shape) != 4 or min(shape) < 2:
        raise TableError(f"tabulate_model: shape must be 4 sizes >= 2, got {shape}")
    axes = [np.linspace(lo[d], hi[d], shape[d]) for d in range(4)]
    ray, xc, dc = _is_ray(model)
    n_cells = int(np.prod(shape))
    T = 1 if ray else 2
    vals = np.empty((n_cells, T), dtype=np.float32)
    # grid points in C order, generated chunk by chunk (no (n_cells, 4) float64 array)
    idx = np.arange(n_cells, dtype=np.int64)
    strides = [shape[1] * shape[2] * shape[3], shape[2] * shape[3], shape[3], 1]
    for s in range(0, n_cells, chunk):
        ii = idx[s:s + chunk]
        G = np.empty((ii.size, 4))
        for d in range(4):
            G[:, d] = axes[d][(ii // strides[d]) % shape[d]]
        if ray:
            dz = model.estimator_.predict(G)
            vals[s:s + ii.size, 0] = np.asarray(dz, dtype=np.float64).reshape(-1) * model.target_scale_
        else:
            vals[s:s + ii.size] = np.asarray(model.predict(G), dtype=np.float64).reshape(-1, 2)
    return ModelTable(lo, hi, vals.reshape(shape + (T,)), ray=ray, x_col=xc, d_col=dc,
                      info={"shape": list(shape)})


def tabulation_error(table: ModelTable, model: Any, X: np.ndarray) -> dict:
    """Table vs model at the features X (N, 4), clipped to the table's box: RMS and max of
    the 2-D difference, mm, and the RMS of each target."""
    X = np.asarray(X, dtype=np.float64).reshape(-1, 4)
    X = X[np.all(np.isfinite(X), axis=1)]
    Xc = np.clip(X, table.lo, table.hi)
    d = table.predict(Xc) - np.asarray(model.predict(Xc), dtype=np.float64).reshape(-1, 2)
    e = np.sqrt(np.sum(d * d, axis=1))
    return {"n": int(X.shape[0]), "rms_mm": float(np.sqrt(np.mean(e * e))) if e.size else 0.0,
            "max_mm": float(e.max()) if e.size else 0.0,
            "p99_mm": float(np.percentile(e, 99)) if e.size else 0.0,
            "rms_dx_mm": float(np.sqrt(np.mean(d[:, 0] ** 2))) if e.size else 0.0,
            "rms_dz_mm": float(np.sqrt(np.mean(d[:, 1] ** 2))) if e.size else 0.0}


def _nodes(table: ModelTable, axis: int) -> np.ndarray:
    """(n,) the table's node coordinates along ``axis``."""
    return np.linspace(table.lo[axis], table.hi[axis], table.shape[axis])


def _node_edges(table: ModelTable, axis: int) -> np.ndarray:
    """(n + 1,) edges half a grid step either side of the table's nodes along ``axis``."""
    n = table.shape[axis]
    step = 1.0 / table.scale[axis]
    return table.lo[axis] + (np.arange(n + 1) - 0.5) * step


def fill_unseen_along_line(table: ModelTable, x_s: np.ndarray, alpha: np.ndarray, *,
                           min_count: float = UNSEEN_MIN_COUNT,
                           alpha_max: float = UNSEEN_ALPHA_MAX) -> tuple[ModelTable, dict]:
    """The table with its values at unseen (x_s, α) cells interpolated along the laser line.

    A cell is a table node's neighbourhood in x_s and α (half a grid step each way, every
    d_SZ and β); it is *seen* when at least ``min_count`` calibration points fall in it.
    For each α node with |α| ≤ ``alpha_max`` and at least two seen cells, the values of
    the cells not seen are replaced by the linear interpolation along x_s of the seen
    cells' values (per d_SZ, β and target), and beyond the outermost seen cell by its
    value (the nearest correction the scan showed). A sphere scanned by arcs across the
    line shows α ≈ 0 only where its crown passes (a few places along the line); between
    them a model learnt at other angles carries structure the sphere never showed there,
    which on a real sensor's field makes plates seen head-on less flat (docs/NO_HARM.md).
    Where the scan covers the line (sweeps along it) only a few cells at its ends change.

    Args:
        table: the tabulated model (not modified).
        x_s, alpha: (N,) the calibration points' features (mm, rad).
        min_count: points per cell for it to count as seen (scale it with a subsample).
        alpha_max: |α| bound of the filled α nodes, rad.

    Returns:
        (table, info): a new :class:`ModelTable`; info ``{"cells": filled (x_s, α) cells,
        "of": cells with |α| ≤ alpha_max, "alpha_max", "min_count"}``.
    """
    x_s = np.asarray(x_s, dtype=np.float64).reshape(-1)
    alpha = np.asarray(alpha, dtype=np.float64).reshape(-1)
    if x_s.shape != alpha.shape:
        raise TableError(f"fill_unseen_along_line: x_s {x_s.shape} and alpha {alpha.shape} differ")
    n0, _, n2, _ = table.shape
    ok = np.isfinite(x_s) & np.isfinite(alpha)
    # a node's cell: half a grid step either side of it, in x_s and α
    counts, _ = pair_occupancy(x_s[ok], alpha[ok], _node_edges(table, 0), _node_edges(table, 2),
                               int(np.ceil(min_count)))
    seen = counts >= float(min_count)
    alpha_nodes = _nodes(table, 2)
    values = table.values.copy()
    filled = 0
    near = np.flatnonzero(np.abs(alpha_nodes) <= float(alpha_max))
    for ia in near:
        good = np.flatnonzero(seen[:, ia])
        if good.size < 2:
            continue
        bad = np.flatnonzero(~seen[:, ia])
        if bad.size == 0:
            continue
        # each unseen node as a blend of its two seen neighbours along x_s; beyond the
        # outermost seen node, that node's value
        right = np.clip(np.searchsorted(good, bad), 1, good.size - 1)
        g_lo, g_hi = good[right - 1], good[right]
        w = np.clip((bad - g_lo) / (g_hi - g_lo), 0.0, 1.0)
        sl = values[:, :, ia]                      # (n0, n1, n3, T) view
        sl[bad] = ((1.0 - w)[:, None, None, None] * sl[g_lo]
                   + w[:, None, None, None] * sl[g_hi]).astype(np.float32)
        filled += int(bad.size)
    info = {"cells": filled, "of": int(near.size * n0), "alpha_max": float(alpha_max),
            "min_count": float(min_count)}
    out = ModelTable(table.lo, table.hi, values, ray=table.ray, x_col=table.x_col,
                     d_col=table.d_col, info=dict(table.info))
    return out, info


def fill_between_layers(table: ModelTable, X: np.ndarray, *, min_count: float = UNSEEN_MIN_COUNT,
                        box: tuple[int, int, int] = LAYER_BOX,
                        max_gap_mm: float = LAYER_MAX_GAP_MM,
                        alpha_max: float | None = UNSEEN_ALPHA_MAX) -> tuple[ModelTable, dict]:
    """The table with its nodes between the calibration's depth layers interpolated along d_SZ.

    A path scans the sphere at a few depths; a surface between them (a face at d_SZ 85 mm
    between crowns at 83 and 86 mm) sees the model where it had no data at that (x_s, α, β),
    and boosted trees are a step there, at a depth set by the split. A node *has data* when
    at least ``min_count`` calibration points fall within ``box`` nodes around it in
    (x_s, α, β), at its own d_SZ node (half a grid step). In each d_SZ column (x_s, α, β
    fixed) the nodes without data that lie between two nodes with data at most
    ``max_gap_mm`` apart take the linear interpolation of those two along d_SZ (per target);
    nodes beyond the outermost ones with data, and longer gaps, keep the model's values.
    Only the columns near normal incidence (|α| ≤ ``alpha_max``) are filled, as in
    :func:`fill_unseen_along_line`: at larger angles the trees' values between the layers
    held better on a real sensor's table (docs/NO_HARM.md).

    Args:
        table: the tabulated model (not modified).
        X: (N, 4) the calibration points' features (x_s, d_SZ, α, β; mm, mm, rad, rad).
        min_count: points per box for a node to have data (scale it with a subsample).
        box: (bx, ba, bb) box size in nodes along x_s, α, β (odd).
        max_gap_mm: the longest d_SZ gap interpolated, mm.
        alpha_max: |α| bound of the filled columns, rad (None = every α).

    Returns:
        (table, info): a new :class:`ModelTable`; info ``{"nodes": interpolated nodes,
        "of": all nodes, "min_count", "max_gap_m", "alpha_max"}`` (SI, as calibration.yaml
        keeps it).
    """
    from scipy.ndimage import uniform_filter

    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 4:
        raise TableError(f"fill_between_layers: features must be (N, 4), got {X.shape}")
    n = table.shape
    X = X[np.all(np.isfinite(X), axis=1)]
    # the node of each point: half a grid step either side, the grid's edge nodes take the rest
    idx = tuple(np.clip(np.rint((X[:, d] - table.lo[d]) * table.scale[d]).astype(np.int64), 0, n[d] - 1)
                for d in range(4))
    counts = np.zeros(n, dtype=np.float64)
    np.add.at(counts, idx, 1.0)
    size = (int(box[0]), 1, int(box[1]), int(box[2]))
    counts = uniform_filter(counts, size, mode="constant") * float(np.prod(size))
    has = counts >= float(min_count) - 1e-9             # (n0, n1, n2, n3)
    j = np.arange(n[1]).reshape(1, -1, 1, 1)
    # per d_SZ column, the nearest node with data below and above each node (-1 / n1: none)
    below = np.maximum.accumulate(np.where(has, j, -1), axis=1)
    above = np.flip(np.minimum.accumulate(np.flip(np.where(has, j, n[1]), axis=1), axis=1), axis=1)
    step_mm = 1.0 / float(table.scale[1])
    gap = (above - below) * step_mm
    fill = (~has) & (below >= 0) & (above < n[1]) & (gap <= float(max_gap_mm) + 1e-9)
    if alpha_max is not None:
        alpha_nodes = _nodes(table, 2)
        fill &= (np.abs(alpha_nodes) <= float(alpha_max)).reshape(1, 1, -1, 1)
    values = table.values.copy()
    if fill.any():
        lo_i = np.where(fill, below, 0)[..., None]
        hi_i = np.where(fill, above, 0)[..., None]
        v_lo = np.take_along_axis(table.values, lo_i, axis=1)
        v_hi = np.take_along_axis(table.values, hi_i, axis=1)
        w = ((j - below) / np.maximum(above - below, 1))[..., None]
        blend = ((1.0 - w) * v_lo + w * v_hi).astype(np.float32)
        values = np.where(fill[..., None], blend, values).astype(np.float32)
    info = {"nodes": int(fill.sum()), "of": int(fill.size), "min_count": float(min_count),
            "max_gap_m": float(max_gap_mm) * 1e-3,
            "alpha_max": None if alpha_max is None else float(alpha_max)}
    out = ModelTable(table.lo, table.hi, values, ray=table.ray, x_col=table.x_col,
                     d_col=table.d_col, info=dict(table.info))
    return out, info
