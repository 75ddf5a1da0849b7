"""The metre check of the input topics (REP 103): millimetres on a metre topic are refused.

A laser-line sensor sees less than a metre, and a Cartesian cell's axes travel less than
ten: a profile whose median |(x, z)| exceeds :data:`PROFILE_UNITS_LIMIT_M`, or an axis
position beyond :data:`AXIS_UNITS_LIMIT_M`, was published in millimetres. The bag reader,
the live buffers and the nodes apply the same limits and say the same thing.
"""

from __future__ import annotations

import numpy as np

from ..core.errors import InputUnitsError

__all__ = ["PROFILE_UNITS_LIMIT_M", "AXIS_UNITS_LIMIT_M", "check_profile_units",
           "check_axis_units"]

#: median |(x_s, z_s)| above this (metres) means the profile topic carries millimetres
PROFILE_UNITS_LIMIT_M = 1.0
#: any |axis position| above this (metres) means the encoder topic carries millimetres
AXIS_UNITS_LIMIT_M = 10.0


def check_profile_units(x_m: np.ndarray, z_m: np.ndarray, topic: str) -> None:
    """InputUnitsError if the (N,) profile points (metres) look like millimetres.

    The median is taken over at most ~1 M points (a regular subsample)."""
    if x_m.shape[0] == 0:
        return
    step = max(1, x_m.shape[0] // 1_000_000)
    med = float(np.median(np.hypot(x_m[::step], z_m[::step])))
    if med > PROFILE_UNITS_LIMIT_M:
        raise InputUnitsError(
            f"profile points on {topic} look like millimetres (median |(x, z)| = {med:.4g}, "
            f"a laser-line sensor sees < {PROFILE_UNITS_LIMIT_M:g} m); PointCloud2 must be "
            "in metres (REP 103): scale the driver output by 0.001"
        )


def check_axis_units(pos_m: np.ndarray, topic: str) -> None:
    """InputUnitsError if any (M, 3) axis position (metres) looks like millimetres."""
    big = float(np.max(np.abs(pos_m))) if pos_m.size else 0.0
    if big > AXIS_UNITS_LIMIT_M:
        raise InputUnitsError(
            f"axis positions on {topic} look like millimetres (|position| up to {big:.4g}, "
            f"more than {AXIS_UNITS_LIMIT_M:g} m); JointState must be in metres (REP 103): "
            "scale the encoder output by 0.001"
        )
