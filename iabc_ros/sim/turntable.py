"""The synthetic cell's rotary table: artifacts fixed in the turning workpiece frame W, the
table angle a function of time, the rotary joint in the bags (DESIGN, "Rotary workpiece axis").

Geometry: the table turns about the axis (u, a) of B — u not exactly vertical, a not at B's
origin; an artifact fixed on the table is at ``P_B = a + Rot(u, θ(t)) P_W``
(:mod:`iabc_ros.core.rotary`), W's axes are B's at θ = 0, and a is the foot on the axis of the
calibration sphere's centre (so the sphere's centre in W is ⟂ u).

Motion: :class:`TableMotion` is θ(t) built from holds, rest-to-rest moves and constant-speed
turns with smooth (half-cosine velocity) ramps, so θ is C¹ and the encoders' linear
interpolation stays exact to nanoradians. :func:`rotary_scenario` builds one recording in
which the table stands still at each station while the tool sweeps over the sphere (the
sweeps planned, as an operator would, from a rough guess of the axis), turns between
stations while the tool waits, and finally turns at constant speed under a resting tool, so
that the turn itself sweeps the sphere through the laser plane (the scan while turning).

Sensor: :func:`simulate_turntable` runs :func:`iabc_ros.sim.scanner.simulate_scan` (its
clocks, random streams, error field, noise, dropouts and spikes) with the table as the
scene's pose (``scene_pose``): each profile's rays are cast against the scene moved by the
table angle at its exposure (the rays are taken into W, the normals back into B). With the
table at θ ≡ 0 and a = 0 it returns exactly what ``simulate_scan`` returns. The rotary joint is sampled on
the encoders' clock and written into the same JointState messages (:func:`write_rotary_bag`).
Lengths mm, angles rad, stamps int64 ns.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..core.errors import SimulationError
from ..core.rotary import RotaryAxis, axis_rotation, unit_vector
from ..core.types import EncoderTrack, HandEye, Scan
from ..io.cdr import encode_xyz_cloud
from ..plan.paths import (
    CALIBRATION_SPHERE_RADIUS,
    PathBuilder,
    Trajectory,
    default_hand_eye,
    laser_axes_in_workpiece,
    nominal_hand_eye,
)
from .errorfield import DefaultField, ErrorField
from .scanner import SimConfig, simulate_scan
from .scene import Artifact, Sphere

__all__ = ["TableMotion", "RotaryScenario", "rotary_scenario", "simulate_turntable",
           "write_rotary_bag", "DEFAULT_AXIS_DIRECTION", "DEFAULT_AXIS_POINT"]

#: the simulated table's axis: 2.5 mrad off vertical, through a point away from B's origin
DEFAULT_AXIS_DIRECTION = (0.002, -0.0015, 1.0)
DEFAULT_AXIS_POINT = (20.0, 35.0, -3.0)
_EZ = np.array([0.0, 0.0, 1.0])


# =========================================================================== motion
@dataclass
class _Seg:
    t0: float
    T: float
    th0: float
    v0: float
    v1: float


class TableMotion:
    """θ(t) (rad, t in s from the recording's start): segments in which the angular velocity
    blends from v0 to v1 as a half cosine (holds have v0 = v1 = 0). Built in time order by
    :meth:`hold`, :meth:`move_to`, :meth:`ramp` and :meth:`cruise`; θ holds its last value
    after the end."""

    def __init__(self, theta0: float = 0.0) -> None:
        self.segments: list[_Seg] = []
        self.t = 0.0
        self.theta = float(theta0)
        self.v = 0.0

    def _add(self, T: float, v1: float) -> "TableMotion":
        if T < 0:
            raise SimulationError("table motion: negative duration")
        if T > 0:
            self.segments.append(_Seg(self.t, float(T), self.theta, self.v, float(v1)))
            self.theta += T * (self.v + v1) / 2.0
            self.t += T
        self.v = float(v1)
        return self

    def hold(self, T: float) -> "TableMotion":
        if self.v != 0.0:
            raise SimulationError("table motion: ramp to rest before holding")
        return self._add(T, 0.0)

    def ramp(self, v1: float, T: float) -> "TableMotion":
        """Blend the speed from the current one to ``v1`` (rad/s) over ``T`` s."""
        return self._add(T, v1)

    def cruise(self, T: float) -> "TableMotion":
        return self._add(T, self.v)

    def move_to(self, theta: float, T: float) -> "TableMotion":
        """Rest-to-rest move to ``theta`` in ``T`` s (peak speed 2 Δθ / T)."""
        if self.v != 0.0:
            raise SimulationError("table motion: moves start at rest")
        if T <= 0:
            raise SimulationError("table motion: a move needs a positive duration")
        vp = 2.0 * (float(theta) - self.theta) / T
        self._add(T / 2, vp)._add(T / 2, 0.0)
        self.theta = float(theta)  # exact end angle (no rounding drift)
        return self

    @property
    def duration(self) -> float:
        return self.t

    def angle(self, t: ArrayLike) -> np.ndarray:
        """(N,) seconds -> (N,) table angle, rad."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = np.full(t.shape, self.theta)
        if not self.segments:
            return out
        t0 = np.array([s.t0 for s in self.segments])
        idx = np.searchsorted(t0, t, side="right") - 1
        out[idx < 0] = self.segments[0].th0
        for i in np.unique(idx[idx >= 0]):
            s = self.segments[i]
            m = idx == i
            x = np.clip((t[m] - s.t0) / s.T, 0.0, 1.0)
            out[m] = s.th0 + s.T * (s.v0 * x + (s.v1 - s.v0) * 0.5 * (x - np.sin(np.pi * x) / np.pi))
        return out

    def describe(self) -> dict[str, Any]:
        return {"duration_s": self.duration, "n_segments": len(self.segments),
                "final_angle_rad": self.theta}


# =========================================================================== the scanner
def simulate_turntable(scene: Sequence[Artifact], path: Trajectory, motion: TableMotion,
                       table: RotaryAxis, config: SimConfig | None = None,
                       chunk_rays: int = 1_000_000) -> tuple[Scan, EncoderTrack, np.ndarray, dict]:
    """Simulate a scan of ``scene`` (fixed in W) on the turning table.

    Args:
        scene: artifacts in W, mm.
        path: the tool trajectory p_T(t); motion: the table angle θ(t) on the same time axis.
        table: the true axis (u, a) in B.
        config: sensor, clocks, truth (:class:`~iabc_ros.sim.scanner.SimConfig`).
    Returns:
        (scan, encoders, theta, truth): ``theta`` (M,) is the rotary joint at the encoder
        stamps (rad); ``truth`` is :func:`~iabc_ros.sim.scanner.simulate_scan`'s (its
        'p_w_true' are the true points in B, as there) plus 'table' (RotaryAxis),
        per-profile 'theta' and per-point 'p_workpiece_true' (the true points in W).
    """
    def table_pose(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # P_B = a + Rot(u, θ(t)) P_W
        return axis_rotation(table.direction, motion.angle(t)), table.origin

    scan, encoders, base = simulate_scan(list(scene), path, config, chunk_rays, scene_pose=table_pose)
    t0_ns = base["start_ns"]
    exp_ns = base["per_profile"]["exposure_ns"]
    P = exp_ns.shape[0]
    enc_theta = motion.angle((encoders.stamp_ns - t0_ns) * 1e-9)
    theta_p = motion.angle((exp_ns - t0_ns) * 1e-9) if P else np.zeros(0)
    p_b_true = base["per_point"]["p_w_true"]
    p_w_true = table.to_workpiece(p_b_true, theta_p[scan.profile_index()]) if P else np.zeros((0, 3))
    pp = base["per_profile"]
    truth = {k: v for k, v in base.items() if k not in ("per_profile", "per_point")}
    truth.update(table=table, motion=motion.describe(),
                 per_profile={"exposure_ns": exp_ns, "tool_position": pp["tool_position"],
                              "theta": theta_p, "sweep": pp["sweep"]},
                 per_point={**base["per_point"], "p_workpiece_true": p_w_true})
    return scan, encoders, enc_theta, truth


# ============ the scenario
@dataclass
class RotaryScenario:
    """One recording on the turning table: scene (W), tool path, table motion, the true axis,
    the sensor; ``windows`` names the time spans (s) of each part: ``station_<k>`` (table
    still at ``station_angles[k]``) and ``turn_<j>`` (the constant-speed turns recorded)."""

    scene: list
    path: Trajectory
    motion: TableMotion
    table: RotaryAxis
    config: SimConfig
    station_angles: list[float]
    windows: dict[str, tuple[float, float]]
    sphere_center_w: np.ndarray
    sphere_radius: float
    name: str = "rotary"
    meta: dict = field(default_factory=dict)

    def run(self) -> tuple[Scan, EncoderTrack, np.ndarray, dict]:
        scan, enc, theta, truth = simulate_turntable(self.scene, self.path, self.motion,
                                                     self.table, self.config)
        truth.update(scenario=self.name, windows=dict(self.windows),
                     station_angles=list(self.station_angles),
                     sphere_center_w=self.sphere_center_w.copy(),
                     sphere_radius=self.sphere_radius, **self.meta)
        return scan, enc, theta, truth

    def window_mask(self, truth: dict, prefix: str) -> np.ndarray:
        """(P,) profiles exposed inside the windows whose name starts with ``prefix``."""
        t = (truth["per_profile"]["exposure_ns"] - truth["start_ns"]) * 1e-9
        m = np.zeros(t.shape, dtype=bool)
        for name, (a, b) in self.windows.items():
            if name.startswith(prefix):
                m |= (t >= a) & (t <= b)
        return m


def rotary_scenario(seed: int = 0, *, station_angles: Sequence[float] = (0.0, 2.0944, 4.1888),
                   turn: bool = True, axis_direction: ArrayLike = DEFAULT_AXIS_DIRECTION,
                   axis_point: ArrayLike = DEFAULT_AXIS_POINT, circle_radius: float = 40.0,
                   sphere_azimuth: float = 0.3, sphere_radius: float = CALIBRATION_SPHERE_RADIUS,
                   hand_eye: HandEye | None = None, error_field: ErrorField | None = None,
                   plan_error: ArrayLike = (0.6, -0.4, 0.2),
                   sphere_plan_error: ArrayLike = (1.5, -1.0, 0.0), line_offset: float = 4.5,
                   n_pixels: int = 128, profile_rate_hz: float = 200.0,
                   encoder_rate_hz: float = 500.0, speed: float = 20.0, table_speed: float = 1.0,
                   ramp_s: float = 0.3, **config_overrides: Any) -> RotaryScenario:
    """The calibration sphere fixed on the table, scanned at each station and while turning.

    Args:
        seed: noise / dropout / clock seed.
        station_angles: table angles of the stations (rad); the table stands still at each
            while two straight sweeps (±``line_offset`` mm along the laser line, through the
            crown 4 mm above the range centre) cross the sphere.
        turn: add the scan while turning: two passes at ±``line_offset`` with the table at
            constant speed (forward, then back) under a resting tool, the sphere passing
            across the laser line at ``speed`` mm/s.
        axis_direction, axis_point: the true axis in B (u normalised; a = the foot of the
            sphere centre on it); circle_radius: the sphere centre's distance from the axis,
            mm; sphere_azimuth: its direction in W about u (rad, from B's X axis).
        plan_error, sphere_plan_error: the operator's errors when planning the sweeps (mm):
            the planned axis is vertical through a + plan_error and the sphere at
            c_w + sphere_plan_error on the table, so each station's sweeps miss the crown
            differently (as in a real cell).
        table_speed: peak speed of the moves between stations, rad/s; ramp_s: the turning
            passes' speed ramps, s.
        config_overrides: any other :class:`SimConfig` field.
    """
    he = hand_eye if hand_eye is not None else default_hand_eye()
    cfg = replace(SimConfig(seed=seed), hand_eye=he,
                  error_field=error_field if error_field is not None else DefaultField(),
                  n_pixels=n_pixels, profile_rate_hz=profile_rate_hz,
                  encoder_rate_hz=encoder_rate_hz,
                  **{k: v for k, v in config_overrides.items() if v is not None})
    u = unit_vector(axis_direction)
    e1 = np.array([1.0, 0.0, 0.0]) - u[0] * u
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    c_w = circle_radius * (math.cos(sphere_azimuth) * e1 + math.sin(sphere_azimuth) * e2)
    # c_w ⟂ u, so the axis point is the foot of the sphere centre (a_B + c_w) on the axis
    table = RotaryAxis("c", u, np.asarray(axis_point, dtype=np.float64).reshape(3))
    sphere = Sphere(c_w, sphere_radius, "table_sphere")
    guess = nominal_hand_eye(he)
    line, sweep = laser_axes_in_workpiece(guess)
    offs = -guess.translation
    a_plan = table.origin + np.asarray(plan_error, dtype=np.float64)
    c_plan = c_w + np.asarray(sphere_plan_error, dtype=np.float64)

    def planned(theta: float) -> np.ndarray:  # where the operator expects the sphere centre
        return a_plan + axis_rotation(_EZ, theta) @ c_plan

    def crown(c: np.ndarray) -> np.ndarray:
        return c + (sphere_radius - 4.0) * _EZ

    L = 2.0 * sphere_radius + 2.0
    windows: dict[str, tuple[float, float]] = {}
    motion = TableMotion(float(station_angles[0]) if len(station_angles) else 0.0)
    b: PathBuilder | None = None

    def tool_at(target: np.ndarray) -> np.ndarray:
        return target + offs

    def sync(t_before: float) -> None:  # the table holds while the tool does its part
        motion.hold(b.t - t_before)

    for k, th in enumerate(station_angles):
        c = crown(planned(th))
        if b is None:
            b = PathBuilder(tool_at(c - line_offset * line - 0.5 * L * sweep), speed)
            b.dwell(0.1)
            motion.hold(0.1)
        else:  # the table moves while the tool waits, then the tool transits
            T = max(abs(th - motion.theta) / table_speed * 2.0, 0.4)
            motion.move_to(th, T)
            b.dwell(T)
        t_before = b.t
        for i, s in enumerate((-1.0, 1.0)):
            d = 1.0 if i % 2 == 0 else -1.0
            a0 = tool_at(c + s * line_offset * line - d * 0.5 * L * sweep)
            b.line_to(a0)
            if i == 0:
                t_rec = b.t
            b.line_to(a0 + d * L * sweep, record=True)
        windows[f"station_{k}"] = (t_rec, b.t)
        b.dwell(0.1)
        sync(t_before)
    if turn:
        if b is None:
            raise SimulationError("a turning scan needs at least one station first")
        # at θ_s the sphere's centre lies along the laser line from the axis: the line is
        # radial there and the turn carries the sphere across it
        th_s = math.atan2(line[1], line[0]) - sphere_azimuth
        omega = speed / circle_radius
        half = (0.5 * L) / circle_radius
        ramp_angle = 0.5 * omega * ramp_s
        for j, (s, d) in enumerate(((-1.0, 1.0), (1.0, -1.0))):
            c = crown(planned(th_s))
            rest = tool_at(c + s * line_offset * line)
            start = th_s - d * (half + ramp_angle)
            T = max(abs(start - motion.theta) / table_speed * 2.0, 0.4)
            t_before = b.t
            b.line_to(rest)
            b.dwell(max(T - (b.t - t_before), 0.0))
            motion.move_to(start, b.t - t_before)
            motion.ramp(d * omega, ramp_s)
            b.dwell(ramp_s)
            t_rec = b.t
            T_rec = 2.0 * half / omega
            motion.cruise(T_rec)
            b.line_to(rest + 0.2 * sweep, record=True, speed=0.2 / T_rec)
            windows[f"turn_{j}"] = (t_rec, b.t)
            motion.ramp(0.0, ramp_s)
            b.dwell(ramp_s)
    if b is None:
        raise SimulationError("a rotary scenario needs stations or a turn")
    b.dwell(0.1)
    motion.hold(max(b.t - motion.t, 0.0))
    path = b.build("rotary", {"kind": "rotary", "n_stations": len(station_angles), "turn": bool(turn)})
    return RotaryScenario([sphere], path, motion, table, cfg, [float(t) for t in station_angles],
                         windows, c_w, float(sphere_radius),
                         meta={"plan_error_mm": list(map(float, plan_error)),
                               "sphere_plan_error_mm": list(map(float, sphere_plan_error))})


# =========================================================================== bags
def write_rotary_bag(path: str | Path, scan: Scan, encoders: EncoderTrack, theta: np.ndarray, *,
                     joint: str = "c", axis_names: Sequence[str] = ("x", "y", "z"),
                     storage: str = "sqlite3", profile_topic: str = "/lds/profile",
                     encoder_topic: str = "/axes/joint_states", frame_id: str | None = None,
                     overwrite: bool = False) -> Path:
    """A rosbag2 in the layouts of DESIGN §2 whose JointState also carries the rotary joint
    (names ``axis_names + [joint]``, positions x, y, z in metres and θ in radians), written
    into a temporary sibling directory and renamed into place.

    Raises:
        SimulationError: ``path`` exists (without overwrite), bad names or lengths.
    """
    # deferred, as in io.bag: rosbags' writer and typestore only when a bag is written
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    names = [str(a) for a in axis_names] + [str(joint)]
    if len(set(names)) != 4 or not all(names):
        raise SimulationError(f"joint names must be 4 different names, got {names}")
    theta = np.asarray(theta, dtype=np.float64).reshape(-1)
    if theta.shape[0] != len(encoders):
        raise SimulationError("rotary angles and encoder samples differ in number")
    if path.exists() and not overwrite:
        raise SimulationError(f"{path} exists; refusing to overwrite")
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    frame = scan.frame_id if frame_id is None else frame_id
    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}.get(storage)
    if plugin is None:
        raise SimulationError(f"unknown storage {storage!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    n_p = scan.n_profiles
    order = np.argsort(np.concatenate([scan.stamp_ns, encoders.stamp_ns]), kind="stable")
    empty = np.zeros(0, np.float64)
    try:
        with Writer(tmp / path.name, version=9, storage_plugin=plugin) as w:
            c_prof = w.add_connection(profile_topic, "sensor_msgs/msg/PointCloud2", typestore=ts)
            c_enc = w.add_connection(encoder_topic, "sensor_msgs/msg/JointState", typestore=ts)
            for k in order:
                if k < n_p:
                    h, wd = int(scan.height[k]), int(scan.width[k])
                    a, e = int(scan.offsets[k]), int(scan.offsets[k + 1])
                    xyz = np.full((h * wd, 3), np.nan)
                    pix = scan.pixel[a:e]
                    xyz[pix, 0] = scan.x_s[a:e] * 1e-3
                    xyz[pix, 1] = 0.0
                    xyz[pix, 2] = scan.z_s[a:e] * 1e-3
                    stamp = int(scan.stamp_ns[k])
                    w.write(c_prof, stamp, encode_xyz_cloud(stamp, frame, h, wd, xyz))
                else:
                    j = k - n_p
                    stamp = int(encoders.stamp_ns[j])
                    sec, nsec = divmod(stamp, 1_000_000_000)
                    hdr = T["std_msgs/msg/Header"](
                        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="")
                    pos = np.concatenate([encoders.position[j] * 1e-3, [theta[j]]])
                    msg = T["sensor_msgs/msg/JointState"](header=hdr, name=names, position=pos,
                                                          velocity=empty, effort=empty)
                    w.write(c_enc, stamp, ts.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
        if path.exists():
            os.replace(path, tmp / ".old")
        os.replace(tmp / path.name, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path
