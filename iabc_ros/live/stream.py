"""The compensation node's streaming engine (ROS-free): profiles and encoder samples in,
compensated clouds out, equal to the offline compensation of the same data.

* the tool position of a profile is interpolated with :func:`iabc_ros.core.sync.tool_positions`'
  formula (:func:`~iabc_ros.core.sync.interpolate_bracketed`), relative to the *first* encoder
  sample of the stream (``t0``), so that the float64 arithmetic is the offline one, bit for bit;
* :class:`StreamCompensator` decides each profile's pose as soon as an encoder sample *newer*
  than its stamp (+ offset) has arrived, keeps the kept profiles in order (empty profiles
  included, profiles without a pose left out, exactly as in the offline
  :class:`~iabc_ros.core.types.Scan`), and compensates them in blocks with
  ``context_profiles`` kept profiles on either side, which is what the organised normals
  (:func:`iabc_ros.compensation.normals.normals_organised`, ±``half_window_profiles``) look at;
* the clouds come from :func:`iabc_ros.io.cloud.scatter_clouds`, like ``iabc compensate``'s.
"""

from __future__ import annotations

import inspect
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from ..compensation.normals import normals_organised
from ..core.sync import interpolate_bracketed
from ..core.types import CellPoints, Scan
from ..io.cloud import ParsedProfile, scatter_clouds
from .capture import LastSampleCheck

__all__ = ["CompensatedProfile", "StreamCompensator", "default_context_profiles"]


@dataclass
class CompensatedProfile:
    """One output cloud: the input's stamp and shape, xyz float32 metres (NaN = invalid)."""

    stamp_ns: int
    height: int
    width: int
    xyz: np.ndarray  # (height*width, 3) float32 metres
    recv_time: float  # time.monotonic() when the input profile arrived
    n_valid: int = 0
    #: the extra joints (the rotary table's angle, rad) at the profile's stamp, or None
    extra: np.ndarray | None = None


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
    """Encoder samples of one epoch: t0 (first stamp), trimmed stamps and positions (mm;
    extra joints after x, y, z — the rotary table's angle — as they came, radians)."""

    __slots__ = ("t0", "te", "pe")

    def __init__(self) -> None:
        self.t0: int | None = None
        self.te = np.zeros(0, np.int64)
        self.pe = np.zeros((0, 3))

    def append(self, new_t: list[int], new_p: list[tuple]) -> None:
        if not new_t:
            return
        width = len(new_p[0])
        if any(len(p) != width for p in new_p) or (self.te.size and self.pe.shape[1] != width):
            # the joints read changed (a calibration with / without a rotary axis): a new track
            keep = [k for k, p in enumerate(new_p) if len(p) == len(new_p[-1])]
            new_t, new_p = [new_t[k] for k in keep], [new_p[k] for k in keep]
            width = len(new_p[0])
            self.t0, self.te, self.pe = None, np.zeros(0, np.int64), np.zeros((0, width))
        if self.t0 is None:
            self.t0 = int(new_t[0])
        pm = np.array(new_p, dtype=np.float64).reshape(-1, width)
        pm[:, :3] *= 1000.0  # metres -> mm exactly like the offline reader
        self.te = np.concatenate([self.te, np.array(new_t, np.int64)])
        self.pe = pm if not self.pe.size else np.concatenate([self.pe, pm])
        new_t.clear()
        new_p.clear()

    def trim(self, te_rel: np.ndarray, t_keep: float) -> None:
        """Drop samples no longer needed for times >= t_keep (te_rel = te - t0)."""
        j = int(np.searchsorted(te_rel, t_keep, side="right")) - 2
        if j > 0:
            self.te = self.te[j:]
            self.pe = self.pe[j:]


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
        self.own_extra = np.zeros((0, 0))
        self.reset()

    # -- configuration / state
    def reset(self) -> None:
        """Forget every profile, encoder sample and counter (a new stream)."""
        with self._in_lock:
            self._in_prof.clear()
            self._in_enc.clear()
        self._enc_store = LastSampleCheck()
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
        """One encoder sample: (x, y, z) metres of the configured axes, then any extra
        joints (the rotary table's angle, radians), interpolated at the profile stamps like
        the axes; a compensate callable finds them in :attr:`own_extra`."""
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
        pos, ok, gap = interpolate_bracketed(tpd, te, track.pe, self.max_gap_s * 1e9)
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

    def _cell_points(self, profs: Sequence[_Prof]) -> tuple[CellPoints, np.ndarray]:
        counts = np.array([p.x_mm.shape[0] for p in profs], dtype=np.int64)
        offsets = np.zeros(len(profs) + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        scan = Scan(np.array([p.stamp_ns for p in profs], np.int64), offsets,
                    np.concatenate([p.x_mm for p in profs]),
                    np.concatenate([p.z_mm for p in profs]),
                    np.concatenate([p.pixel for p in profs]).astype(np.int32, copy=False),
                    np.array([p.height for p in profs], np.int32),
                    np.array([p.width for p in profs], np.int32))
        try:  # every profile decided with the same joints (the usual case)
            full = np.array([p.position for p in profs], dtype=np.float64).reshape(len(profs), -1)
        except ValueError:  # some decided before the joints read changed: NaN where missing
            full = np.full((len(profs), max(p.position.shape[0] for p in profs)), np.nan)
            for k, p in enumerate(profs):
                full[k, :p.position.shape[0]] = p.position
        #: the extra joints (after x, y, z) at each profile of the block, context included:
        #: (P, k), NaN for a profile decided before they were read
        self.own_extra = full[:, 3:]
        prof_pos = np.ascontiguousarray(full[:, :3])
        tool = np.repeat(prof_pos, counts, axis=0)
        return CellPoints(scan, tool, prof_pos, len(profs), 0, 0), offsets

    def _compute(self, a: int, b: int) -> list[CompensatedProfile]:
        lo = max(0, a - self.context)
        hi = min(len(self._kept), b + self.context)
        profs = [self._kept[k] for k in range(lo, hi)]
        t_start = time.perf_counter()
        ks = [k for k in range(a, b) if not self._kept[k].skip]
        sizes = np.array([self._kept[k].height * self._kept[k].width for k in ks], np.int64)
        xyz = starts = n_valid = None
        if self.compensate is not None:
            cp, offsets = self._cell_points(profs)
            #: the block's own profiles [a, b) among its points' profiles (the rest is
            #: context): what a compensate callable counts
            self.own_profiles = (a - lo, b - lo)
            try:
                pts_mm = np.asarray(self.compensate(cp), dtype=np.float64)
                xyz, starts, n_valid = scatter_clouds(
                    pts_mm, cp.scan.pixel, offsets, np.array([k - lo for k in ks], np.int64),
                    sizes)
            except Exception as exc:  # noqa: BLE001 - reported, the stream goes on
                self.counts["errors"] += 1
                self.last_error = f"compensation failed: {exc}"
                xyz = None
        if xyz is None:  # no compensation: the clouds are all NaN
            starts = np.zeros(len(ks) + 1, np.int64)
            np.cumsum(sizes, out=starts[1:])
            xyz = np.full((int(starts[-1]), 3), np.nan, np.float32)
            n_valid = np.zeros(len(ks), np.int64)
        out = []
        for q, k in enumerate(ks):
            p = self._kept[k]
            out.append(CompensatedProfile(p.stamp_ns, p.height, p.width,
                                          xyz[starts[q]:starts[q + 1]], p.recv_time,
                                          int(n_valid[q]),
                                          p.position[3:] if p.position.shape[0] > 3 else None))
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


def default_context_profiles() -> int:
    """Neighbouring profiles (each side) the organised normals use by default."""
    try:
        p = inspect.signature(normals_organised).parameters["half_window_profiles"]
        return int(p.default)
    except (KeyError, TypeError, ValueError):  # pragma: no cover - defensive
        return 2
