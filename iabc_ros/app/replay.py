"""Offline replay of a bag in bounded memory: ``iabc compensate`` and ``iabc verify`` of any
length, in windows of profiles, over worker processes or a Dask cluster.

:func:`compensate_bag` reads the bag once (:func:`iabc_ros.app.scanplan.plan_scan`: every
check of the in-memory path; the points spooled to disk beyond one window), cuts the kept
profiles into windows of about ``window_points`` points, compensates each window with the
normals' context profiles on each side and the whole scan's normal statistics
(:func:`~iabc_ros.app.scanplan.scan_normal_stats`) through
:func:`iabc_ros.app.compensate.compensate_cell_points`, builds its clouds with
:func:`iabc_ros.io.cloud.scatter_clouds` and writes them as they come, in order, to a
temporary bag renamed into place at the end. The output equals the in-memory path's
(load, compensate the whole scan, write) byte for byte. A scan that fits in one window is
the in-memory path itself (no spool, no statistics pass). Estimators that see the whole
scan at once (``normals='open3d'``, ``'organised-2d'``) and a machine without Numba get one
window. Above the normals' dense-grid limit (20 M grid cells, ~25 k profiles of 800 px) the
in-memory normals switch to their gather path; the windows keep the dense one (what every
shorter bag gets).

:func:`replay_points` is ``iabc verify``'s compensation in the same windows, one method at
a time: only the compensated points a selection keeps (the artifact's: finite, inside
``--box``) are kept for the fit, 24 bytes per point.

Windows run in this process, in ``workers`` forked processes or as tasks of a Dask cluster
(:func:`iabc_ros.app.distribute.ordered_map`; the spool must then be on a filesystem the
workers share; ``dask_scheduler`` wins over ``workers``, the command line refuses both);
:func:`compensate_bags` sends a fleet of bags to a Dask cluster as one task per bag, staged
beside the outputs and renamed into place in order.

With a rotary axis (``ReplayOptions.rotary_axis``, the calibration's ``rotary_axis``
section: :func:`iabc_ros.app.rotary.load_rotary_axis`) every point goes into the turning
workpiece frame W: the joint is read from the bag's JointState topic
(:func:`iabc_ros.io.rotary.read_rotary_track`), θ interpolated at each profile's stamp with
the job's time offset (profiles without one are dropped, as the axes drop theirs), and each
window compensated by :func:`iabc_ros.app.rotary.compensate_cell_points_turning`. Its
normals run block by block of table angle with each block's own statistics, so the windows
start only where the blocks of the whole scan restart
(:func:`iabc_ros.app.rotary.turning_window_spans`) and need no statistics pass: the output
again equals the in-memory path's (load, θ at the profiles, compensate the whole scan in W).
"""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..compensation import compensate_jit as _cjit
from ..compensation.compensate import warm_up_kernels as _warm_compensation
from ..core.errors import CalibrationError, IabcError
from ..io.bagwrite import PointsBagWriter, XyzCloudEncoder
from ..io.cloud import scatter_clouds
from ..io.cloud import warm_up_kernels as _warm_clouds
from ..live.stream import default_context_profiles
from ..calibration.support import SupportStats
from ..core.rotary import RotaryAxis
from ..core.sync import DEFAULT_MAX_ENCODER_GAP_S
from ..io.rotary import RotaryJointError, read_rotary_track, rotary_at_profiles
from .compensate import compensate_cell_points
from .distribute import ordered_map, resolve_workers
from .rotary import compensate_cell_points_turning, turning_window_spans
from .scanplan import ScanPlan, plan_scan, scan_normal_stats, window_spans

__all__ = ["DEFAULT_WINDOW_POINTS", "ReplayOptions", "ReplayResult", "compensate_bag",
           "compensate_bags", "replay_points"]

#: points per window: ~0.3 GB peak RSS (docs/PERFORMANCE.md, 2026-12-20: 100 k 0.30 GB, 250 k
#: 0.31, 500 k 0.37, 1 M 0.50 GB on 12.6 M points; the CPU time is the same)
DEFAULT_WINDOW_POINTS = 250_000


@dataclass
class ReplayOptions:
    """How a replay compensates and runs (library units)."""

    traditional: bool = False
    use_error_model: bool = True
    exact_model: bool = False
    normals: str | None = None
    threads: int = 2
    window_points: int = DEFAULT_WINDOW_POINTS    # 0 = the whole scan in one window
    workers: int = 1
    dask_scheduler: str | None = None             # set: the windows / bags go there, not to workers
    spool_dir: str | Path | None = None           # None: beside the output
    support_policy: str | None = None             # None: the calibration's
    rotary_axis: RotaryAxis | None = None         # set: the points in the turning frame W

    def compensate_kwargs(self, traditional: bool | None = None) -> dict:
        t = self.traditional if traditional is None else traditional
        return dict(traditional=t, use_error_model=self.use_error_model,
                    exact_model=self.exact_model, normals=self.normals,
                    support_policy=self.support_policy)


@dataclass
class ReplayResult:
    """What a replay did: counts, its summary line, seconds (and CPU seconds) per stage."""

    n_clouds: int
    n_points: int
    n_windows: int
    summary: str
    report: Any
    stats: dict | None = None
    times: dict = field(default_factory=dict)
    #: points outside the model's feature support and what the policy did (None: no support)
    support: SupportStats | None = None


@dataclass
class _Job:
    """What a window needs (inherited by forked workers, scattered to Dask workers)."""

    plan: ScanPlan
    calibration: Any
    kwargs: dict
    threads: int
    normal_options: dict | None
    context: int
    frame_id: str = "workpiece"
    box: Callable | None = None       # replay_points' selection
    axis: RotaryAxis | None = None    # a rotary axis: the points in W ...
    theta: np.ndarray | None = None   # ... at these (P,) table angles of the kept profiles


def _uses_normals(calibration: Any, kwargs: dict) -> bool:
    if kwargs["traditional"] or not kwargs["use_error_model"]:
        return False
    return (getattr(calibration, "model_table", None) is not None or calibration.model is not None
            or getattr(calibration, "model_loader", None) is not None)


def _window(job: _Job, span: tuple[int, int]):
    """CellPoints of the kept profiles [a, b) with their context, compensated: (points,
    P (mm), the window's first own profile, the support counts of its own profiles)."""
    a, b = span
    lo, hi = max(0, a - job.context), min(job.plan.n_profiles, b + job.context)
    pts = job.plan.cell_points(lo, hi)
    st = SupportStats()
    if job.axis is not None:
        P = compensate_cell_points_turning(pts, job.theta[lo:hi], job.calibration, job.axis,
                                           threads=job.threads, stats=st,
                                           count_profiles=(a - lo, b - lo), **job.kwargs)
    else:
        P = compensate_cell_points(pts, job.calibration, threads=job.threads,
                                   normal_options=job.normal_options, stats=st,
                                   count_profiles=(a - lo, b - lo), **job.kwargs)
    return pts, P, a - lo, st


def _window_clouds(job: _Job, span: tuple[int, int]) -> tuple:
    """The output clouds of the kept profiles [a, b) as arrays: (stamps, heights, widths,
    xyz float32, cloud starts, dense, points) — what ``encode_block`` takes, and what a Dask
    task sends back (a few buffers; a list of thousands of messages costs Dask ~0.25 s of
    serialisation per 250 k-point window, one frame per message)."""
    pts, P, first, st = _window(job, span)
    a, b = span
    sizes = job.plan.height[a:b].astype(np.int64) * job.plan.width[a:b]
    xyz, starts, n_valid = scatter_clouds(P, pts.scan.pixel, pts.scan.offsets,
                                          np.arange(first, first + b - a), sizes)
    return (job.plan.stamp[a:b], job.plan.height[a:b], job.plan.width[a:b], xyz, starts,
            n_valid == sizes, int(job.plan.offsets[b] - job.plan.offsets[a]), st)


def _compensate_window(job: _Job, span: tuple[int, int]) -> tuple[list, list, int]:
    """(stamps, serialised output clouds, points) of the kept profiles [a, b) (what a forked
    worker sends back: the parent only writes)."""
    stamps, heights, widths, xyz, starts, dense, npts, st = _window_clouds(job, span)
    blobs = XyzCloudEncoder(job.frame_id).encode_block(stamps, heights, widths, xyz, starts,
                                                       dense)
    return stamps.tolist(), blobs, npts, st


def _points_window(job: _Job, span: tuple[int, int]) -> tuple[np.ndarray, SupportStats]:
    """The compensated points of [a, b) (mm) that ``job.box`` selects (all), in order, and
    the support counts of the window's own profiles."""
    pts, P, first, st = _window(job, span)
    a, b = span
    off = pts.scan.offsets
    P = P[int(off[first]):int(off[first + b - a])]
    return (P if job.box is None else P[job.box(P)]), st


def _support_or_none(calibration: Any, kwargs: dict, counts: SupportStats) -> SupportStats | None:
    """``counts`` when the run compensated with an error model that has a feature support."""
    if getattr(calibration, "support", None) is None or not _uses_normals(calibration, kwargs):
        return None
    return counts


def _prefetch_kernels(normals: bool) -> threading.Thread | None:
    """Load the compiled kernels a replay uses from Numba's cache (~0.6 s of CPU, mostly
    Numba's own start-up) in a thread while the bag is read, instead of at the first window;
    the thread is joined before any worker is forked."""
    if not _cjit.AVAILABLE:
        return None

    def run() -> None:
        try:
            if normals:
                _warm_compensation()
            else:
                n = 2
                _cjit.forward(np.zeros(n), np.zeros(n), np.zeros((n, 3)), np.zeros(3),
                              np.eye(3), np.empty((n, 3)))
            _warm_clouds()
        except Exception:  # pragma: no cover - the windows load them anyway
            pass

    th = threading.Thread(target=run, name="iabc-kernels", daemon=True)
    th.start()
    return th


@dataclass
class _Turning:
    """The rotary axis of a replay and the table angle of each kept profile."""

    axis: RotaryAxis
    theta: np.ndarray
    n_dropped: int = 0      # profiles without a table angle (outside the joint's record)

    def summary(self) -> str:
        return (f"in the turning workpiece frame W of rotary joint '{self.axis.joint}'"
                + (f" ({self.n_dropped} profiles without a table angle dropped)"
                   if self.n_dropped else ""))


def _with_angles(plan: ScanPlan, bag: Any, axis: RotaryAxis,
                 input_kwargs: dict) -> tuple[ScanPlan, _Turning]:
    """The plan's profiles that have a table angle and their angles: the rotary joint of the
    bag's JointState topic at each profile's stamp + the time offset, interpolated and
    dropped as :func:`iabc_ros.app.rotary.rotary_for_points` does."""
    from dataclasses import replace

    bags = list(bag) if isinstance(bag, (list, tuple)) else [bag]
    track = read_rotary_track(bags, axis.joint,
                              input_kwargs.get("encoder_topic", "/axes/joint_states"))
    th, ok = rotary_at_profiles(plan.stamp, track,
                                offset_s=float(input_kwargs.get("time_offset_s", 0.0)),
                                max_gap_s=float(input_kwargs.get("max_encoder_gap_s",
                                                                 DEFAULT_MAX_ENCODER_GAP_S)))
    n_drop = int(np.count_nonzero(~ok))
    if n_drop:
        count = plan.count[ok]
        offsets = np.zeros(count.shape[0] + 1, np.int64)
        np.cumsum(count, out=offsets[1:])
        plan = replace(plan, orig=plan.orig[ok], stamp=plan.stamp[ok], height=plan.height[ok],
                       width=plan.width[ok], count=count, offsets=offsets,
                       position=plan.position[ok])
        if plan.n_profiles == 0:
            raise RotaryJointError(f"no profile lies inside the record of the rotary joint "
                                   f"'{axis.joint}' on {track.topic}")
        if plan.n_points == 0:
            raise CalibrationError("the profiles with a table angle contain no valid point")
    return plan, _Turning(axis, th[ok], n_drop)


def _prepare(bag: Any, calibration: Any, opts: ReplayOptions, input_kwargs: dict,
             spool_base: Path, progress: Any, times: dict, traditional_only: bool = False):
    """Read the bag (and the rotary joint), plan its windows, compute the normal statistics
    when needed."""
    t0, c0 = time.perf_counter(), time.process_time()
    wp = int(opts.window_points)
    kw = opts.compensate_kwargs()
    kernels = _prefetch_kernels(not traditional_only and _uses_normals(calibration, kw)
                                and opts.normals in (None, "organised"))
    one_window = (wp <= 0 or (opts.normals not in (None, "organised") and not traditional_only
                              and _uses_normals(calibration, kw)))
    memory = 2**62 if one_window else wp
    sdir = None
    if not one_window:
        sdir = Path(tempfile.mkdtemp(prefix=f".{spool_base.name}.", suffix=".spool",
                                     dir=spool_base.parent))
    turning = None
    try:
        plan = plan_scan(bag, spool_dir=sdir, memory_points=memory,
                         progress=getattr(progress, "bag", None), **input_kwargs)
        if opts.rotary_axis is not None:
            try:
                plan, turning = _with_angles(plan, bag, opts.rotary_axis, input_kwargs)
            except BaseException:
                plan.spool.close()
                raise
    except BaseException:
        if sdir is not None:
            shutil.rmtree(sdir, ignore_errors=True)
        if kernels is not None:
            kernels.join()
        raise
    times["read_s"], times["read_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
    t1, c1 = time.perf_counter(), time.process_time()
    normals_needed = not traditional_only and _uses_normals(calibration, kw)
    if kw["exact_model"] or (normals_needed and getattr(calibration, "model_table", None) is None):
        if hasattr(calibration, "get_model"):
            calibration.get_model()        # once here, not in every worker
    if one_window or plan.n_points <= wp or (normals_needed and not _cjit.AVAILABLE):
        spans = [(0, plan.n_profiles)]
    elif turning is not None and normals_needed:
        # windows where the normals' blocks of table angle restart (module docstring)
        spans = turning_window_spans(turning.theta, plan.count, wp, default_context_profiles())
    else:
        context = default_context_profiles() if normals_needed else 0
        spans = window_spans(plan, wp, context=context)
    stats = nopts = None
    if normals_needed and len(spans) > 1 and turning is None:
        stats = scan_normal_stats(plan, calibration.hand_eye, calibration.emitter_z,
                                  half_window_profiles=default_context_profiles(),
                                  chunk_points=max(wp, 100_000))
        nopts = {"max_distance": stats["max_distance"],
                 "scan_stats": {"origin": stats["origin"], "view_mean": stats["view_mean"]}}
    if kernels is not None:
        kernels.join()
    times["plan_s"], times["plan_cpu_s"] = time.perf_counter() - t1, time.process_time() - c1
    return plan, spans, stats, nopts, sdir, turning


def _context(calibration: Any, kwargs: dict, spans: list, nopts: dict | None,
             turning: _Turning | None) -> int:
    """The context profiles a window takes on each side: the normals' (windowed, with an
    error model), else none."""
    if nopts or (turning is not None and len(spans) > 1 and _uses_normals(calibration, kwargs)):
        return default_context_profiles()
    return 0


def _threads(opts: ReplayOptions) -> int:
    many = resolve_workers(opts.workers) > 1 or bool(opts.dask_scheduler)
    return 1 if many else max(int(opts.threads), 1)


def compensate_bag(bag: Any, calibration: Any, out: str | Path, *,
                   options: ReplayOptions | None = None, input_kwargs: dict | None = None,
                   storage: str = "mcap", topic: str = "/iabc/points",
                   frame_id: str = "workpiece", overwrite: bool = False,
                   progress: Any = None) -> ReplayResult:
    """``iabc compensate`` of ``bag`` (a path or a list of them, read as one scan) into the
    bag ``out``, in bounded memory (module docstring). An exception or KeyboardInterrupt
    leaves neither ``out`` nor a temporary directory behind."""
    opts = options or ReplayOptions()
    out = Path(out)
    if out.exists() and not overwrite:
        raise IabcError(f"{out} exists; choose another --out or pass --overwrite")
    times: dict = {}
    t0 = time.perf_counter()
    base = Path(opts.spool_dir) / out.name if opts.spool_dir else out
    base.parent.mkdir(parents=True, exist_ok=True)
    plan = None
    sdir = None
    try:
        plan, spans, stats, nopts, sdir, turning = _prepare(bag, calibration, opts,
                                                            input_kwargs or {}, base, progress,
                                                            times)
        kw = opts.compensate_kwargs()
        job = _Job(plan, calibration, kw, _threads(opts), nopts,
                   _context(calibration, kw, spans, nopts, turning), frame_id,
                   axis=None if turning is None else turning.axis,
                   theta=None if turning is None else turning.theta)
        t2, c2 = time.perf_counter(), time.process_time()
        n_out = n_pts = 0
        t_write = 0.0
        support = SupportStats()
        with PointsBagWriter(out, topic=topic, frame_id=frame_id, storage=storage,
                             overwrite=overwrite) as writer:
            on_dask = bool(opts.dask_scheduler)
            with closing(ordered_map(_window_clouds if on_dask else _compensate_window, job,
                                     spans, workers=opts.workers,
                                     dask_scheduler=opts.dask_scheduler)) as results:
                for r in results:
                    tw = time.perf_counter()
                    if on_dask:        # the clouds' arrays: encoded here
                        writer.write_block(*r[:6])
                        n, npts = len(r[0]), r[6]
                    else:
                        writer.write(r[0], r[1])
                        n, npts = len(r[1]), r[2]
                    support.add(r[-1])
                    t_write += time.perf_counter() - tw
                    n_out += n
                    n_pts += npts
                    _progress(progress, "compensate", n_out, plan, n_pts, t2)
        times["compensate_write_s"] = time.perf_counter() - t2
        times["compensate_write_cpu_s"] = time.process_time() - c2
        times["write_s"] = t_write
        times["total_s"] = time.perf_counter() - t0
        summary = plan.summary() + ("" if turning is None else f"; {turning.summary()}")
        return ReplayResult(n_out, plan.n_points, len(spans), summary, plan.report,
                            stats, times, _support_or_none(calibration, job.kwargs, support))
    finally:
        if plan is not None:
            plan.spool.close()
        if sdir is not None:
            shutil.rmtree(sdir, ignore_errors=True)


def _progress(progress: Any, stage: str, done: int, plan: ScanPlan, n_pts: int,
              t_start: float, what: str = "") -> None:
    """``[t] stage  xx.x % k/P profiles, n points, r M points/s, ETA s``."""
    if progress is None:
        return
    el = time.perf_counter() - t_start
    rate = n_pts / el if el > 0 else 0.0
    eta = (plan.n_points - n_pts) / rate if rate > 0 else float("nan")
    progress(stage, n_pts / max(plan.n_points, 1),
             f"{what}{done}/{plan.n_profiles} profiles, {n_pts} points, "
             f"{rate / 1e6:.2f} M points/s, ETA {eta:.0f} s")


def replay_points(bag: Any, calibration: Any, methods: Sequence[str], *,
                  select: Callable[[np.ndarray], np.ndarray] | None = None,
                  input_kwargs: dict | None = None, options: ReplayOptions | None = None,
                  progress: Any = None, support: dict | None = None):
    """The bag compensated by each method (``'traditional'`` or anything else = the
    calibration's own), windowed (module docstring), one method after the other:
    yields (method, points (M, 3) mm) with only the points ``select(P) -> mask`` keeps (a
    module-level function or a partial of one: the workers get it too), in scan order —
    ``iabc verify``'s fits see the arrays the in-memory path gives them. ``support``: a dict
    that gets {method: SupportStats} (methods with an error model and a feature support)."""
    opts = options or ReplayOptions()
    times: dict = {}
    first = Path(bag if not isinstance(bag, (list, tuple)) else bag[0])
    base = (Path(opts.spool_dir) if opts.spool_dir else Path(tempfile.gettempdir())) / first.name
    plan = None
    sdir = None
    try:
        plan, spans, stats, nopts, sdir, turning = _prepare(
            bag, calibration, opts, input_kwargs or {}, base, progress, times,
            traditional_only=tuple(methods) == ("traditional",))
        for m in methods:
            trad = m == "traditional"
            kw = opts.compensate_kwargs(traditional=trad)
            job = _Job(plan, calibration, kw, _threads(opts), None if trad else nopts,
                       _context(calibration, kw, spans, None if trad else nopts, turning),
                       box=select, axis=None if turning is None else turning.axis,
                       theta=None if turning is None else turning.theta)
            t2 = time.perf_counter()
            parts, n_pts = [], 0
            with closing(ordered_map(_points_window, job, spans, workers=opts.workers,
                                     dask_scheduler=opts.dask_scheduler)) as results:
                counts = SupportStats()
                for (a, b), (P, st) in zip(spans, results):
                    parts.append(P)
                    counts.add(st)
                    n_pts += int(plan.offsets[b] - plan.offsets[a])
                    _progress(progress, "compensate", b, plan, n_pts, t2, f"{m}: ")
            P = np.concatenate(parts) if parts else np.zeros((0, 3))
            del parts
            found = _support_or_none(calibration, job.kwargs, counts)
            if support is not None and found is not None:
                support[m] = found
            yield m, P
    finally:
        if plan is not None:
            plan.spool.close()
        if sdir is not None:
            shutil.rmtree(sdir, ignore_errors=True)


@dataclass
class _FleetJob:
    calibration: Any
    options: ReplayOptions
    input_kwargs: dict
    out_kwargs: dict


#: in a fleet's staging directory while the run goes on (its tasks stop when it is gone)
_RUNNING = ".running"


class _FleetStopped(IabcError):
    """The fleet's staging directory is gone: the calling process stopped the run."""


class _StopWhenGone:
    """A fleet task's progress: raises :class:`_FleetStopped` at the next window (or bag
    read step) once the staging directory's mark is gone (looked at every 0.5 s)."""

    def __init__(self, mark: Path) -> None:
        self.mark, self._next = mark, 0.0

    def __call__(self, *_: Any) -> None:
        now = time.monotonic()
        if now >= self._next:
            self._next = now + 0.5
            if not self.mark.exists():
                raise _FleetStopped(f"stopped: {self.mark.parent} is gone")

    bag = __call__


def _compensate_one(job: _FleetJob, task: tuple[str, str]) -> tuple[str, int, str]:
    """A whole bag on a Dask worker: written into the fleet's staging directory (the caller
    renames it into place); nothing is left there if the run was stopped meanwhile."""
    bag, staged = task
    mark = Path(staged).parent / _RUNNING
    stop = _StopWhenGone(mark)
    stop()
    opts = ReplayOptions(**{**job.options.__dict__, "workers": 1, "dask_scheduler": None})
    try:
        r = compensate_bag(bag, job.calibration, staged, options=opts,
                           input_kwargs=job.input_kwargs, progress=stop,
                           **{**job.out_kwargs, "overwrite": False})
        if not mark.exists():
            raise _FleetStopped(f"stopped: {mark.parent} is gone")
    except BaseException:
        if not mark.exists():  # the caller removed the staging directory while this ran
            shutil.rmtree(staged, ignore_errors=True)
            try:               # the last task of the directory removes it (the writer or a
                Path(staged).parent.rmdir()    # spool may have made it again)
            except OSError:
                pass
        raise
    return staged, r.n_clouds, r.summary


def _commit(staged: Path, out: Path, overwrite: bool) -> None:
    """Rename a fleet task's output bag into place (beside it: same filesystem)."""
    if out.exists():
        if not overwrite:
            raise IabcError(f"{out} exists; choose another --out or pass --overwrite")
        old = staged.parent / f".{out.name}.old"
        out.replace(old)
        staged.replace(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        staged.replace(out)


def _fleet_on_dask(pairs: Sequence[tuple[Any, Any]], calibration: Any, opts: ReplayOptions,
                   input_kwargs: dict | None, progress: Callable | None,
                   out_kwargs: dict) -> list[tuple]:
    """One Dask task per bag (``compensate_bags``). The tasks write into a hidden staging
    directory beside their outputs, ``.iabc-fleet.*``; each output is renamed into place
    when its result is taken, in the pairs' order. An exception or KeyboardInterrupt here
    removes the staging directories: the tasks still running stop at their next window, a
    task that ends anyway leaves nothing, and only the bags taken before stay."""
    outs = [Path(o).resolve() for _, o in pairs]
    if len(set(outs)) != len(outs):
        raise IabcError("two bags have the same output bag")
    job = _FleetJob(calibration, opts, dict(input_kwargs or {}), dict(out_kwargs))
    stages: dict[Path, Path] = {}
    made: list[Path] = []          # output directories made here: removed again if empty
    results = None
    try:
        for o in outs:
            if o.parent not in stages:
                made += reversed([d for d in (o.parent, *o.parent.parents) if not d.exists()])
                o.parent.mkdir(parents=True, exist_ok=True)
                stages[o.parent] = Path(tempfile.mkdtemp(prefix=".iabc-fleet.", dir=o.parent))
                (stages[o.parent] / _RUNNING).touch()
        tasks = [(str(Path(b).resolve()), str(stages[o.parent] / o.name))
                 for (b, _), o in zip(pairs, outs)]
        results = ordered_map(_compensate_one, job, tasks, dask_scheduler=opts.dask_scheduler)
        res = []
        for k, (o, (staged, n, summary)) in enumerate(zip(outs, results), start=1):
            _commit(Path(staged), o, bool(out_kwargs.get("overwrite")))
            res.append((str(o), n, summary))
            if progress is not None:
                progress("compensate", k / len(tasks), f"{k}/{len(tasks)} bags: {o}")
        return res
    finally:
        if results is not None and hasattr(results, "close"):
            results.close()        # the client goes: the tasks not started are forgotten
        for s in stages.values():
            (s / _RUNNING).unlink(missing_ok=True)
            shutil.rmtree(s, ignore_errors=True)
        for d in reversed(made):
            try:
                d.rmdir()
            except OSError:
                pass


def compensate_bags(pairs: Sequence[tuple[Any, Any]], calibration: Any, *,
                    options: ReplayOptions | None = None, input_kwargs: dict | None = None,
                    progress: Callable | None = None, **out_kwargs: Any) -> list[tuple]:
    """Every (bag, out) pair compensated; [(out, clouds, summary)] in the pairs' order.

    On a Dask cluster (``options.dask_scheduler``) each bag is one task, run by a worker
    that reads the bag and writes its output itself (paths on a shared filesystem), at most
    two per worker thread submitted ahead; else the bags one after the other, each bag's
    windows over ``options.workers`` processes. Either way an exception or
    KeyboardInterrupt leaves the output bags finished before it and no other.
    """
    opts = options or ReplayOptions()
    for _, out in pairs:
        if Path(out).exists() and not out_kwargs.get("overwrite"):
            raise IabcError(f"{out} exists; choose another --out or pass --overwrite")
    if opts.dask_scheduler and len(pairs) > 1:
        return _fleet_on_dask(pairs, calibration, opts, input_kwargs, progress, out_kwargs)
    res = []
    for bag, out in pairs:
        r = compensate_bag(bag, calibration, out, options=opts, input_kwargs=input_kwargs,
                           progress=progress, **out_kwargs)
        res.append((str(out), r.n_clouds, r.summary
                    + ("" if r.support is None else f"; {r.support.summary()}")))
    return res
