"""The ROS 2 message types the bags carry, as a small rosbags typestore, and rosbags'
PointCloud2 deserialiser with its tolerance of rmw's trailing padding.

``rosbags.typesys.get_typestore(Stores.ROS2_JAZZY)`` imports the definitions of every Jazzy
message type (~0.12 s CPU of every start-up of ``iabc compensate``); the bags of this
package use five of them. :func:`typestore` registers only those five, from the Jazzy
store's own field definitions (:data:`FIELDDEFS`, a copy that ``test/io/test_rostypes.py``
holds equal to rosbags' ``ros2_jazzy.FIELDDEFS``): the same deserialisers, message
classes' fields, message definitions and RIHS01 hashes (what a bag's metadata records).
"""

from __future__ import annotations

import functools
import struct
from typing import Any

from ..core.errors import BagError

__all__ = ["POINTCLOUD2", "JOINTSTATE", "TYPE_NAMES", "fielddefs", "typestore",
           "deserialize_cloud"]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
JOINTSTATE = "sensor_msgs/msg/JointState"
#: the message types of the bags (and what they are made of)
TYPE_NAMES = ("builtin_interfaces/msg/Time", "std_msgs/msg/Header",
              "sensor_msgs/msg/PointField", POINTCLOUD2, JOINTSTATE)


def fielddefs() -> dict[str, Any]:
    """The rosbags field definitions (``Typesdict``) of :data:`TYPE_NAMES`, as in
    ``rosbags.typesys.stores.ros2_jazzy.FIELDDEFS``."""
    # rosbags, imported when a bag is opened
    from rosbags.interfaces import Nodetype as N

    base = N.BASE
    u8, u32 = (base, ("uint8", 0)), (base, ("uint32", 0))
    string, boolean = (base, ("string", 0)), (base, ("bool", 0))
    f64s = (N.SEQUENCE, ((base, ("float64", 0)), 0))
    header = ("header", (N.NAME, "std_msgs/msg/Header"))
    kinds = ("INT8", "UINT8", "INT16", "UINT16", "INT32", "UINT32", "FLOAT32", "FLOAT64")
    return {
        "builtin_interfaces/msg/Time": (
            [], [("sec", (base, ("int32", 0))), ("nanosec", u32)]),
        "std_msgs/msg/Header": (
            [], [("stamp", (N.NAME, "builtin_interfaces/msg/Time")), ("frame_id", string)]),
        "sensor_msgs/msg/PointField": (
            [(k, "uint8", i) for i, k in enumerate(kinds, start=1)],
            [("name", string), ("offset", u32), ("datatype", u8), ("count", u32)]),
        POINTCLOUD2: (
            [], [header, ("height", u32), ("width", u32),
                 ("fields", (N.SEQUENCE, ((N.NAME, "sensor_msgs/msg/PointField"), 0))),
                 ("is_bigendian", boolean), ("point_step", u32), ("row_step", u32),
                 ("data", (N.SEQUENCE, (u8, 0))), ("is_dense", boolean)]),
        JOINTSTATE: (
            [], [header, ("name", (N.SEQUENCE, (string, 0))), ("position", f64s),
                 ("velocity", f64s), ("effort", f64s)]),
    }


@functools.cache
def typestore() -> Any:
    """A rosbags typestore with the Jazzy definitions of :data:`TYPE_NAMES` only (built once)."""
    from rosbags.typesys import Stores, get_typestore  # rosbags, imported when needed

    ts = get_typestore(Stores.EMPTY)
    ts.register(fielddefs())
    return ts


def deserialize_cloud(raw: bytes | memoryview) -> Any:
    """Deserialise a PointCloud2 with rosbags, tolerating the trailing padding rmw may add."""
    from rosbags.serde import SerdeError  # rosbags, imported when a bag is read

    ts = typestore()
    try:
        return ts.deserialize_cdr(raw, POINTCLOUD2)
    except SerdeError as exc:
        if "size mismatch" not in str(exc):
            raise BagError(f"cannot deserialise PointCloud2: {exc}") from None
    msgdef = ts.get_msgdef(POINTCLOUD2)
    func = msgdef.deserialize_cdr_le if raw[1] else msgdef.deserialize_cdr_be
    try:
        return func(memoryview(raw)[4:], 0, msgdef.cls, ts)[0]
    except (struct.error, ValueError, UnicodeDecodeError) as exc:
        raise BagError(f"cannot deserialise PointCloud2: {exc}") from None
