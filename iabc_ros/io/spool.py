"""Crash-safe spool of the calibration node's capture (ROS-free).

While the calibration node buffers a capture it appends every buffered profile and every
buffered encoder sample to an append-only file, so that a node killed in the middle of a
capture (SIGKILL, OOM killer, power cut after the last fsync) finds the capture again when
it restarts.

File format (little-endian)::

    b"IABCSPL\\x01"                          8-byte magic + version
    record*                                  each: u32 length, u32 crc32(payload), payload

    payload = 1 type byte + body
      b"H"  JSON header (version, created, pid, node, axis names, topics)
      b"S"  capture (segment) started          b"T"  capture stopped
      b"P"  profile: i64 stamp_ns, i32 height, i32 width, i32 n, u16 len(frame_id),
            frame_id (utf-8), n float64 x_m, n float64 z_m, n int32 pixel
      b"E"  encoder sample: i64 stamp_ns, 3 float64 positions (metres, X Y Z axes)

A record is written with one ``write`` call; the file is fsync'ed at most every
``fsync_interval_s`` (:meth:`CaptureSpool.sync`, called from the node's timer). SIGKILL
loses nothing that was written (the data is in the page cache); a torn or corrupt record
(short, bad length, CRC mismatch) ends the readable part: :func:`read_spool` returns
everything before it and says how many bytes were dropped, and :meth:`CaptureSpool.open`
truncates the file there before appending again. Nothing in the file is ever executed
or unpickled.
"""

from __future__ import annotations

import json
import os
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import IabcError
from .cloud import ParsedProfile

__all__ = ["MAGIC", "SpoolError", "SpoolContents", "CaptureSpool", "read_spool"]

MAGIC = b"IABCSPL\x01"
_REC = struct.Struct("<II")
_PROF = struct.Struct("<qiiiH")
_ENC = struct.Struct("<qddd")
#: a record longer than this is taken as corruption (a 50 M-point capture is not one record)
MAX_RECORD = 1 << 30


class SpoolError(IabcError):
    """The capture spool cannot be written or is not a spool file."""


@dataclass
class SpoolContents:
    """What :func:`read_spool` recovered from a spool file."""

    path: str
    header: dict = field(default_factory=dict)
    profiles: list = field(default_factory=list)       # ParsedProfile, in arrival order
    encoders: list = field(default_factory=list)       # (stamp_ns, (x, y, z) metres)
    segments: int = 0
    capturing: bool = False     # the last segment was not stopped (killed while capturing)
    records: int = 0
    good_bytes: int = 0         # the valid prefix of the file
    dropped_bytes: int = 0      # after the valid prefix (a torn or corrupt record)
    problem: str | None = None  # why the rest was dropped

    @property
    def n_points(self) -> int:
        return sum(p.n_points for p in self.profiles)

    @property
    def empty(self) -> bool:
        return not self.profiles and not self.encoders

    def summary(self) -> dict[str, Any]:
        return {"path": self.path, "profiles": len(self.profiles), "points": self.n_points,
                "encoder_samples": len(self.encoders), "segments": self.segments,
                "was_capturing": self.capturing, "records": self.records,
                "dropped_bytes": self.dropped_bytes, "problem": self.problem}


def _record(payload: bytes) -> bytes:
    return _REC.pack(len(payload), zlib.crc32(payload)) + payload


def _profile_payload(prof: ParsedProfile) -> bytes:
    frame = str(prof.frame_id).encode("utf-8")[:65535]
    n = prof.n_points
    return b"".join((b"P", _PROF.pack(int(prof.stamp_ns), int(prof.height), int(prof.width),
                                      n, len(frame)), frame,
                     np.ascontiguousarray(prof.x_m, dtype="<f8").tobytes(),
                     np.ascontiguousarray(prof.z_m, dtype="<f8").tobytes(),
                     np.ascontiguousarray(prof.pixel, dtype="<i4").tobytes()))


def _parse_profile(body: memoryview) -> ParsedProfile:
    stamp, h, w, n, nf = _PROF.unpack_from(body, 0)
    pos = _PROF.size
    if n < 0 or h < 0 or w < 0 or len(body) != pos + nf + 20 * n:
        raise ValueError("profile record of the wrong size")
    frame = bytes(body[pos:pos + nf]).decode("utf-8")
    pos += nf
    x = np.frombuffer(body, "<f8", n, pos).astype(np.float64)
    pos += 8 * n
    z = np.frombuffer(body, "<f8", n, pos).astype(np.float64)
    pos += 8 * n
    pix = np.frombuffer(body, "<i4", n, pos).astype(np.int32)
    return ParsedProfile(x, z, pix, int(h), int(w), int(stamp), frame)


def read_spool(path: str | os.PathLike) -> SpoolContents:
    """Read a spool file: everything up to the first torn or corrupt record.

    Raises:
        SpoolError: the file exists but does not start with the spool magic.
        FileNotFoundError: no such file.
    """
    path = Path(path)
    raw = path.read_bytes()
    out = SpoolContents(str(path))
    if not raw.startswith(MAGIC):
        if len(raw) < len(MAGIC) and MAGIC.startswith(raw):  # torn while being created
            out.dropped_bytes = len(raw)
            out.problem = "torn file header"
            return out
        raise SpoolError(f"{path} is not an iabc capture spool (bad magic)")
    mv = memoryview(raw)
    pos = len(MAGIC)
    end = len(raw)
    problem = None
    while pos < end:
        if end - pos < _REC.size:
            problem = f"torn record header at byte {pos}"
            break
        length, crc = _REC.unpack_from(mv, pos)
        if length < 1 or length > MAX_RECORD:
            problem = f"bad record length {length} at byte {pos}"
            break
        if pos + _REC.size + length > end:
            problem = f"torn record at byte {pos} ({length} bytes announced)"
            break
        payload = mv[pos + _REC.size:pos + _REC.size + length]
        if zlib.crc32(payload) != crc:
            problem = f"CRC mismatch in the record at byte {pos}"
            break
        kind, body = bytes(payload[:1]), payload[1:]
        try:
            if kind == b"P":
                out.profiles.append(_parse_profile(body))
            elif kind == b"E":
                if len(body) != _ENC.size:
                    raise ValueError("encoder record of the wrong size")
                t, a, b, c = _ENC.unpack_from(body, 0)
                out.encoders.append((int(t), (a, b, c)))
            elif kind == b"S":
                out.segments += 1
                out.capturing = True
            elif kind == b"T":
                out.capturing = False
            elif kind == b"H":
                out.header = json.loads(bytes(body).decode("utf-8"))
            else:
                raise ValueError(f"unknown record type {kind!r}")
        except (ValueError, UnicodeDecodeError, struct.error) as exc:
            problem = f"bad record at byte {pos}: {exc}"
            break
        out.records += 1
        pos += _REC.size + length
    out.good_bytes = pos
    out.dropped_bytes = end - pos
    out.problem = problem
    return out


class CaptureSpool:
    """The append side (one writer; a second process on the same file is refused).

    Every method that writes catches ``OSError``: the spool then stops (``error`` says
    why) and the capture goes on in memory — a full disk must not lose the capture that
    is still in memory.
    """

    def __init__(self, path: str | os.PathLike, header: dict | None = None,
                 fsync_interval_s: float = 1.0) -> None:
        self.path = Path(path)
        self.header = dict(header or {})
        self.fsync_interval_s = float(fsync_interval_s)
        self.error: str | None = None
        self.bytes = 0
        self.records = 0
        self._fd: int | None = None
        self._dirty = False
        self._last_sync = time.monotonic()
        self._lock = threading.Lock()

    # -- open / close
    def open(self, keep_bytes: int | None = None, records: int = 0) -> None:
        """Open for appending. ``keep_bytes``: length of the valid prefix of an existing
        file (from :func:`read_spool`) to keep — the rest is cut off; None starts afresh.

        Raises:
            SpoolError: the directory cannot be created, the file cannot be opened, or
                another process holds it.
        """
        import fcntl

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise SpoolError(f"cannot open the capture spool {self.path}: {exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise SpoolError(f"the capture spool {self.path} is in use by another process "
                             "(another calibration node with the same name and spool_dir?)"
                             ) from None
        self._fd = fd
        try:
            if keep_bytes is None or keep_bytes < len(MAGIC):
                self._start_file()
            else:
                os.ftruncate(fd, keep_bytes)
                os.lseek(fd, 0, os.SEEK_END)
                self.bytes = keep_bytes
                self.records = int(records)
            self._sync_now()
        except OSError as exc:
            self._fail(exc)

    def _start_file(self) -> None:
        os.ftruncate(self._fd, 0)
        os.lseek(self._fd, 0, os.SEEK_SET)
        hdr = {"version": 1, "created": time.time(), "pid": os.getpid(), **self.header}
        data = MAGIC + _record(b"H" + json.dumps(hdr, sort_keys=True).encode("utf-8"))
        self._write_all(data)
        self.bytes = len(data)
        self.records = 1

    def close(self) -> None:
        with self._lock:
            if self._fd is None:
                return
            try:
                if self._dirty:
                    os.fsync(self._fd)
            except OSError:
                pass
            os.close(self._fd)
            self._fd = None

    @property
    def active(self) -> bool:
        return self._fd is not None and self.error is None

    def _fail(self, exc: OSError) -> None:
        self.error = f"capture spool {self.path} stopped: {exc} (the capture goes on in memory)"

    def _write_all(self, data: bytes) -> None:
        mv = memoryview(data)
        while mv:
            n = os.write(self._fd, mv)
            mv = mv[n:]
        self._dirty = True

    def _append(self, payload: bytes) -> None:
        with self._lock:
            if not self.active:
                return
            rec = _record(payload)
            try:
                self._write_all(rec)
            except OSError as exc:
                self._fail(exc)
                return
            self.bytes += len(rec)
            self.records += 1

    # -- records
    def profile(self, prof: ParsedProfile) -> None:
        self._append(_profile_payload(prof))

    def encoder(self, stamp_ns: int, pos_m: tuple) -> None:
        self._append(b"E" + _ENC.pack(int(stamp_ns), float(pos_m[0]), float(pos_m[1]),
                                      float(pos_m[2])))

    def start(self) -> None:
        self._append(b"S")

    def stop(self) -> None:
        self._append(b"T")

    def reset(self) -> None:
        """Empty the spool (header only), e.g. on ~/clear or after a calibration."""
        with self._lock:
            if not self.active:
                return
            try:
                self._start_file()
                self._sync_now()
            except OSError as exc:
                self._fail(exc)

    def sync(self, force: bool = False) -> None:
        """fsync if something was written and ``fsync_interval_s`` has passed."""
        with self._lock:
            if not self.active or not self._dirty:
                return
            if not force and time.monotonic() - self._last_sync < self.fsync_interval_s:
                return
            try:
                self._sync_now()
            except OSError as exc:
                self._fail(exc)

    def _sync_now(self) -> None:
        os.fsync(self._fd)
        self._dirty = False
        self._last_sync = time.monotonic()

    def status(self) -> dict[str, Any]:
        return {"path": str(self.path), "bytes": self.bytes, "records": self.records,
                "active": self.active, "error": self.error}
