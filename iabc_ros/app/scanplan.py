"""A bag read once for a streaming replay: the synchronised scan without its points.

:func:`plan_scan` is :func:`iabc_ros.app.inputs.load_cell_points` for a bag of any size: it
reads every message once (:class:`iabc_ros.io.bag.CellBagReader`) into a
:class:`~iabc_ros.io.pointspool.PointSpool` (the points on disk beyond ``memory_points``)
and does every check and decision of ``read_cell_bag`` + ``synchronise`` +
``require_points`` on the per-profile metadata (P profiles, not N points): the same errors
in the same order, the same sort of the profiles by stamp, the same tool positions. The
result, a :class:`ScanPlan`, hands out any run of kept profiles as
:class:`~iabc_ros.core.types.CellPoints` (:meth:`ScanPlan.cell_points`), equal to the same
profiles of the in-memory ``CellPoints``.

The organised normals of a window of profiles equal those of the whole scan, bit for bit,
when the window carries the normals' context (``half_window_profiles`` kept profiles on each
side) and the three scan-wide samples the normals take over all N points:
:func:`scan_normal_stats` computes them from the spool, chunk by chunk (the pixel / profile
spacing medians behind ``max_distance``, the float32 grid's origin, the mean view
direction). :func:`window_spans` cuts the scan into windows.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..compensation import compensate_jit as _cjit
from ..compensation import normals as _normals
from ..core.errors import CalibrationError, SyncError
from ..core.sync import DEFAULT_MAX_ENCODER_GAP_S, tool_positions
from ..core.types import CellPoints, Scan
from ..io.bag import BagReport, CellBagReader
from ..io.pointspool import PointSpool

__all__ = ["ScanPlan", "plan_scan", "scan_normal_stats", "window_spans"]


@dataclass
class ScanPlan:
    """The synchronised scan of a bag without its points (those are in ``spool``).

    Per kept profile, in stamp order: ``orig`` its index in reading order (its spool range),
    ``stamp``, ``height``, ``width``, ``count`` (valid points), ``position`` (tool position,
    mm); ``offsets`` (P+1,) the point offsets in the kept scan.
    """

    spool: PointSpool
    orig: np.ndarray
    stamp: np.ndarray
    height: np.ndarray
    width: np.ndarray
    count: np.ndarray
    offsets: np.ndarray
    position: np.ndarray
    n_profiles_in: int
    n_outside: int
    n_gap: int
    frame_id: str
    report: BagReport

    @property
    def n_profiles(self) -> int:
        return int(self.stamp.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.offsets[-1])

    def summary(self) -> str:
        """:meth:`CellPoints.summary` of the whole scan."""
        return (f"{self.n_profiles} of {self.n_profiles_in} profiles synchronised "
                f"({self.n_outside} outside the encoder record, {self.n_gap} across encoder gaps), "
                f"{self.n_points} points")

    def cell_points(self, lo: int, hi: int) -> CellPoints:
        """The kept profiles [lo, hi) as CellPoints (mm), profile indices from 0."""
        x, z, pix = self.spool.points(self.orig[lo:hi])
        np.multiply(x, 1000.0, out=x)
        np.multiply(z, 1000.0, out=z)
        counts = self.count[lo:hi]
        offsets = np.zeros(hi - lo + 1, np.int64)
        np.cumsum(counts, out=offsets[1:])
        scan = Scan(self.stamp[lo:hi], offsets, x, z, pix, self.height[lo:hi], self.width[lo:hi],
                    frame_id=self.frame_id)
        prof_pos = self.position[lo:hi]
        tool = np.repeat(prof_pos, counts, axis=0)
        return CellPoints(scan, tool, prof_pos, hi - lo, 0, 0)


def plan_scan(bags: str | Path | Sequence[str | Path], *, profile_topic: str = "/lds/profile",
              encoder_topic: str = "/axes/joint_states",
              axis_names: Sequence[str] = ("x", "y", "z"), time_offset_s: float = 0.0,
              max_encoder_gap_s: float = DEFAULT_MAX_ENCODER_GAP_S,
              spool_dir: str | Path | None = None, memory_points: int = 2_000_000,
              progress: Callable[[int, int], None] | None = None, fast: bool = True) -> ScanPlan:
    """Read bags once and synchronise (see the module docstring); the points stay in
    memory up to ``memory_points`` points, beyond that in ``spool_dir`` (which the caller
    removes; None: always in memory).

    Raises:
        what :func:`iabc_ros.app.inputs.load_cell_points` raises, in the same order.
    """
    bag = CellBagReader(bags, profile_topic, encoder_topic, axis_names)
    spool = PointSpool(spool_dir, memory_points)
    try:
        bag.read(spool, progress, fast=fast)
        # read_cell_bag's checks and conversions, on the metadata and the spool
        count = bag.profile_counts(spool)
        spool.finish(count)
        spool.check_units(profile_topic)
        stamps = bag.profile_stamps(spool)
        order = np.arange(stamps.shape[0])
        unsorted = bool(np.any(np.diff(stamps) < 0))
        if unsorted:
            order = np.argsort(stamps, kind="stable")
        bag.note_profiles(spool.n_points, unsorted and stamps.shape[0] > 1)
        track = bag.encoder_track(spool)
        # synchronise + require_points, on the stamps
        st = stamps[order]
        sync = tool_positions(st, track, offset_s=time_offset_s, max_gap_s=max_encoder_gap_s)
        keep = order[sync.ok]
        kcount = count[keep]
        offsets = np.zeros(keep.shape[0] + 1, np.int64)
        np.cumsum(kcount, out=offsets[1:])
        frames = bag.report.profile_frame_ids
        plan = ScanPlan(spool, keep, st[sync.ok], np.array(spool.height, np.int32)[keep],
                        np.array(spool.width, np.int32)[keep], kcount, offsets,
                        sync.position[sync.ok], int(stamps.shape[0]), int(sync.n_outside),
                        int(sync.n_gap), frames[0] if frames else "lds", bag.report)
        spool.stamp, spool.count, spool.height, spool.width = [], [], [], []
        spool.enc_stamp, spool.enc_pos = [], []
        if plan.n_profiles == 0:
            raise SyncError(
                f"no profile overlaps the encoder record ({plan.n_outside} outside, {plan.n_gap} "
                f"in gaps > {max_encoder_gap_s:g} s); check the encoder topic, the clocks and "
                "--time-offset")
        if plan.n_points == 0:
            raise CalibrationError("the synchronised profiles contain no valid point")
        return plan
    except BaseException:
        spool.close()
        raise


def window_spans(plan: ScanPlan, window_points: int, *, context: int = 0,
                 max_profiles: int | None = None) -> list[tuple[int, int]]:
    """Runs [lo, hi) of kept profiles of about ``window_points`` points each (whole
    profiles, at least one); ``max_profiles`` bounds the profiles of a window, so that its
    dense grid (with ``context`` profiles on each side) stays within the normals' limit."""
    limit = plan.n_profiles
    if max_profiles is None:
        cells = int((plan.height.astype(np.int64) * plan.width).max()) + 2 * 6 + 1
        max_profiles = max(1, _normals._DENSE_GRID_LIMIT // 2 // cells - 2 * context - 4)
    spans = []
    lo = 0
    while lo < limit:
        hi = int(np.searchsorted(plan.offsets, plan.offsets[lo] + int(window_points),
                                 side="right"))
        hi = min(max(hi - 1, lo + 1), limit, lo + int(max_profiles))
        spans.append((lo, hi))
        lo = hi
    return spans


def scan_normal_stats(plan: ScanPlan, hand_eye: Any, z_l: float, *,
                      half_window_pixels: int = 6, half_window_profiles: int = 2,
                      chunk_points: int = 2_000_000) -> dict:
    """The scan-wide samples of ``normals_organised(refine='separable')`` over all N points
    of the kept scan, from the spool chunk by chunk (ideal points of the sampled rows only):

    * ``max_distance`` = 4·hypot(k·h_pix, m·h_prof), h the medians of the distances from the
      points 0, s, 2s, … (s = max(1, N // 50 000)) to their (pixel + 1) / (profile + 1)
      neighbours (``normals_jit.sample_spacing``'s walk, as a ``searchsorted``);
    * ``origin``: the mean of the ideal points 0, t, 2t, … (t = max(1, N // 4096)), the
      float32 grid's origin (``grid.dense_grid_jit``);
    * ``view_mean``: the mean of (L_W − P) over the same rows (``normals._separable_finish``);
    * ``dense``: whether the whole scan's grid is within the normals' dense-grid limit.
    """
    k, m = max(int(half_window_pixels), 1), max(int(half_window_profiles), 0)
    N = plan.n_points
    s_sp = max(1, N // _normals._SPACING_SAMPLE)
    s_o = max(1, N // 4096)
    t, R = hand_eye.translation, hand_eye.rotation
    d_pix: list[np.ndarray] = []
    d_prof: list[np.ndarray] = []
    Ps: list[np.ndarray] = []
    Ls: list[np.ndarray] = []
    P_all = plan.n_profiles
    pix_lo, pix_hi = np.iinfo(np.int64).max, -1
    lo = 0
    while lo < P_all:
        # a chunk of whole profiles of about chunk_points points, + 1 profile of context
        hi = int(np.searchsorted(plan.offsets, plan.offsets[lo] + chunk_points, side="right"))
        hi = min(max(hi - 1, lo + 1), P_all)
        hc = min(hi + 1, P_all)
        x, z, pix = plan.spool.points(plan.orig[lo:hc])          # metres, as read
        prof = np.repeat(np.arange(hc - lo, dtype=np.int64), plan.count[lo:hc])
        A = int(plan.offsets[lo])
        nA = int(plan.offsets[hi]) - A          # the chunk's own points
        if nA:
            pix_lo = min(pix_lo, int(pix[:nA].min()))
            pix_hi = max(pix_hi, int(pix[:nA].max()))
        rows = np.arange((-A) % s_o, nA, s_o)                 # origin / view rows
        smp = np.arange((-A) % s_sp, nA, s_sp)                # spacing samples
        j = smp + 1
        inb = j < x.shape[0]
        jj, ii = j[inb], smp[inb]
        ok = (prof[jj] == prof[ii]) & (pix[jj] == pix[ii] + 1)
        jj, ii = jj[ok], ii[ok]
        if m > 0:
            # the first point at or after (profile + 1, same pixel) in (profile, pixel)
            # order; a neighbour if it is exactly that
            key = (prof << 32) | pix.astype(np.int64)
            target = key[smp] + (1 << 32)
            jn = np.searchsorted(key, target)
            hit = jn < key.shape[0]
            hit[hit] = key[jn[hit]] == target[hit]
            ii2, jn = smp[hit], jn[hit]
        else:
            ii2 = jn = np.zeros(0, np.int64)
        # the ideal points of the rows needed (the forward model is per point)
        need = np.unique(np.concatenate([rows, ii, jj, ii2, jn]))
        tl = np.ascontiguousarray(plan.position[lo:hc][prof[need]])
        Pn = np.empty((need.shape[0], 3))
        _cjit.forward(x[need] * 1000.0, z[need] * 1000.0, tl, t, R, Pn)

        def at(idx):
            return Pn[np.searchsorted(need, idx)]

        if rows.size:
            Ps.append(at(rows))
            Ls.append(_normals.laser_emitter_positions(tl[np.searchsorted(need, rows)],
                                                       hand_eye, z_l))
        for a_, b_, out_ in ((ii, jj, d_pix), (ii2, jn, d_prof)):
            if a_.size:
                Pa, Pb = at(a_), at(b_)
                dx = Pb[:, 0] - Pa[:, 0]
                dy = Pb[:, 1] - Pa[:, 1]
                dz = Pb[:, 2] - Pa[:, 2]
                out_.append(np.sqrt(dx * dx + dy * dy + dz * dz))
        lo = hi

    def med(parts):
        d = np.concatenate(parts) if parts else np.zeros(0)
        return float(np.median(d)) if d.size else float("nan")

    h_pix = med(d_pix)
    h_prof = med(d_prof) if m > 0 else 0.0
    hp = h_pix if np.isfinite(h_pix) else 0.0
    hq = h_prof if np.isfinite(h_prof) else 0.0
    md = 4.0 * float(np.hypot(k * hp, m * hq))
    if not md > 0:
        md = np.inf
    Pm = np.concatenate(Ps)
    Lm = np.concatenate(Ls)
    has = np.flatnonzero(plan.count > 0)
    p_rows = (int(has[-1] - has[0]) + 1 + 2 * m) if has.size else 0
    p_cols = (pix_hi - pix_lo + 1 + 2 * k) if pix_hi >= 0 else 0
    return {"max_distance": md, "origin": Pm.mean(axis=0), "view_mean": np.mean(Lm - Pm, axis=0),
            "pixel_spacing": h_pix, "profile_spacing": h_prof,
            "dense": p_rows * p_cols <= _normals._DENSE_GRID_LIMIT, "grid_cells": p_rows * p_cols}
