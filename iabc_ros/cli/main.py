"""The `iabc` command: the IABC pipeline offline on rosbag2 files, plus ROS helpers.

Lengths on the command line are metres (like the topics); exit status 0 on success,
2 with a one-line ``iabc: error: ...`` on bad input; nothing half-written is left.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Sequence

from .. import __version__
from ..core.errors import IabcError

__all__ = ["main", "build_parser"]

EPILOG = """\
examples:
  iabc demo
  iabc simulate /tmp/sim --seed 3
  iabc calibrate bags/calibration --sphere-radius 0.0099969 --out /tmp/calib
  iabc compensate bags/big_sphere_pos1 --calibration /tmp/calib --out /tmp/big_iabc
  iabc verify bags/big_sphere_pos1 --calibration /tmp/calib --artifact sphere:0.0127075

All lengths are metres, angles radians, times seconds (REP 103). See README.md.
"""


class _Progress:
    """Progress lines on stderr (one line per stage, throttled), quiet with --quiet."""

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet
        self._last = 0.0
        self._stage = None
        self.t0 = time.monotonic()

    def __call__(self, stage: str, fraction: float = 0.0, message: str = "") -> None:
        if self.quiet:
            return
        now = time.monotonic()
        if stage == self._stage and now - self._last < 2.0 and fraction < 1.0:
            return
        self._stage, self._last = stage, now
        pct = f"{100 * fraction:5.1f} %" if fraction is not None else ""
        print(f"[{now - self.t0:7.1f} s] {stage:<12} {pct} {message}", file=sys.stderr, flush=True)

    def bag(self, done: int, total: int) -> None:
        self("reading", done / max(total, 1), f"{done}/{total} messages")


def _add_threads_arg(p) -> None:
    p.add_argument("--threads", type=int, default=2,
                   help="threads for the normals and the model lookup (default 2; the result does "
                        "not depend on it)")


def _add_input_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("input topics and synchronisation")
    g.add_argument("--profile-topic", default="/lds/profile",
                   help="sensor_msgs/PointCloud2 laser profiles in the sensor frame (default: %(default)s)")
    g.add_argument("--encoder-topic", default="/axes/joint_states",
                   help="sensor_msgs/JointState axis positions in metres (default: %(default)s)")
    g.add_argument("--axis-names", nargs=3, metavar=("X", "Y", "Z"), default=["x", "y", "z"],
                   help="joint names of the X, Y, Z axes (default: x y z)")
    g.add_argument("--time-offset", type=float, default=None, metavar="S",
                   help="seconds added to every profile stamp for the pose lookup (drivers that "
                        "stamp on receipt); default 0, or the calibration's value for compensate/verify")
    g.add_argument("--max-encoder-gap", type=float, default=0.02, metavar="S",
                   help="drop profiles whose bracketing encoder samples are further apart (default: %(default)s s)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="iabc",
        description="IABC hand-eye + laser-line sensor error calibration for on-machine measuring cells.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--version", action="version", version=f"iabc_ros {__version__}")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    # calibrate ---------------------------------------------------------------------
    p = sub.add_parser("calibrate", help="calibrate hand-eye + error model from sphere-scan bags",
                       description="Run IABC (Kernel 1 + AutoML Kernel 2, iterated) on one or more "
                                   "rosbag2 sphere scans and write a calibration directory.")
    p.add_argument("bags", nargs="+", type=Path, help="rosbag2 directories or .mcap/.db3 files")
    p.add_argument("--sphere-radius", type=float, required=True, metavar="R",
                   help="calibration sphere radius in metres (e.g. 0.0099969)")
    p.add_argument("--sphere-center", type=float, nargs=3, default=[0.0, 0.0, 0.0], metavar=("X", "Y", "Z"),
                   help="sphere centre in the workpiece frame, metres (default: origin)")
    p.add_argument("--emitter-z", type=float, default=0.080, metavar="Z",
                   help="virtual emission point z_L of the laser fan in the sensor frame, metres (default: 0.080, LJ-V7060)")
    p.add_argument("--preset", choices=["fast", "paper"], default="fast",
                   help="AutoML candidates: fast (a few HGBM variants) or paper (the 108 candidates) (default: %(default)s)")
    p.add_argument("--search", choices=["auto", "exhaustive", "halving"], default="auto",
                   help="AutoML search: halving (successive halving on growing subsamples, the finalists "
                        "cross-validated on all points), exhaustive (every candidate on all points), "
                        "auto = the preset's default, halving (default: %(default)s)")
    p.add_argument("--max-points", type=int, default=250_000, metavar="N",
                   help="random subsample used for training (default: %(default)s)")
    p.add_argument("--cv-folds", type=int, default=3, help="cross-validation folds (default: %(default)s)")
    p.add_argument("--max-iterations", type=int, default=5, help="IABC iterations at most (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    p.add_argument("--workers", type=int, default=1, help="parallel AutoML workers (default: %(default)s)")
    p.add_argument("--dask-scheduler", metavar="ADDRESS", default=None,
                   help="run Kernel 2 (AutoML) on this Dask scheduler, e.g. tcp://10.0.0.5:8786")
    p.add_argument("--residual", choices=["tls", "lls"], default="tls", help="Kernel 1 residual (default: tls)")
    p.add_argument("--loss", choices=["linear", "huber"], default="linear", help="Kernel 1 loss (default: linear)")
    p.add_argument("--method", choices=["trf", "lm"], default="trf", help="Kernel 1 solver (default: trf)")
    p.add_argument("--estimate-time-offset", action="store_true",
                   help="also solve the constant profile-stamp offset (s, tool position at stamp + offset; "
                        "--time-offset is the starting value); needs a path that reverses direction")
    p.add_argument("--out", type=Path, required=True, help="calibration directory to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing calibration directory")
    _add_input_args(p)

    # compensate --------------------------------------------------------------------
    p = sub.add_parser("compensate", help="write /iabc/points (workpiece frame) for a bag",
                       description="Apply a calibration to the profiles of a bag and write the "
                                   "compensated clouds, exactly as the compensation node publishes them.")
    p.add_argument("bag", type=Path)
    p.add_argument("--calibration", type=Path, required=True, help="calibration directory")
    p.add_argument("--out", type=Path, required=True, help="output bag")
    p.add_argument("--traditional", action="store_true",
                   help="iteration-0 hand-eye and no error model (the traditional method)")
    p.add_argument("--storage", choices=["sqlite3", "mcap"], default="mcap", help="output storage (default: mcap)")
    p.add_argument("--output-topic", default="/iabc/points")
    p.add_argument("--workpiece-frame", default="workpiece")
    p.add_argument("--normals", choices=["organised", "organised-2d", "open3d"], default=None,
                   help="normal estimation for the error model: 'organised' (default; profile grid + "
                        "separable 1-D geometric refits), 'organised-2d' (profile grid + 2-D "
                        "height-field refit: the same accuracy on the verification scans, ~1.4x the "
                        "time), 'open3d' (the paper's KD-tree path)")
    _add_threads_arg(p)
    p.add_argument("--exact-model", action="store_true",
                   help="predict with the error model itself instead of its tabulation (the default when the calibration directory has error_table.npz: multilinear interpolation on a 4-D grid, ~100x faster; see docs/PERFORMANCE.md for its error vs the model)")
    p.add_argument("--overwrite", action="store_true")
    _add_input_args(p)

    # verify ------------------------------------------------------------------------
    p = sub.add_parser("verify", help="fit a reference artifact: size deviation and form RMSE",
                       description="Compensate a verification scan with IABC and with the traditional "
                                   "hand-eye, fit the artifact geometrically, and print both.")
    p.add_argument("bag", type=Path)
    p.add_argument("--calibration", type=Path, required=True)
    p.add_argument("--artifact", required=True, metavar="KIND:SIZE",
                   help="sphere:R (radius), cylinder:D (diameter) or step:H (height), metres")
    p.add_argument("--traditional", action="store_true", help="only the traditional method")
    _add_threads_arg(p)
    p.add_argument("--exact-model", action="store_true",
                   help="predict with the error model itself instead of its tabulation (the default when the calibration directory has error_table.npz: multilinear interpolation on a 4-D grid, ~100x faster; see docs/PERFORMANCE.md for its error vs the model)")
    p.add_argument("--box", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                   help="crop to this workpiece-frame box first, metres")
    p.add_argument("--json", type=Path, help="also write the results as JSON here")
    _add_input_args(p)

    # simulate ----------------------------------------------------------------------
    p = sub.add_parser("simulate", help="the synthetic cell: write simulated bags + truth.yaml",
                       description="Ray-cast the laser fan against the calibration sphere and the "
                                   "verification artifacts, apply an error field, noise and dropouts, "
                                   "and write rosbag2 files with a truth.yaml.")
    from .simulate import add_simulate_arguments

    add_simulate_arguments(p)

    # report ------------------------------------------------------------------------
    p = sub.add_parser("report", help="plots for a calibration directory (HTML + PNG)",
                       description="Write report.html (RMSE per iteration, leaderboard, residuals, "
                                   "coverage, PDP/ICE of the error model) for a calibration directory.")
    from . import quality as _quality
    from . import plan as _plan_cli

    _quality.add_report_arguments(p)
    p.set_defaults(func=_quality.cmd_report)

    p = sub.add_parser("coverage", help="how well a sphere scan covers x_s, d_SZ, alpha, beta",
                       description="Check a calibration scan's feature coverage before calibrating "
                                   "(exit 1 when it is too thin for a reliable error model).")
    _quality.add_coverage_arguments(p)
    p.set_defaults(func=_quality.cmd_coverage)

    p = sub.add_parser("plan-path", help="calibration path (paper Fig. 7) as waypoints and G-code",
                       description="Plan the sphere calibration path from the sensor range, the sphere "
                                   "and the hand-eye guess; write CSV/YAML waypoints (metres) and G-code.")
    _plan_cli.add_arguments(p)
    p.set_defaults(func=_plan_cli.run)

    # demo --------------------------------------------------------------------------
    p = sub.add_parser("demo", help="end to end on the bundled bags: calibrate, compensate, verify",
                       description="Calibrate on bags/ (manifest bags/demo.yaml), compensate every "
                                   "verification scan with the traditional method and with IABC, "
                                   "and print one comparison table.")
    p.add_argument("--bags", type=Path, default=None, help="folder with demo.yaml (default: the bundled bags/)")
    p.add_argument("--out", type=Path, default=Path("iabc_demo_output"),
                   help="where the calibration and the compensated bags go (default: %(default)s)")
    p.add_argument("--preset", choices=["fast", "paper"], default="fast")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--json", type=Path, help="also write the table as JSON here")

    # ROS helpers (rclpy) -------------------------------------------------------------
    try:
        from ..nodes.tools import add_ros_subcommands

        add_ros_subcommands(sub)
    except ImportError:
        pass
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not args.command:
        ap.print_help()
        return 2
    progress = _Progress(args.quiet)
    try:
        from . import commands

        handler = getattr(commands, f"cmd_{args.command.replace('-', '_')}", None)
        if handler is None and hasattr(args, "func"):
            handler = args.func
        if handler is None:
            ap.error(f"command {args.command!r} is not available")
        return int(handler(args, progress) or 0)
    except IabcError as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"iabc: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("iabc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
