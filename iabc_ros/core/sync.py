"""Tool position at the profile stamps: linear interpolation between encoder samples.

Profiles before the first / after the last encoder sample, or whose bracketing samples
are further apart than ``max_gap_s``, are dropped and counted, never guessed. Times are
handled as int64 ns differences to the first encoder sample, converted to float64 only
after the subtraction, so nanosecond precision is kept for any epoch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import CalibrationError, SyncError
from .types import CellPoints, EncoderTrack, Scan

__all__ = ["SyncResult", "tool_positions", "validate_encoders", "interpolate_positions",
           "interpolate_bracketed", "central_velocity", "synchronise", "require_points",
           "DEFAULT_MAX_ENCODER_GAP_S"]

#: Largest allowed gap between the two encoder samples bracketing a profile stamp, s.
DEFAULT_MAX_ENCODER_GAP_S = 0.02


@dataclass
class SyncResult:
    """Interpolated tool positions at the profile stamps.

    Attributes:
        position: (P, 3) float64 tool position p_T in mm; NaN rows where ``ok`` is false.
        ok: (P,) bool, the profile has an interpolated position.
        n_outside: profiles before the first or after the last encoder sample.
        n_gap: profiles whose two bracketing encoder samples are more than max_gap_s apart.
    """

    position: np.ndarray
    ok: np.ndarray
    n_outside: int
    n_gap: int

    @property
    def n_ok(self) -> int:
        return int(np.count_nonzero(self.ok))

    @property
    def n_dropped(self) -> int:
        return self.n_outside + self.n_gap


def _fmt_ns(t_ns: int) -> str:
    """Exact 'sec.nnnnnnnnn s' (no float rounding of epoch stamps)."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return f"{sec}.{nsec:09d} s"


def validate_encoders(track: EncoderTrack) -> EncoderTrack:
    """Check that encoder stamps increase; drop exact repeats.

    Policy: a sample repeating the previous stamp with identical positions is a duplicate
    and removed; the same stamp with different positions, or a stamp earlier than the
    previous one, raises SyncError naming the time.

    Args:
        track: samples in recorded order.

    Returns:
        EncoderTrack with strictly increasing stamps (the input itself if nothing changed).

    Raises:
        SyncError: stamps going backwards or conflicting repeated stamps.
    """
    t = track.stamp_ns
    if t.shape[0] < 2:
        return track
    d = np.diff(t)
    back = np.flatnonzero(d < 0)
    if back.size:
        i = int(back[0])
        raise SyncError(
            f"encoder stamps go backwards at sample {i + 1}: {_fmt_ns(t[i + 1])} after "
            f"{_fmt_ns(t[i])}"
        )
    rep = np.flatnonzero(d == 0)
    if rep.size == 0:
        return track
    p = track.position
    same = np.all((p[rep] == p[rep + 1]) | (np.isnan(p[rep]) & np.isnan(p[rep + 1])), axis=1)
    if not same.all():
        i = int(rep[np.flatnonzero(~same)[0]])
        raise SyncError(
            f"two encoder samples share the stamp {_fmt_ns(t[i])} with different positions"
        )
    keep = np.ones(t.shape[0], dtype=bool)
    keep[rep + 1] = False
    return EncoderTrack(t[keep], p[keep])


def tool_positions(
    profile_stamp_ns: np.ndarray,
    encoders: EncoderTrack,
    *,
    offset_s: float = 0.0,
    max_gap_s: float = 0.01,
) -> SyncResult:
    """Linearly interpolate the tool position at each profile stamp (+ offset_s).

    Args:
        profile_stamp_ns: (P,) int64 profile stamps, any order.
        encoders: validated track (strictly increasing stamps), positions in mm.
        offset_s: constant added to every profile stamp, seconds.
        max_gap_s: largest allowed distance between the two bracketing samples, seconds.

    Returns:
        SyncResult; a profile exactly on an encoder stamp uses that sample (even when
        the neighbouring interval is a gap).

    Raises:
        SyncError: encoder stamps not strictly increasing.
    """
    stamps = np.asarray(profile_stamp_ns, dtype=np.int64).reshape(-1)
    n = stamps.shape[0]
    pos = np.full((n, 3), np.nan)
    ok = np.zeros(n, dtype=bool)
    m = len(encoders)
    if m == 0 or n == 0:
        return SyncResult(pos, ok, n, 0)
    te_i = encoders.stamp_ns
    if m > 1 and np.any(np.diff(te_i) <= 0):
        raise SyncError("encoder stamps are not strictly increasing (run validate_encoders)")
    t0 = te_i[0]
    te = (te_i - t0).astype(np.float64)
    tp = (stamps - t0).astype(np.float64) + float(offset_s) * 1e9
    pos, ok, gap = interpolate_bracketed(tp, te, encoders.position, float(max_gap_s) * 1e9)
    n_gap = int(np.count_nonzero(gap))
    return SyncResult(pos, ok, int(n - np.count_nonzero(ok)) - n_gap, n_gap)


def interpolate_bracketed(tp: np.ndarray, te: np.ndarray, pe: np.ndarray,
                          max_gap_ns: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The interpolation of :func:`tool_positions` on prepared float times (the live stream
    calls it block by block with the same t0, so live and offline agree bit for bit).

    Args:
        tp: (n,) float64 profile times (stamp − t0 + offset), ns.
        te: (m,) float64 encoder times (stamp − t0), strictly increasing, ns.
        pe: (m, k) encoder positions, mm (k = 3; the live stream adds the rotary joint's
            angle as a fourth column, interpolated by the same formula).
        max_gap_ns: largest bracketing interval, ns.

    Returns:
        (position (n, k) NaN where not ok, ok (n,), gap (n,) bool: inside but across a gap;
        a time exactly on a sample uses that sample even next to a gap).
    """
    n = tp.shape[0]
    m = te.shape[0]
    pos = np.full((n, pe.shape[1]), np.nan)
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


def _relative_times(profile_stamp_ns, encoders: EncoderTrack, offset_s: float):
    """(te, tp): encoder and profile(+offset) times in float64 ns since the first encoder sample."""
    stamps = np.asarray(profile_stamp_ns, dtype=np.int64).reshape(-1)
    te_i = encoders.stamp_ns
    if len(encoders) == 0:
        raise SyncError("no encoder samples")
    if len(encoders) > 1 and np.any(np.diff(te_i) <= 0):
        raise SyncError("encoder stamps are not strictly increasing (run validate_encoders)")
    t0 = te_i[0]
    te = (te_i - t0).astype(np.float64)
    tp = (stamps - t0).astype(np.float64) + float(offset_s) * 1e9
    return te, tp


def _interp3(t: np.ndarray, te: np.ndarray, pos: np.ndarray) -> np.ndarray:
    if te.shape[0] == 1:
        return np.repeat(pos[:1], t.shape[0], axis=0)
    return np.column_stack([np.interp(t, te, pos[:, k]) for k in range(3)])


def interpolate_positions(profile_stamp_ns: np.ndarray, encoders: EncoderTrack, *,
                          offset_s: float = 0.0) -> np.ndarray:
    """Tool position at every profile stamp + offset_s, never dropping a profile.

    The same linear interpolation as :func:`tool_positions`, but for re-evaluating the
    positions of profiles that were *already* synchronised at another offset (the time-offset
    estimation moves the lookup time by a few ms): a time outside the encoder record holds
    the first / last sample, a time inside a gap interpolates across it.

    Args:
        profile_stamp_ns: (P,) int64 profile stamps.
        encoders: validated track (strictly increasing stamps), mm.
        offset_s: constant added to every stamp, seconds.
    Returns:
        (P, 3) float64 positions, mm.
    Raises:
        SyncError: no encoder samples, or stamps not strictly increasing.
    """
    te, tp = _relative_times(profile_stamp_ns, encoders, offset_s)
    return _interp3(tp, te, encoders.position)


def central_velocity(profile_stamp_ns: np.ndarray, encoders: EncoderTrack, *,
                     offset_s: float = 0.0, half_window_s: float | None = None) -> np.ndarray:
    """Tool velocity at every profile stamp + offset_s: central difference of the interpolation.

    ``v = (p(t + h) − p(t − h)) / (t₊ − t₋)`` with the linear interpolation of
    :func:`interpolate_positions`, ``t±`` clipped to the encoder record (one-sided at its
    ends). ``h`` (``half_window_s``) defaults to two median encoder periods (at least 1 ms):
    wide enough to average encoder quantisation and noise, short against the path's
    changes of direction.

    Returns:
        (P, 3) float64 velocities, mm/s (zeros where the record has a single sample).
    """
    te, tp = _relative_times(profile_stamp_ns, encoders, offset_s)
    if te.shape[0] < 2:
        return np.zeros((tp.shape[0], 3))
    if half_window_s is None:
        h = max(2.0 * float(np.median(np.diff(te))), 1e6)
    else:
        h = float(half_window_s) * 1e9
        if not np.isfinite(h) or h <= 0:
            raise ValueError(f"half_window_s must be > 0, got {half_window_s!r}")
    tm = np.clip(tp - h, te[0], te[-1])
    tq = np.clip(tp + h, te[0], te[-1])
    dt = tq - tm
    dp = _interp3(tq, te, encoders.position) - _interp3(tm, te, encoders.position)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.where(dt[:, None] > 0, dp / np.where(dt > 0, dt, 1.0)[:, None] * 1e9, 0.0)
    return v


def synchronise(scan: Scan, encoders: EncoderTrack, *, time_offset_s: float = 0.0,
                max_encoder_gap_s: float = DEFAULT_MAX_ENCODER_GAP_S) -> CellPoints:
    """Interpolate the tool position of every profile; drop (and count) the rest.

    ``time_offset_s`` is added to each profile stamp for the pose lookup only; the
    profile's own stamp is kept (the output clouds carry the input stamps).
    """
    sync = tool_positions(scan.stamp_ns, encoders, offset_s=time_offset_s,
                          max_gap_s=max_encoder_gap_s)
    kept = scan.select_profiles(sync.ok)
    prof_pos = sync.position[sync.ok]
    tool = np.repeat(prof_pos, np.diff(kept.offsets), axis=0)
    return CellPoints(kept, tool, prof_pos, scan.n_profiles, int(sync.n_outside), int(sync.n_gap),
                      encoders=encoders)


def require_points(points: CellPoints, max_encoder_gap_s: float,
                   offset_hint: str = "--time-offset") -> CellPoints:
    """``points`` if it holds at least one synchronised point, else the one-line reason.

    Raises:
        SyncError: no profile overlaps the encoder record.
        CalibrationError: the synchronised profiles hold no valid point.
    """
    if points.scan.n_profiles == 0:
        raise SyncError(
            f"no profile overlaps the encoder record ({points.n_outside} outside, {points.n_gap} "
            f"in gaps > {max_encoder_gap_s:g} s); check the encoder topic, the clocks and "
            f"{offset_hint}")
    if points.n_points == 0:
        raise CalibrationError("the synchronised profiles contain no valid point")
    return points
