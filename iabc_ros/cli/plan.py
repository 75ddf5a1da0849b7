"""``iabc plan-path``: the arguments (lengths in metres, angles in radians) and the handler
of the calibration path planner (:mod:`iabc_ros.plan.planning`).

The handler plans the path, writes ``calibration_path.csv`` / ``.yaml`` / ``.ngc`` and, with
``--check``, drives the synthetic cell along it (:func:`iabc_ros.sim.scenarios.simulate_plan`,
guess = truth) and runs the coverage check on the simulated scan.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable

import numpy as np

from ..core.sync import synchronise
from ..core.types import HandEye
from ..plan.planning import CalibrationPlan, PlanningError, SensorRange, plan_calibration_path
from ..quality.coverage import check_coverage
from ..sim.scenarios import simulate_plan

__all__ = ["add_arguments", "plan_from_args", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``iabc plan-path`` (lengths in metres, angles in radians)."""
    parser.add_argument("--sphere-radius", type=float, required=True, metavar="R",
                        help="calibration sphere radius, metres (e.g. 0.0099969)")
    parser.add_argument("--sphere-center", type=float, nargs=3, default=[0.0, 0.0, 0.0],
                        metavar=("X", "Y", "Z"), help="sphere centre in the workpiece frame, m (default: origin)")
    parser.add_argument("--translation", type=float, nargs=3, required=True, metavar=("TX", "TY", "TZ"),
                        help="hand-eye translation guess t_TS (tool_T_lds), metres, e.g. 0.002 -0.001 -0.130")
    parser.add_argument("--angles", type=float, nargs=3, default=[0.0, 0.0, 0.0], metavar=("A", "B", "C"),
                        help="hand-eye orientation guess, XYZ Euler rad (R = Rx(a) Ry(b) Rz(c)); "
                             "the sensor must look down (default: 0 0 0)")
    g = parser.add_argument_group("sensor (default: Keyence LJ-V7060)")
    g.add_argument("--fov-width", type=float, default=0.015, metavar="W",
                   help="laser line width at the reference distance, m (default: %(default)s)")
    g.add_argument("--measuring-range", type=float, nargs=2, default=[0.072, 0.088],
                   metavar=("DMIN", "DMAX"),
                   help="measuring range as distance d_SZ from the emission point, m (default: 0.072 0.088)")
    g.add_argument("--emitter-z", type=float, default=0.080, metavar="Z",
                   help="virtual emission point z_L in the sensor frame, m (default: %(default)s)")
    g = parser.add_argument_group("path (defaults derived from the sensor and the sphere)")
    g.add_argument("--layers", type=int, nargs=2, default=[10, 10], metavar=("NX", "NZ"),
                   help="offsets along the laser line x depth layers (default: 10 10, the paper's)")
    g.add_argument("--x-span", type=float, default=None, metavar="M",
                   help="extent of the offsets along the laser line, m (default: fov + 2 r sin(max-angle))")
    g.add_argument("--y-span", type=float, default=None, metavar="M",
                   help="chord of each arc across the laser line, m (default: 2 r)")
    g.add_argument("--arc-radius", type=float, default=None, metavar="M",
                   help="radius of the sweep arcs, m (default: 1.25 r)")
    g.add_argument("--crown-depths", type=float, nargs=2, default=None, metavar=("ZFIRST", "ZLAST"),
                   help="z_s of the sphere crown at the first / last layer, m "
                        "(default: range top - 1/16 range, range bottom + 1/8 range)")
    g.add_argument("--max-angle", type=float, default=0.7, metavar="RAD",
                   help="in-plane angle reached at the line ends by the outermost offsets (default: 0.7)")
    g.add_argument("--speed", type=float, default=0.020, metavar="M_S",
                   help="sweep speed, m/s (default: %(default)s)")
    g.add_argument("--transit-speed", type=float, default=None, metavar="M_S",
                   help="speed between sweeps, m/s (default: 2 x speed)")
    g.add_argument("--unidirectional", action="store_true",
                   help="every sweep in the same direction (lifted returns)")
    g.add_argument("--record-half-width", type=float, default=None, metavar="M",
                   help="record only while the laser plane is within this distance of the sphere "
                        "centre, m (default: whole arcs)")
    g.add_argument("--chord-tolerance", type=float, default=5e-6, metavar="M",
                   help="largest chord sagitta replacing the arcs, m (default: %(default)s)")
    g = parser.add_argument_group("output")
    g.add_argument("--out", type=Path, required=True,
                   help="directory for calibration_path.csv / .yaml / .ngc")
    g.add_argument("--trigger-on", default=None, metavar="BLOCK",
                   help="G-code block that starts recording, e.g. 'M62 P0' (with --trigger-off)")
    g.add_argument("--trigger-off", default=None, metavar="BLOCK", help="block that stops recording")
    g.add_argument("--approach-clearance", type=float, default=0.020, metavar="M",
                   help="lift before the rapid approach to the start, m (default: %(default)s)")
    g.add_argument("--check", action="store_true",
                   help="simulate the path with the project's synthetic cell (guess = truth) and "
                        "run the coverage check on the simulated scan; exit status 1 if it does not pass")
    g.add_argument("--overwrite", action="store_true", help="replace existing files")
    return parser


def _mm(v: float | None) -> float | None:
    return None if v is None else float(v) * 1e3


def plan_from_args(args: argparse.Namespace) -> CalibrationPlan:
    """The :class:`CalibrationPlan` of parsed ``iabc plan-path`` arguments (metres -> mm)."""
    if args.sphere_radius > 1.0 or (args.sphere_radius < 1e-4):
        raise PlanningError(f"--sphere-radius {args.sphere_radius} m looks wrong (metres expected, "
                            "e.g. 0.0099969)")
    sensor = SensorRange(_mm(args.fov_width), (_mm(args.measuring_range[0]), _mm(args.measuring_range[1])),
                         _mm(args.emitter_z))
    he = HandEye(np.asarray(args.translation, float) * 1e3, np.asarray(args.angles, float))
    return plan_calibration_path(
        _mm(args.sphere_radius), np.asarray(args.sphere_center, float) * 1e3, he, sensor,
        n_x=args.layers[0], n_z=args.layers[1], x_span=_mm(args.x_span), y_span=_mm(args.y_span),
        arc_radius=_mm(args.arc_radius),
        crown_depths=None if args.crown_depths is None else tuple(_mm(v) for v in args.crown_depths),
        max_angle=args.max_angle, speed=_mm(args.speed), transit_speed=_mm(args.transit_speed),
        unidirectional=args.unidirectional, record_half_width=_mm(args.record_half_width),
        chord_tolerance=_mm(args.chord_tolerance))


def run(args: argparse.Namespace, progress: Callable[[str, float, str], None] | None = None) -> int:
    """``iabc plan-path``: plan, write CSV / YAML / G-code, optionally check by simulation."""
    prog = progress or (lambda *a, **k: None)
    plan = plan_from_args(args)
    prog("planning", 1.0, f"{plan.waypoints.n_sweeps} sweeps, {len(plan.waypoints)} waypoints")
    paths = plan.write(args.out, overwrite=args.overwrite, trigger_on=args.trigger_on,
                       trigger_off=args.trigger_off, approach_clearance=_mm(args.approach_clearance))
    wp = plan.waypoints
    p = plan.parameters
    print(f"calibration path: {p['n_x']} x {p['n_z']} arcs, {len(wp)} waypoints, "
          f"{wp.length / 1000:.3f} m, {wp.duration:.1f} s at the programmed feeds")
    print(f"  volume {p['x_span']:.2f} x {p['y_span']:.2f} mm (along x across the laser line), "
          f"crown z_s {p['crown_depths'][0]:.2f} .. {p['crown_depths'][1]:.2f} mm, "
          f"arc radius {p['arc_radius']:.2f} mm")
    for q in paths:
        print(f"  wrote {q}")
    if getattr(args, "check", False):
        prog("simulating", 0.0, "synthetic cell along the planned path")
        scan, enc, _ = simulate_plan(plan)
        pts = synchronise(scan, enc)
        prog("coverage", 0.0, f"{pts.n_points} simulated points")
        rep = check_coverage(pts.x_s, pts.z_s, pts.tool_position, sphere_radius=p["sphere_radius"],
                             sphere_center=p["sphere_center"], emitter_z=p["sensor"]["z_l"],
                             fov_half_width=0.5 * p["sensor"]["fov_width"],
                             d_sz_range=tuple(p["sensor"]["d_sz_range"]))
        print("simulated check (guess = truth, 128 px, 200 Hz):")
        print(rep.format(indent="  "))
        return 0 if rep.verdict == "ok" else 1
    return 0
