"""``iabc calibrate-axis BAG ... --calibration DIR --rotary-axis NAME --sphere-radius R --out DIR2``:
the rotary table's axis from sphere stations (DESIGN, "Rotary workpiece axis").

The flags are the settings schema's (:mod:`iabc_ros.app.settings`); the work is
:mod:`iabc_ros.app.rotary`'s. DIR2 is DIR's content plus a ``rotary_axis`` section in
``calibration.yaml``; DIR is not changed.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from ..app.rotary import calibrate_axis_bags, save_axis_calibration
from ..app.settings import input_kwargs, values_from_args
from ..calibration.calibfile import load_calibration
from ..core.errors import IabcError

__all__ = ["cmd_calibrate_axis"]

M = 1000.0  # metres -> mm


def cmd_calibrate_axis(args: argparse.Namespace, progress: Any = None) -> int:
    values = values_from_args(args, "calibrate-axis")
    joint = str(values["rotary_axis"])
    if not joint:
        raise IabcError("--rotary-axis: name the rotary joint of the JointState (e.g. c)")
    out = Path(args.out)
    cal_dir = Path(values["calibration"])
    if out.exists() and not args.overwrite:
        raise IabcError(f"{out} exists; choose another --out or pass --overwrite")
    if out.absolute() == cal_dir.absolute():
        raise IabcError("--out must be a new directory, not the --calibration itself")
    for b in args.bags:
        if not Path(b).exists():
            raise IabcError(f"bag {b} does not exist")
    cal = load_calibration(cal_dir, load_model="lazy")
    outcome = calibrate_axis_bags(args.bags, cal, joint, float(values["sphere_radius"]) * M,
                                  input_kwargs=input_kwargs(args, cal), progress=progress)
    path = save_axis_calibration(cal_dir, out, outcome, overwrite=args.overwrite)
    _print_summary(outcome, path)
    return 0


def _print_summary(outcome, path: Path) -> None:
    f = outcome.fit
    print(f"rotary axis '{outcome.axis.joint}' written to {path}")
    print(f"  direction u = [{', '.join(f'{v:.7f}' for v in f.direction)}] "
          f"(+- {f.std_tilt * 1e6:.2f} urad)")
    print(f"  origin a = [{', '.join(f'{v / M:.7f}' for v in f.origin)}] m "
          f"(+- [{', '.join(f'{v * 1e3:.2f}' for v in f.std_origin)}] um)")
    print(f"  sphere {f.circle_radius:.3f} mm from the axis; {len(outcome.stations)} stations over "
          f"{np.rad2deg(f.coverage):.1f} deg; residual {f.rms * 1e3:.2f} um rms")
    for s in outcome.stations:
        print(f"    {np.rad2deg(s.theta):9.3f} deg: residual {np.linalg.norm(s.residual) * 1e3:6.2f} um, "
              f"sphere rmse {s.rmse * 1e3:5.2f} um, r {s.radius_free / M:.7f} m, {s.n_used} points")
    for r in outcome.rejected:
        print(f"    {np.rad2deg(r['theta_rad']):9.3f} deg: not used ({r['reason']})")
