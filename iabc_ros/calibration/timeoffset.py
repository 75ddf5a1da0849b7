"""Time offset between profile stamps and encoder stamps (issue #8).

Laser-profiler drivers often stamp a profile when it is *received*, not when it was
*exposed*: profile and encoder stamps then disagree by a constant δ of a few ms (at
10 mm/s, 3 ms is 30 µm). On a path that reverses direction (serpentine sweeps, arcs) the
error splits forward and backward passes apart and inflates every fitted size; with every
sweep in one direction it is a constant shift along the motion, indistinguishable from the
hand-eye translation (harmless for the calibration, but then δ cannot be measured).

Sign convention (the library's, ``sync.tool_positions(offset_s=…)``, ``--time-offset``,
``profile_time_offset`` and ``calibration.yaml``'s ``time_offset_s``): the tool position of
a profile is taken at **stamp + δ**. A driver whose stamps are LATE by L
(stamp = exposure + L, e.g. ``SimConfig.stamp_latency_s = L``) needs δ = −L.

What is here:

- :func:`tool_velocity`: per-point tool velocity (mm/s) from the encoder track by central
  differences of the interpolation;
- :class:`PointMotion`: the tool position (and velocity) of every point of a scan as a
  function of δ, re-interpolated exactly from the encoder track — the ``positions_at``
  callable of :func:`iabc_ros.calibration.iabc.run_iabc`;
- :func:`~iabc_ros.calibration.motion.check_observability` (in :mod:`.motion`, which Kernel 1
  imports too): does the motion reverse (enough) for δ to be observable?
- :func:`solve_hand_eye_time_offset`: Kernel 1 with δ as an outer fixed point — solve
  (hand-eye, δ) with the linearised model, re-interpolate p_T at stamp + δ exactly,
  re-solve (≤ ``rounds``), so the final δ carries no linearisation error.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..core.errors import CalibrationError
from ..core.sync import central_velocity, interpolate_positions
from ..core.types import EncoderTrack, HandEye, Scan
from .kernel1 import solve_hand_eye

__all__ = [
    "PointMotion",
    "tool_velocity",
    "velocity_from_positions",
    "solve_hand_eye_time_offset",
    "DEFAULT_HALF_WINDOW_S",
]

#: Half window of the central difference when velocities are derived from ``positions_at``.
DEFAULT_HALF_WINDOW_S = 0.002

PositionsAt = Callable[[float], np.ndarray]


@dataclass
class PointMotion:
    """Tool position / velocity of every point of a scan as a function of the time offset.

    Build it in one line from the synchronised scan and the encoder track::

        motion = PointMotion.from_scan(points.scan, encoders)
        run_iabc(..., positions_at=motion)        # callable: motion(δ) -> (N, 3) mm

    ``motion(δ)`` equals the pipeline's ``synchronise(scan, encoders, time_offset_s=δ)``
    positions for every profile that was kept; a time that a shift of δ moves outside the
    encoder record holds the first / last sample, one inside a gap interpolates across it
    (the profiles were already accepted at the synchronisation offset; δ moves them by
    milliseconds).

    Attributes:
        stamp_ns: (P,) int64 profile stamps.
        counts: (P,) points per profile.
        encoders: the validated encoder track (mm).
        half_window_s: central-difference half window (None = two encoder periods, ≥ 1 ms).
    """

    stamp_ns: np.ndarray
    counts: np.ndarray
    encoders: EncoderTrack
    half_window_s: float | None = None

    @classmethod
    def from_scan(cls, scan: Scan, encoders: EncoderTrack, *,
                  half_window_s: float | None = None) -> "PointMotion":
        if len(encoders) == 0:
            raise CalibrationError("time offset: the encoder track is empty")
        return cls(np.asarray(scan.stamp_ns, dtype=np.int64), np.diff(scan.offsets), encoders,
                   half_window_s)

    @property
    def n_points(self) -> int:
        return int(self.counts.sum())

    def profile_positions_at(self, offset_s: float) -> np.ndarray:
        """(P, 3) tool position of every profile at stamp + offset_s, mm."""
        return interpolate_positions(self.stamp_ns, self.encoders, offset_s=float(offset_s))

    def positions_at(self, offset_s: float) -> np.ndarray:
        """(N, 3) tool position of every point at its profile's stamp + offset_s, mm."""
        return np.repeat(self.profile_positions_at(offset_s), self.counts, axis=0)

    __call__ = positions_at

    def velocity_at(self, offset_s: float) -> np.ndarray:
        """(N, 3) tool velocity of every point at its profile's stamp + offset_s, mm/s."""
        v = central_velocity(self.stamp_ns, self.encoders, offset_s=float(offset_s),
                             half_window_s=self.half_window_s)
        return np.repeat(v, self.counts, axis=0)


def tool_velocity(scan: Scan, encoders: EncoderTrack, *, offset_s: float = 0.0,
                  half_window_s: float | None = None) -> np.ndarray:
    """(N, 3) tool velocity (mm/s) of every point of ``scan`` at its stamp + offset_s.

    Central differences of the encoder interpolation (:func:`iabc_ros.core.sync.central_velocity`,
    half window two encoder periods by default, at least 1 ms)."""
    return PointMotion.from_scan(scan, encoders, half_window_s=half_window_s).velocity_at(offset_s)


def velocity_from_positions(positions_at: PositionsAt, offset_s: float,
                            half_window_s: float = DEFAULT_HALF_WINDOW_S) -> np.ndarray:
    """Central difference of a ``positions_at`` callable: (p(δ+h) − p(δ−h)) / 2h, mm/s."""
    h = float(half_window_s)
    if not np.isfinite(h) or h <= 0:
        raise ValueError(f"half_window_s must be > 0, got {half_window_s!r}")
    a = np.asarray(positions_at(float(offset_s) + h), dtype=np.float64)
    b = np.asarray(positions_at(float(offset_s) - h), dtype=np.float64)
    return (a - b) / (2.0 * h)


def solve_hand_eye_time_offset(x_s: np.ndarray, z_s: np.ndarray, positions_at: PositionsAt, *,
                               radius: float, time_offset_init: float = 0.0,
                               velocity_at: Callable[[float], np.ndarray] | None = None,
                               init: HandEye | None = None, rounds: int = 3, tol_s: float = 1e-6,
                               half_window_s: float = DEFAULT_HALF_WINDOW_S, **kernel1_options):
    """Kernel 1 with the time offset δ, as an outer fixed point over exact re-interpolation.

    Round k: p = positions_at(δ_k), v = velocity_at(δ_k) (or the central difference of
    ``positions_at``), solve (hand-eye, δ) with ``solve_hand_eye(estimate_time_offset=True,
    time_offset_init=δ_k)`` from the previous hand-eye → δ_{k+1}; stop when
    |δ_{k+1} − δ_k| < ``tol_s`` or after ``rounds`` rounds. The result's δ is then the
    exact fixed point (to ``tol_s``).

    Args:
        x_s, z_s: (N,) sensor coordinates, mm.
        positions_at: callable δ (s) → (N, 3) tool positions at stamp + δ, mm
            (e.g. :class:`PointMotion`).
        radius: sphere radius, mm.
        time_offset_init: starting δ, s (e.g. the user's ``--time-offset``).
        velocity_at: callable δ → (N, 3) mm/s; default ``positions_at.velocity_at`` when it
            exists, else the central difference of ``positions_at`` (``half_window_s``).
        init: initial hand-eye (None → closed form in the first round).
        rounds: at most this many solves (≥ 1).
        kernel1_options: passed to :func:`iabc_ros.calibration.kernel1.solve_hand_eye`.
    Returns:
        (Kernel1Result, positions (N, 3) at the returned result's δ). When δ is not
        observable the result is the six-parameter solve at ``time_offset_init``
        (``time_offset_observable`` False, reason in ``time_offset_reason``).
    """
    if velocity_at is None:
        velocity_at = getattr(positions_at, "velocity_at", None)
    if velocity_at is None:
        def velocity_at(d, _f=positions_at, _h=half_window_s):
            return velocity_from_positions(_f, d, _h)

    d = float(time_offset_init)
    p = np.asarray(positions_at(d), dtype=np.float64)
    he = init
    first = None
    res = None
    for k in range(max(int(rounds), 1)):
        v = np.asarray(velocity_at(d), dtype=np.float64)
        opts = dict(kernel1_options)
        if k > 0:
            opts["check_radius"] = False  # checked in the first round
        res = solve_hand_eye(x_s, z_s, p, radius=radius, init=he, tool_velocity=v,
                             estimate_time_offset=True, time_offset_init=d, **opts)
        if first is None:
            first = res
        if not res.time_offset_estimated:
            break
        step = res.time_offset_s - d
        he = res.hand_eye
        d = res.time_offset_s
        p = np.asarray(positions_at(d), dtype=np.float64)
        if abs(step) < tol_s:
            break
    res.init, res.init_source = first.init, first.init_source
    if first is not res and np.isfinite(first.free_radius):
        res.free_radius = first.free_radius
    return res, p
