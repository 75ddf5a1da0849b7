"""PointCloud2 parsing (laser profiles in) and building (compensated points out).

Duck-typed: works on any object with the ``sensor_msgs/msg/PointCloud2`` attributes
(``height width fields[name offset datatype count] is_bigendian point_step row_step data
header.stamp.sec/.nanosec header.frame_id``), i.e. rosbags message objects (``data`` is a
numpy uint8 array) and rclpy messages (``data`` is ``array.array('B')`` or bytes).

Values stay in metres here (the ROS side); :mod:`iabc_ros.io.bag` and the nodes convert to
millimetres once. Parsing is vectorised: every field is a strided numpy view of the data
buffer, there is no Python loop over points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import numpy as np

from ..core.errors import CloudError

__all__ = [
    "FLOAT32",
    "FLOAT64",
    "DATATYPE_NAMES",
    "FieldSpec",
    "CloudLayout",
    "XYZ32_LAYOUT",
    "ParsedProfile",
    "parse_profile",
    "parse_xyz",
    "stamp_to_ns",
    "ns_to_stamp",
    "build_cloud_fields_xyz32",
    "make_xyz_cloud_bytes",
    "xyz_cloud_kwargs",
]

#: ``sensor_msgs/msg/PointField`` datatype constants.
DATATYPE_NAMES: dict[int, str] = {
    1: "INT8",
    2: "UINT8",
    3: "INT16",
    4: "UINT16",
    5: "INT32",
    6: "UINT32",
    7: "FLOAT32",
    8: "FLOAT64",
}
FLOAT32 = 7
FLOAT64 = 8
_FLOAT_SIZES = {FLOAT32: 4, FLOAT64: 8}
_DATATYPE_SIZES = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}
_MAX_POINTS = 2**31 - 1  # pixel indices are int32


class FieldSpec(NamedTuple):
    """One ``sensor_msgs/msg/PointField`` (name, byte offset, datatype constant, count)."""

    name: str
    offset: int
    datatype: int
    count: int


@dataclass(frozen=True)
class CloudLayout:
    """Byte layout of a point cloud built by this package.

    Attributes:
        point_step: bytes per point.
        fields: the PointFields, in offset order.
        is_bigendian: byte order of the field values.
    """

    point_step: int
    fields: tuple[FieldSpec, ...]
    is_bigendian: bool = False


#: The ``/iabc/points`` layout: x, y, z float32 metres, little-endian, 12 bytes per point.
XYZ32_LAYOUT = CloudLayout(
    point_step=12,
    fields=(
        FieldSpec("x", 0, FLOAT32, 1),
        FieldSpec("y", 4, FLOAT32, 1),
        FieldSpec("z", 8, FLOAT32, 1),
    ),
    is_bigendian=False,
)


@dataclass
class ParsedProfile:
    """The valid points of one laser profile, in the sensor frame, metres.

    Attributes:
        x_m, z_m: (n,) float64 coordinates of the valid points (finite x and z), metres.
        pixel: (n,) int32 flat index of each valid point in the cloud (row*width + col).
        height, width: shape of the PointCloud2 (an unorganised cloud has height 1).
        stamp_ns: header stamp, int nanoseconds.
        frame_id: header frame id.
    """

    x_m: np.ndarray
    z_m: np.ndarray
    pixel: np.ndarray
    height: int
    width: int
    stamp_ns: int
    frame_id: str

    @property
    def n_points(self) -> int:
        """Number of valid points."""
        return int(self.pixel.shape[0])

    @property
    def n_invalid(self) -> int:
        """Number of points dropped because x or z was NaN or ±Inf."""
        return self.height * self.width - self.n_points


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time``-like object (``.sec``, ``.nanosec``) -> int ns."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> tuple[int, int]:
    """int ns -> (sec, nanosec) with 0 <= nanosec < 1e9 (floor division, also for t < 0)."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return sec, nanosec


def _as_uint8(data: Any) -> np.ndarray:
    """A flat uint8 view (no copy where possible) of bytes / array.array / ndarray / list."""
    if isinstance(data, np.ndarray):
        arr = np.ascontiguousarray(data)
        return arr.view(np.uint8).reshape(-1)
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError:  # a plain sequence of ints
        return np.asarray(data, dtype=np.uint8).reshape(-1)


def _field(fields: dict[str, FieldSpec], name: str, point_step: int) -> FieldSpec:
    """Look up and check one coordinate field (float type, fits inside point_step)."""
    f = fields.get(name)
    if f is None:
        have = ", ".join(fields) or "none"
        raise CloudError(f"PointCloud2 has no '{name}' field (fields: {have})")
    if f.datatype not in _FLOAT_SIZES:
        tname = DATATYPE_NAMES.get(f.datatype, "unknown")
        raise CloudError(
            f"PointCloud2 field '{name}' has datatype {f.datatype} ({tname}); "
            "only FLOAT32 (7) and FLOAT64 (8) are supported"
        )
    size = _FLOAT_SIZES[f.datatype]
    if f.offset < 0 or f.offset + size > point_step:
        raise CloudError(
            f"PointCloud2 field '{name}' (offset {f.offset}, {size} bytes) "
            f"does not fit inside point_step {point_step}"
        )
    return f


def _view(buf: np.ndarray, f: FieldSpec, height: int, width: int, row_step: int,
          point_step: int, bigendian: bool) -> np.ndarray:
    """(height, width) strided view of one float field over the raw buffer."""
    dtype = np.dtype((">" if bigendian else "<") + ("f4" if f.datatype == FLOAT32 else "f8"))
    return np.ndarray(shape=(height, width), dtype=dtype, buffer=buf, offset=f.offset,
                      strides=(row_step, point_step))


def _field_views(msg: Any, names: tuple[str, ...]) -> list[np.ndarray]:
    """Validate the layout of a non-empty cloud; (height, width) views of the named fields."""
    height = int(msg.height)
    width = int(msg.width)
    point_step = int(msg.point_step)
    row_step = int(msg.row_step)
    fields: dict[str, FieldSpec] = {}
    for pf in msg.fields:
        spec = FieldSpec(str(pf.name), int(pf.offset), int(pf.datatype), int(pf.count))
        if spec.name in fields:
            raise CloudError(f"PointCloud2 has the field '{spec.name}' twice")
        fields[spec.name] = spec
    specs = [_field(fields, name, point_step) for name in names]
    if row_step < width * point_step:
        raise CloudError(
            f"PointCloud2 row_step {row_step} < width*point_step = {width}*{point_step}"
        )
    buf = _as_uint8(msg.data)
    needed = height * row_step
    if buf.shape[0] < needed:
        raise CloudError(
            f"PointCloud2 data has {buf.shape[0]} bytes, needs height*row_step = "
            f"{height}*{row_step} = {needed}"
        )
    big = bool(msg.is_bigendian)
    return [_view(buf, f, height, width, row_step, point_step, big) for f in specs]


def _check_shape(msg: Any) -> tuple[int, int]:
    height = int(msg.height)
    width = int(msg.width)
    if height < 0 or width < 0:
        raise CloudError(f"PointCloud2 has negative shape {height}x{width}")
    if height * width > _MAX_POINTS:
        raise CloudError(f"PointCloud2 has {height}x{width} points, more than "
                         f"{_MAX_POINTS} (pixel indices are int32)")
    return height, width


def parse_profile(msg: Any, *, allow_empty: bool = True) -> ParsedProfile:
    """Parse one PointCloud2 laser profile into its valid (x, z) points.

    Accepts any field layout that has float32/float64 ``x`` and ``z`` fields (``y`` and
    other fields such as intensity are ignored), any offsets, either endianness, padding
    inside a point and at row ends. Points with NaN or ±Inf in x or z are dropped.

    Args:
        msg: a PointCloud2 (rosbags or rclpy message, or anything with the same attributes).
        allow_empty: False refuses a cloud with height*width == 0 (the live nodes: such a
            message has no pixel at all, unlike a profile whose points are all NaN).

    Returns:
        ParsedProfile with (n,) x_m, z_m float64 metres and (n,) int32 pixel indices.
        A cloud with height*width == 0 gives an empty profile (if allow_empty).

    Raises:
        CloudError: missing x/z field, unsupported datatype, a field outside point_step,
            row_step < width*point_step, data shorter than height*row_step, a negative or
            absurd shape, or (allow_empty=False) height*width == 0.
    """
    height, width = _check_shape(msg)
    if not allow_empty and height * width == 0:
        raise CloudError(f"PointCloud2 has no points (height x width = {height}x{width})")
    stamp_ns = stamp_to_ns(msg.header.stamp)
    frame_id = str(msg.header.frame_id)
    if height * width == 0:
        e = np.zeros(0, np.float64)
        return ParsedProfile(e, e.copy(), np.zeros(0, np.int32), height, width, stamp_ns,
                             frame_id)
    vx, vz = _field_views(msg, ("x", "z"))
    x = vx.astype(np.float64).ravel()
    z = vz.astype(np.float64).ravel()
    valid = np.isfinite(x) & np.isfinite(z)
    if valid.all():
        pixel = np.arange(x.shape[0], dtype=np.int32)
        return ParsedProfile(x, z, pixel, height, width, stamp_ns, frame_id)
    pixel = np.flatnonzero(valid).astype(np.int32)
    return ParsedProfile(x[pixel], z[pixel], pixel, height, width, stamp_ns, frame_id)


def parse_xyz(msg: Any) -> np.ndarray:
    """All points of a PointCloud2 with x, y, z fields, invalid ones included.

    Args:
        msg: a PointCloud2 (any layout accepted by :func:`parse_profile`, plus ``y``).

    Returns:
        (height*width, 3) float64 metres, row-major, NaN/Inf kept as they are.

    Raises:
        CloudError: as :func:`parse_profile`, or no ``y`` field.
    """
    height, width = _check_shape(msg)
    if height * width == 0:
        return np.empty((0, 3), dtype=np.float64)
    views = _field_views(msg, ("x", "y", "z"))  # validate before allocating anything
    out = np.empty((height * width, 3), dtype=np.float64)
    for k, v in enumerate(views):
        out[:, k] = v.ravel()
    return out


def build_cloud_fields_xyz32(field_factory: Callable[..., Any] | None = None) -> list[Any]:
    """The PointFields of the ``/iabc/points`` layout (x@0, y@4, z@8, FLOAT32, count 1).

    Args:
        field_factory: a PointField class (rclpy ``sensor_msgs.msg.PointField`` or
            rosbags ``typestore.types['sensor_msgs/msg/PointField']``) called with keyword
            arguments name, offset, datatype, count. None returns :class:`FieldSpec` tuples.

    Returns:
        list of 3 field objects, in offset order.
    """
    if field_factory is None:
        return list(XYZ32_LAYOUT.fields)
    return [field_factory(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
            for f in XYZ32_LAYOUT.fields]


def make_xyz_cloud_bytes(xyz_m: np.ndarray) -> bytes:
    """Pack (H*W, 3) x, y, z metres (NaN where invalid) into XYZ32_LAYOUT data bytes.

    Args:
        xyz_m: (H*W, 3) array, any float dtype (cast to little-endian float32).

    Returns:
        bytes of length 12*H*W, row-major (row*width + col), no row padding.
    """
    xyz = np.asarray(xyz_m)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise CloudError(f"xyz points must have shape (N, 3), got {xyz.shape}")
    return np.ascontiguousarray(xyz, dtype="<f4").tobytes()


def xyz_cloud_kwargs(height: int, width: int, xyz_m: np.ndarray) -> dict[str, Any]:
    """Keyword arguments (all but header and fields) of an XYZ32 PointCloud2.

    Use as ``PointCloud2(header=h, fields=build_cloud_fields_xyz32(PointField),
    **xyz_cloud_kwargs(H, W, xyz))``. ``data`` is bytes (rclpy accepts it; for rosbags
    wrap it with ``np.frombuffer(.., np.uint8)``).

    Args:
        height, width: cloud shape; xyz_m must have height*width rows.
        xyz_m: (H*W, 3) metres, NaN where invalid.

    Returns:
        dict with height, width, is_bigendian, point_step, row_step, data, is_dense.
    """
    xyz = np.asarray(xyz_m)
    if xyz.ndim != 2 or xyz.shape[0] != int(height) * int(width):
        raise CloudError(f"xyz has {xyz.shape[0] if xyz.ndim else 0} rows, "
                         f"cloud is {height}x{width}")
    data = make_xyz_cloud_bytes(xyz)
    return {
        "height": int(height),
        "width": int(width),
        "is_bigendian": False,
        "point_step": XYZ32_LAYOUT.point_step,
        "row_step": XYZ32_LAYOUT.point_step * int(width),
        "data": data,
        "is_dense": bool(np.isfinite(xyz).all()),
    }
