"""Raw CDR of sensor_msgs/PointCloud2 and JointState: the bag reader's and the nodes' decoders.

At 1 kHz the Python message objects cost more than the work: rclpy converts ``data``
(uint8[]) into an ``array.array`` on take and back on publish (~70 µs each way for an
800-point profile). The nodes therefore take their inputs serialised (``raw=True``) and
publish their clouds serialised (``Publisher.publish(bytes)``), with the decoders /
encoders here (plain CDR, XCDR1, as rmw_fastrtps and rosbag2 use; either endianness on
input, little-endian on output).

:func:`decode_pointcloud2` returns a light object with the attributes of a PointCloud2
(``header.stamp.sec/nanosec``, ``header.frame_id``, ``height``, ``width``, ``fields``
(``name offset datatype count``), ``is_bigendian``, ``point_step``, ``row_step``, ``data``
(a memoryview, no copy), ``is_dense``; also ``data_offset``, where ``data`` starts in the
serialised bytes), which :func:`iabc_ros.io.cloud.parse_profile`
accepts. :func:`decode_joint_state_cdr` decodes a JointState, tolerating the trailing
alignment padding rmw adds (which rosbags' strict size check rejects); the bag reader uses
it for every JointState.
"""

from __future__ import annotations

import struct
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np

from ..core.errors import BagError, CloudError
from .cloud import XYZ32_LAYOUT, ns_to_stamp

__all__ = ["decode_pointcloud2", "encode_xyz_cloud", "JointStateData", "decode_joint_state_cdr",
           "joint_state_cdr_with_offset"]

_U32 = {"<": struct.Struct("<I").unpack_from, ">": struct.Struct(">I").unpack_from}
_STAMP = {"<": struct.Struct("<iI").unpack_from, ">": struct.Struct(">iI").unpack_from}
_FIELD_CACHE: dict[bytes, tuple] = {}


def decode_pointcloud2(raw: bytes | memoryview) -> Any:
    """Decode a serialised sensor_msgs/PointCloud2 (see module docstring).

    Raises:
        CloudError: not plain CDR, or truncated.
    """
    mv = memoryview(raw)
    if len(mv) < 4 or mv[0] != 0 or mv[1] not in (0, 1):
        raise CloudError("PointCloud2 is not plain CDR")
    e = "<" if mv[1] == 1 else ">"
    u32 = _U32[e]
    b = mv[4:]
    end = len(b)
    try:
        sec, nsec = _STAMP[e](b, 0)
        (n,) = u32(b, 8)
        pos = 12
        if pos + n > end:
            raise struct.error("frame_id past the end")
        frame_id = bytes(b[pos:pos + n]).rstrip(b"\0").decode("utf-8")
        pos = (pos + n + 3) & ~3
        height, width, n_fields = struct.unpack_from(e + "III", b, pos)
        pos += 12
        if n_fields > 64:
            raise struct.error("too many fields")
        f_start = pos
        fields = []
        for _ in range(n_fields):
            pos = (pos + 3) & ~3
            (ln,) = u32(b, pos)
            pos += 4
            if pos + ln > end:
                raise struct.error("field name past the end")
            name = bytes(b[pos:pos + ln]).rstrip(b"\0").decode("utf-8")
            pos = (pos + ln + 3) & ~3
            (offset,) = u32(b, pos)
            datatype = b[pos + 4]
            pos = (pos + 5 + 3) & ~3
            (count,) = u32(b, pos)
            pos += 4
            fields.append(SimpleNamespace(name=name, offset=offset, datatype=datatype,
                                          count=count))
        is_bigendian = bool(b[pos])
        pos = (pos + 1 + 3) & ~3
        point_step, row_step, n_data = struct.unpack_from(e + "III", b, pos)
        pos += 12
        if pos + n_data > end:
            raise struct.error("data past the end")
        data = b[pos:pos + n_data]
        data_offset = 4 + pos
        pos += n_data
        is_dense = bool(b[pos]) if pos < end else False
    except (struct.error, IndexError):
        raise CloudError(f"truncated PointCloud2 CDR message ({len(mv)} bytes)") from None
    except UnicodeDecodeError as exc:
        raise CloudError(f"PointCloud2 with a non-UTF-8 string: {exc}") from None
    del f_start
    header = SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nsec), frame_id=frame_id)
    return SimpleNamespace(header=header, height=height, width=width, fields=fields,
                           is_bigendian=is_bigendian, point_step=point_step,
                           row_step=row_step, data=data, is_dense=is_dense,
                           data_offset=data_offset)


def _fields_blob() -> bytes:
    """CDR of the XYZ32 fields sequence (starts 4-aligned)."""
    key = b"xyz32"
    if key in _FIELD_CACHE:
        return _FIELD_CACHE[key][0]
    out = bytearray(struct.pack("<I", len(XYZ32_LAYOUT.fields)))
    for f in XYZ32_LAYOUT.fields:
        while len(out) % 4:
            out.append(0)
        name = f.name.encode() + b"\0"
        out += struct.pack("<I", len(name)) + name
        while len(out) % 4:
            out.append(0)
        out += struct.pack("<IB", f.offset, f.datatype)
        while len(out) % 4:
            out.append(0)
        out += struct.pack("<I", f.count)
    _FIELD_CACHE[key] = (bytes(out),)
    return bytes(out)


def encode_xyz_cloud(stamp_ns: int, frame_id: str, height: int, width: int,
                     xyz_m: np.ndarray) -> bytes:
    """Serialised PointCloud2 in the /iabc/points layout (x, y, z float32 metres,
    little-endian, row-major, NaN where invalid), identical to what rclpy would send for
    the equivalent message object."""
    xyz = np.ascontiguousarray(xyz_m, dtype="<f4")
    n = int(height) * int(width)
    if xyz.shape != (n, 3):
        raise CloudError(f"xyz has shape {xyz.shape}, cloud is {height}x{width}")
    sec, nsec = ns_to_stamp(stamp_ns)
    fid = frame_id.encode() + b"\0"
    head = bytearray(b"\x00\x01\x00\x00")
    head += struct.pack("<iII", sec, nsec, len(fid)) + fid
    while (len(head) - 4) % 4:
        head.append(0)
    head += struct.pack("<II", int(height), int(width))
    head += _fields_blob()
    head += b"\x00"  # is_bigendian
    while (len(head) - 4) % 4:
        head.append(0)
    ps = XYZ32_LAYOUT.point_step
    head += struct.pack("<III", ps, ps * int(width), 12 * n)
    dense = b"\x01" if bool(np.isfinite(xyz).all()) else b"\x00"
    return bytes(head) + xyz.tobytes() + dense


class JointStateData(NamedTuple):
    """A decoded ``sensor_msgs/msg/JointState`` (SI units, as in the message)."""

    stamp_ns: int
    frame_id: str
    name: list[str]
    position: np.ndarray  # (n,) float64
    velocity: np.ndarray
    effort: np.ndarray


def decode_joint_state_cdr(raw: bytes | memoryview) -> JointStateData:
    """Decode a CDR-serialised ``sensor_msgs/msg/JointState``, ignoring trailing padding.

    Works on rclpy / rmw output (which rosbags' strict size check rejects) and on rosbags
    output alike. Plain CDR, either endianness; alignment is relative to the end of the
    4-byte encapsulation header; an empty sequence has no alignment padding.

    Raises:
        BagError: truncated or non-CDR data.
    """
    return joint_state_cdr_with_offset(raw)[0]


def joint_state_cdr_with_offset(raw: bytes | memoryview) -> tuple[JointStateData, int | None]:
    """:func:`decode_joint_state_cdr`, plus the offset in ``raw`` of the first position
    (None without positions): where a reader of same-layout messages finds them."""
    if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
        head = bytes(raw[:2]).hex() if len(raw) >= 2 else "too short"
        raise BagError(f"JointState is not plain CDR (encapsulation {head})")
    e = "<" if raw[1] == 1 else ">"
    u32 = _U32[e]
    body = memoryview(raw)[4:]
    end = len(body)
    try:
        sec, nanosec = _STAMP[e](body, 0)
        pos = 8

        def string(pos: int) -> tuple[str, int]:
            pos = (pos + 3) & ~3
            (n,) = u32(body, pos)
            pos += 4
            if pos + n > end:
                raise struct.error("string past the end")
            text = bytes(body[pos:pos + n]).rstrip(b"\0").decode("utf-8")
            return text, pos + n

        frame_id, pos = string(pos)
        pos = (pos + 3) & ~3
        (n_names,) = u32(body, pos)
        pos += 4
        if n_names > end:
            raise struct.error("name count past the end")
        names = []
        for _ in range(n_names):
            text, pos = string(pos)
            names.append(text)
        seqs = []
        pos_offset = None
        for q in range(3):
            pos = (pos + 3) & ~3
            (n,) = u32(body, pos)
            pos += 4
            if n == 0:
                seqs.append(np.zeros(0, np.float64))
                continue
            pos = (pos + 7) & ~7
            if q == 0:
                pos_offset = 4 + pos
            if pos + 8 * n > end:
                raise struct.error("sequence past the end")
            seqs.append(np.frombuffer(body, dtype=e + "f8", count=n, offset=pos)
                        .astype(np.float64))
            pos += 8 * n
    except struct.error:
        raise BagError(f"truncated JointState CDR message ({len(raw)} bytes)") from None
    except UnicodeDecodeError as exc:
        raise BagError(f"JointState with a non-UTF-8 string: {exc}") from None
    return JointStateData(sec * 1_000_000_000 + nanosec, frame_id, names, *seqs), pos_offset
