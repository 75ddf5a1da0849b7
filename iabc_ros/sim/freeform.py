"""Free-form verification scenes for the simulator: flat plates, a large cylinder, a tilted
step gauge (the "no harm" issue: does the error model make other surfaces worse?).

The calibration sphere ties the features together (the ends of the laser line see the
sphere at grazing angles, β is tied to the profile's position on the sphere), so a model
can score well on the sphere by using one feature as a stand-in for another. These scenes
put the features in combinations the sphere never shows: a plate seen head-on has
α ≈ x_s / d_SZ (≈ ±0.1 rad) at the ends of the line, a plate tilted about the sensor's Y
axis shifts α along the whole line, one tilted about X sets β for the whole profile.

Everything is in the simulator's units (mm, rad) and frames (docs/ARCHITECTURE.md). Tilts
are given in the TRUE sensor frame S (the simulator knows it): a plate "tilted θ_y about
the sensor's Y axis" has the normal ``R_TS · Ry(θ_y) · Rx(θ_x) · e_z`` in W.

Scenes (:func:`freeform_scenarios`), one artifact per scan, each with a :class:`FreeformTruth`
that says how to evaluate it:

* ``plate_y{θ}`` / ``plate_x{θ}``: a 30 × 24 mm plate tilted θ about the sensor's Y / X axis
  (default θ ∈ {0, ±0.3, ±0.6} rad), its centre at the middle of the measuring range, one
  sweep across the laser line in the plate's plane (constant depth at the centre pixel);
* ``plate_0_z{±5}``: the untilted plate 5 mm nearer / farther (z_s = ±5 mm at its centre);
* ``step_tilt_y{θ}`` / ``step_tilt_x{θ}``: the step gauge (two 9 × 35 mm blocks, h = 10 mm)
  with its faces tilted θ about the sensor's Y / X axis, scanned along the blocks;
* ``cylinder_r40_y{θ}``: a cylinder of radius 40 mm, its axis along the laser line and
  tilted θ (0.35 rad) about the sensor's Y axis, swept across the axis (β to ±0.34 rad).

The bundled bags (``scripts/make_bags.py``) hold three plates, :data:`BUNDLED_PLATES`
(:func:`bundled_plate_scenarios`): untilted, 0.6 rad about the sensor's Y axis, 0.6 rad
about its X axis; ``iabc demo`` verifies them as ``plane`` artifacts against their true
planes (bags/demo.yaml).

Evaluation (:func:`evaluate_freeform`): plates and the step gauge's faces are fitted as
planes (:func:`iabc_ros.quality.verify.verify_plane`, orthogonal, MAD-trimmed) on the points whose
TRUE position lies on the face at least ``edge_margin`` (1 mm) from its edges (the truth
selects the points; only the measured / compensated coordinates are fitted), reporting
the form RMSE, flatness and the offset along the true normal; the step gauge also its
height (:func:`iabc_ros.quality.verify.fit_step` via ``verify_points``); the cylinder its
diameter and form RMSE (``verify_points``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ..core.geometry import rot_x, rot_y
from ..core.types import HandEye
from ..plan.paths import _unit, default_hand_eye, nominal_hand_eye, straight_sweeps
from ..quality.verify import (
    ArtifactSpec,
    VerificationError,
    verify_plane,
    verify_points,
)
from .errorfield import DefaultField, ErrorField
from .scenarios import Scenario, _base_config
from .scene import Cylinder, Plate, StepGauge

__all__ = [
    "Plate",
    "FreeformTruth",
    "FaceSelector",
    "plate_scenario",
    "tilted_step_scenario",
    "large_cylinder_scenario",
    "freeform_scenarios",
    "evaluate_freeform",
    "plane_residuals_by_pixel",
    "PLATE_ANGLES",
    "BUNDLED_PLATES",
    "bundled_plate_scenarios",
]

#: default tilts (rad) of the plate scenes, about each sensor axis
PLATE_ANGLES: tuple[float, ...] = (0.0, 0.3, -0.3, 0.6, -0.6)


@dataclass
class FreeformTruth:
    """How a free-form scene is evaluated (mm, W).

    kind: 'plate' | 'step' | 'cylinder'. ``faces``: {name: (point, normal, selector)} for
    plane faces, where ``selector(P_true (N, 3)) -> (N,) bool`` picks the points whose true
    position lies on the face away from its edges; ``nominal``: size of a step / cylinder;
    ``surface``: (point on the axis (3,), axis direction (3,), radius) of a cylinder, mm.
    """

    kind: str
    faces: dict = field(default_factory=dict)
    nominal: float | None = None
    tilt: tuple[float, float] = (0.0, 0.0)
    surface: tuple | None = None


@dataclass
class FaceSelector:
    """``selector(P (N, 3)) -> (N,) bool``: true positions on a planar face, in the face's
    local frame ``q = (P - origin) @ rotation``: q0 in ``u_range``, q1 in ``v_range``,
    q2 = ``height`` (to 1e-6 mm). A class (not a closure) so that scenes can be pickled."""

    origin: np.ndarray
    rotation: np.ndarray
    u_range: tuple[float, float]
    v_range: tuple[float, float]
    height: float = 0.0

    def __call__(self, P: np.ndarray) -> np.ndarray:
        q = (np.asarray(P, dtype=np.float64) - self.origin) @ self.rotation
        return ((q[:, 0] >= self.u_range[0]) & (q[:, 0] <= self.u_range[1])
                & (q[:, 1] >= self.v_range[0]) & (q[:, 1] <= self.v_range[1])
                & (np.abs(q[:, 2] - self.height) < 1e-6))


def _tilt_rotation(hand_eye: HandEye, tilt_x: float, tilt_y: float) -> np.ndarray:
    """Rotation whose columns are the sensor axes tilted by Ry(tilt_y) Rx(tilt_x), in W."""
    return hand_eye.rotation @ rot_y(tilt_y) @ rot_x(tilt_x)


def _tag(axis: str, angle: float) -> str:
    return f"{axis}{angle:+.2f}" if angle else f"{axis}0"


def _cfg(seed: int, hand_eye: HandEye, error_field: ErrorField | None, n_pixels: int,
         profile_rate_hz: float, encoder_rate_hz: float, **overrides):
    return _base_config(seed, hand_eye=hand_eye,
                        error_field=error_field if error_field is not None else DefaultField(),
                        n_pixels=n_pixels, profile_rate_hz=profile_rate_hz,
                        encoder_rate_hz=encoder_rate_hz, **overrides)


def plate_scenario(tilt_x: float = 0.0, tilt_y: float = 0.0, *, seed: int = 0,
                   hand_eye: HandEye | None = None, error_field: ErrorField | None = None,
                   center=(100.0, 0.0, 0.0), depth: float = 0.0,
                   half_size: tuple[float, float] = (15.0, 12.0), sweep_length: float = 20.0,
                   n_pixels: int = 128, profile_rate_hz: float = 200.0,
                   encoder_rate_hz: float = 500.0, speed: float = 20.0,
                   edge_margin: float = 1.0, name: str | None = None,
                   **config_overrides) -> tuple[Scenario, FreeformTruth]:
    """A plate tilted about the sensor's X / Y axes, one sweep across the laser line.

    ``depth`` (mm): z_s at which the plate crosses the centre pixel's ray (0 = range centre).
    """
    he = hand_eye if hand_eye is not None else default_hand_eye()
    Rp = _tilt_rotation(he, tilt_x, tilt_y)
    c = np.asarray(center, dtype=np.float64)
    plate = Plate(c, Rp, half_size, name or f"plate_{_tag('x', tilt_x)}_{_tag('y', tilt_y)}")
    guess = nominal_hand_eye(he)
    # the sensor origin (z_s = 0) passes `depth` above the plate's centre, along the plate
    # (constant depth at the centre pixel)
    target = c - depth * he.rotation[:, 2]
    path = straight_sweeps([target], Rp[:, 1], sweep_length, guess, speed, name=plate.name)
    cfg = _cfg(seed, he, error_field, n_pixels, profile_rate_hz, encoder_rate_hz, **config_overrides)
    a, b = plate.half_size
    on_face = FaceSelector(plate.center, Rp, (-a + edge_margin, a - edge_margin),
                           (-b + edge_margin, b - edge_margin), 0.0)
    truth = FreeformTruth("plate", {"plate": (plate.center.copy(), plate.normal, on_face)},
                          tilt=(float(tilt_x), float(tilt_y)))
    scen = Scenario(plate.name, [plate], path, cfg, "mcap",
                    f"flat plate tilted {tilt_x:+.2f} rad about sensor X, {tilt_y:+.2f} rad about Y")
    return scen, truth


def tilted_step_scenario(tilt_x: float = 0.0, tilt_y: float = 0.3, *, seed: int = 0,
                         hand_eye: HandEye | None = None, error_field: ErrorField | None = None,
                         origin=(0.0, 100.0, -20.0), n_pixels: int = 128,
                         profile_rate_hz: float = 200.0, encoder_rate_hz: float = 500.0,
                         speed: float = 20.0, edge_margin: float = 1.0, name: str | None = None,
                         **config_overrides) -> tuple[Scenario, FreeformTruth]:
    """The step gauge with its local axes = the sensor axes tilted (the step runs along the
    laser line, the blocks across it), scanned along the blocks over both faces."""
    he = hand_eye if hand_eye is not None else default_hand_eye()
    Rg = _tilt_rotation(he, tilt_x, tilt_y)
    step = StepGauge(np.asarray(origin, dtype=np.float64), Rg,
                     name=name or f"step_tilt_{_tag('x', tilt_x)}_{_tag('y', tilt_y)}")
    guess = nominal_hand_eye(he)
    mid = 0.5 * (step.upper_plane_point + step.lower_plane_point)
    path = straight_sweeps([mid], Rg[:, 1], step.block_length - 5.0, guess, speed, name=step.name)
    cfg = _cfg(seed, he, error_field, n_pixels, profile_rate_hz, encoder_rate_hz, **config_overrides)
    w, L, hl = step.block_width, step.block_length, step.low_height
    hu = hl + step.step_height

    def sel(x_lo, x_hi, z, m=edge_margin):
        return FaceSelector(step.origin, Rg, (x_lo + m, x_hi - m), (-L / 2 + m, L / 2 - m), z)

    faces = {"upper": (step.upper_plane_point, step.normal, sel(0.0, w, hu)),
             "lower": (step.lower_plane_point, step.normal, sel(-w, 0.0, hl))}
    truth = FreeformTruth("step", faces, nominal=step.step_height, tilt=(float(tilt_x), float(tilt_y)))
    scen = Scenario(step.name, [step], path, cfg, "mcap",
                    f"step gauge h={step.step_height} mm tilted {tilt_x:+.2f} rad about sensor X, "
                    f"{tilt_y:+.2f} rad about Y")
    return scen, truth


def large_cylinder_scenario(tilt_y: float = 0.35, radius: float = 40.0, *, seed: int = 0,
                            hand_eye: HandEye | None = None, error_field: ErrorField | None = None,
                            center=(-100.0, 0.0, -30.0), sweep_length: float = 28.0,
                            n_pixels: int = 128, profile_rate_hz: float = 200.0,
                            encoder_rate_hz: float = 500.0, speed: float = 20.0,
                            name: str | None = None, **config_overrides
                            ) -> tuple[Scenario, FreeformTruth]:
    """A large cylinder, its axis along the laser line tilted ``tilt_y`` about the sensor's
    Y axis; one sweep across the axis (sensor Y) through the crown."""
    he = hand_eye if hand_eye is not None else default_hand_eye()
    Rt = _tilt_rotation(he, 0.0, tilt_y)
    axis = Rt[:, 0]
    c = np.asarray(center, dtype=np.float64)
    cyl = Cylinder(c, axis, radius, 100.0, name or f"cylinder_r{radius:g}_{_tag('y', tilt_y)}")
    guess = nominal_hand_eye(he)
    top = _unit(Rt[:, 2])                   # the crown faces the sensor (tilted +Z_S)
    crown = c + radius * top
    path = straight_sweeps([crown], he.rotation[:, 1], sweep_length, guess, speed, name=cyl.name)
    cfg = _cfg(seed, he, error_field, n_pixels, profile_rate_hz, encoder_rate_hz, **config_overrides)
    truth = FreeformTruth("cylinder", nominal=2.0 * radius, tilt=(0.0, float(tilt_y)),
                          surface=(c.copy(), _unit(axis), float(radius)))
    scen = Scenario(cyl.name, [cyl], path, cfg, "mcap",
                    f"cylinder r={radius} mm, axis along the laser line tilted {tilt_y:+.2f} rad about Y")
    return scen, truth


def freeform_scenarios(seed: int = 0, *, hand_eye: HandEye | None = None,
                       error_field: ErrorField | None = None,
                       angles: Sequence[float] = PLATE_ANGLES,
                       depths: Sequence[float] = (5.0, -5.0), step_tilts: Sequence[tuple[float, float]] =
                       ((0.0, 0.3), (0.0, -0.3), (0.3, 0.0)), cylinder: bool = True,
                       **kw) -> list[tuple[Scenario, FreeformTruth]]:
    """Plates tilted about the sensor's Y and X axes at ``angles`` (the untilted plate
    once), tilted step gauges, the R = 40 mm cylinder. Each scene gets its own seed."""
    out: list[tuple[Scenario, FreeformTruth]] = []
    k = 0
    for ang in angles:
        for ax in ("y", "x"):
            if ang == 0.0 and ax == "x":
                continue
            k += 1
            tx, ty = (ang, 0.0) if ax == "x" else (0.0, ang)
            out.append(plate_scenario(tx, ty, seed=seed * 1000 + k, hand_eye=hand_eye,
                                      error_field=error_field,
                                      name=f"plate_{ax}{ang:+.1f}" if ang else "plate_0", **kw))
    for dep in depths:
        k += 1
        out.append(plate_scenario(0.0, 0.0, seed=seed * 1000 + k, hand_eye=hand_eye,
                                  error_field=error_field, depth=dep, name=f"plate_0_z{dep:+.0f}",
                                  **kw))
    for tx, ty in step_tilts:
        k += 1
        nm = f"step_tilt_y{ty:+.1f}" if tx == 0 else f"step_tilt_x{tx:+.1f}"
        out.append(tilted_step_scenario(tx, ty, seed=seed * 1000 + k, hand_eye=hand_eye,
                                        error_field=error_field, name=nm, **kw))
    if cylinder:
        k += 1
        out.append(large_cylinder_scenario(0.35, seed=seed * 1000 + k, hand_eye=hand_eye,
                                           error_field=error_field, name="cylinder_r40_y+0.35", **kw))
    return out


#: the bundled free-form plates: (bag name, tilt about the sensor's X axis, tilt about its
#: Y axis) in rad (:func:`plate_scenario`: 30 × 24 mm at W (100, 0, 0) mm)
BUNDLED_PLATES: tuple[tuple[str, float, float], ...] = (
    ("plate_flat", 0.0, 0.0),
    ("plate_tilt_y", 0.0, 0.6),
    ("plate_tilt_x", 0.6, 0.0),
)


def bundled_plate_scenarios(seed: int = 0, **kw) -> list[tuple[Scenario, FreeformTruth]]:
    """The bundled plates (:data:`BUNDLED_PLATES`) as (scenario, truth) pairs, mcap, each
    with its own seed (seed*100 + 7, 8, 9: after the six verification scans of
    :func:`iabc_ros.sim.scenarios.verification_scenarios`).

    ``kw``: what :func:`plate_scenario` takes; ``storage`` sets the bags' storage."""
    storage = kw.pop("storage", "mcap")
    out = []
    for k, (name, tx, ty) in enumerate(BUNDLED_PLATES):
        scen, truth = plate_scenario(tx, ty, seed=seed * 100 + 7 + k, name=name, **kw)
        scen.storage = storage
        scen.description = (f"flat plate 30 x 24 mm tilted {tx:.1f} rad about sensor X, "
                            f"{ty:.1f} rad about sensor Y")
        out.append((scen, truth))
    return out


def evaluate_freeform(points: np.ndarray, p_true: np.ndarray, truth: FreeformTruth) -> dict:
    """Metrics (µm) of compensated points (N, 3) of a free-form scene.

    ``p_true`` (N, 3): the true positions of the same points (simulator truth), used only
    to select which points belong to which face. Returns {'faces': {name: verify_plane
    details}, 'size_dev_um', 'form_um', ...}.
    """

    P = np.asarray(points, dtype=np.float64)
    ok = np.all(np.isfinite(P), axis=1)
    out: dict[str, Any] = {"faces": {}}
    for nm, (p0, n0, sel) in truth.faces.items():
        m = ok & sel(p_true)
        if m.sum() < 50:
            continue
        r = verify_plane(P[m], p0, n0)
        out["faces"][nm] = {"form_um": r.rmse_mm * 1e3, "offset_um": r.deviation_mm * 1e3,
                            "flatness_um": r.details["flatness_mm"] * 1e3,
                            "tilt_urad": r.details["tilt_rad"] * 1e6, "n": r.n_used,
                            "trimmed": r.details["trimmed_fraction"]}
    if truth.kind == "step":
        try:
            r = verify_points(P[ok], ArtifactSpec("step", truth.nominal))
            out["size_dev_um"] = r.deviation_mm * 1e3
        except VerificationError as e:  # pragma: no cover - reported, not raised
            out["size_error"] = str(e)
    elif truth.kind == "cylinder":
        r = verify_points(P[ok], ArtifactSpec("cylinder", truth.nominal))
        out["size_dev_um"] = r.deviation_mm * 1e3
        out["form_um"] = r.rmse_mm * 1e3
        if truth.surface is not None:
            out["surface_offset_um"] = cylinder_surface_offset(P[ok], *truth.surface) * 1e3
    return out


def cylinder_surface_offset(points: np.ndarray, axis_point, axis_direction, radius: float,
                            trim_sigma: float = 4.0) -> float:
    """Mean radial distance (mm) of points (N, 3) from a known cylinder surface (positive =
    outside), after a robust trim at ``trim_sigma`` (MAD) of the residuals.

    The well-conditioned position measure of a large cylinder seen over a short arc: its
    fitted diameter is not — on the R = 40 mm cylinder across a 28 mm sweep, a 1 µm error
    of the arc's sagitta moves the fitted radius by about 16 µm (dR/ds = −8R²/c²)."""
    P = np.asarray(points, dtype=np.float64)
    a = _unit(axis_direction)
    d = P - np.asarray(axis_point, dtype=np.float64)
    r = np.linalg.norm(d - np.outer(d @ a, a), axis=1) - float(radius)
    med = float(np.median(r))
    mad = 1.4826 * float(np.median(np.abs(r - med))) or 1e-12
    keep = np.abs(r - med) <= trim_sigma * mad
    return float(np.mean(r[keep]))


def plane_residuals_by_pixel(points: np.ndarray, pixel: np.ndarray, p0, n0, select=None,
                             n_bins: int = 16, n_pixels: int = 128) -> np.ndarray:
    """Mean signed distance (µm) of points to the TRUE plane (p0, n0) per pixel bin along the
    laser line: (n_bins,) from the line's −x end to its +x end (NaN for an empty bin)."""
    P = np.asarray(points, dtype=np.float64)
    d = (P - np.asarray(p0)) @ _unit(n0)
    m = np.all(np.isfinite(P), axis=1) if select is None else (select & np.all(np.isfinite(P), axis=1))
    b = np.minimum((np.asarray(pixel)[m] * n_bins) // n_pixels, n_bins - 1)
    s = np.bincount(b, weights=d[m], minlength=n_bins)
    c = np.bincount(b, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        return 1e3 * s / c
