"""The bag reader's message parsing: serialised PointCloud2 / JointState → batches of arrays.

A bag of a scan holds thousands of messages of one layout. :class:`ProfileBatcher` sends
the first message of a layout through the reference path — rosbags' deserialiser
(:func:`iabc_ros.io.rostypes.deserialize_cloud`, tolerant of rmw's padding) and
:func:`iabc_ros.io.cloud.parse_profile`, with every check and error message — and, if it is
a little-endian cloud with float32 ``x`` and ``z``, remembers its *layout bytes*: everything
after the stamp up to the data (frame id, height, width, the fields, endianness,
point_step, row_step, data length, with their padding; the layout plan of
:mod:`iabc_ros.io.fastinput`, compared here byte for byte) and the message length. A later
message with the same length and layout bytes differs only in its stamp, data and
is_dense: it joins a batch, and a batch is parsed with a handful of NumPy calls (x and z as
``(B, height, width)`` strided float32 views, ``isfinite``, ``nonzero``): the values
``parse_profile`` gives, bit for bit, in message order. Anything else (a new layout, another
frame id, float64 fields, big-endian data, an empty cloud) ends the batch and takes the
reference path, which may raise — so the errors, their text and their order are the
reference's. :class:`EncoderBatcher` does the same for JointState: the first message of a
layout through the tolerant decoder (:func:`iabc_ros.io.cdr.joint_state_cdr_with_offset`)
and the axis lookup (:class:`iabc_ros.io.joints.AxisMapper`), then messages of the same
length with the same bytes up to the first position (frame id, names, position count) and
the same velocity / effort counts are read as a ``(B, n)`` float64 array.

Both feed a *sink* (``profiles(...)``, ``encoders(...)``): the in-memory accumulator of
:func:`iabc_ros.io.bag.read_cell_bag`, or the spool of the streaming replay
(:mod:`iabc_ros.io.pointspool`). ``fast=False`` sends every message through the reference
path (the validator the tests compare with).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any, Protocol, Sequence

import numpy as np

from ..core.errors import CloudError
from .cdr import decode_pointcloud2, joint_state_cdr_with_offset
from .cloud import FLOAT32, parse_profile
from .joints import AxisMapper
from .rostypes import deserialize_cloud

__all__ = ["CellSink", "ProfileBatcher", "EncoderBatcher"]

_STAMP = struct.Struct("<iI")


class CellSink(Protocol):
    """Where the batchers put what they parse, in message order."""

    def profiles(self, x_m: np.ndarray, z_m: np.ndarray, pixel: np.ndarray,
                 counts: Sequence[int], stamps: Sequence[int], heights: Sequence[int],
                 widths: Sequence[int], frames: Sequence[str], n_invalid: int) -> None:
        """Valid points (float64 metres, int32 pixels) of consecutive profiles, and per
        profile its valid-point count, header stamp, shape and frame id; the invalid points
        of them all."""

    def encoders(self, stamps: np.ndarray, positions: np.ndarray) -> None:
        """(B,) int64 header stamps and (B, 3) float64 metres of the X, Y, Z axes."""


@dataclass
class _CloudPlan:
    """A PointCloud2 layout the reference path accepted, as bytes."""

    total: int          # message length
    enc: bytes          # raw[0:4], the encapsulation header
    prefix: bytes       # raw[12:data_off]: frame id, height, width, fields, ..., data length
    data_off: int
    height: int
    width: int
    point_step: int
    row_step: int
    xo: int
    zo: int
    frame_id: str


def _cloud_plan(raw: Any, msg: Any) -> _CloudPlan | None:
    """The plan of a message the reference path accepted, or None (big-endian, not float32
    x / z, empty, or a layout the light decoder reads differently)."""
    if raw[1] != 1 or msg.is_bigendian:
        return None
    h, w = int(msg.height), int(msg.width)
    if h * w == 0:
        return None
    fields = {str(f.name): f for f in msg.fields}
    fx, fz = fields.get("x"), fields.get("z")
    if fx is None or fz is None or int(fx.datatype) != FLOAT32 or int(fz.datatype) != FLOAT32:
        return None
    try:
        light = decode_pointcloud2(raw)
    except CloudError:
        return None
    if (int(light.height), int(light.width), int(light.point_step), int(light.row_step),
            len(light.data)) != (h, w, int(msg.point_step), int(msg.row_step), len(msg.data)):
        return None
    off = int(light.data_offset)
    return _CloudPlan(len(raw), bytes(raw[0:4]), bytes(raw[12:off]), off, h, w,
                      int(msg.point_step), int(msg.row_step), int(fx.offset), int(fz.offset),
                      str(msg.header.frame_id))


def _stamps(raws: list) -> list[int]:
    return [s * 1_000_000_000 + ns for s, ns in (_STAMP.unpack_from(r, 4) for r in raws)]


class ProfileBatcher:
    """Serialised PointCloud2 profiles → ``sink.profiles(...)`` (see the module docstring).

    Args:
        sink: a :class:`CellSink`.
        batch: messages parsed together at most.
        fast: False sends every message through the reference path.
    """

    def __init__(self, sink: CellSink, batch: int = 256, fast: bool = True) -> None:
        self.sink = sink
        self.batch = max(int(batch), 1)
        self.fast = bool(fast)
        self.plan: _CloudPlan | None = None
        self._raws: list[Any] = []
        self.n_fast = 0
        self.n_generic = 0

    def add(self, raw: Any) -> None:
        """Take one message; raises what the reference path raises (the caller adds which
        profile of which bag it was)."""
        p = self.plan
        if (p is not None and len(raw) == p.total and raw[12:p.data_off] == p.prefix
                and raw[0:4] == p.enc):
            self._raws.append(raw)
            if len(self._raws) >= self.batch:
                self.flush()
            return
        self.flush()
        msg = deserialize_cloud(raw)
        prof = parse_profile(msg)
        self.n_generic += 1
        self.sink.profiles(prof.x_m, prof.z_m, prof.pixel, [prof.n_points], [prof.stamp_ns],
                           [prof.height], [prof.width], [prof.frame_id], prof.n_invalid)
        self.plan = _cloud_plan(raw, msg) if self.fast else None

    def flush(self) -> None:
        """Parse the batch collected so far."""
        raws = self._raws
        if not raws:
            return
        self._raws = []
        p = self.plan
        B, h, w, rs = len(raws), p.height, p.width, p.row_step
        a, n = p.data_off, h * rs
        buf = b"".join([r[a:a + n] for r in raws])
        shape, strides = (B, h, w), (n, rs, p.point_step)
        x = np.ndarray(shape, "<f4", buf, p.xo, strides)        # float32 views, no copy
        z = np.ndarray(shape, "<f4", buf, p.zo, strides)
        valid = np.isfinite(x)             # finite in float32 <=> finite in float64
        valid &= np.isfinite(z)
        if valid.all():
            counts = [h * w] * B
            pixel = np.tile(np.arange(h * w, dtype=np.int32), B)
            xv, zv = x.astype(np.float64).reshape(-1), z.astype(np.float64).reshape(-1)
        else:
            counts = np.count_nonzero(valid.reshape(B, h * w), axis=1).tolist()
            pixel = (np.flatnonzero(valid) % (h * w)).astype(np.int32)
            xv, zv = x[valid].astype(np.float64), z[valid].astype(np.float64)
        self.n_fast += B
        self.sink.profiles(xv, zv, pixel, counts, _stamps(raws), [h] * B, [w] * B,
                           [p.frame_id] * B, B * h * w - int(xv.shape[0]))


@dataclass
class _JointPlan:
    total: int
    enc: bytes
    prefix: bytes       # raw[12:start]: frame id, names, position count (+ padding)
    start: int          # the first position
    n: int              # positions
    vo: int             # offset of the velocity count
    vc: bytes           # its 4 bytes
    eo: int             # offset of the effort count
    ec: bytes
    idx: np.ndarray     # the X, Y, Z columns


class EncoderBatcher:
    """Serialised JointState → ``sink.encoders(stamps, positions)`` (module docstring).

    Args:
        sink: a :class:`CellSink`.
        mapper: the X, Y, Z axes' lookup (its errors name the topic).
        batch, fast: as for :class:`ProfileBatcher`.
    """

    def __init__(self, sink: CellSink, mapper: AxisMapper, batch: int = 1024,
                 fast: bool = True) -> None:
        self.sink = sink
        self.mapper = mapper
        self.batch = max(int(batch), 1)
        self.fast = bool(fast)
        self.plan: _JointPlan | None = None
        self._raws: list[Any] = []
        self.n_fast = 0
        self.n_generic = 0

    def add(self, raw: Any) -> None:
        p = self.plan
        if (p is not None and len(raw) == p.total and raw[12:p.start] == p.prefix
                and raw[0:4] == p.enc and raw[p.vo:p.vo + 4] == p.vc
                and raw[p.eo:p.eo + 4] == p.ec):
            self._raws.append(raw)
            if len(self._raws) >= self.batch:
                self.flush()
            return
        self.flush()
        js, start = joint_state_cdr_with_offset(raw)
        idx = self.mapper.index(js.name)
        self.mapper.check_count(js.name, js.position)
        self.n_generic += 1
        self.sink.encoders(np.array([js.stamp_ns], np.int64), js.position[idx][None, :])
        self.plan = None
        if self.fast and raw[1] == 1 and start is not None:
            n = int(js.position.shape[0])
            # where the velocity and effort counts lie (CDR alignment relative to raw[4:])
            pv = 4 + ((start + 8 * n - 4 + 3) & ~3)
            pe = pv + 4
            if js.velocity.shape[0]:
                pe = 4 + ((pe - 4 + 7) & ~7) + 8 * js.velocity.shape[0]
            pe = 4 + ((pe - 4 + 3) & ~3)
            self.plan = _JointPlan(len(raw), bytes(raw[0:4]), bytes(raw[12:start]), start, n,
                                   pv, bytes(raw[pv:pv + 4]), pe, bytes(raw[pe:pe + 4]),
                                   np.asarray(idx))

    def flush(self) -> None:
        raws = self._raws
        if not raws:
            return
        self._raws = []
        p = self.plan
        a, b = p.start, p.start + 8 * p.n
        buf = b"".join([r[a:b] for r in raws])
        pos = np.frombuffer(buf, dtype="<f8").reshape(len(raws), p.n).astype(np.float64)
        self.n_fast += len(raws)
        self.sink.encoders(np.array(_stamps(raws), np.int64), pos[:, p.idx])
