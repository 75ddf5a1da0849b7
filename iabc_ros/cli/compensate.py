"""``iabc compensate``: write ``/iabc/points`` for a bag, exactly as the compensation node
publishes it — in windows of profiles (:mod:`iabc_ros.app.replay`), so a bag of any length
runs in bounded memory; several bags each into their own output bag, a fleet of them on a
Dask cluster with ``--dask-scheduler``. A calibration with a ``rotary_axis`` section puts
every point into the turning workpiece frame W (the joint it names read from the bag's
JointState topic); without one nothing changes."""

from __future__ import annotations

import argparse
import signal
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..app.compensate import compensate_cell_points
from ..app.inputs import load_cell_points
from ..app.replay import DEFAULT_WINDOW_POINTS, ReplayOptions, compensate_bags
from ..app.rotary import load_rotary_axis
from ..app.settings import CompensationSettings, input_kwargs, values_from_args
from ..calibration.calibfile import load_calibration
from ..core.errors import IabcError
from ..core.types import CellPoints

__all__ = ["cmd_compensate", "compensate_bag", "replay_options", "sigterm_interrupts"]


M = 1000.0  # metres -> mm


def compensate_bag(bag: Path, calibration: Any, *, traditional: bool, input_kwargs: dict,
                   normals: str | None = None, progress: Any = None, exact_model: bool = False,
                   threads: int = 1, use_error_model: bool = True) -> tuple[CellPoints, np.ndarray]:
    """(CellPoints, (N, 3) mm points) of a bag compensated with a calibration, in memory."""
    points, _ = load_cell_points([bag], progress=getattr(progress, "bag", None), **input_kwargs)
    P = compensate_cell_points(points, calibration, traditional=traditional, normals=normals,
                               exact_model=exact_model, threads=threads,
                               use_error_model=use_error_model)
    return points, P


def replay_options(args: argparse.Namespace, command: str) -> ReplayOptions:
    """The replay of ``iabc compensate / verify``: the compensation settings, the workers,
    the Dask scheduler and the window."""
    values = values_from_args(args, command)
    comp = CompensationSettings.from_values(values)
    wp = getattr(args, "window_points", None)
    if wp is not None and wp < 0:
        raise IabcError(f"--window-points must be >= 0, got {wp}")
    if values["dask_scheduler"] and int(values["workers"]) != 1:
        raise IabcError("--workers and --dask-scheduler exclude each other: on a Dask cluster "
                        "the cluster's workers compute (dask worker --nworkers / --nthreads)")
    return ReplayOptions(traditional=comp.traditional, use_error_model=comp.use_error_model,
                         exact_model=comp.exact_model, normals=comp.normals, threads=comp.threads,
                         window_points=DEFAULT_WINDOW_POINTS if wp is None else int(wp),
                         workers=int(values["workers"]),
                         dask_scheduler=str(values["dask_scheduler"]) or None,
                         support_policy=comp.support_policy)


@contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt here (as Ctrl-C does), so that the temporary output
    and the spool are removed and the command exits 130 without an output bag."""
    def _term(signum, frame):  # noqa: ARG001
        raise KeyboardInterrupt

    try:
        old = signal.signal(signal.SIGTERM, _term)
    except ValueError:  # not the main thread (tests calling main() from a thread)
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _outputs(bags: list[Path], out: Path) -> list[tuple[Path, Path]]:
    if len(bags) == 1:
        return [(bags[0], out)]
    names = [(b.stem if b.is_file() else b.name) for b in bags]
    if len(set(names)) != len(names):
        raise IabcError("several input bags have the same name; compensate them one by one")
    return [(b, out / n) for b, n in zip(bags, names)]


def cmd_compensate(args: argparse.Namespace, progress: Any = None) -> int:
    bags = [Path(b) for b in (args.bag if isinstance(args.bag, list) else [args.bag])]
    pairs = _outputs(bags, Path(args.out))
    for _, out in pairs:
        if out.exists() and not args.overwrite:
            raise IabcError(f"{out} exists; choose another --out or pass --overwrite")
    opts = replay_options(args, "compensate")
    comp = CompensationSettings.from_values(values_from_args(args, "compensate"))
    cal = load_calibration(comp.calibration, load_model="lazy" if not comp.traditional else False)
    opts.rotary_axis = load_rotary_axis(comp.calibration)
    with sigterm_interrupts():
        done = compensate_bags(pairs, cal, options=opts, input_kwargs=input_kwargs(args, cal),
                               progress=progress, storage=args.storage, topic=comp.output_topic,
                               frame_id=comp.workpiece_frame, overwrite=args.overwrite)
    for out, n, summary in done:   # with a rotary axis the summary names W and the joint
        print(f"{out}: {n} clouds on {comp.output_topic} (frame {comp.workpiece_frame}); "
              f"{summary}")
    return 0
