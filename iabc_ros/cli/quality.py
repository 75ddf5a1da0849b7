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
from ..app.settings import InputSettings, values_from_args
from ..calibration.calibfile import load_calibration
from ..core.errors import IabcError
from ..core.fsutil import atomic_path, atomic_write_text
from ..quality.coverage import CoverageConfig, check_coverage, plot_coverage
from ..quality.report import write_report

__all__ = [
    "cmd_report",
    "coverage_config_from_args",
    "cmd_coverage",
]

Progress = Callable[[str, float, str], None]


# --------------------------------------------------------------------------------------
# iabc report DIR
# --------------------------------------------------------------------------------------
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
    inputs = InputSettings.from_values(values_from_args(args, "coverage"))
    pts, _ = load_cell_points(args.bags, **inputs.load_kwargs(),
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
