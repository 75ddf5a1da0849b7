"""Motion paths of the measuring cell: the time-parameterised tool path and the scan
patterns built from it (the calibration arcs of paper Fig. 7, the calibration's straight
sweeps along the laser line, straight serpentine verification sweeps).

The planner (:mod:`iabc_ros.plan.planning`) exports these paths for the cell controller and
the simulator (:mod:`iabc_ros.sim`) drives its sensor along them. Lengths are mm, angles
rad, times s from the path start.

Motion
    A :class:`Trajectory` is a time-parameterised, continuous tool path p_T(t) made of
    straight and circular segments traversed at constant speed (built by
    :class:`PathBuilder`). Profiles are exposed only while the path is on a *recording*
    segment (the sensor is triggered along the sweeps); the moves in between are
    transitions at ``transit_speed`` (default twice the sweep speed).

Paths are planned with a *guess* of the hand-eye (``nominal_hand_eye``: translation
rounded to whole mm, angles rounded to multiples of 90°), as an operator would: sweeps go
perpendicular to the laser line's projection on the machine XY plane
(:func:`laser_axes_in_workpiece`), so a sensor mounted with c = π/2 (laser line along
machine Y) sweeps along machine X. Positions are planned for the sensor frame origin (the
centre of the measuring range) and converted to the tool position with the guess's
translation: p_T = S origin − t_guess. :func:`default_hand_eye` is the default mounting
(the simulator's default truth); the default calibration path is planned for its nominal
guess.

Calibration path (paper Fig. 7, Sec. 4.1, :func:`calibration_path`): a volume around the
sphere, ``x_span`` (paper 30 mm) along the laser line × ``y_span`` (20 mm) across it;
sweeps across the laser line, each an arc of radius ``arc_radius`` (12.5 mm) in the
vertical plane, bulging upwards between its end points at ±y_span/2, at ``n_x`` offsets
along the line and ``n_z`` depth layers. The depth layers put the sphere's crown at z_s
from ``crown_depths[0]`` to ``crown_depths[1]`` (default +7.0 … -6.0 mm): the paper's
30 mm Z extent includes heights where the sphere is outside the 16 mm measuring range,
which give no points. Serpentine order, or ``unidirectional=True`` (every sweep in the
same direction, returning lifted in between). The defaults: 5 × 5 arcs over 26 mm,
recording only while the laser plane is within 8.5 mm of the sphere centre (with 5, 7
or 10 offsets the crowns pass under the laser line 6.5 / 4.3 / 2.9 mm apart, and the
coverage check's x_s × α occupancy is 45 / 70 / 89 % of its 20 × 20 bins); the paper's
path is ``n_x=10, n_z=10, x_span=30, record_half_width=None``. ``lengthwise=(n_beta,
n_depth)`` then adds straight sweeps along the laser line (:func:`lengthwise_sweeps`;
``iabc plan-path`` and the bundled bag, ``BUNDLED_CALIBRATION_LENGTHWISE`` in
:mod:`iabc_ros.sim.scenarios`, have 5 × 5 of them after 5 × 5 arcs): each pixel sees the
sphere at every in-plane angle α, head-on included, which the arcs show it only where a
crown passes.

Verification scans use :func:`straight_sweeps`: serpentine straight sweeps through given
target points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..core.errors import SimulationError
from ..core.types import HandEye

__all__ = [
    "Trajectory",
    "PathBuilder",
    "default_hand_eye",
    "nominal_hand_eye",
    "laser_axes_in_workpiece",
    "calibration_path",
    "lengthwise_sweeps",
    "lengthwise_counts",
    "straight_sweeps",
    "CALIBRATION_SPHERE_RADIUS",
]

#: nominal radius (mm) of the paper's calibration sphere
CALIBRATION_SPHERE_RADIUS = 9.9969

_EZ = np.array([0.0, 0.0, 1.0])


def _vec3(v: ArrayLike) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(3)
    return a


def _unit(v: ArrayLike) -> np.ndarray:
    a = _vec3(v)
    n = np.linalg.norm(a)
    if n == 0:
        raise SimulationError("zero-length direction")
    return a / n


# =========================================================================== trajectory


@dataclass
class _Segment:
    t0: float
    duration: float
    kind: str  # 'line' | 'arc'
    p0: np.ndarray
    p1: np.ndarray
    center: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    radius: float
    th0: float
    th1: float
    record: bool
    sweep: int  # sweep index (-1 for transitions)


class Trajectory:
    """Continuous, time-parameterised tool path p_T(t) (mm, t in s from the path start)."""

    def __init__(self, segments: list[_Segment], name: str = "path",
                 meta: dict[str, Any] | None = None) -> None:
        if not segments:
            raise SimulationError("empty trajectory")
        self.segments = segments
        self.name = name
        self.meta = dict(meta or {})
        self._t0 = np.array([s.t0 for s in segments])

    @property
    def duration(self) -> float:
        s = self.segments[-1]
        return s.t0 + s.duration

    @property
    def n_sweeps(self) -> int:
        return len({s.sweep for s in self.segments if s.sweep >= 0})

    def record_windows(self, include_transitions: bool = False) -> list[tuple[float, float]]:
        """Merged [t0, t1) windows during which the sensor is triggered."""
        out: list[list[float]] = []
        for s in self.segments:
            if not (s.record or include_transitions) or s.duration <= 0:
                continue
            a, b = s.t0, s.t0 + s.duration
            if out and abs(out[-1][1] - a) < 1e-12:
                out[-1][1] = b
            else:
                out.append([a, b])
        return [(a, b) for a, b in out]

    def position(self, t: ArrayLike) -> np.ndarray:
        """(N,) seconds -> (N, 3) tool position (clamped outside [0, duration])."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        idx = np.clip(np.searchsorted(self._t0, t, side="right") - 1, 0, len(self.segments) - 1)
        out = np.empty((t.shape[0], 3))
        for i in np.unique(idx):
            m = idx == i
            s = self.segments[i]
            u = np.clip((t[m] - s.t0) / s.duration, 0.0, 1.0) if s.duration > 0 else np.zeros(m.sum())
            if s.kind == "line":
                out[m] = s.p0 + u[:, None] * (s.p1 - s.p0)
            else:
                th = s.th0 + u * (s.th1 - s.th0)
                out[m] = (s.center + s.radius * (np.cos(th)[:, None] * s.e1
                                                 + np.sin(th)[:, None] * s.e2))
        return out

    def sweep_index(self, t: ArrayLike) -> np.ndarray:
        """(N,) seconds -> (N,) sweep index of the segment at each time (-1: transition)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        idx = np.clip(np.searchsorted(self._t0, t, side="right") - 1, 0, len(self.segments) - 1)
        return np.array([s.sweep for s in self.segments])[idx]

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "duration_s": self.duration, "n_sweeps": self.n_sweeps,
                "n_segments": len(self.segments), **self.meta}


class PathBuilder:
    """Build a :class:`Trajectory` from moves at constant speed (mm, mm/s)."""

    def __init__(self, start: ArrayLike, speed: float = 20.0, transit_speed: float | None = None) -> None:
        self.p = _vec3(start).copy()
        self.t = 0.0
        self.speed = float(speed)
        self.transit_speed = float(transit_speed if transit_speed is not None else 2 * speed)
        self.segments: list[_Segment] = []
        self._sweeps = 0
        if self.speed <= 0 or self.transit_speed <= 0:
            raise SimulationError("speeds must be positive")

    def _add(self, seg: _Segment) -> None:
        self.segments.append(seg)
        self.t += seg.duration

    def dwell(self, seconds: float) -> "PathBuilder":
        if seconds > 0:
            z = np.zeros(3)
            self._add(_Segment(self.t, float(seconds), "line", self.p.copy(), self.p.copy(), z, z, z,
                               0.0, 0.0, 0.0, False, -1))
        return self

    def line_to(self, p: ArrayLike, record: bool = False, speed: float | None = None) -> "PathBuilder":
        p = _vec3(p)
        L = float(np.linalg.norm(p - self.p))
        if L < 1e-12:
            return self
        v = speed if speed is not None else (self.speed if record else self.transit_speed)
        z = np.zeros(3)
        sweep = self._next_sweep() if record else -1
        self._add(_Segment(self.t, L / v, "line", self.p.copy(), p.copy(), z, z, z, 0.0, 0.0, 0.0,
                           record, sweep))
        self.p = p.copy()
        return self

    def arc(self, center: ArrayLike, e1: ArrayLike, e2: ArrayLike, radius: float, th0: float,
            th1: float, record: bool = True, speed: float | None = None) -> "PathBuilder":
        """Arc center + radius (cos θ e1 + sin θ e2), θ: th0 -> th1; moves there first if needed."""
        center, e1, e2 = _vec3(center), _unit(e1), _unit(e2)
        start = center + radius * (math.cos(th0) * e1 + math.sin(th0) * e2)
        self.line_to(start)
        v = speed if speed is not None else (self.speed if record else self.transit_speed)
        L = abs(th1 - th0) * radius
        sweep = self._next_sweep() if record else -1
        self._add(_Segment(self.t, L / v, "arc", start, start, center, e1, e2, float(radius),
                           float(th0), float(th1), record, sweep))
        self.p = center + radius * (math.cos(th1) * e1 + math.sin(th1) * e2)
        return self

    def _next_sweep(self) -> int:
        self._sweeps += 1
        return self._sweeps - 1

    def build(self, name: str = "path", meta: dict[str, Any] | None = None) -> Trajectory:
        return Trajectory(self.segments, name, meta)


# =========================================================================== mounting


def default_hand_eye() -> HandEye:
    """Default hand-eye truth ``tool_T_lds``.

    The tool point T is the flange reading p_T; the sensor hangs below it, its frame origin
    (the centre of the measuring range, 80 mm below the virtual emission point) sits
    130 mm below the flange, offset a little sideways, with small mounting angles.
    With the sphere crown (z = 10 mm) at the range centre, the Z axis reads ≈ 140 mm.
    """
    return HandEye(np.array([2.345, -1.234, -130.0]), np.array([0.012, -0.021, 0.035]))


def nominal_hand_eye(he: HandEye) -> HandEye:
    """The operator's guess of a mounting: translation to whole mm, angles to k·90°."""
    return HandEye(np.round(he.translation), np.round(he.angles / (np.pi / 2)) * (np.pi / 2))


# =========================================================================== paths


def laser_axes_in_workpiece(hand_eye: HandEye) -> tuple[np.ndarray, np.ndarray]:
    """(u, v): (3,) horizontal unit vectors along the laser line (X_S projected on W's XY
    plane) and across it (v = e_z × u, the sweep direction)."""
    xs = hand_eye.rotation[:, 0]
    u = np.array([xs[0], xs[1], 0.0])
    if np.linalg.norm(u) < 1e-6:  # laser line vertical: fall back to machine X
        u = np.array([1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(_EZ, u)
    return u, v


def lengthwise_counts(lengthwise: tuple[int, int], error: type[Exception] = SimulationError
                      ) -> tuple[int, int]:
    """(n_beta, n_depth) of ``lengthwise`` as ints; ``error`` unless both are >= 1 or both 0."""
    n_b, n_z = (int(v) for v in lengthwise)
    if min(n_b, n_z) < 0 or (min(n_b, n_z) == 0 and max(n_b, n_z) > 0):
        raise error(f"lengthwise sweeps need both counts >= 1, or 0 0 for none; got {n_b} {n_z}")
    return n_b, n_z


def calibration_path(sphere_center: ArrayLike = (0.0, 0.0, 0.0),
                     sphere_radius: float = CALIBRATION_SPHERE_RADIUS,
                     hand_eye_guess: HandEye | None = None, *, n_x: int = 5, n_z: int = 5,
                     x_span: float = 26.0, y_span: float = 20.0, arc_radius: float = 12.5,
                     crown_depths: tuple[float, float] = (7.0, -6.0), speed: float = 20.0,
                     transit_speed: float | None = None, unidirectional: bool = False,
                     record_half_width: float | None = 8.5, lift: float = 5.0,
                     dwell_s: float = 0.1, lengthwise: tuple[int, int] = (0, 0),
                     lengthwise_beta: float = 0.6, lengthwise_reach: float = 8.5,
                     lengthwise_depths: tuple[float, float] = (6.0, -6.0)) -> Trajectory:
    """Calibration path of paper Fig. 7 (see module docstring). Positions are planned for
    the sensor frame origin (range centre) using ``hand_eye_guess``; returns p_T(t).

    The defaults: 5 × 5 arcs over 26 mm × 20 mm, radius 12.5 mm (the bundled bag adds
    ``lengthwise=(5, 5)``);
    the paper's path is ``n_x=10, n_z=10, x_span=30, record_half_width=None``.

    ``record_half_width`` (mm; None = the whole arc) triggers the sensor only while the
    laser plane is within that distance of the sphere centre across the line; the arc
    is still driven end to end at the sweep speed.

    ``lengthwise = (n_beta, n_depth)`` adds, after the arcs, straight sweeps *along* the
    laser line (:func:`lengthwise_sweeps`, serpentine also when ``unidirectional``): the
    laser plane cuts the sphere at a fixed offset from its centre (the out-of-plane angle
    β = −``lengthwise_beta`` … +``lengthwise_beta`` in n_beta steps) while the crown of
    that cut travels the whole line (±``lengthwise_reach`` along it: half the LJ-V7060's
    15 mm line and 1 mm), at n_depth crown depths z_s from ``lengthwise_depths[0]`` to
    ``[1]`` (the range's centre ± 3/4 of its half; the arcs' +7 … −6 mm left 6 criteria of
    84 unmet against 2 on a real sensor's error table: docs/NO_HARM.md). The arcs show the
    sensor every β but, at a given pixel, a small α only where a crown passes (every
    x_span / (n_x − 1) along the line); a lengthwise sweep shows every α at every pixel for
    its β. (0, 0) = none, the paper's path."""
    if n_x < 1 or n_z < 1:
        raise SimulationError("calibration path needs n_x, n_z >= 1")
    n_lb, n_lz = lengthwise_counts(lengthwise)
    he = hand_eye_guess if hand_eye_guess is not None else nominal_hand_eye(default_hand_eye())
    c = _vec3(sphere_center)
    u, v = laser_axes_in_workpiece(he)
    half = 0.5 * y_span
    if half >= arc_radius:
        raise SimulationError("y_span must be shorter than the arc's diameter")
    th = math.asin(half / arc_radius)
    th_rec = th if record_half_width is None else math.asin(min(record_half_width, half) / arc_radius)
    xo = np.linspace(-0.5 * x_span, 0.5 * x_span, n_x) if n_x > 1 else np.zeros(1)
    zc = np.linspace(crown_depths[0], crown_depths[1], n_z) if n_z > 1 else np.array([crown_depths[0]])
    offs = -he.translation  # p_T = S origin - t_TS
    sweeps = []
    for k, z_crown in enumerate(zc):
        apex_z = c[2] + sphere_radius - z_crown
        order = xo if k % 2 == 0 else xo[::-1]
        for a in order:
            center = c + a * u + (apex_z - arc_radius - c[2]) * _EZ + offs
            sweeps.append(center)
    b = None
    for i, center in enumerate(sweeps):
        forward = unidirectional or (i % 2 == 0)
        th0, th1 = (-th, th) if forward else (th, -th)
        start = center + arc_radius * (math.cos(th0) * _EZ + math.sin(th0) * v)
        if b is None:
            b = PathBuilder(start, speed, transit_speed)
            b.dwell(dwell_s)
        elif unidirectional:
            b.line_to(b.p + lift * _EZ)
            b.line_to(start + lift * _EZ)
            b.line_to(start)
        if th_rec < th:
            sg = 1.0 if th1 > th0 else -1.0
            b.arc(center, _EZ, v, arc_radius, th0, -sg * th_rec, record=False, speed=speed)
            b.arc(center, _EZ, v, arc_radius, -sg * th_rec, sg * th_rec, record=True)
            b.arc(center, _EZ, v, arc_radius, sg * th_rec, th1, record=False, speed=speed)
        else:
            b.arc(center, _EZ, v, arc_radius, th0, th1, record=True)
    if n_lb > 0:
        lengthwise_sweeps(b, c, sphere_radius, u, v, offs, n_beta=n_lb, n_depth=n_lz,
                          beta_max=lengthwise_beta, crown_depths=lengthwise_depths,
                          reach=lengthwise_reach, lift=lift)
    b.dwell(dwell_s)
    meta = {"kind": "calibration", "n_x": int(n_x), "n_z": int(n_z), "x_span_m": x_span * 1e-3,
            "y_span_m": y_span * 1e-3, "arc_radius_m": arc_radius * 1e-3,
            "crown_depths_m": [crown_depths[0] * 1e-3, crown_depths[1] * 1e-3],
            "record_half_width_m": (half if record_half_width is None else min(record_half_width, half)) * 1e-3,
            "speed_m_s": speed * 1e-3, "unidirectional": bool(unidirectional),
            "sweep_direction": v.tolist(), "laser_line_direction": u.tolist(),
            "lengthwise": [n_lb, n_lz], "lengthwise_beta_rad": float(lengthwise_beta),
            "lengthwise_reach_m": float(lengthwise_reach) * 1e-3}
    return b.build("calibration", meta)


def lengthwise_sweeps(b: PathBuilder, sphere_center: np.ndarray, sphere_radius: float,
                      u: np.ndarray, v: np.ndarray, offs: np.ndarray, *, n_beta: int,
                      n_depth: int, beta_max: float, crown_depths: tuple[float, float],
                      reach: float, lift: float) -> PathBuilder:
    """Append straight recording sweeps along the laser line ``u`` to ``b`` (mm).

    Sweep (β, z_crown): the laser plane at ``R sin β`` across the line from the sphere
    centre cuts a circle of radius ``R cos β``, whose every normal makes the out-of-plane
    angle β with the plane; the sensor origin is held so that the circle's crown sits at
    z_s = z_crown, and the sweep runs from +reach to −reach along u (serpentine), so the
    crown passes every pixel and each pixel sees the circle at every in-plane angle α.
    Between sweeps the tool lifts by ``lift``. ``offs`` = −t_guess (p_T = S origin + offs)."""
    if n_beta < 1 or n_depth < 1:
        raise SimulationError("lengthwise sweeps need n_beta, n_depth >= 1")
    if not 0.0 <= beta_max < math.pi / 2:
        raise SimulationError("lengthwise_beta must be in [0, pi/2)")
    c = _vec3(sphere_center)
    betas = np.linspace(-beta_max, beta_max, n_beta) if n_beta > 1 else np.zeros(1)
    depths = (np.linspace(crown_depths[0], crown_depths[1], n_depth) if n_depth > 1
              else np.array([0.5 * (crown_depths[0] + crown_depths[1])]))
    k = 0
    for z_crown in depths:
        for beta in (betas if k % 2 == 0 else betas[::-1]):
            across = sphere_radius * math.sin(beta)
            up = sphere_radius * math.cos(beta) - z_crown
            ends = (reach, -reach) if k % 2 == 0 else (-reach, reach)
            p0, p1 = (c + t * u + across * v + up * _EZ + offs for t in ends)
            b.line_to(b.p + lift * _EZ)
            b.line_to(p0 + lift * _EZ)
            b.line_to(p0)
            b.line_to(p1, record=True)
            k += 1
    b.line_to(b.p + lift * _EZ)
    return b


def straight_sweeps(center_targets: Sequence[np.ndarray], direction: ArrayLike, length: float,
                    hand_eye_guess: HandEye, speed: float = 20.0,
                    transit_speed: float | None = None, dwell_s: float = 0.1,
                    name: str = "verification") -> Trajectory:
    """Serpentine straight sweeps: sweep i runs through ``center_targets[i]`` ((3,) mm,
    where the sensor frame origin should pass) along ±``direction`` ((3,), may be inclined)
    over ``length`` mm."""
    d = _unit(direction)
    offs = -hand_eye_guess.translation
    b = None
    for i, ct in enumerate(center_targets):
        ct = _vec3(ct) + offs
        s = 1.0 if i % 2 == 0 else -1.0
        a, e = ct - s * 0.5 * length * d, ct + s * 0.5 * length * d
        if b is None:
            b = PathBuilder(a, speed, transit_speed)
            b.dwell(dwell_s)
        else:
            b.line_to(a)
        b.line_to(e, record=True)
    b.dwell(dwell_s)
    return b.build(name, {"kind": "verification", "n_sweeps": len(center_targets),
                          "sweep_length_m": length * 1e-3, "sweep_direction": d.tolist(),
                          "speed_m_s": speed * 1e-3})

