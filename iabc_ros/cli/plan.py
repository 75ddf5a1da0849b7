"""``iabc plan-path``: the arguments (lengths in metres, angles in radians) and the handler
of the calibration path planner (:mod:`iabc_ros.plan.planning`).

The handler plans the path, writes ``calibration_path.csv`` / ``.yaml`` / ``.ngc`` and, with
``--check``, drives the synthetic cell along it (:func:`iabc_ros.sim.scenarios.simulate_plan`,
guess = truth) and runs the coverage check on the simulated scan.
"""

from __future__ import annotations

import argparse
from typing import Callable

import numpy as np

from ..core.sync import synchronise
from ..core.types import HandEye
from ..plan.planning import (
    CalibrationPlan,
    PlanningError,
    SensorRange,
    plan_calibration_path,
)
from ..quality.coverage import check_coverage
from ..sim.scenarios import simulate_plan

__all__ = ["plan_from_args", "cmd_plan_path"]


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
        chord_tolerance=_mm(args.chord_tolerance), lengthwise=tuple(args.lengthwise),
        lengthwise_beta=args.lengthwise_beta)


def cmd_plan_path(args: argparse.Namespace, progress: Callable[[str, float, str], None] | None = None) -> int:
    """``iabc plan-path``: plan, write CSV / YAML / G-code, optionally check by simulation."""
    prog = progress or (lambda *a, **k: None)
    plan = plan_from_args(args)
    prog("planning", 1.0, f"{plan.waypoints.n_sweeps} sweeps, {len(plan.waypoints)} waypoints")
    paths = plan.write(args.out, overwrite=args.overwrite, trigger_on=args.trigger_on,
                       trigger_off=args.trigger_off, approach_clearance=_mm(args.approach_clearance))
    wp = plan.waypoints
    p = plan.parameters
    lw = p.get("lengthwise", (0, 0))
    lw_text = (f" + {lw[0]} x {lw[1]} sweeps along the line (beta +-{p['lengthwise_beta']:.2f} rad)"
               if min(lw) > 0 else "")
    print(f"calibration path: {p['n_x']} x {p['n_z']} arcs{lw_text}, {len(wp)} waypoints, "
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
