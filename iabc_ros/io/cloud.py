"""PointCloud2 parsing (laser profiles in) and building (compensated points out).

Duck-typed: works on any object with the ``sensor_msgs/msg/PointCloud2`` attributes
(``height width fields[name offset datatype count] is_bigendian point_step row_step data
header.stamp.sec/.nanosec header.frame_id``), i.e. rosbags message objects (``data`` is a
numpy uint8 array) and rclpy messages (``data`` is ``array.array('B')`` or bytes).

Values stay in metres here (the ROS side); :mod:`iabc_ros.io.bag` and the nodes convert to
millimetres once. Parsing is vectorised: every field is a strided numpy view of the data
buffer, there is no Python loop over points.

Output clouds (``/iabc/points``) have the input profile's height × width, x y z float32
metres, NaN where a point was invalid or dropped: :func:`scatter_clouds` builds them from
compensated points (one compiled pass per block; the NumPy path gives the same bits), and
every writer — ``iabc compensate``, the compensation node — takes them from there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator, NamedTuple

import numpy as np

from ..core.errors import CloudError
from ..core.jit import AVAILABLE as _JIT
from ..core.jit import JIT_OPTIONS, njit
from ..core.types import Scan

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
    "scatter_clouds",
    "output_clouds",
    "warm_up_kernels",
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


# --------------------------------------------------------------------------- output clouds
@njit(**JIT_OPTIONS)
def _scatter_clouds(pts_mm, pixel, offsets, js, starts, xyz, n_valid):
    """Output clouds of the block profiles ``js``: rows ``starts[q]:starts[q + 1]`` of ``xyz``
    (float32 metres) NaN, then the points ``offsets[j]:offsets[j + 1]`` of ``pts_mm`` at their
    pixels (float32(mm × 1e-3), as NumPy converts); ``n_valid`` counts the finite ones.
    False (nothing more written) if a pixel lies outside its cloud."""
    nan = np.float32(np.nan)
    for q in range(js.shape[0]):
        j = js[q]
        base = starts[q]
        size = starts[q + 1] - base
        for i in range(base, base + size):
            xyz[i, 0] = nan
            xyz[i, 1] = nan
            xyz[i, 2] = nan
        cnt = 0
        for i in range(offsets[j], offsets[j + 1]):
            px = pixel[i]
            if px < 0 or px >= size:
                return False
            x = np.float32(pts_mm[i, 0] * 1e-3)
            y = np.float32(pts_mm[i, 1] * 1e-3)
            z = np.float32(pts_mm[i, 2] * 1e-3)
            xyz[base + px, 0] = x
            xyz[base + px, 1] = y
            xyz[base + px, 2] = z
            if np.isfinite(x) and np.isfinite(y) and np.isfinite(z):
                cnt += 1
        n_valid[q] = cnt
    return True


def _scatter_numpy(pts_mm, pixel, offsets, js, starts, xyz, n_valid) -> bool:
    """:func:`_scatter_clouds` with NumPy (Numba missing or ``IABC_NO_JIT=1``): the same bits."""
    for q in range(js.shape[0]):
        j = js[q]
        base, size = int(starts[q]), int(starts[q + 1] - starts[q])
        xyz[base:base + size] = np.nan
        a, b = offsets[j], offsets[j + 1]
        px = pixel[a:b]
        if px.size and (px.min() < 0 or px.max() >= size):
            return False
        vals = (pts_mm[a:b] * 1e-3).astype(np.float32)
        xyz[base + px] = vals
        n_valid[q] = int(np.count_nonzero(np.isfinite(vals).all(axis=1)))
    return True


def scatter_clouds(points_mm: np.ndarray, pixel: np.ndarray, offsets: np.ndarray,
                   profiles: np.ndarray, sizes: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Output clouds of some profiles of a block of compensated points.

    Args:
        points_mm: (N, 3) output points, mm, NaN rows for dropped points.
        pixel: (N,) int32 flat pixel index of each point inside its profile.
        offsets: (P+1,) int64; the points of profile j are ``offsets[j]:offsets[j+1]``.
        profiles: (Q,) int64 the profiles j to build clouds for.
        sizes: (Q,) int64 height × width of each of them.

    Returns:
        (xyz (sum(sizes), 3) float32 metres, NaN where no point; starts (Q+1,) int64, cloud q
        is ``xyz[starts[q]:starts[q+1]]``; n_valid (Q,) int64 finite points per cloud).

    Raises:
        CloudError: a pixel index outside its profile's height × width.
    """
    pts = np.ascontiguousarray(points_mm, dtype=np.float64)
    pix = np.ascontiguousarray(pixel, dtype=np.int32)
    offs = np.ascontiguousarray(offsets, dtype=np.int64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] != pix.shape[0] \
            or (offs.shape[0] and offs[-1] > pix.shape[0]):
        raise CloudError(f"points {pts.shape} do not match {pix.shape[0]} pixel indices")
    js = np.ascontiguousarray(profiles, dtype=np.int64)
    if js.shape[0] and (js.min() < 0 or js.max() >= offs.shape[0] - 1):
        raise CloudError("a profile index outside the block")
    starts = np.zeros(js.shape[0] + 1, np.int64)
    np.cumsum(np.asarray(sizes, dtype=np.int64), out=starts[1:])
    xyz = np.empty((int(starts[-1]), 3), np.float32)
    n_valid = np.zeros(js.shape[0], np.int64)
    args = (pts, pix, offs, js, starts, xyz, n_valid)
    ok = _scatter_clouds(*args) if _JIT else _scatter_numpy(*args)
    if not ok:
        raise CloudError("a profile's pixel index lies outside its height x width")
    return xyz, starts, n_valid


def output_clouds(scan: Scan, points_mm: np.ndarray) -> Iterator[tuple[int, int, int, np.ndarray]]:
    """Per-profile output clouds of a whole scan, in the input layout.

    Args:
        scan: the profiles (their stamps, height × width and the pixel of every point).
        points_mm: (N, 3) output points in mm, NaN rows for dropped points.
    Yields:
        (stamp_ns, height, width, xyz (height*width, 3) float32 metres, NaN where invalid).
    """
    sizes = scan.height.astype(np.int64) * scan.width.astype(np.int64)
    xyz, starts, _ = scatter_clouds(points_mm, scan.pixel, scan.offsets,
                                    np.arange(scan.n_profiles, dtype=np.int64), sizes)
    for i in range(scan.n_profiles):
        yield (int(scan.stamp_ns[i]), int(scan.height[i]), int(scan.width[i]),
               xyz[starts[i]:starts[i + 1]])


def warm_up_kernels() -> float:
    """Compile :func:`_scatter_clouds` now (from Numba's disk cache after the first time), so
    that the first block of a live stream is not slowed; returns the seconds it took."""
    t = time.perf_counter()
    if _JIT:
        one = np.array([0, 1], np.int64)
        _scatter_clouds(np.zeros((1, 3)), np.zeros(1, np.int32), one, np.zeros(1, np.int64),
                        one, np.zeros((1, 3), np.float32), np.zeros(1, np.int64))
    return time.perf_counter() - t
