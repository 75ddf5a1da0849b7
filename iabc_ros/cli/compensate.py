"""``iabc compensate``: write ``/iabc/points`` for a bag, exactly as the compensation node
publishes it."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from ..app.compensate import compensate_cell_points
from ..app.inputs import load_cell_points
from ..app.settings import CompensationSettings, input_kwargs, values_from_args
from ..calibration.calibfile import load_calibration
from ..core.errors import IabcError
from ..core.types import CellPoints
from ..io.bag import write_points_bag
from ..io.cloud import output_clouds

__all__ = ["cmd_compensate", "compensate_bag"]


M = 1000.0  # metres -> mm


def compensate_bag(bag: Path, calibration: Any, *, traditional: bool, input_kwargs: dict,
                   normals: str | None = None, progress: Any = None, exact_model: bool = False,
                   threads: int = 1, use_error_model: bool = True) -> tuple[CellPoints, np.ndarray]:
    """(CellPoints, (N, 3) mm points) of a bag compensated with a calibration."""
    points, _ = load_cell_points([bag], progress=getattr(progress, "bag", None), **input_kwargs)
    P = compensate_cell_points(points, calibration, traditional=traditional, normals=normals,
                               exact_model=exact_model, threads=threads,
                               use_error_model=use_error_model)
    return points, P


def cmd_compensate(args: argparse.Namespace, progress: Any = None) -> int:
    if Path(args.out).exists() and not args.overwrite:
        raise IabcError(f"{args.out} exists; choose another --out or pass --overwrite")
    comp = CompensationSettings.from_values(values_from_args(args, "compensate"))
    cal = load_calibration(comp.calibration, load_model="lazy" if not comp.traditional else False)
    points, P = compensate_bag(args.bag, cal, traditional=comp.traditional,
                               input_kwargs=input_kwargs(args, cal), normals=comp.normals,
                               progress=progress, exact_model=comp.exact_model,
                               threads=comp.threads, use_error_model=comp.use_error_model)
    scan = points.scan
    clouds = ((h, w, xyz) for _, h, w, xyz in output_clouds(scan, P))
    n = write_points_bag(args.out, scan.stamp_ns, clouds, topic=comp.output_topic,
                         frame_id=comp.workpiece_frame, storage=args.storage, overwrite=args.overwrite)
    print(f"{args.out}: {n} clouds on {comp.output_topic} (frame {comp.workpiece_frame}); "
          f"{points.summary()}")
    return 0


