"""``iabc report`` and ``iabc coverage``: the quality layer's command line (argparse + handlers).

Owns the arguments of both subcommands (:func:`add_report_arguments`,
:func:`add_coverage_arguments`, lengths in metres) and their handlers (:func:`cmd_report`,
:func:`cmd_coverage`: bags in, files and a few lines out). The work itself is in
:mod:`iabc_ros.quality.report` and :mod:`iabc_ros.quality.coverage`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..app.inputs import load_cell_points
from ..calibration.calibfile import load_calibration
from ..core.errors import IabcError
from ..core.fsutil import atomic_path, atomic_write_text
from ..quality.coverage import CoverageConfig, check_coverage, plot_coverage
from ..quality.report import write_report

__all__ = [
    "add_report_arguments",
    "cmd_report",
    "add_coverage_arguments",
    "coverage_config_from_args",
    "cmd_coverage",
]

Progress = Callable[[str, float, str], None]


# --------------------------------------------------------------------------------------
# iabc report DIR
# --------------------------------------------------------------------------------------
def add_report_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``iabc report DIR``."""
    parser.add_argument("calibration", type=Path, metavar="DIR", help="calibration directory")
    parser.add_argument("--out", type=Path, default=None,
                        help="HTML file to write (default: DIR/report.html; PNGs in report/ beside it)")
    parser.add_argument("--top", type=int, default=10, help="leaderboard rows shown (default: %(default)s)")
    parser.add_argument("--no-pdp", action="store_true", help="skip the PDP / ICE plots")
    parser.add_argument("--pdp-samples", type=int, default=500,
                        help="rows sampled for the PDP / ICE plots (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="subsample seed (default: %(default)s)")
    g = parser.add_argument_group("recompute the residuals from bags (when DIR has no residuals.npz)")
    g.add_argument("--bags", type=Path, nargs="+", default=None, metavar="BAG",
                   help="the calibration bags; topics, axis names and time offset default to the "
                        "calibration's own")
    g.add_argument("--profile-topic", default=None)
    g.add_argument("--encoder-topic", default=None)
    g.add_argument("--axis-names", nargs=3, default=None, metavar=("X", "Y", "Z"))
    g.add_argument("--time-offset", type=float, default=None, metavar="S")
    return parser


def cmd_report(args: argparse.Namespace, progress: Progress | None = None) -> int:
    """``iabc report DIR``: prints the HTML path; 0 on success."""
    points = None
    if getattr(args, "bags", None):
        cal = load_calibration(args.calibration, load_model=False)
        src = cal.source
        points, _ = load_cell_points(
            args.bags, profile_topic=args.profile_topic or src.profile_topic,
            encoder_topic=args.encoder_topic or src.encoder_topic,
            axis_names=args.axis_names or src.axis_names,
            time_offset_s=cal.time_offset_s if args.time_offset is None else args.time_offset)
    path = write_report(args.calibration, points, out=args.out, top=args.top, pdp=not args.no_pdp,
                        pdp_samples=args.pdp_samples, seed=args.seed, progress=progress)
    print(path)
    return 0


# --------------------------------------------------------------------------------------
# iabc coverage BAG...
# --------------------------------------------------------------------------------------
def add_coverage_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``iabc coverage BAG... --sphere-radius R`` (metres, radians)."""
    parser.add_argument("bags", nargs="+", type=Path, help="rosbag2 sphere scans (directories or files)")
    parser.add_argument("--sphere-radius", type=float, required=True, metavar="R",
                        help="calibration sphere radius, metres (e.g. 0.0099969)")
    parser.add_argument("--sphere-center", type=float, nargs=3, default=[0.0, 0.0, 0.0],
                        metavar=("X", "Y", "Z"), help="sphere centre in the workpiece frame, m (default: origin)")
    parser.add_argument("--emitter-z", type=float, default=0.080, metavar="Z",
                        help="virtual emission point z_L, m (default: %(default)s, LJ-V7060)")
    g = parser.add_argument_group("bins and thresholds")
    g.add_argument("--fov-half-width", type=float, default=0.0075, metavar="M",
                   help="x_s bins over ±this, m (default: %(default)s)")
    g.add_argument("--measuring-range", type=float, nargs=2, default=[0.072, 0.088], metavar=("DMIN", "DMAX"),
                   help="d_SZ bins over this range, m (default: 0.072 0.088)")
    g.add_argument("--angle-range", type=float, default=1.0, metavar="RAD",
                   help="α, β bins over ±this (default: %(default)s)")
    g.add_argument("--bins", type=int, default=10, help="bins per axis (default: %(default)s)")
    g.add_argument("--min-count", type=int, default=20, help="points for a bin to count as occupied (default: %(default)s)")
    g.add_argument("--min-occupied", type=float, default=0.8,
                   help="fraction of occupied bins needed (default: %(default)s)")
    g.add_argument("--angle-extent", type=float, default=0.7, metavar="RAD",
                   help="α and β must reach ±this (default: %(default)s)")
    g = parser.add_argument_group("input topics and synchronisation")
    g.add_argument("--profile-topic", default="/lds/profile", help="(default: %(default)s)")
    g.add_argument("--encoder-topic", default="/axes/joint_states", help="(default: %(default)s)")
    g.add_argument("--axis-names", nargs=3, metavar=("X", "Y", "Z"), default=["x", "y", "z"],
                   help="joint names of the X, Y, Z axes (default: x y z)")
    g.add_argument("--time-offset", type=float, default=0.0, metavar="S",
                   help="seconds added to every profile stamp for the pose lookup (default: 0)")
    g.add_argument("--max-encoder-gap", type=float, default=0.02, metavar="S",
                   help="drop profiles across larger encoder gaps (default: %(default)s s)")
    g = parser.add_argument_group("output")
    g.add_argument("--json", type=Path, default=None, help="also write the report as JSON here")
    g.add_argument("--png", type=Path, default=None, help="also write the occupancy heat maps here")
    g.add_argument("--seed", type=int, default=0, help="subsample seed of the hand-eye solve (default: 0)")
    return parser


def coverage_config_from_args(args: argparse.Namespace) -> CoverageConfig:
    """The :class:`CoverageConfig` (mm, rad) of ``iabc coverage``'s arguments (m, rad)."""
    return CoverageConfig(fov_half_width=args.fov_half_width * 1e3,
                          d_sz_range=(args.measuring_range[0] * 1e3, args.measuring_range[1] * 1e3),
                          angle_range=args.angle_range, bins_xd=(args.bins, args.bins),
                          bins_ab=(args.bins, args.bins), min_count=args.min_count,
                          min_occupied=args.min_occupied, angle_extent=args.angle_extent)


def cmd_coverage(args: argparse.Namespace, progress: Progress | None = None) -> int:
    """``iabc coverage``: prints the verdict; exit 0 = ok, 1 = warn or fail."""
    prog = progress or (lambda *a, **k: None)
    if not 1e-4 < args.sphere_radius < 1.0:
        raise IabcError(f"--sphere-radius {args.sphere_radius} m looks wrong (metres expected, e.g. 0.0099969)")
    cfg = coverage_config_from_args(args)
    pts, _ = load_cell_points(args.bags, profile_topic=args.profile_topic, encoder_topic=args.encoder_topic,
                              axis_names=args.axis_names, time_offset_s=args.time_offset,
                              max_encoder_gap_s=args.max_encoder_gap,
                              progress=lambda d, t: prog("reading", d / max(t, 1), f"{d}/{t} messages"))
    prog("coverage", 0.0, pts.summary())
    rep = check_coverage(pts.x_s, pts.z_s, pts.tool_position, sphere_radius=args.sphere_radius * 1e3,
                         sphere_center=np.asarray(args.sphere_center) * 1e3, emitter_z=args.emitter_z * 1e3,
                         config=cfg, seed=args.seed)
    prog("coverage", 1.0, rep.verdict)
    print(rep.format())
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(rep.to_dict(), indent=1) + "\n")
    if args.png is not None:
        fig = plot_coverage(rep)
        fig.suptitle(f"calibration data coverage: {rep.verdict}")
        _save_fig(fig, args.png)
    return 0 if rep.verdict == "ok" else 1


def _save_fig(fig: Any, path: Path, dpi: int = 110) -> None:
    """``fig.savefig`` to ``path`` (PNG) atomically."""
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi)
