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
from ..sim.scenarios import Scenario, calibration_scenario, verification_scenarios, write_simulation

__all__ = ["add_simulate_arguments", "run_simulate"]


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
