"""Calibration path planning (paper Fig. 7): the planner behind ``iabc plan-path``
(:mod:`iabc_ros.cli.plan`).

From the sensor's range, the sphere and a guess of the mounting, plan the path that makes
every pixel of the laser line see the sphere crown at many depths and angles, and export
it for the cell controller.

Steps (paper §3.3, Fig. 7)
    1. **Volume construction** — a box around the sphere in the workpiece frame W, aligned
       with the laser line's projection u on W's XY plane and the sweep direction
       v = e_z × u (both from the hand-eye guess): ``x_span`` along u, ``y_span`` along v,
       and a depth extent given as the z_s of the sphere crown, ``crown_depths``.
    2. **Discretisation** — ``n_x`` offsets along the laser line × ``n_z`` depth layers.
    3. **Traversal** — one sweep per (offset, layer): an arc of radius ``arc_radius`` in the
       vertical plane through v, bulging upwards between its end points at ±y_span/2, so the
       sensor keeps a nearly constant distance from the crown while the normal sweeps β;
       serpentine order (or ``unidirectional``, lifted returns).
    4. **Sweeps along the line** — ``lengthwise`` straight sweeps along u (below).

The geometry is :func:`iabc_ros.plan.paths.calibration_path` — the very path the bundled
calibration bag was simulated on; this module derives its parameters from the sensor's
range and exports the :class:`~iabc_ros.plan.paths.Trajectory` as waypoints / G-code. The
path is planned for the sensor frame origin (centre of the measuring range) and converted
to the tool position with the translation guess: ``p_T = S origin − t_guess``. The angles
of the guess only choose the directions u and v (the operator's guess, e.g. k·90°); a
sensor that does not look down (−Z_W, within 30°) is refused.

Default parameters (derived; every one can be given explicitly)
    * measuring range: z_s ∈ [z_L − d_max, z_L − d_min] (LJ-V7060: d_SZ 72 … 88 mm → ±8 mm);
    * ``crown_depths`` = (z_s,max − L/16, z_s,min + L/8) with L = d_max − d_min (+7 … −6 mm):
      the crown stays in range, and at the deepest layer the flanks still give points;
    * ``x_span`` = fov_width + 2 r sin(max_angle) (15 + 2·10·sin 0.7 = 27.9 mm; paper 30 mm):
      at the outermost offsets the pixels at the line's ends see the sphere at an in-plane
      angle α of ±max_angle (the paper's trusted range, 0.7 rad);
    * ``y_span`` = 2 r (paper 20 mm) and ``arc_radius`` = 1.25 r (paper 12.5 mm);
    * ``n_x`` = ``n_z`` = 5 (the paper: 10 × 10), sweep speed 20 mm/s, transitions at twice
      that;
    * then ``lengthwise`` = 5 × 5 straight sweeps along the laser line (not in the paper):
      the laser plane cuts the sphere at β = −0.6 … +0.6 rad and the cut's crown travels
      the whole line (±(fov_width/2 + 1 mm)) at z_s from the range's top − L/8 to its
      bottom + L/8. The arcs show a pixel the sphere head-on only where a crown passes
      it; these show every pixel every α at five β. Measured on a real sensor's error
      table (docs/NO_HARM.md, "Sweeps along the line"), 5 × 5 arcs with them (63 s at the
      default feeds) left 2 of 84 criteria unmet over three seeds (10 of 168 over six),
      the paper's 10 × 10 arcs (123 s) 7 of 84 (15 of 168), and 10 × 10 arcs with them 6 of
      84 (more arcs thin the sweeps' share of the 250 k points the model is trained on).

Exports (SI at the interface; library units mm inside)
    * waypoints: the polyline the tool position follows, arcs sampled by chords with a
      sagitta of at most ``chord_tolerance`` (5 µm); each waypoint is the end of a straight
      move from the previous one at ``feed`` and records (sensor triggered) or not.
      CSV columns ``x_m, y_m, z_m, feed_m_s, record, sweep``; YAML with the parameters.
    * G-code (``.ngc``): **densely sampled G1**, not G2/G3 — the arcs lie in the vertical
      plane through the sweep direction v, which is a principal plane (G18/G19) only when
      the laser line is along a machine axis; chords work for any mounting, on any
      controller, and execute exactly the exported waypoints. ``G21 G90 G94 G17``: mm,
      absolute, feed in mm/min; the programmed coordinates are the tool position p_T, i.e.
      the axis readings X, Y, Z. The program first lifts Z by ``approach_clearance`` from
      wherever the tool is, rapids (G0) above the start point, then feeds down (G1) at the
      transit feed. Optional trigger M-codes (e.g. ``M62 P0`` / ``M63 P0``) are inserted
      where recording starts / stops; without them the sensor simply records the whole
      program (the calibration uses every synchronised profile). No dwell (G4: its unit
      differs between controllers) and no collision check of the sensor housing against
      the sphere's stand or fixtures — dry-run the program first.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import yaml

from .. import __version__
from ..core import yamlio
from ..core.errors import IabcError
from ..core.fsutil import atomic_write_text
from ..core.types import HandEye
from .paths import (CALIBRATION_SPHERE_RADIUS, PathBuilder, Trajectory, calibration_path,
                    laser_axes_in_workpiece, lengthwise_counts)

__all__ = [
    "PlanningError",
    "SensorRange",
    "Waypoints",
    "CalibrationPlan",
    "plan_calibration_path",
    "trajectory_to_waypoints",
    "waypoints_to_trajectory",
    "write_waypoints_csv",
    "write_waypoints_yaml",
    "write_gcode",
    "load_waypoints",
    "gcode_text",
    "PATH_SCHEMA",
    "DEFAULT_LENGTHWISE",
]

PATH_SCHEMA = "iabc_ros/calibration_path/1"
#: Largest tilt of the sensor's viewing direction from −Z_W the planner accepts.
MAX_VIEW_TILT_DEG = 30.0
#: (out-of-plane angles, depths) of the straight sweeps along the laser line that follow
#: the arcs by default (docs/NO_HARM.md, "Sweeps along the line").
DEFAULT_LENGTHWISE = (5, 5)


class PlanningError(IabcError):
    """A calibration path cannot be planned from the given parameters."""


@dataclass
class SensorRange:
    """What the planner needs to know about the laser-line sensor (mm).

    Attributes:
        fov_width: width of the laser line (x_s extent) at the reference distance
            d_SZ = z_L (LJ-V7060: 15 mm).
        d_sz_range: (min, max) distance from the virtual emission point, d_SZ = z_L − z_s
            (LJ-V7060: 72 … 88 mm, i.e. z_s = ±8 mm).
        z_l: z of the virtual emission point in S (LJ-V7060: 80 mm).
    """

    fov_width: float = 15.0
    d_sz_range: tuple[float, float] = (72.0, 88.0)
    z_l: float = 80.0

    def __post_init__(self) -> None:
        self.fov_width = float(self.fov_width)
        self.d_sz_range = (float(self.d_sz_range[0]), float(self.d_sz_range[1]))
        self.z_l = float(self.z_l)
        if not self.fov_width > 0:
            raise PlanningError("the field of view width must be positive")
        if not 0 < self.d_sz_range[0] < self.d_sz_range[1]:
            raise PlanningError(f"bad measuring range d_SZ {self.d_sz_range} (need 0 < min < max)")

    @property
    def z_range(self) -> tuple[float, float]:
        """(min, max) z_s of the measuring range."""
        return (self.z_l - self.d_sz_range[1], self.z_l - self.d_sz_range[0])

    @property
    def range_length(self) -> float:
        return self.d_sz_range[1] - self.d_sz_range[0]


@dataclass
class Waypoints:
    """A polyline for the tool position p_T (library units).

    Attributes:
        position: (M, 3) mm; row 0 is the start point.
        feed: (M,) mm/s of the move that *ends* at each waypoint (0 for row 0).
        record: (M,) bool, the move ending here is a recording move (sensor triggered).
        sweep: (M,) int, sweep index of that move, −1 for transitions.
    """

    position: np.ndarray
    feed: np.ndarray
    record: np.ndarray
    sweep: np.ndarray

    def __post_init__(self) -> None:
        self.position = np.asarray(self.position, dtype=np.float64).reshape(-1, 3)
        m = self.position.shape[0]
        self.feed = np.asarray(self.feed, dtype=np.float64).reshape(m)
        self.record = np.asarray(self.record, dtype=bool).reshape(m)
        self.sweep = np.asarray(self.sweep, dtype=np.int64).reshape(m)

    def __len__(self) -> int:
        return int(self.position.shape[0])

    @property
    def length(self) -> float:
        """Total path length, mm."""
        return float(np.sum(np.linalg.norm(np.diff(self.position, axis=0), axis=1)))

    @property
    def duration(self) -> float:
        """Time to drive the polyline at the given feeds, s (no acceleration)."""
        L = np.linalg.norm(np.diff(self.position, axis=0), axis=1)
        f = self.feed[1:]
        return float(np.sum(np.divide(L, f, out=np.zeros_like(L), where=f > 0)))

    @property
    def n_sweeps(self) -> int:
        return int(len(set(self.sweep[self.sweep >= 0].tolist())))


@dataclass
class CalibrationPlan:
    """A planned calibration path.

    Attributes:
        trajectory: the continuous path (arcs exact), :class:`~iabc_ros.plan.paths.Trajectory`.
        waypoints: the exported polyline (arcs as chords).
        parameters: the resolved parameters (library units), see :func:`plan_calibration_path`.
    """

    trajectory: Trajectory
    waypoints: Waypoints
    parameters: dict = field(default_factory=dict)

    def write(self, out_dir: "str | os.PathLike", stem: str = "calibration_path",
              overwrite: bool = False, trigger_on: str | None = None,
              trigger_off: str | None = None, approach_clearance: float = 20.0) -> list[Path]:
        """Write ``<stem>.csv``, ``<stem>.yaml`` and ``<stem>.ngc`` into ``out_dir``."""
        out = Path(out_dir)
        paths = [out / f"{stem}.csv", out / f"{stem}.yaml", out / f"{stem}.ngc"]
        if out.exists() and not out.is_dir():
            raise PlanningError(f"{out} exists and is not a directory")
        if not overwrite:
            for p in paths:
                if p.exists():
                    raise PlanningError(f"{p} exists (use --overwrite)")
        out.mkdir(parents=True, exist_ok=True)
        write_waypoints_csv(self.waypoints, paths[0])
        write_waypoints_yaml(self, paths[1])
        write_gcode(self, paths[2], trigger_on=trigger_on, trigger_off=trigger_off,
                    approach_clearance=approach_clearance)
        return paths

    def simulation_trajectory(self, dwell_s: float = 0.1) -> Trajectory:
        """The trajectory the controller drives when it executes the G-code / waypoints."""
        return waypoints_to_trajectory(self.waypoints, dwell_s=dwell_s)


# --------------------------------------------------------------------------------------
# Planning
# --------------------------------------------------------------------------------------
def plan_calibration_path(sphere_radius: float = CALIBRATION_SPHERE_RADIUS,
                          sphere_center: Sequence[float] = (0.0, 0.0, 0.0),
                          hand_eye_guess: HandEye | None = None,
                          sensor: SensorRange | None = None, *,
                          n_x: int = 5, n_z: int = 5,
                          x_span: float | None = None, y_span: float | None = None,
                          arc_radius: float | None = None,
                          crown_depths: tuple[float, float] | None = None,
                          max_angle: float = 0.7, speed: float = 20.0,
                          transit_speed: float | None = None, unidirectional: bool = False,
                          record_half_width: float | None = None, lift: float = 5.0,
                          chord_tolerance: float = 0.005,
                          lengthwise: tuple[int, int] = DEFAULT_LENGTHWISE,
                          lengthwise_beta: float = 0.6) -> CalibrationPlan:
    """Plan the calibration path of paper Fig. 7 (see the module docstring).

    Args:
        sphere_radius: mm.
        sphere_center: sphere centre in W, mm.
        hand_eye_guess: the operator's guess of ``tool_T_lds`` (translation mm, angles rad);
            None = translation (0, 0, −130) mm, angles 0 (sensor 130 mm below the flange,
            laser line along machine X).
        sensor: the sensor's range (default LJ-V7060).
        n_x, n_z: offsets along the laser line × depth layers.
        x_span, y_span, arc_radius, crown_depths: volume and arcs (mm; crown depths as the
            z_s of the sphere crown at the first and last layer); None = derived defaults.
        max_angle: in-plane angle (rad) the outermost offsets should reach at the line ends
            (only used for the default x_span).
        speed, transit_speed: sweep / transition speed, mm/s (transit default 2·speed).
        unidirectional: every sweep in the same direction (lifted by ``lift`` mm between).
        record_half_width: trigger the sensor only while the laser plane is within this
            distance (mm) of the sphere centre; None = the whole arc.
        chord_tolerance: largest sagitta of the chords replacing the arcs, mm.
        lengthwise: (n_beta, n_depth) straight sweeps along the laser line after the arcs:
            the laser plane cuts the sphere at n_beta out-of-plane angles from
            −``lengthwise_beta`` to +``lengthwise_beta`` (rad), and the cut's crown travels
            to 1 mm past each end of the line, at n_depth depths from L/8 below the range's
            top to L/8 above its bottom (:func:`iabc_ros.plan.paths.lengthwise_sweeps`);
            (0, 0) = the arcs alone.
    Returns:
        :class:`CalibrationPlan`.
    Raises:
        PlanningError: inconsistent parameters, or a sensor that does not look down.
    """
    sensor = sensor if sensor is not None else SensorRange()
    r = float(sphere_radius)
    if not (np.isfinite(r) and r > 0):
        raise PlanningError("the sphere radius must be positive")
    c = np.asarray(sphere_center, dtype=np.float64).reshape(3)
    he = hand_eye_guess if hand_eye_guess is not None else HandEye([0.0, 0.0, -130.0], [0.0, 0.0, 0.0])
    if not (np.all(np.isfinite(he.translation)) and np.all(np.isfinite(he.angles))):
        raise PlanningError("the hand-eye guess contains NaN or Inf")
    view = he.rotation[:, 2]  # +Z_S in W: the sensor looks along -Z_S
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(view[2])))))
    if tilt > MAX_VIEW_TILT_DEG:
        raise PlanningError(f"the hand-eye guess has the sensor looking {tilt:.0f}° away from "
                            f"straight down (-Z of the workpiece frame); the planner needs "
                            f"<= {MAX_VIEW_TILT_DEG:.0f}° (check the angles: XYZ Euler, rad)")
    if n_x < 1 or n_z < 1:
        raise PlanningError("need at least one offset and one layer (n_x, n_z >= 1)")
    if not (speed > 0 and (transit_speed is None or transit_speed > 0)):
        raise PlanningError("speeds must be positive")
    if not chord_tolerance > 0:
        raise PlanningError("the chord tolerance must be positive")
    zlo, zhi = sensor.z_range
    L = sensor.range_length
    if crown_depths is None:
        crown_depths = (zhi - L / 16.0, zlo + L / 8.0)
    crown_depths = (float(crown_depths[0]), float(crown_depths[1]))
    for z in crown_depths:
        if not zlo <= z <= zhi:
            raise PlanningError(f"crown depth z_s = {z:g} mm is outside the measuring range "
                                f"z_s {zlo:g} … {zhi:g} mm")
    if x_span is None:
        x_span = sensor.fov_width + 2.0 * r * math.sin(min(max(max_angle, 0.0), math.pi / 2))
    if y_span is None:
        y_span = 2.0 * r
    if arc_radius is None:
        arc_radius = 1.25 * r
    x_span, y_span, arc_radius = float(x_span), float(y_span), float(arc_radius)
    if x_span < 0 or not y_span > 0 or not arc_radius > 0:
        raise PlanningError("x_span must be >= 0, y_span and arc_radius > 0")
    if 0.5 * y_span >= arc_radius:
        raise PlanningError(f"y_span ({y_span:g} mm) must be shorter than the arc's diameter "
                            f"(2 x arc_radius = {2 * arc_radius:g} mm)")
    if record_half_width is not None and not record_half_width > 0:
        raise PlanningError("record_half_width must be positive (or None for whole arcs)")
    lengthwise = lengthwise_counts(lengthwise, PlanningError)
    if not 0.0 <= lengthwise_beta <= 1.2:
        raise PlanningError(f"the lengthwise sweeps' out-of-plane angle must be within 0 .. 1.2 "
                            f"rad; got {lengthwise_beta:g}")
    traj = calibration_path(c, r, he, n_x=int(n_x), n_z=int(n_z), x_span=x_span, y_span=y_span,
                            arc_radius=arc_radius, crown_depths=crown_depths, speed=float(speed),
                            transit_speed=transit_speed, unidirectional=unidirectional,
                            record_half_width=record_half_width, lift=lift,
                            lengthwise=lengthwise, lengthwise_beta=float(lengthwise_beta),
                            lengthwise_reach=0.5 * sensor.fov_width + 1.0,
                            lengthwise_depths=(zhi - L / 8.0, zlo + L / 8.0))
    wp = trajectory_to_waypoints(traj, chord_tolerance=chord_tolerance)
    u, v = laser_axes_in_workpiece(he)
    params = {
        "sphere_radius": r, "sphere_center": c.tolist(),
        "hand_eye_guess": {"translation": he.translation.tolist(), "angles": he.angles.tolist()},
        "sensor": {"fov_width": sensor.fov_width, "d_sz_range": list(sensor.d_sz_range),
                   "z_l": sensor.z_l},
        "n_x": int(n_x), "n_z": int(n_z), "x_span": x_span, "y_span": y_span,
        "arc_radius": arc_radius, "crown_depths": list(crown_depths), "max_angle": float(max_angle),
        "speed": float(speed),
        "transit_speed": float(transit_speed if transit_speed is not None else 2 * speed),
        "unidirectional": bool(unidirectional), "record_half_width": record_half_width,
        "lift": float(lift), "chord_tolerance": float(chord_tolerance),
        "laser_line_direction": u.tolist(), "sweep_direction": v.tolist(),
        "lengthwise": list(lengthwise), "lengthwise_beta": float(lengthwise_beta),
    }
    return CalibrationPlan(traj, wp, params)


def trajectory_to_waypoints(traj: Trajectory, chord_tolerance: float = 0.005) -> Waypoints:
    """Sample a Trajectory into a polyline: lines as they are, arcs as chords whose
    sagitta R (1 − cos(Δθ/2)) is at most ``chord_tolerance`` (mm); dwells are dropped."""
    pos = [traj.position(0.0)[0]]
    feed, rec, sw = [0.0], [False], [-1]
    for s in traj.segments:
        if s.duration <= 0:
            continue
        if s.kind == "line":
            L = float(np.linalg.norm(s.p1 - s.p0))
            if L < 1e-9:  # dwell
                continue
            pts = [s.p1]
            v = L / s.duration
        else:
            dth = abs(s.th1 - s.th0)
            if s.radius * dth < 1e-9:
                continue
            x = 1.0 - chord_tolerance / s.radius
            step = 2.0 * math.acos(x) if x > -1.0 else math.pi
            n = max(1, int(math.ceil(dth / step - 1e-9)))
            th = s.th0 + (s.th1 - s.th0) * np.arange(1, n + 1) / n
            pts = list(s.center + s.radius * (np.cos(th)[:, None] * s.e1 + np.sin(th)[:, None] * s.e2))
            v = s.radius * dth / s.duration
        for p in pts:
            pos.append(np.asarray(p, dtype=np.float64))
            feed.append(v)
            rec.append(bool(s.record))
            sw.append(int(s.sweep))
    return Waypoints(np.array(pos), np.array(feed), np.array(rec), np.array(sw))


def waypoints_to_trajectory(wp: Waypoints, dwell_s: float = 0.1, name: str = "calibration") -> Trajectory:
    """The Trajectory a controller drives along the polyline (constant feed per move,
    no acceleration), with ``dwell_s`` at the start and the end."""
    if len(wp) < 2:
        raise PlanningError("a path needs at least two waypoints")
    b = PathBuilder(wp.position[0], speed=1.0)
    b.dwell(dwell_s)
    for i in range(1, len(wp)):
        f = float(wp.feed[i])
        if not f > 0:
            raise PlanningError(f"waypoint {i}: feed must be positive")
        b.line_to(wp.position[i], record=bool(wp.record[i]), speed=f)
    b.dwell(dwell_s)
    return b.build(name, {"kind": "calibration", "source": "waypoints", "n_waypoints": len(wp)})


# --------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------
_COLUMNS = ("x_m", "y_m", "z_m", "feed_m_s", "record", "sweep")


def _rows_si(wp: Waypoints) -> list[list]:
    return [[float(f"{p[0] * 1e-3:.10g}"), float(f"{p[1] * 1e-3:.10g}"), float(f"{p[2] * 1e-3:.10g}"),
             float(f"{f * 1e-3:.10g}"), int(r), int(s)]
            for p, f, r, s in zip(wp.position, wp.feed, wp.record, wp.sweep)]


def write_waypoints_csv(wp: Waypoints, path: "str | os.PathLike") -> None:
    """CSV, one waypoint per row: x_m, y_m, z_m (tool position), feed_m_s (of the move
    ending at the row; 0 on the start row), record (0/1), sweep (−1 = transition)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_COLUMNS)
    for row in _rows_si(wp):
        w.writerow(row)
    atomic_write_text(Path(path), buf.getvalue())


def _yaml_doc(plan: CalibrationPlan) -> dict:
    p = plan.parameters
    wp = plan.waypoints

    def m(v):
        return None if v is None else float(f"{float(v) * 1e-3:.12g}")

    return {
        "schema": PATH_SCHEMA,
        "software": {"name": "iabc_ros", "version": __version__},
        "description": "IABC calibration path (paper Fig. 7): serpentine arcs over the sphere",
        "frame": "tool position p_T = axis readings (X, Y, Z) in the workpiece/base frame",
        "units": "metres, metres per second, radians",
        "parameters": {
            "sphere_radius_m": m(p["sphere_radius"]),
            "sphere_center_m": [m(v) for v in p["sphere_center"]],
            "hand_eye_guess": {"transform": "tool_T_lds",
                               "translation_m": [m(v) for v in p["hand_eye_guess"]["translation"]],
                               "euler_xyz_rad": [float(v) for v in p["hand_eye_guess"]["angles"]]},
            "sensor": {"fov_width_m": m(p["sensor"]["fov_width"]),
                       "d_sz_range_m": [m(v) for v in p["sensor"]["d_sz_range"]],
                       "emitter_z_m": m(p["sensor"]["z_l"])},
            "n_x": p["n_x"], "n_z": p["n_z"], "x_span_m": m(p["x_span"]),
            "y_span_m": m(p["y_span"]), "arc_radius_m": m(p["arc_radius"]),
            "crown_depths_z_s_m": [m(v) for v in p["crown_depths"]],
            "max_angle_rad": p["max_angle"], "speed_m_s": m(p["speed"]),
            "transit_speed_m_s": m(p["transit_speed"]), "unidirectional": p["unidirectional"],
            "record_half_width_m": m(p["record_half_width"]), "lift_m": m(p["lift"]),
            "chord_tolerance_m": m(p["chord_tolerance"]),
            "lengthwise": list(p.get("lengthwise", (0, 0))),
            "lengthwise_beta_rad": float(p.get("lengthwise_beta", 0.0)),
            "laser_line_direction": [float(v) for v in p["laser_line_direction"]],
            "sweep_direction": [float(v) for v in p["sweep_direction"]],
        },
        "summary": {"n_waypoints": len(wp), "n_sweeps": wp.n_sweeps,
                    "length_m": float(f"{wp.length * 1e-3:.6g}"),
                    "duration_s": float(f"{wp.duration:.6g}")},
        "columns": list(_COLUMNS),
        "waypoints": _rows_si(wp),
    }


def write_waypoints_yaml(plan: CalibrationPlan, path: "str | os.PathLike") -> None:
    """YAML: schema, parameters (SI), summary, ``columns`` and ``waypoints`` rows."""
    doc = _yaml_doc(plan)
    rows = doc.pop("waypoints")
    head = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100)
    body = "waypoints:\n" + "".join(f"- [{r[0]!r}, {r[1]!r}, {r[2]!r}, {r[3]!r}, {r[4]}, {r[5]}]\n"
                                    for r in rows)
    atomic_write_text(Path(path), head + body)


def load_waypoints(path: "str | os.PathLike") -> Waypoints:
    """Read waypoints back from the CSV or YAML written here (→ mm, mm/s)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise PlanningError(f"cannot read {p}: {e.strerror}") from None
    if p.suffix.lower() in (".yaml", ".yml"):
        doc = yamlio.safe_load(text)
        if not isinstance(doc, dict) or doc.get("schema") != PATH_SCHEMA:
            raise PlanningError(f"{p} is not an iabc_ros calibration path ({PATH_SCHEMA})")
        if list(doc.get("columns") or []) != list(_COLUMNS):
            raise PlanningError(f"{p}: unexpected columns {doc.get('columns')}")
        rows = doc.get("waypoints") or []
    else:
        r = list(csv.reader(io.StringIO(text)))
        if not r or tuple(r[0]) != _COLUMNS:
            raise PlanningError(f"{p}: expected the header {','.join(_COLUMNS)}")
        rows = r[1:]
    try:
        a = np.array([[float(v) for v in row] for row in rows], dtype=np.float64).reshape(-1, 6)
    except (TypeError, ValueError):
        raise PlanningError(f"{p}: non-numeric waypoint") from None
    return Waypoints(a[:, :3] * 1e3, a[:, 3] * 1e3, a[:, 4] != 0, a[:, 5].astype(np.int64))


def gcode_text(plan: CalibrationPlan, trigger_on: str | None = None, trigger_off: str | None = None,
               approach_clearance: float = 20.0) -> str:
    """The G-code program (see the module docstring for the dialect and the approach)."""
    wp = plan.waypoints
    p = plan.parameters
    if (trigger_on is None) != (trigger_off is None):
        raise PlanningError("give both trigger codes (on and off) or neither")
    for code in (trigger_on, trigger_off):
        if code is not None and (not code.strip() or any(ch in code for ch in "();\n%")):
            raise PlanningError(f"bad trigger code {code!r} (one block without comments, e.g. 'M62 P0')")
    if not approach_clearance >= 0:
        raise PlanningError("the approach clearance must be >= 0")

    def xyz(q):
        return f"X{q[0]:.4f} Y{q[1]:.4f} Z{q[2]:.4f}"

    he = p["hand_eye_guess"]
    lines = [
        "%",
        f"(iabc_ros {__version__}: IABC calibration path, paper Fig. 7)",
        "(programmed coordinates = tool position p_T = axis readings X Y Z, workpiece frame, mm)",
        f"(sphere r {p['sphere_radius']:.4f} mm at X{p['sphere_center'][0]:.4f} "
        f"Y{p['sphere_center'][1]:.4f} Z{p['sphere_center'][2]:.4f})",
        "(hand-eye guess t " + " ".join(f"{v:.3f}" for v in he["translation"]) + " mm, abc "
        + " ".join(f"{v:.4f}" for v in he["angles"]) + " rad)",
        f"({p['n_x']} x {p['n_z']} arcs r {p['arc_radius']:.3f} mm over {p['x_span']:.3f} x "
        f"{p['y_span']:.3f} mm, crown z_s {p['crown_depths'][0]:.3f} .. {p['crown_depths'][1]:.3f} mm)",
        *([f"(then {p['lengthwise'][0]} x {p['lengthwise'][1]} straight sweeps along the laser line, "
           f"out-of-plane angle +-{p['lengthwise_beta']:.2f} rad)"] if min(p.get("lengthwise", (0, 0))) > 0
          else []),
        f"(arcs as G1 chords, sagitta <= {p['chord_tolerance'] * 1000:.1f} um; "
        f"{len(wp)} waypoints, {wp.length:.1f} mm, {wp.duration:.1f} s at programmed feeds)",
        "G21 G90 G94 G17",
    ]
    p0 = wp.position[0]
    f_tr = p["transit_speed"] * 60.0
    lines += [
        "(approach: lift, rapid above the start, feed down)",
        "G91 G0 Z{:.4f}".format(approach_clearance),
        "G90",
        f"G0 X{p0[0]:.4f} Y{p0[1]:.4f}",
        f"G0 Z{p0[2] + approach_clearance:.4f}",
        f"G1 {xyz(p0)} F{f_tr:.1f}",
        "(begin path)",
    ]
    last_f = f_tr
    recording = False
    last_sweep = None
    for i in range(1, len(wp)):
        rec = bool(wp.record[i])
        if wp.sweep[i] != last_sweep and wp.sweep[i] >= 0:
            lines.append(f"(sweep {int(wp.sweep[i])})")
        last_sweep = wp.sweep[i]
        if trigger_on is not None and rec != recording:
            lines.append(trigger_on if rec else trigger_off)
        recording = rec
        f = float(wp.feed[i]) * 60.0
        fw = ""
        if abs(f - last_f) > 0.05:
            fw = f" F{f:.1f}"
            last_f = f
        lines.append(f"G1 {xyz(wp.position[i])}{fw}")
    if trigger_on is not None and recording:
        lines.append(trigger_off)
    pe = wp.position[-1]
    lines += [
        "(end path)",
        f"G1 Z{pe[2] + approach_clearance:.4f} F{f_tr:.1f}",
        "M2",
        "%",
    ]
    return "\n".join(lines) + "\n"


def write_gcode(plan: CalibrationPlan, path: "str | os.PathLike", trigger_on: str | None = None,
                trigger_off: str | None = None, approach_clearance: float = 20.0) -> None:
    atomic_write_text(Path(path), gcode_text(plan, trigger_on, trigger_off, approach_clearance))
