"""The reference artifacts of the synthetic cell and their ray casting (mm, in W).

:class:`Sphere` (calibration sphere, big verification sphere), :class:`Cylinder` (pin gauge,
flat end caps), :class:`Box` and :class:`StepGauge` (two gauge blocks on a base plate).
Each artifact intersects rays (nearest hit with t > 0 and the surface normal there) and
describes itself in SI for ``truth.yaml``; :func:`_artifact_from_description` reads such a
description back. The nominal sizes are the paper's artifacts.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.errors import SimulationError
from ..core.geometry import matrix_to_euler_xyz
from ..plan.paths import _unit, _vec3

__all__ = [
    "Sphere",
    "Cylinder",
    "Box",
    "Plate",
    "StepGauge",
    "Artifact",
    "BIG_SPHERE_RADIUS",
    "PIN_GAUGE_DIAMETER",
    "STEP_HEIGHT",
]

#: nominal sizes (mm) of the paper's verification artifacts (the calibration sphere's radius
#: is :data:`iabc_ros.plan.paths.CALIBRATION_SPHERE_RADIUS`)
BIG_SPHERE_RADIUS = 12.7075
PIN_GAUGE_DIAMETER = 9.000
STEP_HEIGHT = 10.0000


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
        """Nearest hit of rays O + t D (O, D (M, 3), D unit): (t (M,), normal (M, 3)), t = inf on miss."""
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
        """Nearest hit of rays O + t D (O, D (M, 3), D unit): (t (M,), normal (M, 3)), t = inf on miss."""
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
        """Nearest hit of rays O + t D (O, D (M, 3), D unit): (t (M,), normal (M, 3)), t = inf on miss."""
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
    if k == "plate":
        return Plate(np.asarray(d["center_m"]) * 1e3, np.asarray(d["rotation"]),
                     tuple(v * 1e3 for v in d["half_size_m"]), d.get("name", "plate"))
    if k == "box":
        return Box(np.asarray(d["center_m"]) * 1e3, np.asarray(d["rotation"]),
                   np.asarray(d["half_size_m"]) * 1e3, d.get("name", "box"))
    raise SimulationError(f"unknown artifact kind {k!r}")


@dataclass
class Plate:
    """A finite flat rectangle in W (mm): ``center + s e1 + t e2``, |s| <= a, |t| <= b.

    ``rotation`` columns are (e1, e2, normal). Only the face matters (a ray hits it from
    either side; the simulator orients normals towards the sensor).
    """

    center: np.ndarray
    rotation: np.ndarray
    half_size: tuple[float, float] = (15.0, 12.0)
    name: str = "plate"
    kind: str = field(default="plate", init=False)

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, dtype=np.float64).reshape(3)
        R = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-9):
            raise SimulationError("Plate: rotation must be orthonormal")
        self.rotation = R
        self.half_size = (float(self.half_size[0]), float(self.half_size[1]))

    @property
    def normal(self) -> np.ndarray:
        return self.rotation[:, 2].copy()

    def local(self, P: np.ndarray) -> np.ndarray:
        """(N, 3) W points -> plate coordinates (s, t, height above the plane)."""
        return (np.asarray(P, dtype=np.float64) - self.center) @ self.rotation

    def intersect(self, O: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.rotation[:, 2]
        dn = D @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.center - O) @ n) / dn
        ok = np.isfinite(t) & (t > 1e-9)
        P = O + np.where(ok, t, 0.0)[:, None] * D
        q = (P - self.center) @ self.rotation
        ok &= (np.abs(q[:, 0]) <= self.half_size[0]) & (np.abs(q[:, 1]) <= self.half_size[1])
        t = np.where(ok, t, np.inf)
        return t, np.broadcast_to(n, O.shape).copy()

    def describe(self) -> dict[str, Any]:
        return {"kind": "plate", "name": self.name, "center_m": (self.center * 1e-3).tolist(),
                "rotation": self.rotation.tolist(),
                "half_size_m": [self.half_size[0] * 1e-3, self.half_size[1] * 1e-3],
                "plane_normal": self.normal.tolist(),
                "plane_offset_m": float(self.normal @ self.center) * 1e-3}
