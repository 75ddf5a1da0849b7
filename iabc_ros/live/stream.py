"""ROS-free streaming logic of the live nodes: buffering, synchronisation, windowing.

Everything the two rclpy nodes do with the data lives here, so it is testable without a
ROS runtime, and it is written so that the live results equal the offline ones
(:func:`iabc_ros.io.bag.read_cell_bag` + :func:`iabc_ros.app.pipeline.synchronise`):

* profiles are kept as the parser returns them (float64 metres, valid points only, pixel
  index) and converted to millimetres exactly like :func:`read_cell_bag` does
  (concatenate, then multiply by 1000), sorted by header stamp with a stable sort;
* encoder samples are validated on arrival with the offline policy
  (:func:`iabc_ros.core.sync.validate_encoders`: exact repeats dropped, non-finite positions
  dropped; a conflicting repeat or a stamp going backwards is refused and counted — the
  offline reader refuses the whole bag instead);
* the tool position of a profile is interpolated with the formula of
  :func:`iabc_ros.core.sync.tool_positions`, relative to the *first* encoder sample of the
  stream (``t0``), so that the float64 arithmetic is the same as offline, bit for bit.

:class:`CaptureBuffer` is the calibration node's buffer (synchronisation happens at
calibrate time through :func:`iabc_ros.app.pipeline.synchronise`, so the result is the offline
one). :class:`StreamCompensator` is the compensation node's engine: it decides each
profile's pose as soon as an encoder sample *newer* than its stamp (+ offset) has arrived,
keeps the kept profiles in order (empty profiles included, profiles without a pose left
out, exactly as in the offline :class:`~iabc_ros.core.types.Scan`), and compensates them in
blocks with ``context_profiles`` kept profiles on either side, which is what the organised
normals (:func:`iabc_ros.compensation.normals.normals_organised`, ±``half_window_profiles``) look at.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from ..core.errors import InputUnitsError, IabcError
from ..core.jit import AVAILABLE as _JIT, JIT_OPTIONS, njit
from ..io.cloud import ParsedProfile
from ..core.types import EncoderTrack, Scan

__all__ = [
    "PROFILE_UNITS_LIMIT_M",
    "AXIS_UNITS_LIMIT_M",
    "AxisMapper",
    "AxisError",
    "ProfileStore",
    "EncoderStore",
    "CaptureBuffer",
    "CompensatedProfile",
    "StreamCompensator",
    "RateMeter",
    "LatencyStats",
    "default_context_profiles",
    "interpolate_positions",
]

#: median |(x_s, z_s)| above this (metres) means the profile topic carries millimetres
PROFILE_UNITS_LIMIT_M = 1.0
#: any |axis position| above this (metres) means the encoder topic carries millimetres
AXIS_UNITS_LIMIT_M = 10.0


class AxisError(IabcError):
    """A JointState does not name the configured axes (once each)."""


def default_context_profiles() -> int:
    """Neighbouring profiles (each side) the organised normals use by default."""
    import inspect

    from ..compensation.normals import normals_organised

    try:
        p = inspect.signature(normals_organised).parameters["half_window_profiles"]
        return int(p.default)
    except (KeyError, TypeError, ValueError):  # pragma: no cover - defensive
        return 2


# --------------------------------------------------------------------------- encoders


class AxisMapper:
    """Index of the X, Y, Z axes in a JointState's ``name`` list (cached per name list)."""

    def __init__(self, axis_names: Sequence[str]) -> None:
        names = tuple(str(a) for a in axis_names)
        if len(names) != 3 or len(set(names)) != 3 or not all(names):
            raise AxisError(f"axis_names must be 3 different joint names, got {list(names)}")
        self.axis_names = names
        self._cache: dict[tuple[str, ...], np.ndarray] = {}

    def index(self, names: Sequence[str]) -> np.ndarray:
        key = tuple(names)
        idx = self._cache.get(key)
        if idx is not None:
            return idx
        out = []
        for a in self.axis_names:
            hits = [i for i, n in enumerate(key) if n == a]
            if not hits:
                have = ", ".join(repr(n) for n in key) or "none"
                raise AxisError(f"axis '{a}' is not among the JointState names ({have}); "
                                "set axis_names")
            if len(hits) > 1:
                raise AxisError(f"JointState names the joint '{a}' {len(hits)} times")
            out.append(hits[0])
        idx = np.array(out, dtype=np.intp)
        if len(self._cache) < 64:
            self._cache[key] = idx
        return idx

    def positions(self, names: Sequence[str], position: Sequence[float]) -> tuple:
        """(x, y, z) float metres of the configured axes; AxisError if absent / short."""
        idx = self.index(names)
        if len(position) != len(names):
            raise AxisError(f"JointState has {len(names)} names but {len(position)} positions")
        i, j, k = idx
        return (float(position[i]), float(position[j]), float(position[k]))


class EncoderStore:
    """Validated encoder samples in arrival order (metres, strictly increasing stamps).

    :meth:`add` returns ``'ok'``, ``'duplicate'`` (same stamp, same position: dropped as
    offline), ``'nonfinite'`` (a NaN/Inf axis: dropped as offline), ``'backwards'``
    (stamp before the previous one) or ``'conflict'`` (same stamp, other position); the
    last two are refused (offline, the whole bag would be refused). Positions are kept as
    float tuples (cheap per sample) and become arrays in :meth:`to_track`.
    """

    def __init__(self) -> None:
        self._t: list[int] = []
        self._p: list[tuple[float, float, float]] = []
        self.counts = {"duplicate": 0, "nonfinite": 0, "backwards": 0, "conflict": 0}

    def __len__(self) -> int:
        return len(self._t)

    @property
    def last_stamp(self) -> int | None:
        return self._t[-1] if self._t else None

    @property
    def first_stamp(self) -> int | None:
        return self._t[0] if self._t else None

    @staticmethod
    def _tuple(pos_m: Any) -> tuple[float, float, float]:
        a, b, c = pos_m
        return (float(a), float(b), float(c))

    def check(self, stamp_ns: int, pos_m: Any) -> str:
        p = pos_m if isinstance(pos_m, tuple) else self._tuple(pos_m)
        if not (math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])):
            return "nonfinite"
        if self._t:
            last = self._t[-1]
            if stamp_ns < last:
                return "backwards"
            if stamp_ns == last:
                return "duplicate" if self._p[-1] == p else "conflict"
        return "ok"

    def add(self, stamp_ns: int, pos_m: Any) -> str:
        stamp_ns = int(stamp_ns)
        p = pos_m if isinstance(pos_m, tuple) else self._tuple(pos_m)
        st = self.check(stamp_ns, p)
        if st == "ok":
            self._t.append(stamp_ns)
            self._p.append(p)
        else:
            self.counts[st] += 1
        return st

    def copy(self) -> "EncoderStore":
        """A snapshot sharing the (immutable) samples; later adds do not affect it."""
        c = EncoderStore()
        c._t = list(self._t)
        c._p = list(self._p)
        c.counts = dict(self.counts)
        return c

    def stamps(self) -> np.ndarray:
        return np.array(self._t, dtype=np.int64)

    def positions_m(self) -> np.ndarray:
        return np.array(self._p, dtype=np.float64).reshape(-1, 3)

    def extend_from(self, samples: Sequence[tuple[int, Any]]) -> None:
        for t, p in samples:
            self.add(t, p)

    def clear(self) -> None:
        self._t.clear()
        self._p.clear()
        self.counts = dict.fromkeys(self.counts, 0)

    def to_track(self, check_units: bool = True, topic: str = "encoder topic") -> EncoderTrack:
        """EncoderTrack in mm, converted like :func:`read_cell_bag` (metres × 1000)."""
        t = np.array(self._t, dtype=np.int64)
        p = np.array(self._p, dtype=np.float64).reshape(-1, 3)
        if check_units and p.size:
            big = float(np.max(np.abs(p)))
            if big > AXIS_UNITS_LIMIT_M:
                raise InputUnitsError(
                    f"axis positions on {topic} look like millimetres (|position| up to "
                    f"{big:.4g}, more than {AXIS_UNITS_LIMIT_M:g} m); JointState must be in "
                    "metres (REP 103): scale the encoder output by 0.001")
        track = EncoderTrack(t, p)
        track.position *= 1000.0
        return track


class _LastSample:
    """Validation state of a live stream: only the last accepted sample."""

    __slots__ = ("stamp", "pos")

    def __init__(self) -> None:
        self.stamp: int | None = None
        self.pos: tuple | None = None

    def check(self, stamp_ns: int, p: tuple) -> str:
        if not (math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])):
            return "nonfinite"
        if self.stamp is not None:
            if stamp_ns < self.stamp:
                return "backwards"
            if stamp_ns == self.stamp:
                return "duplicate" if self.pos == p else "conflict"
        return "ok"

    def set(self, stamp_ns: int, p: tuple) -> None:
        self.stamp = stamp_ns
        self.pos = p

    def clear(self) -> None:
        self.stamp = None
        self.pos = None


# --------------------------------------------------------------------------- profiles


def _sort_scan(scan: Scan) -> Scan:
    """Reorder profiles by stamp (stable), keeping each profile's points together
    (the same reordering as the offline reader)."""
    order = np.argsort(scan.stamp_ns, kind="stable")
    counts = np.diff(scan.offsets)[order]
    starts = scan.offsets[:-1][order]
    offsets = np.zeros(order.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    take = np.repeat(starts - offsets[:-1], counts) + np.arange(int(offsets[-1]))
    return Scan(scan.stamp_ns[order], offsets, scan.x_s[take], scan.z_s[take],
                scan.pixel[take], scan.height[order], scan.width[order], scan.frame_id)


class ProfileStore:
    """Raw laser profiles (valid points, float64 metres, pixel index) in arrival order."""

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self._x: list[np.ndarray] = []
        self._z: list[np.ndarray] = []
        self._pix: list[np.ndarray] = []
        self._count: list[int] = []
        self._stamp: list[int] = []
        self._h: list[int] = []
        self._w: list[int] = []
        self.frames: dict[str, None] = {}
        self.n_points = 0
        self.n_invalid = 0
        self.n_empty = 0
        self.x_range = [math.inf, -math.inf]
        self.z_range = [math.inf, -math.inf]
        self._pixels_seen: np.ndarray | None = None

    @property
    def n_profiles(self) -> int:
        return len(self._stamp)

    def copy(self) -> "ProfileStore":
        """A snapshot sharing the (never modified) per-profile arrays."""
        c = ProfileStore.__new__(ProfileStore)
        c.__dict__.update(self.__dict__)
        for k in ("_x", "_z", "_pix", "_count", "_stamp", "_h", "_w"):
            setattr(c, k, list(getattr(self, k)))
        c.frames = dict(self.frames)
        c.x_range = list(self.x_range)
        c.z_range = list(self.z_range)
        c._pixels_seen = None if self._pixels_seen is None else self._pixels_seen.copy()
        return c

    def stamps(self) -> np.ndarray:
        return np.array(self._stamp, dtype=np.int64)

    def profile(self, k: int, frame_id: str | None = None) -> ParsedProfile:
        """Profile k as it was appended (the frame is the store's first one unless given)."""
        frame = frame_id or (next(iter(self.frames)) if self.frames else "lds")
        return ParsedProfile(self._x[k], self._z[k], self._pix[k], self._h[k], self._w[k],
                             self._stamp[k], frame)

    @property
    def last_stamp(self) -> int | None:
        return self._stamp[-1] if self._stamp else None

    @property
    def first_stamp(self) -> int | None:
        return min(self._stamp) if self._stamp else None

    def append(self, prof: ParsedProfile) -> None:
        n = prof.n_points
        self._x.append(prof.x_m)
        self._z.append(prof.z_m)
        self._pix.append(prof.pixel)
        self._count.append(n)
        self._stamp.append(int(prof.stamp_ns))
        self._h.append(int(prof.height))
        self._w.append(int(prof.width))
        self.frames[prof.frame_id] = None
        self.n_points += n
        self.n_invalid += prof.n_invalid
        if n == 0:
            self.n_empty += 1
            return
        self.x_range[0] = min(self.x_range[0], float(prof.x_m.min()))
        self.x_range[1] = max(self.x_range[1], float(prof.x_m.max()))
        self.z_range[0] = min(self.z_range[0], float(prof.z_m.min()))
        self.z_range[1] = max(self.z_range[1], float(prof.z_m.max()))
        size = prof.height * prof.width
        if self._pixels_seen is None or self._pixels_seen.shape[0] != size:
            if self._pixels_seen is None or size > self._pixels_seen.shape[0]:
                old = self._pixels_seen
                self._pixels_seen = np.zeros(size, dtype=bool)
                if old is not None:
                    self._pixels_seen[:old.shape[0]] = old
        self._pixels_seen[prof.pixel[prof.pixel < self._pixels_seen.shape[0]]] = True

    def coverage(self) -> dict[str, Any]:
        """Ranges of the buffered points (metres) and the fraction of pixels that saw one."""
        if self.n_points == 0:
            return {"x_s_m": None, "z_s_m": None, "pixel_fraction": 0.0}
        frac = float(self._pixels_seen.mean()) if self._pixels_seen is not None else 0.0
        return {"x_s_m": [self.x_range[0], self.x_range[1]],
                "z_s_m": [self.z_range[0], self.z_range[1]],
                "pixel_fraction": round(frac, 4)}

    def to_scan(self, check_units: bool = True, topic: str = "profile topic") -> Scan:
        """The Scan (mm) the offline reader would build from the same messages."""
        count = np.array(self._count, dtype=np.int64)
        if self._x:
            x_s = np.concatenate(self._x)
            z_s = np.concatenate(self._z)
            pixel = np.concatenate(self._pix).astype(np.int32, copy=False)
        else:
            x_s = np.zeros(0)
            z_s = np.zeros(0)
            pixel = np.zeros(0, np.int32)
        if check_units and x_s.shape[0]:
            step = max(1, x_s.shape[0] // 1_000_000)
            med = float(np.median(np.hypot(x_s[::step], z_s[::step])))
            if med > PROFILE_UNITS_LIMIT_M:
                raise InputUnitsError(
                    f"profile points on {topic} look like millimetres (median |(x, z)| = "
                    f"{med:.4g}, a laser-line sensor sees < {PROFILE_UNITS_LIMIT_M:g} m); "
                    "PointCloud2 must be in metres (REP 103): scale the driver output by 0.001")
        # concatenate made fresh arrays: scale in place, exactly like the offline reader
        np.multiply(x_s, 1000.0, out=x_s)
        np.multiply(z_s, 1000.0, out=z_s)
        offsets = np.zeros(count.shape[0] + 1, dtype=np.int64)
        np.cumsum(count, out=offsets[1:])
        stamps = np.array(self._stamp, dtype=np.int64)
        frame = next(iter(self.frames)) if self.frames else "lds"
        scan = Scan(stamps, offsets, x_s, z_s, pixel, np.array(self._h, np.int32),
                    np.array(self._w, np.int32), frame_id=frame)
        if stamps.shape[0] > 1 and np.any(np.diff(stamps) < 0):
            scan = _sort_scan(scan)
        return scan


# --------------------------------------------------------------------------- capture


class CaptureBuffer:
    """The calibration node's capture: raw profiles + encoder samples between start/stop.

    Encoder samples are kept in a short ring outside a capture too, so that the samples
    just before the first captured profile (needed to interpolate its pose) are added at
    :meth:`start`; after :meth:`stop`, samples keep being added until one is newer than the
    last captured profile (+ ``tail_s``), so the last profile can be interpolated as well.
    Start/stop can be repeated: segments accumulate until :meth:`clear`.

    Not thread-safe by itself; the node calls it under one lock.
    """

    def __init__(self, axis_names: Sequence[str], *, preroll_s: float = 1.0,
                 tail_s: float = 0.0, max_points: int = 50_000_000) -> None:
        self.mapper = AxisMapper(axis_names)
        self.profiles = ProfileStore()
        self.encoders = EncoderStore()
        self.preroll_s = float(preroll_s)
        self.tail_s = float(tail_s)
        self.max_points = int(max_points)
        self._ring: deque[tuple[int, tuple]] = deque(maxlen=20_000)
        self._ring_store = _LastSample()  # validation state of the live encoder stream
        self.capturing = False
        self._tail_open = False
        self.n_segments = 0
        self.counts = {"profiles_rejected": 0, "profiles_full": 0, "encoders_rejected": 0,
                       "encoders_nonfinite": 0, "encoders_duplicate": 0, "time_jumps": 0}
        self.last_error: str | None = None
        #: optional :class:`iabc_ros.io.spool.CaptureSpool`: every buffered profile and encoder
        #: sample, start / stop and clear are written to it as they happen
        self.spool: Any = None
        #: incremented by clear() (a job can tell whether the buffer it froze is still there)
        self.generation = 0

    def set_axis_names(self, axis_names: Sequence[str]) -> None:
        self.mapper = AxisMapper(axis_names)

    # -- state
    def start(self) -> None:
        """Open (or re-open) the capture; adds the ring's recent encoder samples."""
        if self.capturing:
            return
        self.capturing = True
        self._tail_open = False
        self.n_segments += 1
        if self.spool is not None:
            self.spool.start()
        if self._ring:
            newest = self._ring[-1][0]
            lo = newest - int(self.preroll_s * 1e9)
            last = self.encoders.last_stamp
            for t, p in self._ring:
                if t >= lo and (last is None or t > last):
                    self._store_encoder(t, p)

    def stop(self) -> None:
        if not self.capturing:
            return
        self.capturing = False
        self._tail_open = self.profiles.n_profiles > 0
        if self.spool is not None:
            self.spool.stop()

    def clear(self) -> None:
        self.profiles.clear()
        self.encoders.clear()
        self._tail_open = False
        self.n_segments = 1 if self.capturing else 0
        self.counts = dict.fromkeys(self.counts, 0)
        self.last_error = None
        self.generation += 1
        if self.spool is not None:
            self.spool.reset()
            if self.capturing:
                self.spool.start()

    def _store_encoder(self, stamp_ns: int, pos: tuple) -> str:
        st = self.encoders.add(stamp_ns, pos)
        if st == "ok" and self.spool is not None:
            self.spool.encoder(stamp_ns, pos)
        return st

    def restore(self, profiles: Sequence[ParsedProfile],
                encoders: Sequence[tuple[int, Any]], segments: int = 1) -> None:
        """Put a recovered capture (from the spool) into the empty buffer, not capturing;
        a later start() appends a new segment to it as usual. Nothing is re-spooled."""
        spool, self.spool = self.spool, None
        try:
            self.clear()
            for prof in profiles:
                self.profiles.append(prof)
            for t, p in encoders:
                self.encoders.add(int(t), tuple(float(v) for v in p))
            self.n_segments = int(segments)
            self.capturing = False
            self._tail_open = False
        finally:
            self.spool = spool

    def respool(self, skip_profiles: int = 0, skip_encoders: int = 0) -> None:
        """Rewrite the spool with the buffer's profiles / encoder samples beyond the first
        ``skip_*`` (after a calibration of those: what was captured since is kept)."""
        if self.spool is None:
            return
        self.spool.reset()
        for k in range(skip_profiles, self.profiles.n_profiles):
            self.spool.profile(self.profiles.profile(k))
        t, p = self.encoders.stamps(), self.encoders.positions_m()
        for k in range(skip_encoders, t.shape[0]):
            self.spool.encoder(int(t[k]), tuple(p[k]))
        if self.capturing:
            self.spool.start()

    @property
    def empty(self) -> bool:
        return self.profiles.n_profiles == 0

    # -- data
    def add_profile(self, prof: ParsedProfile) -> bool:
        """Buffer a parsed profile if capturing; False if it was not buffered."""
        if not self.capturing:
            return False
        if self.profiles.n_points + prof.n_points > self.max_points:
            self.counts["profiles_full"] += 1
            return False
        self.profiles.append(prof)
        if self.spool is not None:
            self.spool.profile(prof)
        return True

    def reject_profile(self, reason: str) -> None:
        self.counts["profiles_rejected"] += 1
        self.last_error = reason

    def add_encoder(self, stamp_ns: int, names: Sequence[str], position: Sequence[float],
                    time_offset_s: float = 0.0) -> str:
        """Route one JointState sample; returns the validation status (see EncoderStore)."""
        try:
            pos = self.mapper.positions(names, position)
        except AxisError as exc:
            self.counts["encoders_rejected"] += 1
            self.last_error = str(exc)
            return "rejected"
        stamp_ns = int(stamp_ns)
        st = self._ring_store.check(stamp_ns, pos)
        if st == "nonfinite":
            self.counts["encoders_nonfinite"] += 1
            return st
        if st == "duplicate":
            self.counts["encoders_duplicate"] += 1
            return st
        if st == "backwards" and (len(self.encoders) == 0 or not (self.capturing
                                                                  or self._tail_open)):
            # a new time base (a bag played again, a clock reset) outside a capture that
            # already holds samples: restart the encoder history
            self._ring.clear()
            self._ring_store.clear()
            self._tail_open = False
            self.counts["time_jumps"] += 1
            st = "ok"
        if st in ("backwards", "conflict"):
            self.counts["encoders_rejected"] += 1
            self.last_error = (f"encoder sample at {stamp_ns} ns refused ({st}: the stamps "
                               "must increase)")
            return st
        self._ring_store.set(stamp_ns, pos)
        self._ring.append((stamp_ns, pos))
        if self.capturing or self._tail_open:
            st2 = self._store_encoder(stamp_ns, pos)
            if st2 != "ok":
                self.counts["encoders_rejected"] += 1
                self.last_error = ("the encoder clock went back in time during the capture "
                                   "(a bag played twice?): ~/clear, then capture again")
                return st2
        if self._tail_open:
            last_prof = self.profiles.last_stamp
            off = max(float(time_offset_s), 0.0) + self.tail_s
            if last_prof is None or stamp_ns > last_prof + int(off * 1e9):
                self._tail_open = False
        return "ok"

    # -- results
    def snapshot(self, profile_topic: str = "profile topic",
                 encoder_topic: str = "encoder topic") -> tuple[Scan, EncoderTrack]:
        """(Scan mm, EncoderTrack mm) as the offline reader would return them.

        Raises:
            InputUnitsError: millimetres on a metre topic.
        """
        return (self.profiles.to_scan(topic=profile_topic),
                self.encoders.to_track(topic=encoder_topic))

    def frozen(self) -> tuple[ProfileStore, EncoderStore]:
        """Copies of the two stores (cheap: the arrays are shared, never modified)."""
        return self.profiles.copy(), self.encoders.copy()

    def status(self) -> dict[str, Any]:
        return {
            "capturing": self.capturing,
            "segments": self.n_segments,
            "profiles": self.profiles.n_profiles,
            "empty_profiles": self.profiles.n_empty,
            "points": self.profiles.n_points,
            "invalid_points": self.profiles.n_invalid,
            "encoder_samples": len(self.encoders),
            "coverage": self.profiles.coverage(),
            "rejected": dict(self.counts),
        }


# --------------------------------------------------------------------------- interpolation


def interpolate_positions(tp: np.ndarray, te: np.ndarray, pe: np.ndarray,
                          max_gap_ns: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The interpolation of :func:`iabc_ros.core.sync.tool_positions` on prepared floats.

    Args:
        tp: (n,) float64 profile times (stamp − t0 + offset), ns.
        te: (m,) float64 encoder times (stamp − t0), strictly increasing, ns.
        pe: (m, 3) encoder positions, mm.
        max_gap_ns: largest bracketing interval, ns.

    Returns:
        (position (n, 3) NaN where not ok, ok (n,), gap (n,) bool: inside but across a gap).
    """
    n = tp.shape[0]
    m = te.shape[0]
    pos = np.full((n, 3), np.nan)
    ok = np.zeros(n, dtype=bool)
    gap = np.zeros(n, dtype=bool)
    if m == 0 or n == 0:
        return pos, ok, gap
    inside = (tp >= te[0]) & (tp <= te[-1])
    if m == 1:
        pos[inside] = pe[0]
        return pos, inside, gap
    idx = np.flatnonzero(inside)
    tpi = tp[idx]
    i = np.clip(np.searchsorted(te, tpi, side="right") - 1, 0, m - 2)
    span = te[i + 1] - te[i]
    good = (span <= max_gap_ns) | (tpi == te[i]) | (tpi == te[i + 1])
    gap[idx[~good]] = True
    idx, i, span, tpi = idx[good], i[good], span[good], tpi[good]
    w = ((tpi - te[i]) / span)[:, None]
    pos[idx] = pe[i] + w * (pe[i + 1] - pe[i])
    ok[idx] = True
    return pos, ok, gap


# --------------------------------------------------------------------------- streaming


@dataclass
class CompensatedProfile:
    """One output cloud: the input's stamp and shape, xyz float32 metres (NaN = invalid)."""

    stamp_ns: int
    height: int
    width: int
    xyz: np.ndarray  # (height*width, 3) float32 metres
    recv_time: float  # time.monotonic() when the input profile arrived
    n_valid: int = 0


@dataclass
class _Prof:
    stamp_ns: int
    x_mm: np.ndarray
    z_mm: np.ndarray
    pixel: np.ndarray
    height: int
    width: int
    recv_time: float
    position: np.ndarray | None = None  # (3,) mm
    skip: bool = False  # kept as context but not published (overload)
    epoch: int = 0      # +1 at every jump back in time of the profile stamps


class _Track:
    """Encoder samples of one epoch: t0 (first stamp), trimmed stamps and positions (mm)."""

    __slots__ = ("t0", "te", "pe")

    def __init__(self) -> None:
        self.t0: int | None = None
        self.te = np.zeros(0, np.int64)
        self.pe = np.zeros((0, 3))

    def append(self, new_t: list[int], new_p: list[tuple]) -> None:
        if not new_t:
            return
        if self.t0 is None:
            self.t0 = int(new_t[0])
        pm = np.array(new_p, dtype=np.float64).reshape(-1, 3)
        pm *= 1000.0  # metres -> mm exactly like the offline reader
        self.te = np.concatenate([self.te, np.array(new_t, np.int64)])
        self.pe = np.concatenate([self.pe, pm])
        new_t.clear()
        new_p.clear()

    def trim(self, te_rel: np.ndarray, t_keep: float) -> None:
        """Drop samples no longer needed for times >= t_keep (te_rel = te - t0)."""
        j = int(np.searchsorted(te_rel, t_keep, side="right")) - 2
        if j > 0:
            self.te = self.te[j:]
            self.pe = self.pe[j:]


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


def warm_up_kernels() -> float:
    """Compile :func:`_scatter_clouds` now (from Numba's disk cache after the first time), so
    that the first block of a live stream is not slowed; returns the seconds it took."""
    t = time.perf_counter()
    if _JIT:
        one = np.array([0, 1], np.int64)
        _scatter_clouds(np.zeros((1, 3)), np.zeros(1, np.int32), one, np.zeros(1, np.int64),
                        one, np.zeros((1, 3), np.float32), np.zeros(1, np.int64))
    return time.perf_counter() - t


class StreamCompensator:
    """Live Algorithm 2: profiles + encoders in, compensated clouds out, in stamp order.

    Feed it from the ROS callbacks with :meth:`push_profile` / :meth:`push_encoder`
    (thread-safe, cheap) and call :meth:`process` from one worker thread; it returns the
    clouds that are ready. ``compensate(points: CellPoints) -> (N, 3) mm`` is called on
    blocks of consecutive kept profiles with up to ``context_profiles`` kept profiles on
    each side (taken from the stream, not padded), so the result for a profile equals the
    offline one as long as the compensation only looks that far (organised normals).

    Pose decisions (``time_offset_s``, ``max_gap_s`` as offline):

    * a profile is decided once an encoder sample with a stamp *later* than its stamp +
      offset exists: kept with the interpolated position, or dropped (``outside`` before
      the first encoder sample; ``gap`` across a gap longer than ``max_gap_s``);
    * when nothing (neither profile nor encoder sample) has arrived for
      ``flush_timeout_s`` (wall clock), the profiles the encoder track already covers
      (stamp + offset up to its last sample) are decided against it; if no profile is
      left waiting, the kept profiles still waiting for their following context are
      compensated with the context that exists (the end of a scan is treated as the
      offline scan's end). Profiles *after* the last encoder sample are **not** decided
      by the quiet: encoder messages can arrive late (queued in DDS for seconds on a busy
      machine), so they stay pending, and the window waits with them, until encoder
      samples covering them arrive, until the input has been quiet for
      ``encoder_wait_s`` (0 = never), or until an explicit end — :meth:`process` with
      ``flush=True`` (the node's ``~/flush``). Only then are the remaining ones
      ``outside_after``, as offline;
    * if more than ``max_pending`` profiles wait for a pose (the encoder stream stalled
      or lags while profiles keep coming), the oldest are decided against the track as it
      is (``outside_after`` / ``gap`` if it does not cover them: counted, bounded memory).

    Profiles arriving with a stamp older than one already decided are ``late`` (dropped).
    A jump back in time by more than ``time_jump_s`` (a bag played again, ``--loop``)
    starts a new epoch on that topic: profiles are decided only against the encoder track
    of their own epoch, whichever topic jumps first, and the old scan's window is finished
    (like the end of a scan) before the first profile of the new one is kept.
    Overload: if more than ``max_backlog`` decided profiles wait for compensation, or a
    profile arrived more than ``max_latency_s`` ago when its turn comes, it is not
    computed (``overload``, no cloud) but stays in the window as a neighbour of the others,
    so the clouds that are published are still the offline ones. Blocks are sized from
    the measured compute rate to take about ``target_block_s`` each (0.2 s: a block carries
    2 × ``context`` neighbour profiles and fixed costs, so small blocks waste the machine
    exactly when it is behind — 800-px profiles with the error model: 0.16 M points/s with
    0.05 s blocks, 0.30 M with 0.2 s, 0.34 M with 0.5 s; at low rates a block holds only
    what is ready, so the latency there does not change).
    Age: with ``max_age_s`` > 0 and a ``stamp_clock`` (the node's ROS clock, ns; it follows
    ``use_sim_time``), a profile whose header stamp is older than ``stamp_clock() −
    max_age_s`` when its turn comes is not computed either (``stale``; it stays a
    neighbour). A clock reading of 0 or None (sim time before the first /clock) disables
    the check for that call; a stamp in the future (a clock that jumped back) is never
    stale.
    """

    def __init__(self, compensate: Callable[[Any], np.ndarray] | None, *,
                 context_profiles: int = 2, time_offset_s: float = 0.0,
                 max_gap_s: float = 0.02, flush_timeout_s: float = 0.5,
                 max_block: int = 256, max_backlog: int = 5000, max_pending: int = 20000,
                 max_latency_s: float | None = None, target_block_s: float = 0.2,
                 time_jump_s: float = 1.0, encoder_wait_s: float = 0.0,
                 max_age_s: float = 0.0, stamp_clock: Callable[[], int | None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.compensate = compensate
        self.context = max(int(context_profiles), 0)
        self.time_offset_s = float(time_offset_s)
        self.max_gap_s = float(max_gap_s)
        self.flush_timeout_s = float(flush_timeout_s)
        self.max_block = max(int(max_block), 1)
        self.max_backlog = max(int(max_backlog), 1)
        self.max_pending = max(int(max_pending), 1)
        self.max_latency_s = None if max_latency_s is None else float(max_latency_s)
        self.target_block_s = float(target_block_s)
        self._pts_per_s: float | None = None
        self.time_jump_s = float(time_jump_s)
        self.encoder_wait_s = float(encoder_wait_s)
        self.max_age_s = float(max_age_s)
        self.stamp_clock = stamp_clock
        self.clock = clock
        self._in_prof: deque[_Prof] = deque()
        self._in_enc: deque[tuple[int, np.ndarray]] = deque()
        self._in_lock = threading.Lock()
        self.reset()

    # -- configuration / state
    def reset(self) -> None:
        """Forget every profile, encoder sample and counter (a new stream)."""
        with self._in_lock:
            self._in_prof.clear()
            self._in_enc.clear()
        self._enc_store = _LastSample()
        self._track = _Track()                          # encoder track of the current epoch
        self._old_tracks: dict[int, _Track] = {}        # finished epochs still needed
        self._enc_epoch = 0                             # +1 at every jump back in time
        self._prof_epoch = 0
        self._pending: list[_Prof] = []                 # waiting for a pose ((epoch, stamp) order)
        self._kept: deque[_Prof] = deque()              # context + waiting for compensation
        self._n_done_in_kept = 0                        # leading kept profiles already output
        self._last_decided: int | None = None           # stamp of the last decided profile
        self._last_enc_time = self.clock()   # when the last input was pushed (any thread)
        self._last_prof_time = self.clock()
        self._quiet_since: float | None = None  # first process() that found no new input
        self._had_input = False
        self.counts = {"profiles_in": 0, "profiles_out": 0, "outside": 0, "gap": 0,
                       "late": 0, "overload": 0, "stale": 0, "time_jumps": 0,
                       "encoder_in": 0,
                       "outside_before": 0, "outside_after": 0, "outside_no_track": 0,
                       "forced": 0,
                       "encoder_rejected": 0,
                       "encoder_nonfinite": 0, "encoder_duplicate": 0, "errors": 0}
        self.last_error: str | None = None

    def set_timing(self, time_offset_s: float | None = None, max_gap_s: float | None = None) -> None:
        if time_offset_s is not None:
            self.time_offset_s = float(time_offset_s)
        if max_gap_s is not None:
            self.max_gap_s = float(max_gap_s)

    # -- input (any thread)
    def push_profile(self, prof: ParsedProfile, recv_time: float | None = None) -> None:
        self.push_profile_mm(prof.stamp_ns, prof.x_m * 1000.0, prof.z_m * 1000.0, prof.pixel,
                             prof.height, prof.width, recv_time)

    def push_profile_mm(self, stamp_ns: int, x_mm: np.ndarray, z_mm: np.ndarray,
                        pixel: np.ndarray, height: int, width: int,
                        recv_time: float | None = None) -> None:
        """:meth:`push_profile` of valid points already in millimetres ((n,) float64 x, z;
        (n,) int32 flat pixel indices) — the node's fast input path."""
        p = _Prof(int(stamp_ns), x_mm, z_mm, pixel, int(height), int(width),
                  self.clock() if recv_time is None else float(recv_time))
        with self._in_lock:
            self._in_prof.append(p)
            self._last_prof_time = p.recv_time

    def push_encoder(self, stamp_ns: int, position_m: Any) -> None:
        """One encoder sample: (x, y, z) metres of the configured axes."""
        p = tuple(float(v) for v in position_m)
        with self._in_lock:
            self._in_enc.append((int(stamp_ns), p))
            self._last_enc_time = self.clock()

    @property
    def backlog(self) -> int:
        """Profiles received but not yet output or dropped."""
        with self._in_lock:
            n_in = len(self._in_prof)
        return n_in + len(self._pending) + len(self._kept) - self._n_done_in_kept

    def has_input(self) -> bool:
        with self._in_lock:
            return bool(self._in_prof or self._in_enc)

    # -- worker
    def _drain(self) -> list[CompensatedProfile]:
        """Move the input queues into the state; returns clouds flushed by time jumps.

        A jump back in time (more than ``time_jump_s``) on a topic starts a new *epoch* of
        that topic; a profile is only ever decided against the encoder track of its own
        epoch (profiles of a newer epoch than the encoders wait for them, the track of an
        older epoch is kept until its profiles are decided), whichever topic jumps first.
        """
        with self._in_lock:
            profs = list(self._in_prof)
            self._in_prof.clear()
            encs = list(self._in_enc)
            self._in_enc.clear()
        out: list[CompensatedProfile] = []
        jump_ns = int(self.time_jump_s * 1e9)
        self._had_input = bool(encs or profs)
        if encs:
            new_t: list[int] = []
            new_p: list[tuple] = []
            for t, p_m in encs:
                self.counts["encoder_in"] += 1
                st = self._enc_store.check(t, p_m)
                if st == "backwards" and t < self._enc_store.stamp - jump_ns:
                    # the encoder clock jumped back (a bag played again, a clock reset)
                    self._track.append(new_t, new_p)
                    self._old_tracks[self._enc_epoch] = self._track
                    self._track = _Track()
                    self._enc_epoch += 1
                    self._enc_store.clear()
                    self.counts["time_jumps"] += 1
                    st = "ok"
                if st != "ok":
                    key = {"duplicate": "encoder_duplicate", "nonfinite": "encoder_nonfinite"}.get(
                        st, "encoder_rejected")
                    self.counts[key] += 1
                    if key == "encoder_rejected":
                        self.last_error = f"encoder sample at {t} ns refused ({st})"
                    continue
                self._enc_store.set(t, p_m)
                new_t.append(t)
                new_p.append(p_m)
            self._track.append(new_t, new_p)
        if profs:
            for p in profs:
                self.counts["profiles_in"] += 1
                if self._last_decided is not None and p.stamp_ns < self._last_decided:
                    if p.stamp_ns < self._last_decided - jump_ns:
                        # the profile clock jumped back: a new scan
                        self._prof_epoch += 1
                        self._last_decided = None
                        self.counts["time_jumps"] += 1
                    else:
                        self.counts["late"] += 1
                        continue
                elif self._pending and p.stamp_ns < self._pending[-1].stamp_ns - jump_ns \
                        and self._pending[-1].epoch == self._prof_epoch:
                    self._prof_epoch += 1
                    self._last_decided = None
                    self.counts["time_jumps"] += 1
                p.epoch = self._prof_epoch
                # insert in (epoch, stamp) order (stable: after equal stamps)
                pend = self._pending
                if not pend or (pend[-1].epoch, pend[-1].stamp_ns) <= (p.epoch, p.stamp_ns):
                    pend.append(p)
                else:
                    k = len(pend)
                    while k > 0 and (pend[k - 1].epoch, pend[k - 1].stamp_ns) > \
                            (p.epoch, p.stamp_ns):
                        k -= 1
                    pend.insert(k, p)
        return out

    def _finish_window(self) -> list[CompensatedProfile]:
        """Compensate every kept profile with the context that exists; empty the window."""
        out = []
        while True:
            blk = self._block(flush=True)
            if blk is None:
                break
            out.extend(self._compute(*blk))
            self._n_done_in_kept = blk[1]
        self._kept.clear()
        self._n_done_in_kept = 0
        return out

    def _decide(self, force: bool, limit: int | None = None,
                covered: bool = False) -> list[CompensatedProfile]:
        """Give the pending profiles a pose (or drop them) where their epoch's track allows
        it (``force``: against the track as it is; ``limit``: at most that many;
        ``covered``: also those exactly on the track's last sample — the stream is quiet).
        Returns clouds of a previous scan finished because a new scan's profiles became
        kept."""
        out: list[CompensatedProfile] = []
        budget = None if limit is None else int(limit)
        while self._pending and (budget is None or budget > 0):
            e = self._pending[0].epoch
            run = 1
            while run < len(self._pending) and self._pending[run].epoch == e:
                run += 1
            if e < self._enc_epoch:
                track, run_force = self._old_tracks.get(e, _Track()), True
            elif e == self._enc_epoch:
                track, run_force = self._track, force
            else:  # the encoders have not jumped to this epoch yet
                if not force:
                    break
                track, run_force = _Track(), True
            n = run if budget is None else min(run, budget)
            n_done = self._decide_run(track, e, n, run_force, out, covered)
            if budget is not None:
                budget -= n_done
            if n_done < run:
                break  # the rest of this epoch waits for encoders
        # a finished epoch's track is needed while its profiles may still come or wait
        live = {p.epoch for p in self._pending} | {self._prof_epoch}
        for e in [e for e in self._old_tracks if e not in live]:
            del self._old_tracks[e]
        return out

    def _note_decided(self, p: "_Prof") -> None:
        """Remember the newest decided stamp of the current profile epoch (late check)."""
        if p.epoch == self._prof_epoch:
            self._last_decided = p.stamp_ns

    def _decide_run(self, track: "_Track", epoch: int, n: int, force: bool,
                    out: list[CompensatedProfile], covered: bool = False) -> int:
        """Decide up to ``n`` leading pending profiles (one epoch) against ``track``
        (``covered``: those up to its last sample included; otherwise a strictly later
        sample must exist, so that the interpolation is the offline one)."""
        if track.t0 is None:
            if not force:
                return 0
            for p in self._pending[:n]:
                self.counts["outside"] += 1
                self.counts["outside_no_track"] += 1
                self._note_decided(p)
            del self._pending[:n]
            return n
        t0 = track.t0
        te = (track.te - t0).astype(np.float64)
        stamps = np.array([p.stamp_ns for p in self._pending[:n]], dtype=np.int64)
        tp = (stamps - t0).astype(np.float64) + self.time_offset_s * 1e9
        if force:
            n_dec = n
        else:
            # decidable: a strictly later encoder sample exists (tp sorted within an epoch)
            # (covered, on a quiet stream: also exactly on the last sample, interpolated as
            # the end of the record; a later sample would give the same pose to an ulp)
            n_dec = int(np.searchsorted(tp, te[-1], side="right" if covered else "left"))
        if n_dec == 0:
            return 0
        tpd = tp[:n_dec]
        pos, ok, gap = interpolate_positions(tpd, te, track.pe, self.max_gap_s * 1e9)
        late = tpd < te[0]          # te[0] > 0 once the track was trimmed
        before_first = tpd < 0.0    # before the first encoder sample of the epoch
        for k in range(n_dec):
            p = self._pending[k]
            if self._kept and self._kept[-1].epoch != p.epoch:
                out.extend(self._finish_window())  # a new scan: finish the old one first
            if before_first[k]:
                self.counts["outside"] += 1
                self.counts["outside_before"] += 1
            elif late[k]:  # older than the trimmed track: only after a late arrival
                self.counts["late"] += 1
            elif ok[k]:
                p.position = pos[k]
                self._kept.append(p)
            elif gap[k]:
                self.counts["gap"] += 1
            else:
                self.counts["outside"] += 1
                self.counts["outside_after"] += 1
            self._note_decided(p)
        del self._pending[:n_dec]
        # trim the track: keep from the sample bracketing the oldest undecided time
        nxt = self._pending[0] if self._pending else None
        if nxt is not None and nxt.epoch == epoch:
            t_keep = (nxt.stamp_ns - t0) + self.time_offset_s * 1e9
        else:
            t_keep = float(tpd[-1])
        track.trim(te, t_keep)
        return n_dec

    def _block(self, flush: bool) -> tuple[int, int] | None:
        """(first, last+1) indices in _kept of the next block to compute, or None.

        Overload policy: profiles beyond ``max_backlog`` waiting, or received more than
        ``max_latency_s`` ago, are not computed (counted as ``overload``) but stay in the
        window as neighbours; so do those stamped more than ``max_age_s`` before
        ``stamp_clock()`` (counted as ``stale``, first: one counter per profile). The block
        size follows the measured compute rate so that a block takes about
        ``target_block_s``."""
        n = len(self._kept)
        end = n if flush else n - self.context
        start = self._n_done_in_kept
        if self.max_age_s > 0 and self.stamp_clock is not None and start < end:
            now_ns = self.stamp_clock()
            if now_ns:  # 0 / None: no clock yet (sim time before the first /clock)
                too_old_ns = int(now_ns) - int(self.max_age_s * 1e9)
                # one epoch in the window, in stamp order: the stale ones lead
                k = start
                while k < end and self._kept[k].stamp_ns < too_old_ns:
                    if not self._kept[k].skip:
                        self._kept[k].skip = True
                        self.counts["stale"] += 1
                    k += 1
        n_skip = max(end - start - self.max_backlog, 0)
        if self.max_latency_s is not None:
            too_old = self.clock() - self.max_latency_s
            while start + n_skip < end and self._kept[start + n_skip].recv_time < too_old:
                n_skip += 1
            if self._pts_per_s:
                # sustained overload: drop the oldest until what waits can be done in half
                # the latency budget (serve the newest profiles rather than stale ones)
                waiting = sum(self._kept[k].x_mm.shape[0] for k in range(start + n_skip, end))
                budget = 0.5 * self.max_latency_s * self._pts_per_s
                while start + n_skip < end - 1 and waiting > budget:
                    waiting -= self._kept[start + n_skip].x_mm.shape[0]
                    n_skip += 1
        if n_skip:
            for k in range(start, start + n_skip):
                if not self._kept[k].skip:
                    self._kept[k].skip = True
                    self.counts["overload"] += 1
        while start < end and self._kept[start].skip:
            start += 1
        self._n_done_in_kept = max(start, self._n_done_in_kept)
        if start >= end:
            return None
        size = self.max_block if self._pts_per_s is not None else min(self.max_block, 4)
        if self._pts_per_s is not None:
            pts = max(int(self._pts_per_s * self.target_block_s), 1)
            k, acc = start, 0
            while k < end and k - start < size and (acc == 0 or acc < pts):
                acc += self._kept[k].x_mm.shape[0] or 1
                k += 1
            # but not so small that the neighbours (2 x context) dominate the work
            size = max(k - start, 4 * self.context, 1)
        return start, min(end, start + size)

    def _cell_points(self, profs: Sequence[_Prof]):
        from ..app.pipeline import CellPoints

        counts = np.array([p.x_mm.shape[0] for p in profs], dtype=np.int64)
        offsets = np.zeros(len(profs) + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        scan = Scan(np.array([p.stamp_ns for p in profs], np.int64), offsets,
                    np.concatenate([p.x_mm for p in profs]),
                    np.concatenate([p.z_mm for p in profs]),
                    np.concatenate([p.pixel for p in profs]).astype(np.int32, copy=False),
                    np.array([p.height for p in profs], np.int32),
                    np.array([p.width for p in profs], np.int32))
        prof_pos = np.array([p.position for p in profs], dtype=np.float64).reshape(-1, 3)
        tool = np.repeat(prof_pos, counts, axis=0)
        return CellPoints(scan, tool, prof_pos, len(profs), 0, 0), offsets

    def _compute(self, a: int, b: int) -> list[CompensatedProfile]:
        lo = max(0, a - self.context)
        hi = min(len(self._kept), b + self.context)
        profs = [self._kept[k] for k in range(lo, hi)]
        t_start = time.perf_counter()
        out: list[CompensatedProfile] = []
        compensate = self.compensate
        pts_m = None
        offsets = None
        n_ok = None
        if compensate is not None:
            cp, offsets = self._cell_points(profs)
            try:
                pts_mm = np.asarray(compensate(cp), dtype=np.float64)
                if _JIT and pts_mm.shape == (cp.scan.pixel.shape[0], 3):
                    return self._finish_block(a, b, lo, np.ascontiguousarray(pts_mm),
                                              np.ascontiguousarray(cp.scan.pixel, np.int32),
                                              offsets, t_start, profs)
                # metres, float32: the same element-wise conversion as output_clouds
                pts_m = (pts_mm * 1e-3).astype(np.float32)
                ok_cum = np.concatenate([[0], np.cumsum(np.isfinite(pts_m).all(axis=1))])
                n_ok = ok_cum[offsets[1:]] - ok_cum[offsets[:-1]]
            except Exception as exc:  # noqa: BLE001 - reported, the stream goes on
                self.counts["errors"] += 1
                self.last_error = f"compensation failed: {exc}"
                pts_m = None
        for k in range(a, b):
            p = self._kept[k]
            if p.skip:
                continue
            xyz = np.full((p.height * p.width, 3), np.nan, dtype=np.float32)
            n_valid = 0
            if pts_m is not None:
                j = k - lo
                xyz[p.pixel] = pts_m[offsets[j]:offsets[j + 1]]
                n_valid = int(n_ok[j])
            out.append(CompensatedProfile(p.stamp_ns, p.height, p.width, xyz, p.recv_time,
                                          n_valid))
        return self._done(out, t_start, profs)

    def _finish_block(self, a: int, b: int, lo: int, pts_mm: np.ndarray, pixel: np.ndarray,
                      offsets: np.ndarray, t_start: float, profs: list) -> list[CompensatedProfile]:
        """The clouds of the block's profiles from the compensated points in one compiled
        pass (:func:`_scatter_clouds`; the NumPy loop of :meth:`_compute` otherwise)."""
        ks = [k for k in range(a, b) if not self._kept[k].skip]
        js = np.array([k - lo for k in ks], dtype=np.int64)
        sizes = np.array([self._kept[k].height * self._kept[k].width for k in ks], np.int64)
        starts = np.zeros(len(ks) + 1, np.int64)
        np.cumsum(sizes, out=starts[1:])
        xyz = np.empty((int(starts[-1]), 3), np.float32)
        n_valid = np.zeros(len(ks), np.int64)
        if not _scatter_clouds(pts_mm, pixel, offsets, js, starts, xyz, n_valid):
            raise IabcError("a profile's pixel index lies outside its height x width")
        out = []
        for q, k in enumerate(ks):
            p = self._kept[k]
            out.append(CompensatedProfile(p.stamp_ns, p.height, p.width,
                                          xyz[starts[q]:starts[q + 1]], p.recv_time,
                                          int(n_valid[q])))
        return self._done(out, t_start, profs)

    def _done(self, out: list, t_start: float, profs: list) -> list[CompensatedProfile]:
        dt = time.perf_counter() - t_start
        n_pts = sum(q.x_mm.shape[0] for q in profs)
        if dt > 0 and n_pts:
            rate = n_pts / dt
            self._pts_per_s = rate if self._pts_per_s is None else \
                0.7 * self._pts_per_s + 0.3 * rate
        self.counts["profiles_out"] += len(out)
        return out

    def _window_waits(self) -> bool:
        """Whether a pending profile may still join the window (same epoch as its last
        kept profile): then the end of the window waits for it as its right context."""
        if not self._pending:
            return False
        if not self._kept:
            return True
        return self._pending[0].epoch <= self._kept[-1].epoch

    def process(self, flush: bool | None = None) -> list[CompensatedProfile]:
        """Drain the input, decide poses, compensate what is ready; returns the clouds.

        Args:
            flush: the explicit end of the stream (the end of an offline bag, the node's
                ``~/flush``): every pending profile is decided against the encoder track as
                it is (those after its last sample are ``outside_after``) and the window is
                finished. None / False: the idle rules of the class docstring.
        """
        out = self._drain()
        now = self.clock()
        # end of the stream: no input on either topic for flush_timeout (an input thread
        # starved for a moment on a busy machine must not look like the end of the record)
        # ... and quiet as observed by this worker for that long: after a long block the
        # worker must look again before it calls the stream ended
        if self._had_input:
            self._quiet_since = None
        elif self._quiet_since is None:
            self._quiet_since = now
        with self._in_lock:
            last_in = max(self._last_enc_time, self._last_prof_time)
        quiet = 0.0 if self._quiet_since is None else min(now - self._quiet_since,
                                                          now - last_in)
        idle = quiet > self.flush_timeout_s
        # profiles after the last encoder sample wait for it (late encoder messages) until
        # an explicit flush, or encoder_wait of quiet (0: never)
        give_up = self.encoder_wait_s > 0 and quiet > max(self.encoder_wait_s,
                                                          self.flush_timeout_s)
        force = bool(flush) or give_up
        n_pending = len(self._pending)
        out.extend(self._decide(force=force, covered=idle))
        if (force or idle) and len(self._pending) < n_pending:
            self.counts["forced"] += 1  # decisions the end of the stream made
        if len(self._pending) > self.max_pending:
            # the encoder stream stalled or lags while profiles keep coming: decide the
            # oldest against the track as it is (counted), so memory stays bounded
            out.extend(self._decide(force=True, limit=len(self._pending) - self.max_pending))
        while True:
            blk = self._block(flush=force or (idle and not self._window_waits()))
            if blk is None:
                break
            a, b = blk
            out.extend(self._compute(a, b))
            self._n_done_in_kept = b
        # keep only `context` already-output profiles as the left context
        extra = self._n_done_in_kept - self.context
        for _ in range(max(extra, 0)):
            self._kept.popleft()
        if extra > 0:
            self._n_done_in_kept -= extra
        return out

    def status(self) -> dict[str, Any]:
        return {**self.counts, "pending_pose": len(self._pending),
                "epochs": [self._prof_epoch, self._enc_epoch],
                "waiting_context": len(self._kept) - self._n_done_in_kept,
                "encoder_window": int(self._track.te.shape[0])}


# --------------------------------------------------------------------------- stats


class RateMeter:
    """Events per second over a sliding window (monotonic clock)."""

    def __init__(self, window_s: float = 2.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.window_s = float(window_s)
        self.clock = clock
        self._events: deque[tuple[float, int]] = deque()
        self._lock = threading.Lock()

    def add(self, n: int = 1) -> None:
        now = self.clock()
        with self._lock:
            self._events.append((now, n))
            self._trim(now)

    def _trim(self, now: float) -> None:
        lo = now - self.window_s
        while self._events and self._events[0][0] < lo:
            self._events.popleft()

    def rate(self) -> float:
        now = self.clock()
        with self._lock:
            self._trim(now)
            total = sum(n for _, n in self._events)
        return total / self.window_s


@dataclass
class LatencyStats:
    """Receive-to-publish latency: running totals and a recent window (seconds)."""

    window: int = 2000
    _recent: deque = field(default_factory=deque)
    n: int = 0
    total: float = 0.0
    max: float = 0.0

    def add(self, latency_s: float) -> None:
        self.n += 1
        self.total += latency_s
        self.max = max(self.max, latency_s)
        self._recent.append(latency_s)
        while len(self._recent) > self.window:
            self._recent.popleft()

    def summary(self) -> dict[str, Any]:
        if not self._recent:
            return {"n": self.n, "mean_ms": None, "p50_ms": None, "p95_ms": None,
                    "max_ms": None, "recent_max_ms": None}
        r = np.array(self._recent)
        return {"n": self.n, "mean_ms": round(1e3 * self.total / self.n, 3),
                "p50_ms": round(1e3 * float(np.percentile(r, 50)), 3),
                "p95_ms": round(1e3 * float(np.percentile(r, 95)), 3),
                "max_ms": round(1e3 * self.max, 3),
                "recent_max_ms": round(1e3 * float(r.max()), 3)}
