"""The calibration node's capture buffer (ROS-free): raw profiles and encoder samples as
they arrive, turned into the Scan / EncoderTrack the offline reader would build.

* profiles are kept as the parser returns them (float64 metres, valid points only, pixel
  index) and converted to millimetres exactly like :func:`iabc_ros.io.bag.read_cell_bag`
  does (concatenate, then multiply by 1000), sorted by header stamp with a stable sort;
* encoder samples are validated on arrival with the offline policy
  (:func:`iabc_ros.core.sync.validate_encoders`: exact repeats dropped, non-finite positions
  dropped; a conflicting repeat or a stamp going backwards is refused and counted — the
  offline reader refuses the whole bag instead).

Synchronisation happens at calibrate time through :func:`iabc_ros.core.sync.synchronise`,
so the node's calibration is the offline one.
"""

from __future__ import annotations

import math
import os
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..core.errors import IabcError
from ..core.sync import tool_positions
from ..core.types import EncoderTrack, Scan
from ..io.cloud import ParsedProfile
from ..io.joints import AxisError, AxisMapper
from ..io.spool import CaptureSpool, SpoolError, read_spool
from ..io.units import check_axis_units, check_profile_units

__all__ = ["CaptureBuffer", "EncoderStore", "LastSampleCheck", "ProfileStore", "SpoolOpened",
           "open_spool", "sync_counts"]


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
        if not all(math.isfinite(v) for v in p):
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

    def clear(self) -> None:
        self._t.clear()
        self._p.clear()
        self.counts = dict.fromkeys(self.counts, 0)

    def to_track(self, check_units: bool = True, topic: str = "encoder topic") -> EncoderTrack:
        """EncoderTrack in mm, converted like :func:`read_cell_bag` (metres × 1000)."""
        t = np.array(self._t, dtype=np.int64)
        p = np.array(self._p, dtype=np.float64).reshape(-1, 3)
        if check_units:
            check_axis_units(p, topic)
        track = EncoderTrack(t, p)
        track.position *= 1000.0
        return track


class LastSampleCheck:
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

    def counts(self) -> np.ndarray:
        """(P,) int64 valid points of each buffered profile."""
        return np.array(self._count, dtype=np.int64)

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
        if check_units:
            check_profile_units(x_s, z_s, topic)
        # concatenate made fresh arrays: scale in place, exactly like the offline reader
        np.multiply(x_s, 1000.0, out=x_s)
        np.multiply(z_s, 1000.0, out=z_s)
        offsets = np.zeros(count.shape[0] + 1, dtype=np.int64)
        np.cumsum(count, out=offsets[1:])
        stamps = np.array(self._stamp, dtype=np.int64)
        frame = next(iter(self.frames)) if self.frames else "lds"
        scan = Scan(stamps, offsets, x_s, z_s, pixel, np.array(self._h, np.int32),
                    np.array(self._w, np.int32), frame_id=frame)
        return scan.sorted_by_stamp()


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
        self._ring_store = LastSampleCheck()  # validation state of the live encoder stream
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
        """Forget the capture, and the encoder samples seen before it: a bag played again
        after a clear starts a new time base (the ring's samples of the first run would be
        added as the new capture's preroll, and then every replayed sample refused as older)."""
        self.profiles.clear()
        self.encoders.clear()
        self._ring.clear()
        self._ring_store.clear()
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

    @property
    def recording(self) -> bool:
        """Encoder samples go into the capture: capturing, or the tail after a stop."""
        return self.capturing or self._tail_open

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


def sync_counts(capture: CaptureBuffer, time_offset_s: float, max_gap_s: float) -> dict:
    """How many buffered profiles / points have a pose, and why the others do not
    (the synchronisation of :func:`iabc_ros.core.sync.tool_positions`, counts only)."""
    out = {"profiles_synchronised": 0, "points_synchronised": 0, "outside": 0, "gap": 0}
    n_prof = capture.profiles.n_profiles
    if n_prof and len(capture.encoders):
        enc = capture.encoders
        track = EncoderTrack(enc.stamps(), enc.positions_m())
        try:
            r = tool_positions(capture.profiles.stamps(), track, offset_s=time_offset_s,
                               max_gap_s=max_gap_s)
        except IabcError:
            return out
        counts = capture.profiles.counts()
        out = {"profiles_synchronised": r.n_ok, "points_synchronised": int(counts[r.ok].sum()),
               "outside": r.n_outside, "gap": r.n_gap}
    elif n_prof:
        out["outside"] = n_prof
    return out


@dataclass
class SpoolOpened:
    """What :func:`open_spool` did: the capture it recovered (``recovered``: the spool's
    summary, ``message``: one line for the log), and what went wrong (``error``; the spool is
    then not used, the capture goes on in memory; ``unreadable``: where an unreadable spool
    was moved)."""

    recovered: dict | None = None
    message: str | None = None
    error: str | None = None
    unreadable: str | None = None


def open_spool(capture: CaptureBuffer, path: Path, header: dict[str, Any],
               stamp: str) -> SpoolOpened:
    """Recover a capture left in the spool ``path`` by a previous run into the (empty)
    ``capture``, then attach the spool so that everything buffered from now on is appended.

    An unreadable spool is renamed ``<path>.unreadable-<stamp>`` and a fresh one started; a
    torn last record is dropped and said so. Never raises: the reasons are in the result.
    """
    res = SpoolOpened()
    contents = None
    if path.exists():
        try:
            contents = read_spool(path)
        except (SpoolError, OSError) as exc:
            bad = path.with_name(f"{path.name}.unreadable-{stamp}")
            res.error = f"capture spool not readable ({exc})"
            try:
                os.replace(path, bad)
                res.unreadable = str(bad)
                res.error += f"; kept as {bad}"
            except OSError:
                pass
    if contents is not None and not contents.empty:
        capture.restore(contents.profiles, contents.encoders, max(contents.segments, 1))
        res.recovered = contents.summary()
        msg = (f"recovered the capture from {path}: {len(contents.profiles)} profiles, "
               f"{contents.n_points} points, {len(contents.encoders)} encoder samples"
               + (" (the node stopped while capturing)" if contents.capturing else ""))
        if contents.dropped_bytes:
            msg += (f"; {contents.dropped_bytes} bytes after the last complete record "
                    f"dropped ({contents.problem})")
        if contents.header.get("axis_names") not in (None, header.get("axis_names")):
            msg += f"; spooled with axis_names {contents.header['axis_names']}"
        res.message = msg
    spool = CaptureSpool(path, header)
    try:
        if contents is not None and contents.good_bytes:
            spool.open(keep_bytes=contents.good_bytes, records=contents.records)
        else:
            spool.open()
    except SpoolError as exc:
        res.error = str(exc)
        return res
    capture.spool = spool
    return res
