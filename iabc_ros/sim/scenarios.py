"""The project's own synthetic measuring cell (DESIGN §5): a laser-line sensor on a 3-axis
Cartesian robot, scanning reference artifacts, with a known truth.

Everything here is ROS-free, vectorised numpy and deterministic in a seed. Lengths are mm,
angles rad, stamps int64 ns inside; ``write_simulation`` converts to SI at the bag /
``truth.yaml`` boundary (bags through :func:`iabc_ros.io.bag.write_cell_bag`).

Sensor model (LJ-V7060-like, frame S of docs/ARCHITECTURE.md)
    * laser plane = XZ of S, virtual emission point L_S = (0, 0, z_L), z_L = 80 mm;
    * ``n_pixels`` rays (default 800), each a fixed ray from L_S in the XZ plane, equally
      spaced in x at the reference plane z_s = 0 over ±``half_width_ref`` (7.5 mm), so x_s
      spans ±6.75 mm at z_s = +8 and ±8.25 mm at z_s = -8;
    * measuring range z_s ∈ ``z_range`` = [-8, +8] mm (d_SZ ∈ [72, 88] mm); hits outside it
      are absent (NaN in a bag);
    * each ray is cast against the scene (nearest hit with t > 0); the surface normal of the
      hit gives the features (x_s, d_SZ, α, β) *at the true point*; the reported point is
      ``true - Δ(features)`` (error field, :mod:`iabc_ros.sim.errorfield`; true = measured + Δ);
    * Gaussian noise along z_s (``noise_mm``, 1.5 µm) and x_s (``noise_x_mm``, 0.5 µm);
    * dropouts: probability ``dropout_base`` everywhere plus
      ((θ - θ_start)/(θ_full - θ_start))² for an incidence angle θ (between the ray and the
      normal) above ``dropout_start_deg`` = 45°, all points dropped above
      ``dropout_full_deg`` = 75°;
    * spikes: a fraction ``spike_fraction`` (1e-4) of points displaced along the ray by
      ±U(0.05, 0.5) mm;
    * no occlusion of the receiver (triangulation shadowing) and no multiple reflections;
      nothing is quantised.

Motion
    A :class:`Trajectory` is a time-parameterised, continuous tool path p_T(t) made of
    straight and circular segments traversed at constant speed. Profiles are exposed only
    while the path is on a *recording* segment (the sensor is triggered along the sweeps;
    ``record_transitions=True`` records the moves in between too). Encoders are sampled at
    ``encoder_rate_hz`` (1 kHz) over the whole path on their own clock; profiles at
    ``profile_rate_hz`` (500 Hz) on theirs with a random phase; both stamps are int64 ns
    since ``epoch_ns`` (a realistic ROS time). A profile's true pose is the trajectory at
    its exposure time; its header stamp is exposure + ``stamp_latency_s``.

Paths are planned with a *guess* of the hand-eye (``nominal_hand_eye``: translation
rounded to whole mm, angles rounded to multiples of 90°), as an operator would: sweeps go
perpendicular to the laser line's projection on the machine XY plane, so a sensor mounted
with c = π/2 (laser line along machine Y) sweeps along machine X.

Calibration path (paper Fig. 7, Sec. 4.1): a volume around the sphere, ``x_span`` (paper 30 mm)
along the laser line × ``y_span`` (20 mm) across it; sweeps across the laser line, each an
arc of radius ``arc_radius`` (12.5 mm) in the vertical plane, bulging upwards between its
end points at ±y_span/2, at ``n_x`` offsets along the line and ``n_z`` depth layers. The
depth layers put the sphere's crown at z_s from ``crown_depths[0]`` to ``crown_depths[1]``
(default +7.0 … -6.0 mm): the paper's 30 mm Z extent includes heights where the sphere is
outside the 16 mm measuring range, which give no points here. Serpentine order, or
``unidirectional=True`` (every sweep in the same direction, returning lifted in between).
The defaults (``calibration_path``, :func:`calibration_scenario`): 5 × 5 arcs over 26 mm,
recording only while the laser plane is within 8.5 mm of the sphere centre, with 128
pixels, 200 Hz profiles, 500 Hz encoders, 20 mm/s (≈ 247 k valid points, ≈ 10.5 MB of
sqlite3). The bundled bag (:func:`bundled_scenarios`) drives the same 25 arcs at
``BUNDLED_CALIBRATION_SPEED`` = 40 mm/s, a profile every 0.2 mm (≈ 124 k valid points,
≈ 5.3 MB, under the repository's 8 MiB per-file limit). The paper's path is
``n_x=10, n_z=10, x_span=30, record_half_width=None``.

Verification (:func:`verification_scenarios`): an "integrated artifact" plate on a
turntable at W (60, 40, -30) mm carrying a big sphere (r 12.7075 mm), a 50 mm pin gauge
(d 9 mm) and a step gauge (two 9 × 35 mm gauge blocks, 10 and 20 mm high, on a base
plate: h = 10 mm); position 1 upright, position 2 = Rz(35°) · Rx(15°). Each scan holds
one artifact, scanned by straight serpentine sweeps.

Scan layout: one organised 1 × n_pixels profile per exposure (``Scan.pixel`` = column);
dropped / out-of-range pixels are absent from the Scan (NaN in a bag). Memory: the in-memory
truth keeps per-point float64 arrays, ≈ 250 B per valid point at peak (the paper's full
path at 800 px / 500 Hz, 16 M points, needs ≈ 4 GB and ≈ 40 s).
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .errorfield import DefaultField, ErrorField, field_from_dict, make_field
from ..core.errors import IabcError
from ..core.geometry import matrix_to_euler_xyz, matrix_to_quaternion_xyzw, rot_x, rot_z
from ..core.types import EncoderTrack, HandEye, Scan

__all__ = [
    "Sphere",
    "Cylinder",
    "Box",
    "StepGauge",
    "Trajectory",
    "PathBuilder",
    "SimConfig",
    "Scenario",
    "SimulationError",
    "default_hand_eye",
    "nominal_hand_eye",
    "pixel_directions",
    "incidence_features",
    "cast_rays",
    "simulate_scan",
    "laser_axes_in_workpiece",
    "calibration_path",
    "straight_sweeps",
    "verification_artifacts",
    "calibration_scenario",
    "verification_scenarios",
    "bundled_scenarios",
    "write_simulation",
    "truth_to_yaml_dict",
    "load_truth",
    "hand_eye_from_truth",
    "error_field_from_truth",
    "artifacts_from_truth",
    "add_simulate_arguments",
    "run_simulate",
    "CALIBRATION_SPHERE_RADIUS",
    "BUNDLED_CALIBRATION_SPEED",
    "BIG_SPHERE_RADIUS",
    "PIN_GAUGE_DIAMETER",
    "STEP_HEIGHT",
    "DEFAULT_EPOCH_NS",
]

#: nominal sizes (mm) of the paper's artifacts
CALIBRATION_SPHERE_RADIUS = 9.9969
BIG_SPHERE_RADIUS = 12.7075
PIN_GAUGE_DIAMETER = 9.000
STEP_HEIGHT = 10.0000
#: 2023-11-14T22:13:20Z — a realistic ROS time
DEFAULT_EPOCH_NS = 1_700_000_000_000_000_000

_EZ = np.array([0.0, 0.0, 1.0])


class SimulationError(IabcError):
    """Bad simulator input (a path that sees nothing, an unknown scenario, ...)."""


def _vec3(v) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(3)
    return a


def _unit(v) -> np.ndarray:
    a = _vec3(v)
    n = np.linalg.norm(a)
    if n == 0:
        raise SimulationError("zero-length direction")
    return a / n


# =========================================================================== artifacts


@dataclass
class Sphere:
    """A sphere in W (mm)."""

    center: np.ndarray
    radius: float
    name: str = "sphere"
    kind: str = field(default="sphere", init=False)

    def __post_init__(self) -> None:
        self.center = _vec3(self.center)
        self.radius = float(self.radius)

    def intersect(self, O: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit t > 0 of rays O + t D (D unit); (t (M,), normal (M,3)), t = inf on miss."""
        w = O - self.center
        b = np.einsum("ij,ij->i", w, D)
        c = np.einsum("ij,ij->i", w, w) - self.radius ** 2
        disc = b * b - c
        ok = disc >= 0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        t = -b - sq
        t = np.where(t > 1e-9, t, -b + sq)  # origin inside: far root
        t = np.where(ok & (t > 1e-9), t, np.inf)
        P = O + np.where(np.isfinite(t), t, 0.0)[:, None] * D
        n = (P - self.center) / self.radius
        return t, n

    def describe(self) -> dict[str, Any]:
        return {"kind": "sphere", "name": self.name, "center_m": (self.center * 1e-3).tolist(),
                "radius_m": self.radius * 1e-3, "nominal": {"radius_m": self.radius * 1e-3}}


@dataclass
class Cylinder:
    """A finite solid cylinder (pin gauge) with flat end caps, in W (mm).

    ``axis_point`` is the middle of the axis segment, ``length`` the total length.
    """

    axis_point: np.ndarray
    axis_dir: np.ndarray
    radius: float
    length: float = 50.0
    name: str = "cylinder"
    kind: str = field(default="cylinder", init=False)

    def __post_init__(self) -> None:
        self.axis_point = _vec3(self.axis_point)
        self.axis_dir = _unit(self.axis_dir)
        self.radius = float(self.radius)
        self.length = float(self.length)

    def intersect(self, O: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = self.axis_dir
        w = O - self.axis_point
        wa = w @ a
        da = D @ a
        wp = w - wa[:, None] * a
        dp = D - da[:, None] * a
        A = np.einsum("ij,ij->i", dp, dp)
        B = np.einsum("ij,ij->i", wp, dp)
        C = np.einsum("ij,ij->i", wp, wp) - self.radius ** 2
        disc = B * B - A * C
        ok = (disc >= 0) & (A > 1e-15)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        As = np.where(A > 1e-15, A, 1.0)
        t_side = (-B - sq) / As
        s = wa + t_side * da
        side_ok = ok & (t_side > 1e-9) & (np.abs(s) <= 0.5 * self.length)
        t_side = np.where(side_ok, t_side, np.inf)
        # end caps
        best_t = t_side.copy()
        n = np.zeros_like(O)
        hit_side = np.isfinite(t_side)
        Ps = O + np.where(hit_side, t_side, 0.0)[:, None] * D
        rel = Ps - self.axis_point
        n_side = (rel - (rel @ a)[:, None] * a) / self.radius
        n[hit_side] = n_side[hit_side]
        with np.errstate(divide="ignore", invalid="ignore"):
            for sign in (-1.0, 1.0):
                t_cap = (sign * 0.5 * self.length - wa) / da
                Pc = w + np.where(np.isfinite(t_cap), t_cap, 0.0)[:, None] * D
                radial = Pc - (Pc @ a)[:, None] * a
                cap_ok = (np.isfinite(t_cap) & (t_cap > 1e-9)
                          & (np.einsum("ij,ij->i", radial, radial) <= self.radius ** 2)
                          & (t_cap < best_t))
                best_t = np.where(cap_ok, t_cap, best_t)
                n[cap_ok] = sign * a
        return best_t, n

    def describe(self) -> dict[str, Any]:
        return {"kind": "cylinder", "name": self.name,
                "axis_point_m": (self.axis_point * 1e-3).tolist(),
                "axis_dir": self.axis_dir.tolist(), "radius_m": self.radius * 1e-3,
                "diameter_m": 2e-3 * self.radius, "length_m": self.length * 1e-3,
                "nominal": {"diameter_m": 2e-3 * self.radius}}


@dataclass
class Box:
    """An oriented box: points ``center + rotation @ q`` with |q_i| <= half_size_i (mm)."""

    center: np.ndarray
    rotation: np.ndarray
    half_size: np.ndarray
    name: str = "box"
    kind: str = field(default="box", init=False)

    def __post_init__(self) -> None:
        self.center = _vec3(self.center)
        self.rotation = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        self.half_size = _vec3(self.half_size)

    def intersect(self, O: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Ol = (O - self.center) @ self.rotation
        Dl = D @ self.rotation
        h = self.half_size
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / Dl
            t1 = (-h - Ol) * inv
            t2 = (h - Ol) * inv
        t1 = np.where(np.isnan(t1), -np.inf, t1)
        t2 = np.where(np.isnan(t2), np.inf, t2)
        tlo = np.minimum(t1, t2)
        thi = np.maximum(t1, t2)
        axis = np.argmax(tlo, axis=1)
        tmin = np.take_along_axis(tlo, axis[:, None], axis=1)[:, 0]
        tmax = np.min(thi, axis=1)
        hit = (tmax >= tmin) & (tmin > 1e-9) & np.isfinite(tmin)
        t = np.where(hit, tmin, np.inf)
        nl = np.zeros_like(O)
        sgn = -np.sign(np.take_along_axis(Dl, axis[:, None], axis=1)[:, 0])
        nl[np.arange(O.shape[0]), axis] = sgn
        return t, nl @ self.rotation.T

    def describe(self) -> dict[str, Any]:
        return {"kind": "box", "name": self.name, "center_m": (self.center * 1e-3).tolist(),
                "rotation": self.rotation.tolist(), "half_size_m": (self.half_size * 1e-3).tolist()}


@dataclass
class StepGauge:
    """Two gauge blocks wrung side by side on a base plate: two parallel top planes.

    Local frame (``origin``, ``rotation``; W = origin + rotation @ local): the base plate's
    top face is z = 0; the lower block occupies x ∈ [-block_width, 0], the upper block
    x ∈ [0, block_width], both y ∈ ±block_length/2; the lower top plane is z = low_height,
    the upper one z = low_height + step_height. The step face is the plane x = 0 between
    the two tops. The base plate is ``base_size`` (x, y, thickness) below z = 0.
    """

    origin: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    step_height: float = STEP_HEIGHT
    low_height: float = 10.0
    block_width: float = 9.0
    block_length: float = 35.0
    base_size: tuple[float, float, float] = (60.0, 60.0, 8.0)
    name: str = "step_gauge"
    kind: str = field(default="step", init=False)

    def __post_init__(self) -> None:
        self.origin = _vec3(self.origin)
        self.rotation = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)

    def _boxes(self) -> list[Box]:
        R, o = self.rotation, self.origin
        w, L, hl = self.block_width, self.block_length, self.low_height
        hu = hl + self.step_height
        bx, by, bt = self.base_size
        local = [
            (np.array([-w / 2, 0.0, hl / 2]), np.array([w / 2, L / 2, hl / 2]), "lower_block"),
            (np.array([w / 2, 0.0, hu / 2]), np.array([w / 2, L / 2, hu / 2]), "upper_block"),
            (np.array([0.0, 0.0, -bt / 2]), np.array([bx / 2, by / 2, bt / 2]), "base_plate"),
        ]
        return [Box(o + R @ c, R, h, name) for c, h, name in local]

    @property
    def normal(self) -> np.ndarray:
        """Unit normal of the top planes in W (local +z)."""
        return self.rotation[:, 2].copy()

    @property
    def upper_plane_point(self) -> np.ndarray:
        return self.origin + self.rotation @ np.array([self.block_width / 2, 0.0,
                                                       self.low_height + self.step_height])

    @property
    def lower_plane_point(self) -> np.ndarray:
        return self.origin + self.rotation @ np.array([-self.block_width / 2, 0.0, self.low_height])

    def intersect(self, O: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        best_t = np.full(O.shape[0], np.inf)
        best_n = np.zeros_like(O)
        for b in self._boxes():
            t, n = b.intersect(O, D)
            m = t < best_t
            best_t = np.where(m, t, best_t)
            best_n[m] = n[m]
        return best_t, best_n

    def describe(self) -> dict[str, Any]:
        n = self.normal
        return {"kind": "step", "name": self.name, "origin_m": (self.origin * 1e-3).tolist(),
                "rotation": self.rotation.tolist(),
                "rotation_euler_xyz_rad": matrix_to_euler_xyz(self.rotation).tolist(),
                "step_height_m": self.step_height * 1e-3, "low_height_m": self.low_height * 1e-3,
                "block_width_m": self.block_width * 1e-3, "block_length_m": self.block_length * 1e-3,
                "base_size_m": [v * 1e-3 for v in self.base_size],
                "plane_normal": n.tolist(),
                "upper_plane_offset_m": float(n @ self.upper_plane_point) * 1e-3,
                "lower_plane_offset_m": float(n @ self.lower_plane_point) * 1e-3,
                "nominal": {"height_m": self.step_height * 1e-3}}


Artifact = Sphere | Cylinder | StepGauge | Box


def _artifact_from_description(d: dict[str, Any]) -> Artifact:
    k = d["kind"]
    if k == "sphere":
        return Sphere(np.asarray(d["center_m"]) * 1e3, d["radius_m"] * 1e3, d.get("name", "sphere"))
    if k == "cylinder":
        return Cylinder(np.asarray(d["axis_point_m"]) * 1e3, d["axis_dir"], d["radius_m"] * 1e3,
                        d["length_m"] * 1e3, d.get("name", "cylinder"))
    if k == "step":
        return StepGauge(np.asarray(d["origin_m"]) * 1e3, np.asarray(d["rotation"]),
                         d["step_height_m"] * 1e3, d["low_height_m"] * 1e3,
                         d["block_width_m"] * 1e3, d["block_length_m"] * 1e3,
                         tuple(v * 1e3 for v in d["base_size_m"]), d.get("name", "step_gauge"))
    if k == "box":
        return Box(np.asarray(d["center_m"]) * 1e3, np.asarray(d["rotation"]),
                   np.asarray(d["half_size_m"]) * 1e3, d.get("name", "box"))
    raise SimulationError(f"unknown artifact kind {k!r}")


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

    def position(self, t) -> np.ndarray:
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

    def sweep_index(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        idx = np.clip(np.searchsorted(self._t0, t, side="right") - 1, 0, len(self.segments) - 1)
        return np.array([s.sweep for s in self.segments])[idx]

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "duration_s": self.duration, "n_sweeps": self.n_sweeps,
                "n_segments": len(self.segments), **self.meta}


class PathBuilder:
    """Build a :class:`Trajectory` from moves at constant speed (mm, mm/s)."""

    def __init__(self, start, speed: float = 20.0, transit_speed: float | None = None) -> None:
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

    def line_to(self, p, record: bool = False, speed: float | None = None) -> "PathBuilder":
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

    def arc(self, center, e1, e2, radius: float, th0: float, th1: float, record: bool = True,
            speed: float | None = None) -> "PathBuilder":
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


# =========================================================================== config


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


@dataclass
class SimConfig:
    """Sensor, clocks and truth of one simulated scan (mm, rad, s)."""

    hand_eye: HandEye = field(default_factory=default_hand_eye)
    error_field: ErrorField = field(default_factory=DefaultField)
    z_L: float = 80.0
    n_pixels: int = 800
    half_width_ref: float = 7.5
    z_range: tuple[float, float] = (-8.0, 8.0)
    noise_mm: float = 0.0015
    noise_x_mm: float = 0.0005
    dropout_base: float = 5e-4
    dropout_start_deg: float = 45.0
    dropout_full_deg: float = 75.0
    spike_fraction: float = 1e-4
    spike_range_mm: tuple[float, float] = (0.05, 0.5)
    profile_rate_hz: float = 500.0
    encoder_rate_hz: float = 1000.0
    encoder_jitter_s: float = 0.0
    encoder_noise_mm: float = 0.0
    stamp_latency_s: float = 0.0
    record_transitions: bool = False
    epoch_ns: int = DEFAULT_EPOCH_NS
    frame_id: str = "lds"
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        """SI, unit-named (for truth.yaml)."""
        return {
            "emitter_z_m": self.z_L * 1e-3,
            "n_pixels": int(self.n_pixels),
            "half_width_ref_m": self.half_width_ref * 1e-3,
            "z_range_m": [self.z_range[0] * 1e-3, self.z_range[1] * 1e-3],
            "noise_z_m": self.noise_mm * 1e-3,
            "noise_x_m": self.noise_x_mm * 1e-3,
            "dropout_base": self.dropout_base,
            "dropout_start_rad": math.radians(self.dropout_start_deg),
            "dropout_full_rad": math.radians(self.dropout_full_deg),
            "spike_fraction": self.spike_fraction,
            "spike_range_m": [self.spike_range_mm[0] * 1e-3, self.spike_range_mm[1] * 1e-3],
            "profile_rate_hz": self.profile_rate_hz,
            "encoder_rate_hz": self.encoder_rate_hz,
            "encoder_jitter_s": self.encoder_jitter_s,
            "encoder_noise_m": self.encoder_noise_mm * 1e-3,
            "stamp_latency_s": self.stamp_latency_s,
            "record_transitions": bool(self.record_transitions),
            "epoch_ns": int(self.epoch_ns),
            "frame_id": self.frame_id,
            "seed": int(self.seed),
        }


def pixel_directions(n_pixels: int = 800, z_L: float = 80.0, half_width_ref: float = 7.5) -> np.ndarray:
    """(n, 3) unit ray directions in S from L_S: equally spaced in x at z_s = 0, y = 0."""
    x = np.linspace(-half_width_ref, half_width_ref, int(n_pixels))
    d = np.stack([x, np.zeros_like(x), np.full_like(x, -z_L)], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def incidence_features(x_s, z_s, normal_s, z_L: float = 80.0) -> tuple[np.ndarray, ...]:
    """IABC features of points P_S = (x_s, 0, z_s) with unit normals n (N, 3) in S.

    The normal is flipped, where needed, to face the sensor (n · I > 0).

    Returns:
        (dsz, alpha, beta, incidence): d_SZ = z_L - z_s; α = atan2(I_z n_x - I_x n_z,
        I_x n_x + I_z n_z) with I = L_S - P_S; β = atan2(-n_y, n_z); incidence = angle
        between I and n (rad).
    """
    x_s = np.asarray(x_s, dtype=np.float64)
    z_s = np.asarray(z_s, dtype=np.float64)
    n = np.asarray(normal_s, dtype=np.float64).reshape(-1, 3)
    Ix = -x_s
    Iz = z_L - z_s
    dot = Ix * n[:, 0] + Iz * n[:, 2]
    flip = dot < 0
    if np.any(flip):
        n = np.where(flip[:, None], -n, n)
        dot = np.where(flip, -dot, dot)
    alpha = np.arctan2(Iz * n[:, 0] - Ix * n[:, 2], dot)
    beta = np.arctan2(-n[:, 1], n[:, 2])
    inc = np.arccos(np.clip(dot / np.hypot(Ix, Iz) / np.linalg.norm(n, axis=1), -1.0, 1.0))
    return Iz, alpha, beta, inc


# =========================================================================== ray casting


def cast_rays(scene: Sequence[Artifact], origins_w: np.ndarray, dirs_w: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit over the scene: (t (M,), normal_w (M,3), artifact index (M,), -1 = miss)."""
    best_t = np.full(origins_w.shape[0], np.inf)
    best_n = np.zeros_like(origins_w)
    which = np.full(origins_w.shape[0], -1, dtype=np.int32)
    for i, art in enumerate(scene):
        t, n = art.intersect(origins_w, dirs_w)
        m = t < best_t
        best_t = np.where(m, t, best_t)
        best_n[m] = n[m]
        which[m] = i
    return best_t, best_n, which


def _as_scene(scene) -> list[Artifact]:
    if isinstance(scene, (Sphere, Cylinder, StepGauge, Box)):
        return [scene]
    return list(scene)


def _clock_stamps(t_start_ns: int, period_ns: float, phase_ns: float, windows_ns: list[tuple[int, int]]
                  ) -> np.ndarray:
    """int64 stamps t_start + phase + k·period falling inside any [a, b) window."""
    out = []
    for a, b in windows_ns:
        k0 = math.ceil((a - t_start_ns - phase_ns) / period_ns)
        k1 = math.ceil((b - t_start_ns - phase_ns) / period_ns)
        if k1 > k0:
            k = np.arange(k0, k1, dtype=np.float64)
            out.append(t_start_ns + np.round(phase_ns + k * period_ns).astype(np.int64))
    if not out:
        return np.zeros(0, dtype=np.int64)
    s = np.unique(np.concatenate(out))
    return s


def simulate_scan(scene, path: Trajectory, config: SimConfig | None = None,
                  chunk_rays: int = 1_000_000) -> tuple[Scan, EncoderTrack, dict[str, Any]]:
    """Simulate one scan of ``scene`` along ``path``.

    Args:
        scene: an artifact or a list of artifacts (mm, W).
        path: the tool trajectory.
        config: sensor / clocks / truth; default ``SimConfig()``.
        chunk_rays: rays processed at once (memory bound).

    Returns:
        (scan, encoders, truth). ``truth`` (mm, rad, in memory) holds: 'hand_eye' (HandEye),
        'error_field' (ErrorField), 'artifacts' (list), 'config' (SimConfig), 'path'
        (summary dict), 'counts' (dict), 'per_profile' {'exposure_ns', 'tool_position'},
        'per_point' {'x_s_true', 'z_s_true', 'dsz', 'alpha', 'beta', 'incidence', 'dx',
        'dz', 'spike', 'artifact', 'p_w_true'}.
    """
    cfg = config if config is not None else SimConfig()
    arts = _as_scene(scene)
    if not arts:
        raise SimulationError("empty scene")
    ss = np.random.SeedSequence([0x51AB, int(cfg.seed)])
    rng_clock, rng_enc, rng_drop, rng_noise, rng_spike = (np.random.default_rng(s) for s in ss.spawn(5))

    he = cfg.hand_eye
    R = he.rotation
    t_TS = he.translation
    L_S = np.array([0.0, 0.0, cfg.z_L])
    d_S = pixel_directions(cfg.n_pixels, cfg.z_L, cfg.half_width_ref)
    D_W = d_S @ R.T
    npx = d_S.shape[0]

    # ---- clocks
    if cfg.profile_rate_hz <= 0 or cfg.encoder_rate_hz <= 0:
        raise SimulationError("rates must be positive")
    if cfg.n_pixels < 1 or cfg.noise_mm < 0 or cfg.noise_x_mm < 0 or not cfg.z_range[0] < cfg.z_range[1]:
        raise SimulationError("bad sensor settings (n_pixels >= 1, noise >= 0, z_range low < high)")
    t0_ns = int(cfg.epoch_ns) + int(rng_clock.integers(0, 10**9))  # random start second
    dur_ns = int(round(path.duration * 1e9))
    windows = path.record_windows(cfg.record_transitions)
    win_ns = [(t0_ns + int(round(a * 1e9)), t0_ns + int(round(b * 1e9))) for a, b in windows]
    p_period = 1e9 / cfg.profile_rate_hz
    e_period = 1e9 / cfg.encoder_rate_hz
    exp_ns = _clock_stamps(t0_ns, p_period, float(rng_clock.uniform(0, p_period)), win_ns)
    enc_ns = _clock_stamps(t0_ns, e_period, float(rng_clock.uniform(0, e_period)), [(t0_ns, t0_ns + dur_ns + 1)])
    if cfg.encoder_jitter_s > 0 and enc_ns.size:
        j = rng_enc.normal(0.0, cfg.encoder_jitter_s * 1e9, enc_ns.size)
        j = np.clip(j, -0.45 * e_period, 0.45 * e_period)
        enc_ns = enc_ns + np.round(j).astype(np.int64)
    enc_pos = path.position((enc_ns - t0_ns) * 1e-9)
    if cfg.encoder_noise_mm > 0:
        enc_pos = enc_pos + rng_enc.normal(0.0, cfg.encoder_noise_mm, enc_pos.shape)
    encoders = EncoderTrack(enc_ns, enc_pos)

    P = exp_ns.shape[0]
    tool = path.position((exp_ns - t0_ns) * 1e-9) if P else np.zeros((0, 3))
    O_W = tool + t_TS + R @ L_S  # (P, 3) emission point per profile

    # ---- ray casting, chunked by profiles
    per_chunk = max(1, chunk_rays // npx)
    keep_prof: list[np.ndarray] = []
    keep_pix: list[np.ndarray] = []
    cols: dict[str, list[np.ndarray]] = {k: [] for k in (
        "x_s", "z_s", "x_s_true", "z_s_true", "dsz", "alpha", "beta", "incidence", "dx", "dz",
        "spike", "artifact")}
    counts = {"profiles": int(P), "rays": int(P * npx), "hits": 0, "in_range": 0,
              "dropped_incidence": 0, "spikes": 0, "spikes_out_of_range": 0, "points": 0}
    z_lo, z_hi = cfg.z_range
    th_s, th_f = math.radians(cfg.dropout_start_deg), math.radians(cfg.dropout_full_deg)
    for p0 in range(0, P, per_chunk):
        p1 = min(P, p0 + per_chunk)
        O = np.repeat(O_W[p0:p1], npx, axis=0)
        D = np.tile(D_W, (p1 - p0, 1))
        t, n_w, which = cast_rays(arts, O, D)
        hit = np.isfinite(t)
        counts["hits"] += int(hit.sum())
        pix = np.tile(np.arange(npx, dtype=np.int32), p1 - p0)
        prof = np.repeat(np.arange(p0, p1, dtype=np.int64), npx)
        t = t[hit]
        pix, prof, n_w, which = pix[hit], prof[hit], n_w[hit], which[hit]
        # exact in-plane sensor coordinates of the true hit
        xs_t = t * d_S[pix, 0]
        zs_t = cfg.z_L + t * d_S[pix, 2]
        rng_ok = (zs_t >= z_lo) & (zs_t <= z_hi)
        counts["in_range"] += int(rng_ok.sum())
        xs_t, zs_t, pix, prof, n_w, which, t = (a[rng_ok] for a in (xs_t, zs_t, pix, prof, n_w, which, t))
        n_s = n_w @ R
        dsz, alpha, beta, inc = incidence_features(xs_t, zs_t, n_s, cfg.z_L)
        # dropouts
        frac = np.clip((inc - th_s) / max(th_f - th_s, 1e-12), 0.0, 1.0)
        p_drop = np.where(inc >= th_f, 1.0, cfg.dropout_base + (1 - cfg.dropout_base) * frac ** 2)
        keep = rng_drop.random(inc.shape[0]) >= p_drop
        counts["dropped_incidence"] += int((~keep).sum())
        xs_t, zs_t, pix, prof, which, dsz, alpha, beta, inc = (
            a[keep] for a in (xs_t, zs_t, pix, prof, which, dsz, alpha, beta, inc))
        # systematic error: measured = true - Δ
        dx, dz = cfg.error_field.delta(xs_t, dsz, alpha, beta)
        xs_m = xs_t - dx
        zs_m = zs_t - dz
        k = xs_m.shape[0]
        if cfg.noise_mm > 0:
            zs_m = zs_m + rng_noise.normal(0.0, cfg.noise_mm, k)
        if cfg.noise_x_mm > 0:
            xs_m = xs_m + rng_noise.normal(0.0, cfg.noise_x_mm, k)
        spike = np.zeros(k, dtype=bool)
        if cfg.spike_fraction > 0:
            spike = rng_spike.random(k) < cfg.spike_fraction
            ns = int(spike.sum())
            if ns:
                amp = rng_spike.uniform(cfg.spike_range_mm[0], cfg.spike_range_mm[1], ns)
                amp *= rng_spike.choice([-1.0, 1.0], ns)
                xs_m[spike] += amp * d_S[pix[spike], 0]
                zs_m[spike] += amp * d_S[pix[spike], 2]
            counts["spikes"] += ns
        ok = (zs_m >= z_lo) & (zs_m <= z_hi)
        counts["spikes_out_of_range"] += int((~ok & spike).sum())
        for name, arr in (("x_s", xs_m), ("z_s", zs_m), ("x_s_true", xs_t), ("z_s_true", zs_t),
                          ("dsz", dsz), ("alpha", alpha), ("beta", beta), ("incidence", inc),
                          ("dx", dx), ("dz", dz), ("spike", spike), ("artifact", which)):
            cols[name].append(arr[ok])
        keep_prof.append(prof[ok])
        keep_pix.append(pix[ok])

    cat = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in cols.items()}
    prof = np.concatenate(keep_prof) if keep_prof else np.zeros(0, np.int64)
    pix = np.concatenate(keep_pix) if keep_pix else np.zeros(0, np.int32)
    counts["points"] = int(prof.shape[0])
    offsets = np.zeros(P + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(np.bincount(prof, minlength=P)) if P else []
    stamp_ns = exp_ns + int(round(cfg.stamp_latency_s * 1e9))
    scan = Scan(stamp_ns, offsets, cat["x_s"], cat["z_s"], pix,
                np.ones(P, np.int32), np.full(P, npx, np.int32), cfg.frame_id)
    p_w_true = (tool[prof] + t_TS + np.outer(cat["x_s_true"], R[:, 0])
                + np.outer(cat["z_s_true"], R[:, 2])) if P else np.zeros((0, 3))
    truth = {
        "hand_eye": HandEye(he.translation.copy(), he.angles.copy()),
        "error_field": cfg.error_field,
        "artifacts": arts,
        "config": cfg,
        "path": path.describe(),
        "counts": counts,
        "start_ns": t0_ns,
        "per_profile": {"exposure_ns": exp_ns, "tool_position": tool,
                        "sweep": path.sweep_index((exp_ns - t0_ns) * 1e-9) if P else np.zeros(0, int)},
        "per_point": {**{k: cat[k] for k in ("x_s_true", "z_s_true", "dsz", "alpha", "beta",
                                              "incidence", "dx", "dz")},
                      "spike": cat["spike"].astype(bool), "artifact": cat["artifact"].astype(np.int32),
                      "p_w_true": p_w_true},
    }
    return scan, encoders, truth


# =========================================================================== paths


def laser_axes_in_workpiece(hand_eye: HandEye) -> tuple[np.ndarray, np.ndarray]:
    """(u, v): horizontal unit vectors along the laser line (X_S projected on W's XY plane)
    and across it (v = e_z × u, the sweep direction)."""
    xs = hand_eye.rotation[:, 0]
    u = np.array([xs[0], xs[1], 0.0])
    if np.linalg.norm(u) < 1e-6:  # laser line vertical: fall back to machine X
        u = np.array([1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(_EZ, u)
    return u, v


def calibration_path(sphere_center=(0.0, 0.0, 0.0), sphere_radius: float = CALIBRATION_SPHERE_RADIUS,
                     hand_eye_guess: HandEye | None = None, *, n_x: int = 5, n_z: int = 5,
                     x_span: float = 26.0, y_span: float = 20.0, arc_radius: float = 12.5,
                     crown_depths: tuple[float, float] = (7.0, -6.0), speed: float = 20.0,
                     transit_speed: float | None = None, unidirectional: bool = False,
                     record_half_width: float | None = 8.5, lift: float = 5.0,
                     dwell_s: float = 0.1) -> Trajectory:
    """Calibration path of paper Fig. 7 (see module docstring). Positions are planned for
    the sensor frame origin (range centre) using ``hand_eye_guess``; returns p_T(t).

    The defaults are the bundled bag's (5 × 5 arcs over 26 mm × 20 mm, radius 12.5 mm);
    the paper's path is ``n_x=10, n_z=10, x_span=30, record_half_width=None``.

    ``record_half_width`` (mm; None = the whole arc) triggers the sensor only while the
    laser plane is within that distance of the sphere centre across the line; the arc
    is still driven end to end at the sweep speed."""
    if n_x < 1 or n_z < 1:
        raise SimulationError("calibration path needs n_x, n_z >= 1")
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
    b.dwell(dwell_s)
    meta = {"kind": "calibration", "n_x": int(n_x), "n_z": int(n_z), "x_span_m": x_span * 1e-3,
            "y_span_m": y_span * 1e-3, "arc_radius_m": arc_radius * 1e-3,
            "crown_depths_m": [crown_depths[0] * 1e-3, crown_depths[1] * 1e-3],
            "record_half_width_m": (half if record_half_width is None else min(record_half_width, half)) * 1e-3,
            "speed_m_s": speed * 1e-3, "unidirectional": bool(unidirectional),
            "sweep_direction": v.tolist(), "laser_line_direction": u.tolist()}
    return b.build("calibration", meta)


def straight_sweeps(center_targets: Sequence[np.ndarray], direction, length: float,
                    hand_eye_guess: HandEye, speed: float = 20.0,
                    transit_speed: float | None = None, dwell_s: float = 0.1,
                    name: str = "verification") -> Trajectory:
    """Serpentine straight sweeps: sweep i runs through ``center_targets[i]`` (where the
    sensor frame origin should pass) along ±``direction`` (3-D, may be inclined) over
    ``length`` mm."""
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


# =========================================================================== scenarios


@dataclass
class Scenario:
    """A named scene + path + config; ``run()`` simulates it."""

    name: str
    scene: list
    path: Trajectory
    config: SimConfig
    storage: str = "sqlite3"
    description: str = ""

    def run(self) -> tuple[Scan, EncoderTrack, dict[str, Any]]:
        scan, enc, truth = simulate_scan(self.scene, self.path, self.config)
        truth["scenario"] = self.name
        truth["description"] = self.description
        return scan, enc, truth


def _base_config(seed: int, **overrides) -> SimConfig:
    cfg = SimConfig(seed=seed)
    return replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


def calibration_scenario(seed: int = 0, n_layers: int | tuple[int, int] | None = None, *,
                         hand_eye: HandEye | None = None, error_field: ErrorField | None = None,
                         sphere_center=(0.0, 0.0, 0.0), sphere_radius: float = CALIBRATION_SPHERE_RADIUS,
                         x_span: float = 26.0, record_half_width: float | None = 8.5,
                         n_pixels: int = 128, profile_rate_hz: float = 200.0,
                         encoder_rate_hz: float = 500.0, speed: float = 20.0,
                         unidirectional: bool = False, storage: str = "sqlite3",
                         **config_overrides) -> Scenario:
    """The calibration sphere scan (paper Fig. 7) with the bundled-bag defaults.

    Args:
        seed: noise / dropout / clock seed (the truth hand-eye and field do not depend on it).
        n_layers: (n_x, n_z) offsets along the laser line × depth layers; an int sets both;
            None = (5, 5) (≈ 245 k valid points with the defaults below).
        hand_eye, error_field: truth (defaults: :func:`default_hand_eye`, DefaultField()).
        x_span: extent of the offsets along the laser line (paper: 30 mm; 26 mm keeps the
            outermost sweeps from wasting most of the line on empty pixels).
        record_half_width: the sensor records only while the laser plane is within this
            distance (mm) of the sphere centre (the arc ends, where the plane barely cuts
            the sphere, give few points); None records the whole arc.
        n_pixels, profile_rate_hz, encoder_rate_hz, speed: the bundled bag's size budget
            (128 px over the 800-px fan's field of view, 200 Hz, 500 Hz, 20 mm/s); the real
            sensor is ``n_pixels=800`` with kHz rates (``SimConfig`` defaults: 800 px,
            500 Hz profiles, 1 kHz encoders).
        config_overrides: any other :class:`SimConfig` field (noise_mm, stamp_latency_s, ...).
    """
    if n_layers is None:
        nx, nz = 5, 5
    elif isinstance(n_layers, (int, np.integer)):
        nx = nz = int(n_layers)
    else:
        nx, nz = (int(v) for v in n_layers)
    he = hand_eye if hand_eye is not None else default_hand_eye()
    cfg = _base_config(seed, hand_eye=he, error_field=error_field if error_field is not None else DefaultField(),
                       n_pixels=n_pixels, profile_rate_hz=profile_rate_hz,
                       encoder_rate_hz=encoder_rate_hz, **config_overrides)
    sphere = Sphere(sphere_center, sphere_radius, "calibration_sphere")
    path = calibration_path(sphere.center, sphere.radius, nominal_hand_eye(he), n_x=nx, n_z=nz,
                            x_span=x_span, speed=speed, unidirectional=unidirectional,
                            record_half_width=record_half_width)
    return Scenario("calibration", [sphere], path, cfg, storage,
                    f"calibration sphere r={sphere_radius} mm at the workpiece origin, {nx}x{nz} arc sweeps")


def _turntable(pos: int) -> tuple[np.ndarray, np.ndarray]:
    """(origin, rotation) of the integrated verification artifact's plate in W."""
    T0 = np.array([60.0, 40.0, -30.0])
    if pos == 1:
        return T0, np.eye(3)
    return T0, rot_z(math.radians(35.0)) @ rot_x(math.radians(15.0))


def verification_artifacts(pos: int) -> dict[str, Artifact]:
    """The integrated verification artifact (big sphere, pin gauge, step gauge) at turntable
    position 1 (upright) or 2 (rotated 35° about Z after a 15° tilt about X)."""
    T0, Rt = _turntable(pos)
    big = Sphere(T0 + Rt @ np.array([-25.0, 15.0, 35.0]), BIG_SPHERE_RADIUS, f"big_sphere_pos{pos}")
    pin = Cylinder(T0 + Rt @ np.array([0.0, -25.0, 30.0]), Rt @ np.array([0.0, 1.0, 0.0]),
                   PIN_GAUGE_DIAMETER / 2, 50.0, f"pin_gauge_pos{pos}")
    step = StepGauge(T0 + Rt @ np.array([25.0, 15.0, 20.0]), Rt, STEP_HEIGHT, 10.0,
                     name=f"step_gauge_pos{pos}")
    return {"big_sphere": big, "pin_gauge": pin, "step_gauge": step}


def _plan_verification(art: Artifact, he_guess: HandEye, speed: float) -> Trajectory:
    u, v = laser_axes_in_workpiece(he_guess)
    if isinstance(art, Sphere):
        crown_zs = 4.0  # crown 4 mm above the range centre: flanks stay in range
        c = art.center + (art.radius - crown_zs) * _EZ
        targets = [c - 4.5 * u, c + 4.5 * u]
        return straight_sweeps(targets, v, 2 * art.radius + 2.0, he_guess, speed,
                               name=art.name)
    if isinstance(art, Cylinder):
        a = art.axis_dir.copy()
        if a[2] < 0:
            a = -a
        ah = np.array([a[0], a[1], 0.0])
        if np.linalg.norm(ah) < 1e-6 or abs(ah @ u) / np.linalg.norm(ah) > 0.8:
            # axis (nearly) along the laser line or vertical: sweep across it
            d = v
        else:
            d = a if a @ v >= 0 else -a
        top = _unit(_EZ - (_EZ @ art.axis_dir) * art.axis_dir)
        crown_zs = 2.0
        c = art.axis_point + (art.radius / top[2] - crown_zs) * _EZ
        side = _unit(np.cross(_EZ, np.array([d[0], d[1], 0.0])))
        targets = [c - 1.0 * side, c + 1.0 * side]
        return straight_sweeps(targets, d, 0.5 * art.length, he_guess, speed, name=art.name)
    if isinstance(art, StepGauge):
        R = art.rotation
        mid = 0.5 * (art.upper_plane_point + art.lower_plane_point)
        # sweep along the block length (laser line across the step) unless the laser line
        # runs along the blocks; then sweep across the step
        along = abs(R[:, 1] @ v) >= abs(R[:, 0] @ v)
        d = R[:, 1] if along else R[:, 0]
        d = d if d @ v >= 0 else -d
        length = art.block_length - 5.0 if along else 2.0 * art.block_width + 6.0
        return straight_sweeps([mid], d, length, he_guess, speed, name=art.name)
    raise SimulationError(f"no verification plan for {type(art).__name__}")


def verification_scenarios(seed: int = 0, *, hand_eye: HandEye | None = None,
                           error_field: ErrorField | None = None, n_pixels: int = 128,
                           profile_rate_hz: float = 200.0, encoder_rate_hz: float = 500.0,
                           speed: float = 20.0, storage: str = "mcap",
                           names: Sequence[str] | None = None, **config_overrides) -> list[Scenario]:
    """The six verification scans: 'big_sphere_pos1', 'big_sphere_pos2', 'pin_gauge_pos1',
    'pin_gauge_pos2', 'step_gauge_pos1', 'step_gauge_pos2' (one artifact per scan).

    Each scenario gets its own seed (seed*100 + index) so noise differs between scans.
    """
    he = hand_eye if hand_eye is not None else default_hand_eye()
    guess = nominal_hand_eye(he)
    out = []
    idx = 0
    for pos in (1, 2):
        arts = verification_artifacts(pos)
        for key in ("big_sphere", "pin_gauge", "step_gauge"):
            art = arts[key]
            idx += 1
            name = f"{key}_pos{pos}"
            if names is not None and name not in names:
                continue
            cfg = _base_config(seed * 100 + idx, hand_eye=he,
                               error_field=error_field if error_field is not None else DefaultField(),
                               n_pixels=n_pixels, profile_rate_hz=profile_rate_hz,
                               encoder_rate_hz=encoder_rate_hz, **config_overrides)
            path = _plan_verification(art, guess, speed)
            desc = {"big_sphere": f"big sphere r={BIG_SPHERE_RADIUS} mm",
                    "pin_gauge": f"pin gauge d={PIN_GAUGE_DIAMETER} mm",
                    "step_gauge": f"step gauge h={STEP_HEIGHT} mm"}[key]
            out.append(Scenario(name, [art], path, cfg, storage,
                                f"{desc}, turntable position {pos}"))
    if names is not None:
        missing = set(names) - {s.name for s in out}
        if missing:
            raise SimulationError(f"unknown verification scenario(s): {', '.join(sorted(missing))}")
    return out


#: sweep speed (mm/s) of the bundled calibration scan: the default 5 × 5 arcs at twice the
#: default speed, a profile every 0.2 mm at 200 Hz (every offset and depth layer kept, the
#: feature coverage unchanged, half the profiles: bags/calibration ≈ 5.3 MB of sqlite3)
BUNDLED_CALIBRATION_SPEED = 40.0


def bundled_scenarios(seed: int = 0, **kw) -> list[Scenario]:
    """What ``scripts/make_bags.py`` writes into bags/: calibration + six verification scans.

    The calibration scan is :func:`calibration_scenario` at ``BUNDLED_CALIBRATION_SPEED``
    (unless ``kw`` sets ``speed``, which then applies to every scan); the verification
    scans sweep at the default 20 mm/s.
    """
    return ([calibration_scenario(seed, **{"speed": BUNDLED_CALIBRATION_SPEED, **kw})]
            + verification_scenarios(seed, **kw))


# =========================================================================== truth files


def _hand_eye_dict(he: HandEye) -> dict[str, Any]:
    R = he.rotation
    M = he.matrix.copy()
    M[:3, 3] *= 1e-3
    return {"frame": "tool_T_lds (P_tool = t + Rx(a) Ry(b) Rz(c) P_lds)",
            "translation_m": (he.translation * 1e-3).tolist(),
            "euler_xyz_rad": he.angles.tolist(),
            "quaternion_xyzw": matrix_to_quaternion_xyzw(R).tolist(),
            "matrix_m": M.tolist()}


def truth_to_yaml_dict(truth: dict[str, Any], bag: str | None = None) -> dict[str, Any]:
    """The SI, unit-named summary of one scenario's truth (no per-point arrays)."""
    cfg: SimConfig = truth["config"]
    pp = truth["per_point"]
    d: dict[str, Any] = {
        "scenario": truth.get("scenario", "scan"),
        "description": truth.get("description", ""),
        "seed": int(cfg.seed),
        "hand_eye": _hand_eye_dict(truth["hand_eye"]),
        "error_field": truth["error_field"].to_dict(),
        "sensor": cfg.to_dict(),
        "artifacts": [a.describe() for a in truth["artifacts"]],
        "path": truth["path"],
        "counts": {k: int(v) for k, v in truth["counts"].items()},
        "start_ns": int(truth["start_ns"]),
        "feature_ranges": {
            "x_s_m": _rng(pp["x_s_true"], 1e-3), "dsz_m": _rng(pp["dsz"], 1e-3),
            "alpha_rad": _rng(pp["alpha"]), "beta_rad": _rng(pp["beta"]),
        },
    }
    if bag is not None:
        d["bag"] = bag
    return d


def _rng(a: np.ndarray, scale: float = 1.0) -> list[float]:
    return [float(a.min()) * scale, float(a.max()) * scale] if a.size else [0.0, 0.0]


def _plain(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, np.ndarray):
        return _plain(o.tolist())
    if isinstance(o, (float, np.floating)):
        return float(f"{float(o):.15g}")  # drop mm->m conversion noise (0.0023450000000000003)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return o


def _write_yaml_atomic(path: Path, data: dict[str, Any]) -> None:
    import os
    import tempfile

    import yaml

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            yaml.safe_dump(_plain(data), f, sort_keys=False, default_flow_style=None, width=100)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_truth(path: str | Path) -> dict[str, Any]:
    """Read a ``truth.yaml`` (a file, or a directory containing one); SI as written."""
    import yaml

    p = Path(path)
    if p.is_dir():
        p = p / "truth.yaml"
    try:
        with open(p, encoding="utf-8") as f:
            d = yaml.safe_load(f)
    except OSError as e:
        raise SimulationError(f"cannot read truth file {p}: {e.strerror}") from None
    if not isinstance(d, dict) or "hand_eye" not in d:
        raise SimulationError(f"{p} is not a simulator truth file")
    return d


def hand_eye_from_truth(d: dict[str, Any]) -> HandEye:
    """HandEye (mm, rad) from a truth dict (the file's top level or one scenario entry)."""
    he = d["hand_eye"]
    return HandEye(np.asarray(he["translation_m"], dtype=float) * 1e3,
                   np.asarray(he["euler_xyz_rad"], dtype=float))


def error_field_from_truth(d: dict[str, Any]) -> ErrorField:
    return field_from_dict(d["error_field"])


def artifacts_from_truth(d: dict[str, Any]) -> dict[str, Artifact]:
    """{artifact name: artifact (mm)} over every scenario in a truth file."""
    out: dict[str, Artifact] = {}
    entries = d.get("scenarios", [d])
    for e in entries:
        for a in e.get("artifacts", []):
            art = _artifact_from_description(a)
            out[art.name] = art
    return out


# =========================================================================== writing


def write_simulation(out_dir: str | Path, scenarios: Sequence[Scenario] | None = None, *,
                     seed: int = 0, storage: str | None = None, overwrite: bool = False,
                     progress: Callable[[str], None] | None = None,
                     profile_topic: str = "/lds/profile", encoder_topic: str = "/axes/joint_states",
                     axis_names: Sequence[str] = ("x", "y", "z"),
                     compression: str | None = None) -> dict[str, Any]:
    """Simulate ``scenarios`` (default: :func:`bundled_scenarios(seed)`) and write one
    rosbag2 per scenario into ``out_dir/<name>`` plus ``out_dir/truth.yaml``.

    Args:
        storage: force 'sqlite3' or 'mcap' for every bag (None: each scenario's own).
        overwrite: replace existing bags / truth.
        progress: called with one line per scenario.

    Returns:
        the truth dict written to truth.yaml.
    """
    from ..io.bag import write_cell_bag

    out = Path(out_dir)
    scen = list(scenarios) if scenarios is not None else bundled_scenarios(seed)
    if not scen:
        raise SimulationError("no scenarios to write")
    names = [s.name for s in scen]
    if len(set(names)) != len(names):
        raise SimulationError("scenario names must be unique")
    truth_path = out / "truth.yaml"
    if not overwrite:
        for n in names:
            if (out / n).exists():
                raise SimulationError(f"{out / n} exists; refusing to overwrite (--overwrite)")
        if truth_path.exists():
            raise SimulationError(f"{truth_path} exists; refusing to overwrite (--overwrite)")
    import os
    import shutil
    import tempfile

    out.mkdir(parents=True, exist_ok=True)
    # stage every bag in a hidden sibling directory; move them into place only when all
    # of them are written, then write truth.yaml (nothing half-written is left behind)
    stage = Path(tempfile.mkdtemp(prefix=".iabc_simulate.", dir=out))
    try:
        entries = []
        for s in scen:
            t0 = time.perf_counter()
            scan, enc, truth = s.run()
            st = storage or s.storage
            bag = stage / s.name
            write_cell_bag(bag, scan, enc, storage=st, profile_topic=profile_topic,
                           encoder_topic=encoder_topic, axis_names=tuple(axis_names),
                           frame_id=s.config.frame_id, compression=compression)
            size = sum(f.stat().st_size for f in bag.rglob("*") if f.is_file())
            e = truth_to_yaml_dict(truth, bag=s.name)
            e["storage"] = st
            e["bag_bytes"] = int(size)
            entries.append(e)
            if progress is not None:
                progress(f"{s.name}: {scan.n_profiles} profiles, {scan.n_points} points, "
                         f"{len(enc)} encoder samples -> {out / s.name} ({st}, {size / 1e6:.2f} MB, "
                         f"{time.perf_counter() - t0:.1f} s)")
        doc = {
            "schema": "iabc_ros/simulation_truth/1",
            "units": "SI: metres, radians, seconds; stamps int ns",
            "seed": int(seed),
            "hand_eye": entries[0]["hand_eye"],
            "error_field": entries[0]["error_field"],
            "profile_topic": profile_topic,
            "encoder_topic": encoder_topic,
            "axis_names": list(axis_names),
            "bags": [e["bag"] for e in entries],
            "scenarios": entries,
        }
        old = stage / ".replaced"
        old.mkdir()
        for n in names:
            if (out / n).exists():  # only with overwrite (checked above)
                os.replace(out / n, old / n)
            os.replace(stage / n, out / n)
        _write_yaml_atomic(truth_path, doc)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return doc


# =========================================================================== CLI hook


def add_simulate_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``iabc simulate OUT_DIR`` (lengths in metres, like the topics)."""
    parser.add_argument("out_dir", metavar="OUT_DIR", help="directory for the bags and truth.yaml")
    parser.add_argument("--seed", type=int, default=0, help="noise / dropout / clock seed (default 0)")
    parser.add_argument("--storage", choices=("sqlite3", "mcap"), default=None,
                        help="storage of every bag (default: sqlite3 calibration, mcap verification)")
    parser.add_argument("--error-field", choices=("default", "none", "linear"), default="default",
                        help="systematic sensor error field (default: the realistic default)")
    parser.add_argument("--field-seed", type=int, default=0,
                        help="DefaultField coefficient seed (0 = nominal)")
    parser.add_argument("--field-scale", type=float, default=1.0, help="error field multiplier")
    parser.add_argument("--noise", type=float, default=None, metavar="M",
                        help="range noise sigma along z_s in metres (default 1.5e-6)")
    parser.add_argument("--pixels", type=int, default=None, help="pixels per profile (default 128 for the bundled bags; the sensor has 800)")
    parser.add_argument("--profile-rate", type=float, default=None, metavar="HZ",
                        help="profile rate (default 200)")
    parser.add_argument("--encoder-rate", type=float, default=None, metavar="HZ",
                        help="encoder sample rate (default 500)")
    parser.add_argument("--speed", type=float, default=None, metavar="M_S",
                        help="sweep speed in m/s (default 0.02)")
    parser.add_argument("--layers", type=int, nargs="+", default=None, metavar="N",
                        help="calibration layers: N (both) or NX NZ (default 5 5)")
    parser.add_argument("--latency", type=float, default=0.0, metavar="S",
                        help="profile stamp latency added to the exposure time, seconds")
    parser.add_argument("--unidirectional", action="store_true",
                        help="calibration sweeps all in the same direction")
    parser.add_argument("--paper-path", action="store_true",
                        help="the paper's calibration path: 10 x 10 arcs over 30 mm, whole arcs "
                             "recorded (use with --pixels 800 --profile-rate 500 for the real sensor)")
    parser.add_argument("--hand-eye", type=float, nargs=6, default=None,
                        metavar=("TX", "TY", "TZ", "A", "B", "C"),
                        help="true hand-eye: translation m, XYZ Euler rad")
    parser.add_argument("--scenarios", default="calibration,verification",
                        help="comma list: calibration, verification, or scenario names")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output")
    return parser


def _scenarios_from_args(args: argparse.Namespace) -> list[Scenario]:
    field_ = make_field(args.error_field, seed=args.field_seed, scale=args.field_scale)
    he = None
    if args.hand_eye is not None:
        v = np.asarray(args.hand_eye, dtype=float)
        he = HandEye(v[:3] * 1e3, v[3:])
    common: dict[str, Any] = {"hand_eye": he, "error_field": field_}
    for key, val in (("n_pixels", args.pixels), ("profile_rate_hz", args.profile_rate),
                     ("encoder_rate_hz", args.encoder_rate)):
        if val is not None:
            common[key] = val
    if args.speed is not None:
        common["speed"] = args.speed * 1e3
    if args.noise is not None:
        if args.noise < 0 or args.noise > 1e-3:
            raise SimulationError(f"--noise {args.noise} m looks wrong (metres expected, e.g. 1.5e-6)")
        common["noise_mm"] = args.noise * 1e3
    if args.latency:
        common["stamp_latency_s"] = args.latency
    wanted = [w.strip() for w in args.scenarios.split(",") if w.strip()]
    out: list[Scenario] = []
    ver_names = [f"{k}_pos{p}" for p in (1, 2) for k in ("big_sphere", "pin_gauge", "step_gauge")]
    layers = None
    if args.layers:
        if len(args.layers) not in (1, 2) or min(args.layers) < 1:
            raise SimulationError("--layers takes N or NX NZ (positive)")
        layers = args.layers[0] if len(args.layers) == 1 else tuple(args.layers)
    for w in wanted:
        if w not in ("calibration", "verification", *ver_names):
            raise SimulationError(f"unknown scenario {w!r} (calibration, verification, "
                                  f"{', '.join(ver_names)})")
    if "calibration" in wanted:
        extra: dict[str, Any] = {}
        if args.paper_path:
            extra = {"x_span": 30.0, "record_half_width": None}
            layers = 10 if layers is None else layers
        out.append(calibration_scenario(args.seed, layers, unidirectional=args.unidirectional,
                                        **extra, **common))
    vn = ver_names if "verification" in wanted else [w for w in wanted if w in ver_names]
    if vn:
        out.extend(verification_scenarios(args.seed, names=vn, **common))
    return out


def run_simulate(args: argparse.Namespace) -> int:
    """Run ``iabc simulate``; prints one progress line per scenario. Returns 0."""
    scen = _scenarios_from_args(args)
    write_simulation(args.out_dir, scen, seed=args.seed, storage=args.storage,
                     overwrite=args.overwrite, progress=lambda s: print(s, flush=True))
    print(f"truth: {Path(args.out_dir) / 'truth.yaml'}", flush=True)
    return 0
