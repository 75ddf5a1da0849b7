"""``iabc simulate OUT_DIR``: the arguments (lengths in metres, like the topics) and the
handler of the synthetic cell (:mod:`iabc_ros.sim`): the chosen scenarios are simulated and
written as rosbag2 files plus ``truth.yaml`` (:func:`iabc_ros.sim.scenarios.write_simulation`).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import SimulationError
from ..core.types import HandEye
from ..sim.errorfield import make_field
from ..sim.scenarios import (
    Scenario,
    calibration_scenario,
    verification_scenarios,
    write_simulation,
)

__all__ = ["cmd_simulate"]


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
                                        lengthwise=tuple(args.lengthwise), **extra, **common))
    vn = ver_names if "verification" in wanted else [w for w in wanted if w in ver_names]
    if vn:
        out.extend(verification_scenarios(args.seed, names=vn, **common))
    return out


def cmd_simulate(args: argparse.Namespace, progress: Any = None) -> int:
    """Run ``iabc simulate``; prints one progress line per scenario. Returns 0."""
    scen = _scenarios_from_args(args)
    write_simulation(args.out_dir, scen, seed=args.seed, storage=args.storage,
                     overwrite=args.overwrite, progress=lambda s: print(s, flush=True))
    print(f"truth: {Path(args.out_dir) / 'truth.yaml'}", flush=True)
    return 0
