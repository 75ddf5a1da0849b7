"""The named scenarios of the synthetic cell and their truth files (DESIGN §5): what
``iabc simulate`` and ``scripts/make_bags.py`` write, with a known truth.

Lengths are mm, angles rad, stamps int64 ns inside; :func:`write_simulation` converts to SI
at the bag / ``truth.yaml`` boundary (bags through :func:`iabc_ros.io.bag.write_cell_bag`).
The artifacts are :mod:`iabc_ros.sim.scene`, the sensor and the scan
:mod:`iabc_ros.sim.scanner`, the motion paths :mod:`iabc_ros.plan.paths`.

Calibration (:func:`calibration_scenario`): the sphere scan of paper Fig. 7 on
:func:`~iabc_ros.plan.paths.calibration_path`, planned with the nominal guess of the true
hand-eye. The defaults: 5 × 5 arcs over 26 mm, recording only while the laser plane is
within 8.5 mm of the sphere centre, with 128 pixels, 200 Hz profiles, 500 Hz encoders,
20 mm/s (≈ 247 k valid points, ≈ 10.5 MB of sqlite3). The bundled bag
(:func:`bundled_scenarios`) drives ``iabc plan-path``'s default path:
``BUNDLED_CALIBRATION_LAYERS`` = 5 × 5 arcs, then ``BUNDLED_CALIBRATION_LENGTHWISE`` =
5 × 5 sweeps along the laser line, at ``BUNDLED_CALIBRATION_SPEED`` = 60 mm/s, a profile
every 0.3 mm (≈ 207 k valid points, ≈ 6.7 MB, under the repository's 8 MiB per-file
limit). The sweeps along the line show every pixel head-on, which the joint coverage
check (x_s × α on 20 × 20 bins) asks for; 5 × 5 arcs alone leave 55 % of its bins thin
(docs/NO_HARM.md). The paper's path is
``n_x=10, n_z=10, x_span=30, record_half_width=None``.

Verification (:func:`verification_scenarios`): an "integrated artifact" plate on a
turntable at W (60, 40, -30) mm carrying a big sphere (r 12.7075 mm), a 50 mm pin gauge
(d 9 mm) and a step gauge (two 9 × 35 mm gauge blocks, 10 and 20 mm high, on a base
plate: h = 10 mm); position 1 upright, position 2 = Rz(35°) · Rx(15°). Each scan holds
one artifact, scanned by straight serpentine sweeps. The bundled bags add free-form
flat plates (:func:`iabc_ros.sim.freeform.bundled_plate_scenarios`): untilted, tilted
0.6 rad about the sensor's Y axis (α shifted along the whole line) and 0.6 rad about its
X axis (β set for the whole profile).

A planned calibration path (:class:`~iabc_ros.plan.planning.CalibrationPlan`) is driven
through the cell by :func:`simulate_plan` (``iabc plan-path --check``).

Truth files: ``truth.yaml`` (schema ``iabc_ros/simulation_truth/1``, SI) holds one entry
per scenario (hand-eye, error field, sensor, artifacts, path, counts, feature ranges);
:func:`load_truth` and the ``*_from_truth`` helpers read it back.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import yaml
from numpy.typing import ArrayLike

from .errorfield import DefaultField, ErrorField, field_from_dict
from .scanner import SimConfig, simulate_scan
from .scene import (BIG_SPHERE_RADIUS, PIN_GAUGE_DIAMETER, STEP_HEIGHT, Artifact, Cylinder, Sphere,
                    StepGauge, _artifact_from_description)
from ..core import yamlio
from ..core.errors import SimulationError
from ..core.fsutil import atomic_write
from ..core.geometry import matrix_to_quaternion_xyzw, rot_x, rot_z
from ..core.types import EncoderTrack, HandEye, Scan
from ..io.bag import write_cell_bag
from ..plan.paths import (CALIBRATION_SPHERE_RADIUS, Trajectory, _EZ, _unit, calibration_path,
                          default_hand_eye, laser_axes_in_workpiece, nominal_hand_eye,
                          straight_sweeps)
from ..plan.planning import CalibrationPlan

__all__ = [
    "Scenario",
    "verification_artifacts",
    "calibration_scenario",
    "verification_scenarios",
    "bundled_scenarios",
    "simulate_plan",
    "write_simulation",
    "truth_to_yaml_dict",
    "load_truth",
    "hand_eye_from_truth",
    "error_field_from_truth",
    "artifacts_from_truth",
    "BUNDLED_CALIBRATION_SPEED",
    "BUNDLED_CALIBRATION_LAYERS",
    "BUNDLED_CALIBRATION_LENGTHWISE",
]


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


def _base_config(seed: int, **overrides: Any) -> SimConfig:
    cfg = SimConfig(seed=seed)
    return replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


def calibration_scenario(seed: int = 0, n_layers: int | tuple[int, int] | None = None, *,
                         hand_eye: HandEye | None = None, error_field: ErrorField | None = None,
                         sphere_center: ArrayLike = (0.0, 0.0, 0.0),
                         sphere_radius: float = CALIBRATION_SPHERE_RADIUS,
                         x_span: float = 26.0, record_half_width: float | None = 8.5,
                         n_pixels: int = 128, profile_rate_hz: float = 200.0,
                         encoder_rate_hz: float = 500.0, speed: float = 20.0,
                         unidirectional: bool = False, storage: str = "sqlite3",
                         lengthwise: tuple[int, int] = (0, 0),
                         **config_overrides: Any) -> Scenario:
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
        lengthwise: (n_beta, n_depth) straight sweeps along the laser line after the arcs
            (:func:`iabc_ros.plan.paths.calibration_path`); (0, 0) = none (the bundled bag
            has ``BUNDLED_CALIBRATION_LENGTHWISE``).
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
                            record_half_width=record_half_width, lengthwise=lengthwise)
    extra = (f" + {lengthwise[0]}x{lengthwise[1]} lengthwise sweeps"
             if min(lengthwise) > 0 else "")
    return Scenario("calibration", [sphere], path, cfg, storage,
                    f"calibration sphere r={sphere_radius} mm at the workpiece origin, {nx}x{nz} arc "
                    f"sweeps{extra}")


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
                           names: Sequence[str] | None = None, **config_overrides: Any) -> list[Scenario]:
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


#: sweep speed (mm/s) of the bundled calibration scan: three times the default speed, a
#: profile every 0.3 mm at 200 Hz (every offset and depth layer kept, the feature coverage
#: unchanged, a third of the profiles of 20 mm/s: the bag stays under the 8 MiB file limit)
BUNDLED_CALIBRATION_SPEED = 60.0

#: (offsets along the laser line, depth layers) of the bundled calibration scan's arcs:
#: 5 × 5, as ``iabc plan-path`` plans them by default (docs/NO_HARM.md)
BUNDLED_CALIBRATION_LAYERS: tuple[int, int] = (5, 5)

#: (out-of-plane angles, depths) of the bundled calibration scan's sweeps along the laser
#: line after the arcs: 5 × 5, ``iabc plan-path``'s default (each sweep's crown passes every
#: pixel, so the line is seen head-on at every x_s; bags/calibration ≈ 6.7 MB of sqlite3)
BUNDLED_CALIBRATION_LENGTHWISE: tuple[int, int] = (5, 5)


def bundled_scenarios(seed: int = 0, **kw: Any) -> list[Scenario]:
    """The calibration scan and the six verification scans of bags/ (``scripts/make_bags.py``
    adds the free-form plates, :func:`iabc_ros.sim.freeform.bundled_plate_scenarios`).

    The calibration scan is :func:`calibration_scenario` with ``BUNDLED_CALIBRATION_LAYERS``
    arcs and ``BUNDLED_CALIBRATION_LENGTHWISE`` sweeps along the line at ``BUNDLED_CALIBRATION_SPEED`` (unless ``kw`` sets ``speed``, which then applies to
    every scan); the verification scans sweep at the default 20 mm/s.
    """
    cal = calibration_scenario(seed, **{"n_layers": BUNDLED_CALIBRATION_LAYERS,
                                        "lengthwise": BUNDLED_CALIBRATION_LENGTHWISE,
                                        "speed": BUNDLED_CALIBRATION_SPEED, **kw})
    return [cal] + verification_scenarios(seed, **kw)


# =========================================================================== planned paths


def simulate_plan(plan: CalibrationPlan, *, n_pixels: int = 128, profile_rate_hz: float = 200.0,
                  encoder_rate_hz: float = 500.0, seed: int = 0,
                  **config_overrides: Any) -> tuple[Scan, EncoderTrack, dict[str, Any]]:
    """Drive the synthetic cell along the plan's waypoints with the guess as the truth.

    Returns (scan, encoders, truth) of :func:`iabc_ros.sim.scanner.simulate_scan`.
    """
    p = plan.parameters
    he = HandEye(p["hand_eye_guess"]["translation"], p["hand_eye_guess"]["angles"])
    cfg = SimConfig(hand_eye=he, z_L=p["sensor"]["z_l"], n_pixels=n_pixels,
                    half_width_ref=0.5 * p["sensor"]["fov_width"],
                    z_range=(p["sensor"]["z_l"] - p["sensor"]["d_sz_range"][1],
                             p["sensor"]["z_l"] - p["sensor"]["d_sz_range"][0]),
                    profile_rate_hz=profile_rate_hz, encoder_rate_hz=encoder_rate_hz, seed=seed)
    for k, v in config_overrides.items():
        setattr(cfg, k, v)
    sphere = Sphere(p["sphere_center"], p["sphere_radius"], "calibration_sphere")
    return simulate_scan([sphere], plan.simulation_trajectory(), cfg)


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


def _write_yaml(path: Path, data: dict[str, Any]) -> None:
    with atomic_write(path) as f:
        yaml.safe_dump(_plain(data), f, sort_keys=False, default_flow_style=None, width=100)


def load_truth(path: str | Path) -> dict[str, Any]:
    """Read a ``truth.yaml`` (a file, or a directory containing one); SI as written."""
    p = Path(path)
    if p.is_dir():
        p = p / "truth.yaml"
    try:
        with open(p, encoding="utf-8") as f:
            d = yamlio.safe_load(f)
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
        _write_yaml(truth_path, doc)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return doc
