"""The points of a bag being replayed: in memory while they are few, on disk beyond that.

:class:`PointSpool` is a sink of the bag reader (:class:`iabc_ros.io.bag.CellAccumulator`
with its per-profile metadata and encoder samples) that keeps the valid points' x, z
(float64 metres, as parsed) and pixel (int32) in memory up to ``memory_points`` points and
then moves them to three flat files in a directory of its own (20 bytes per point). Ranges
are read back with ``os.preadv`` into fresh arrays — the file pages are never mapped, so
they do not count in the process's RSS (the page cache holds them), and forked worker
processes open their own descriptors. The directory is the caller's (a temporary one
beside the output, removed at the end).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..core.errors import BagError
from .bag import CellAccumulator
from .units import check_profile_units

__all__ = ["PointSpool"]

_FILES = (("x.f64", np.float64), ("z.f64", np.float64), ("pix.i32", np.int32))


class PointSpool(CellAccumulator):
    """A reader sink that spills the points to ``directory`` beyond ``memory_points``.

    After reading, :meth:`finish` fixes the point offsets of the profiles (in reading
    order); :meth:`points` reads the points of any list of profiles.
    """

    def __init__(self, directory: str | os.PathLike | None, memory_points: int) -> None:
        super().__init__()
        self.directory = None if directory is None else Path(directory)
        self.memory_points = max(int(memory_points), 0)
        self.n_points = 0
        self.spilled = False
        self._files: list = []
        self._fds: dict[str, int] = {}
        self._pid = os.getpid()
        self.offsets: np.ndarray | None = None
        self._mem: tuple | None = None

    # ------------------------------------------------------------------ writing
    def keep_points(self, x_m: np.ndarray, z_m: np.ndarray, pixel: np.ndarray) -> None:
        self.n_points += int(x_m.shape[0])
        if not self.spilled:
            super().keep_points(x_m, z_m, pixel)
            if self.n_points <= self.memory_points or self.directory is None:
                return
            self._spill()
            return
        self._write(x_m, z_m, pixel)

    def _spill(self) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        self._files = [open(self.directory / name, "wb") for name, _ in _FILES]
        self.spilled = True
        for x, z, p in zip(self.x, self.z, self.pixel):
            self._write(x, z, p)
        self.x, self.z, self.pixel = [], [], []

    def _write(self, x_m, z_m, pixel) -> None:
        for f, a, (_, dt) in zip(self._files, (x_m, z_m, pixel), _FILES):
            arr = np.ascontiguousarray(a, dtype=dt)
            if arr.size:
                f.write(memoryview(arr).cast("B"))

    def finish(self, counts: np.ndarray) -> None:
        """End of reading: ``counts`` (P,) valid points per profile in reading order."""
        for f in self._files:
            f.close()
        self._files = []
        self.offsets = np.zeros(counts.shape[0] + 1, np.int64)
        np.cumsum(counts, out=self.offsets[1:])
        if int(self.offsets[-1]) != self.n_points:
            raise BagError("spool: the profiles' point counts do not add up")
        if not self.spilled:
            cat = [np.concatenate(a) if a else np.zeros(0, dt)
                   for a, (_, dt) in zip((self.x, self.z, self.pixel), _FILES)]
            self._mem = (cat[0], cat[1], cat[2].astype(np.int32, copy=False))
            self.x, self.z, self.pixel = [], [], []

    # ------------------------------------------------------------------ reading
    def _fd(self, name: str) -> int:
        if self._pid != os.getpid():            # a forked worker: descriptors of its own
            self._fds, self._pid = {}, os.getpid()
        fd = self._fds.get(name)
        if fd is None:
            fd = self._fds[name] = os.open(self.directory / name, os.O_RDONLY)
        return fd

    def _read(self, k: int, a: int, b: int, out: np.ndarray) -> None:
        """Elements [a, b) of file ``k`` into ``out``."""
        if self._mem is not None:
            out[:] = self._mem[k][a:b]
            return
        name, dt = _FILES[k]
        mv = memoryview(out).cast("B")
        fd, got, base = self._fd(name), 0, a * np.dtype(dt).itemsize
        while got < mv.nbytes:
            n = os.preadv(fd, [mv[got:]], base + got)
            if not n:
                raise BagError(f"spool {self.directory / name} is shorter than expected")
            got += n

    def read_range(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x_m, z_m, pixel of the points [a, b) in reading order (fresh arrays)."""
        out = (np.empty(b - a), np.empty(b - a), np.empty(b - a, np.int32))
        for k in range(3):
            self._read(k, a, b, out[k])
        return out

    def points(self, profiles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x_m, z_m, pixel of the profiles ``profiles`` (reading-order indices), joined in
        that order; runs of consecutive profiles are one read each."""
        profiles = np.asarray(profiles, dtype=np.int64)
        a, b = self.offsets[profiles], self.offsets[profiles + 1]
        n = int((b - a).sum())
        out = (np.empty(n), np.empty(n), np.empty(n, np.int32))
        if not profiles.size:
            return out
        brk = np.flatnonzero(profiles[1:] != profiles[:-1] + 1) + 1
        starts = np.concatenate([[0], brk])
        ends = np.concatenate([brk, [profiles.shape[0]]])
        pos = 0
        for s, e in zip(starts.tolist(), ends.tolist()):
            lo, hi = int(a[s]), int(b[e - 1])
            if hi > lo:
                for k in range(3):
                    self._read(k, lo, hi, out[k][pos:pos + hi - lo])
            pos += hi - lo
        return out

    def check_units(self, topic: str, chunk: int = 1 << 20) -> None:
        """:func:`~iabc_ros.io.units.check_profile_units` of all the points: its strided
        sample (step N // 1 M) read chunk by chunk, then the same median and message."""
        n = self.n_points
        if n == 0:
            return
        step = max(1, n // 1_000_000)
        chunk = max(step, chunk - chunk % step)       # chunks start on the sample's stride
        xs, zs = [], []
        for a in range(0, n, chunk):
            b = min(a + chunk, n)
            for k, keep in ((0, xs), (1, zs)):
                buf = np.empty(b - a)
                self._read(k, a, b, buf)
                keep.append(buf[::step].copy())     # a copy: the chunk itself is freed
        # the sample has fewer than 2 M points, so the check takes all of it
        check_profile_units(np.concatenate(xs), np.concatenate(zs), topic)

    def close(self) -> None:
        for f in self._files:
            f.close()
        self._files = []
        if self._pid == os.getpid():
            for fd in self._fds.values():
                os.close(fd)
        self._fds = {}

    def __getstate__(self) -> dict:
        """Pickled (to a Dask worker): the directory and the offsets, no descriptor."""
        if not self.spilled and self._mem is None:
            raise BagError("spool: only a finished spool can be sent to another process")
        d = dict(self.__dict__)
        d.update(_files=[], _fds={}, x=[], z=[], pixel=[], count=[], stamp=[], height=[],
                 width=[], enc_stamp=[], enc_pos=[])
        return d

    def __setstate__(self, d: dict) -> None:
        self.__dict__.update(d)
        self._pid = os.getpid()
