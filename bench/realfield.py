"""A real LJ-V7060 error table as a simulator error field — bench code only.

``/work/shared/data/lds_error_field_ljv7060.npz`` (see ``data/README.md`` next to it) is data
from another project: it is never committed, never read by the tests and never needed by
the package. Bench scripts use it through :func:`load_real_field` when the file exists and
skip the real-table rows otherwise.

The field is the table's (dx, dz) interpolated linearly on its regular 4-D grid
(``scipy.interpolate.RegularGridInterpolator``) with the features clipped to the grid's box
(flat beyond it). Convention as every ErrorField: true point = measured point + Δ.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from iabc_ros.sim.errorfield import ErrorField

#: where the table lives on the project's machines (override with IABC_REAL_FIELD)
DEFAULT_PATH = os.environ.get("IABC_REAL_FIELD", "/work/shared/data/lds_error_field_ljv7060.npz")


class TableField(ErrorField):
    """Δ(x_s, d_SZ, α, β) from a regular-grid table, linear interpolation, clipped at the box."""

    kind = "table"

    def __init__(self, path: str) -> None:
        from scipy.interpolate import RegularGridInterpolator

        self.path = str(path)
        with np.load(self.path, allow_pickle=False) as d:
            axes = tuple(np.asarray(d[k], dtype=np.float64) for k in ("x_s", "dsz", "alpha", "beta"))
            dx = np.asarray(d["dx"], dtype=np.float64)
            dz = np.asarray(d["dz"], dtype=np.float64)
        self.lo = np.array([a[0] for a in axes])
        self.hi = np.array([a[-1] for a in axes])
        self._dx = RegularGridInterpolator(axes, dx, method="linear")
        self._dz = RegularGridInterpolator(axes, dz, method="linear")

    def delta(self, x_s, dsz, alpha, beta):
        x_s, dsz, alpha, beta = self._broadcast(x_s, dsz, alpha, beta)
        shape = x_s.shape
        X = np.column_stack([v.ravel() for v in (x_s, dsz, alpha, beta)])
        X = np.clip(X, self.lo, self.hi)
        out_x = np.empty(X.shape[0])
        out_z = np.empty(X.shape[0])
        for s in range(0, X.shape[0], 200_000):
            out_x[s:s + 200_000] = self._dx(X[s:s + 200_000])
            out_z[s:s + 200_000] = self._dz(X[s:s + 200_000])
        return out_x.reshape(shape), out_z.reshape(shape)

    def to_dict(self) -> dict[str, Any]:
        # a reference to the file, never its content
        return {"kind": self.kind, "path": self.path}


def load_real_field(path: str | None = None) -> TableField | None:
    """The real table as an ErrorField, or None when the file is not there."""
    p = path or DEFAULT_PATH
    if not os.path.isfile(p):
        return None
    return TableField(p)
