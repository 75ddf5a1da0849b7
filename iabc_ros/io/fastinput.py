"""The compensation node's input hot path: serialised profiles and encoder samples straight
to what :class:`iabc_ros.live.stream.StreamCompensator` takes.

At 2 kHz the generic path (:func:`iabc_ros.io.cdr.decode_pointcloud2`, then
:func:`iabc_ros.io.cloud.parse_profile`, the units check and the metre → millimetre
conversion: ~20 small NumPy calls, ~55 µs per 800-px profile, all under the GIL) costs
more of the one interpreter than the rest of the node. :class:`ProfileDecoder` validates a
layout once with the generic path and remembers it by its bytes (height, width, the
fields, endianness, point_step, row_step and the data length); a later message whose
layout bytes are the same is read by one compiled pass (:func:`_extract_xz_f32`): the valid
points (finite x and z), their pixel indices, x and z in millimetres and the number of
points beyond the units limit — the same values, bit for bit, as the generic path
(``test/test_fastinput.py``). Any other message (a new layout, big-endian data,
float64 fields, misaligned offsets, no Numba) takes the generic path, with its checks and
error messages. :class:`EncoderDecoder` does the same for sensor_msgs/JointState: once a
message's frame id, joint names and position count were decoded, a message of the same
length with the same bytes up to the positions is read with three ``struct`` unpacks.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.jit import AVAILABLE, JIT_OPTIONS, njit
from .cloud import FLOAT32, parse_profile
from .cdr import decode_pointcloud2, joint_state_cdr_with_offset

__all__ = ["EncoderDecoder", "MmProfile", "ProfileDecoder"]

_HEAD = struct.Struct("<iII").unpack_from
_STAMP = struct.Struct("<iI").unpack_from
_U32 = struct.Struct("<I").unpack_from
_F64 = struct.Struct("<d").unpack_from


@dataclass
class MmProfile:
    """The valid points of one profile in millimetres (sensor frame).

    Attributes:
        stamp_ns: header stamp.
        frame_id: header frame id.
        height, width: the cloud's shape.
        x_mm, z_mm: (n,) float64 millimetres (metres × 1000.0 of the float values).
        pixel: (n,) int32 flat index (row*width + col) of each valid point.
        n_far: how many valid points lie more than ``limit_m`` from the sensor origin.
    """

    stamp_ns: int
    frame_id: str
    height: int
    width: int
    x_mm: np.ndarray
    z_mm: np.ndarray
    pixel: np.ndarray
    n_far: int

    @property
    def n_points(self) -> int:
        return int(self.x_mm.shape[0])


@njit(**JIT_OPTIONS)
def _extract_xz_f32(u8, f, pos, key, mask, height, width, row_stride, point_stride, xo, zo,
                    lim2):
    """The valid (finite x and z) points of a float32 little-endian cloud whose layout bytes
    at ``u8[pos:]`` equal ``key`` where ``mask`` is set (serialisers leave the padding bytes
    undefined): x, z millimetres, pixel, count beyond the limit; ok False (and nothing
    read) if the layout differs. ``f``: the message as float32 words; the data follow the
    layout bytes."""
    nk = key.shape[0]
    for i in range(nk):
        if (u8[pos + i] ^ key[i]) & mask[i]:
            return False, np.empty(0), np.empty(0), np.empty(0, np.int32), 0
    base = (pos + nk) // 4
    n_all = height * width
    x = np.empty(n_all)
    z = np.empty(n_all)
    pix = np.empty(n_all, np.int32)
    n = 0
    far = 0
    for r in range(height):
        b = base + r * row_stride
        for c in range(width):
            i = b + c * point_stride
            xm = np.float64(f[i + xo])
            zm = np.float64(f[i + zo])
            if np.isfinite(xm) and np.isfinite(zm):
                x[n] = xm * 1000.0
                z[n] = zm * 1000.0
                pix[n] = r * width + c
                if xm * xm + zm * zm > lim2:
                    far += 1
                n += 1
    return True, x[:n], z[:n], pix[:n], far


@dataclass
class _Plan:
    key: np.ndarray     # (L,) uint8 the layout bytes: height … data length
    mask: np.ndarray    # (L,) uint8 0 on the padding bytes, 0xFF elsewhere
    height: int
    width: int
    row_stride: int     # in float32 words
    point_stride: int
    xo: int
    zo: int
    n_data: int         # bytes of data
    fid_raw: bytes      # the frame id as serialised (with its NUL)
    frame_id: str


class ProfileDecoder:
    """Serialised PointCloud2 → :class:`MmProfile`, fast for a layout seen before.

    Args:
        limit_m: distance from the sensor beyond which a point counts in ``n_far`` (the
            node's millimetre check).
        fast: False always takes the generic path (to compare).

    :meth:`decode` raises what the generic path raises (:class:`iabc_ros.core.errors.CloudError`
    for a malformed or empty cloud); it is meant for one thread (the node's input reader).
    """

    def __init__(self, limit_m: float = 1.0, fast: bool = True) -> None:
        self.lim2 = float(limit_m) ** 2
        self.fast = bool(fast) and AVAILABLE
        self._plan: _Plan | None = None
        self.n_fast = 0
        self.n_generic = 0

    def warm_up(self) -> float:
        """Compile the fast path's kernel now (from Numba's disk cache after the first time);
        returns the seconds it took."""
        import time

        t = time.perf_counter()
        if self.fast:
            # the live types: read-only views of the message bytes and of the layout key
            raw = bytes(32)
            key = np.frombuffer(bytes(4), np.uint8)
            _extract_xz_f32(np.frombuffer(raw, np.uint8), np.frombuffer(raw, "<f4"), 0, key,
                            np.full(4, 0xFF, np.uint8), 1, 2, 4, 3, 0, 2, self.lim2)
        return time.perf_counter() - t

    def decode(self, raw: bytes | bytearray | memoryview) -> MmProfile:
        plan = self._plan
        if plan is not None and len(raw) > 16 and raw[0] == 0 and raw[1] == 1:
            sec, nsec, n = _HEAD(raw, 4)
            pos = 4 + ((12 + n + 3) & ~3)      # the layout starts 4-aligned after frame_id
            if (pos + plan.key.shape[0] + plan.n_data <= len(raw)
                    and raw[16:16 + n] == plan.fid_raw):
                u8 = np.frombuffer(raw, dtype=np.uint8)
                f = np.frombuffer(raw, dtype="<f4", count=len(raw) // 4)
                ok, x, z, pix, far = _extract_xz_f32(u8, f, pos, plan.key, plan.mask,
                                                     plan.height, plan.width, plan.row_stride,
                                                     plan.point_stride, plan.xo, plan.zo,
                                                     self.lim2)
                if ok:
                    self.n_fast += 1
                    return MmProfile(sec * 1_000_000_000 + nsec, plan.frame_id, plan.height,
                                     plan.width, x, z, pix, int(far))
        return self._generic(raw)

    def _generic(self, raw: bytes | bytearray | memoryview) -> MmProfile:
        msg = decode_pointcloud2(raw)
        prof = parse_profile(msg, allow_empty=False)
        self.n_generic += 1
        x_mm = prof.x_m * 1000.0
        z_mm = prof.z_m * 1000.0
        far = int(np.count_nonzero(prof.x_m * prof.x_m + prof.z_m * prof.z_m > self.lim2))
        self._plan = self._make_plan(raw, msg) if self.fast else None
        return MmProfile(prof.stamp_ns, prof.frame_id, prof.height, prof.width, x_mm, z_mm,
                         prof.pixel, far)

    @staticmethod
    def _make_plan(raw: bytes | bytearray | memoryview, msg: Any) -> _Plan | None:
        """The fast path's plan for a message the generic path accepted, or None where the
        layout is not float32 little-endian on 4-byte boundaries."""
        mv = memoryview(raw)
        if mv[1] != 1 or msg.is_bigendian:
            return None
        fields = {str(f.name): f for f in msg.fields}
        fx, fz = fields["x"], fields["z"]
        ps, rs = int(msg.point_step), int(msg.row_step)
        if (int(fx.datatype) != FLOAT32 or int(fz.datatype) != FLOAT32
                or (ps | rs | int(fx.offset) | int(fz.offset)) & 3):
            return None
        (n,) = _U32(mv, 12)
        start = 4 + ((12 + n + 3) & ~3)
        end = int(msg.data_offset)           # the layout bytes end with the data length
        if end & 3 or end <= start:
            return None
        key = np.frombuffer(bytes(mv[start:end]), dtype=np.uint8)
        mask = _layout_mask(key, len(msg.fields))
        if mask is None:
            return None
        return _Plan(key, mask, int(msg.height), int(msg.width), rs // 4, ps // 4,
                     int(fx.offset) // 4, int(fz.offset) // 4, len(msg.data),
                     bytes(mv[16:16 + n]), str(msg.header.frame_id))


def _layout_mask(key: np.ndarray, n_fields: int) -> np.ndarray | None:
    """0 on the alignment padding of the layout bytes (height, width, the fields, is_bigendian,
    point_step, row_step, data length; ``key`` starts 4-aligned), 0xFF elsewhere; None if
    the walk does not end exactly at the end of ``key``."""
    mask = np.full(key.shape[0], 0xFF, np.uint8)
    raw = key.tobytes()

    def pad(pos: int, to: int) -> int:
        end = (pos + to - 1) & ~(to - 1)
        mask[pos:end] = 0
        return end

    pos = 12                                   # height, width, number of fields
    for _ in range(n_fields):
        pos = pad(pos, 4)
        (ln,) = _U32(raw, pos)
        pos = pad(pos + 4 + ln, 4) + 5         # name, padding, offset, datatype
        pos = pad(pos, 4) + 4                  # padding, count
    pos = pad(pos + 1, 4) + 12                 # is_bigendian, padding, the three u32
    return mask if pos == key.shape[0] else None


class EncoderDecoder:
    """Serialised sensor_msgs/JointState → (stamp ns, (x, y, z) metres of the mapped axes).

    Args:
        mapper: the node's :class:`iabc_ros.live.stream.AxisMapper` (joint names → X, Y, Z).

    :meth:`decode` raises what the generic path raises (:class:`iabc_ros.core.errors.BagError`
    for malformed CDR, :class:`iabc_ros.live.stream.AxisError` for missing axes).
    """

    def __init__(self, mapper: Any) -> None:
        self.mapper = mapper
        self._key: bytes | None = None
        self._len = 0
        self._offs: tuple[int, ...] = (0, 0, 0)
        self.n_fast = 0
        self.n_generic = 0

    def decode(self, raw: bytes | bytearray | memoryview) -> tuple[int, tuple[float, ...]]:
        key = self._key
        if (key is not None and len(raw) == self._len and raw[1] == 1 and raw[0] == 0
                and raw[12:12 + len(key)] == key):
            sec, nsec = _STAMP(raw, 4)
            self.n_fast += 1
            return sec * 1_000_000_000 + nsec, tuple(_F64(raw, o)[0] for o in self._offs)
        js, start = joint_state_cdr_with_offset(raw)
        pos = self.mapper.positions(js.name, js.position)
        self.n_generic += 1
        self._key = None
        if raw[1] == 1 and start is not None:         # little-endian, with positions
            idx = self.mapper.index(js.name)
            self._key = bytes(raw[12:start])
            self._len = len(raw)
            self._offs = tuple(start + 8 * int(q) for q in idx)
        return js.stamp_ns, pos

