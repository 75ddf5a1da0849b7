"""The X, Y, Z axes in a sensor_msgs/JointState: which entries of ``name``/``position`` they are.

One policy for the bag reader, the live buffers and the nodes: each configured axis must
appear exactly once among the message's names (any order; other joints are ignored), and a
message must carry one position per name.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..core.errors import BagError

__all__ = ["AxisError", "AxisMapper", "check_axis_names"]


class AxisError(BagError):
    """A JointState does not name the configured axes (once each)."""


def check_axis_names(axis_names: Sequence[str]) -> tuple[str, str, str]:
    """The three axis names as a tuple of str; AxisError unless 3 different non-empty names."""
    names = tuple(str(a) for a in axis_names)
    if len(names) != 3 or len(set(names)) != 3 or not all(names):
        raise AxisError(f"axis_names must be 3 different joints (X, Y, Z), got {list(names)}")
    return names  # type: ignore[return-value]


class AxisMapper:
    """Index of the X, Y, Z axes in a JointState's ``name`` list (cached per name list).

    Args:
        axis_names: the joint names of the X, Y, Z axes.
        topic: named in the error messages (e.g. ``/axes/joint_states``), if given.
        extra: further joints read after X, Y, Z (e.g. the rotary table's axis), each
            required exactly once like the axes; :meth:`positions` returns them after
            x, y, z, in the message's unit (a rotary joint: radians).
    """

    def __init__(self, axis_names: Sequence[str], topic: str | None = None,
                 extra: Sequence[str] = ()) -> None:
        self.axis_names = check_axis_names(axis_names)
        self.extra = tuple(str(e) for e in extra)
        if any(not e or e in self.axis_names for e in self.extra) or \
                len(set(self.extra)) != len(self.extra):
            raise AxisError(f"extra joints {list(self.extra)} must be non-empty, different "
                            f"and none of the axes {list(self.axis_names)}")
        self.topic = topic
        self._cache: dict[tuple[str, ...], np.ndarray] = {}

    def index(self, names: Sequence[str]) -> np.ndarray:
        """(3 + len(extra),) intp positions of the X, Y, Z axes (then the extra joints) in
        ``names``."""
        key = tuple(names)
        idx = self._cache.get(key)
        if idx is not None:
            return idx
        on = f" on {self.topic}" if self.topic else ""
        out = []
        for q, a in enumerate(self.axis_names + self.extra):
            hits = [i for i, n in enumerate(key) if n == a]
            if not hits:
                have = ", ".join(repr(n) for n in key) or "none"
                what = ("axis", "axis_names") if q < 3 else ("joint", "rotary_axis")
                raise AxisError(f"{what[0]} '{a}' is not among the JointState names{on} "
                                f"(names: {have}); set {what[1]}")
            if len(hits) > 1:
                raise AxisError(f"JointState{on} names the joint '{a}' {len(hits)} times")
            out.append(hits[0])
        idx = np.array(out, dtype=np.intp)
        if len(self._cache) < 64:
            self._cache[key] = idx
        return idx

    def check_count(self, names: Sequence[str], position: Sequence[float]) -> None:
        """AxisError unless there is one position per name."""
        if len(position) != len(names):
            on = f" on {self.topic}" if self.topic else ""
            raise AxisError(f"JointState{on} has {len(names)} names but {len(position)} "
                            "positions")

    def positions(self, names: Sequence[str], position: Sequence[float]) -> tuple:
        """(x, y, z) float metres of the configured axes (then the extra joints); AxisError
        if absent / short."""
        idx = self.index(names)
        self.check_count(names, position)
        return tuple(float(position[i]) for i in idx)
