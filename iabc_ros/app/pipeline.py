"""The offline/online pipeline shared by the CLI and the nodes (ROS-free).

bags / live buffers → :class:`CellPoints` (synchronised points, mm) → calibration or
compensation → output clouds (metres) in the layout of the input profiles.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from ..io.bag import BagReport, read_cell_bag
from ..core.errors import CalibrationError, SyncError
from ..core.sync import SyncResult, tool_positions
from ..core.types import EncoderTrack, HandEye, Scan

__all__ = [
    "CalibrationSettings",
    "CalibrationOutcome",
    "run_calibration",
    "save_outcome",
    "compensate_cell_points",
    "CellPoints",
    "synchronise",
    "load_cell_points",
    "output_clouds",
    "DEFAULT_MAX_ENCODER_GAP_S",
]

#: Largest allowed gap between the two encoder samples bracketing a profile stamp, s.
DEFAULT_MAX_ENCODER_GAP_S = 0.02


@dataclass
class CellPoints:
    """Synchronised measurement points of the profiles whose pose could be interpolated.

    Attributes:
        scan: the profiles kept (pose known), points in the sensor frame (mm).
        tool_position: (N, 3) p_T of each point's profile, mm.
        profile_position: (P, 3) p_T of each kept profile, mm.
        n_profiles_in: profiles before synchronisation.
        n_outside, n_gap: profiles dropped (outside the encoder record / across a gap).
        encoders: the encoder track the positions were interpolated from (kept so the
            time offset can be re-interpolated, ``timeoffset.PointMotion``); None if unknown.
    """

    scan: Scan
    tool_position: np.ndarray
    profile_position: np.ndarray
    n_profiles_in: int
    n_outside: int
    n_gap: int
    encoders: EncoderTrack | None = None

    @property
    def x_s(self) -> np.ndarray:
        return self.scan.x_s

    @property
    def z_s(self) -> np.ndarray:
        return self.scan.z_s

    @property
    def n_points(self) -> int:
        return self.scan.n_points

    @property
    def n_dropped(self) -> int:
        return self.n_outside + self.n_gap

    def summary(self) -> str:
        return (f"{self.scan.n_profiles} of {self.n_profiles_in} profiles synchronised "
                f"({self.n_outside} outside the encoder record, {self.n_gap} across encoder gaps), "
                f"{self.n_points} points")


def synchronise(scan: Scan, encoders: EncoderTrack, *, time_offset_s: float = 0.0,
                max_encoder_gap_s: float = DEFAULT_MAX_ENCODER_GAP_S) -> CellPoints:
    """Interpolate the tool position of every profile; drop (and count) the rest.

    ``time_offset_s`` is added to each profile stamp for the pose lookup only; the
    profile's own stamp is kept (the output clouds carry the input stamps).
    """
    sync: SyncResult = tool_positions(scan.stamp_ns, encoders, offset_s=time_offset_s,
                                      max_gap_s=max_encoder_gap_s)
    kept = scan.select_profiles(sync.ok)
    prof_pos = sync.position[sync.ok]
    tool = np.repeat(prof_pos, np.diff(kept.offsets), axis=0)
    return CellPoints(kept, tool, prof_pos, scan.n_profiles, int(sync.n_outside), int(sync.n_gap),
                      encoders=encoders)


def load_cell_points(
    bags: str | Path | Sequence[str | Path],
    *,
    profile_topic: str = "/lds/profile",
    encoder_topic: str = "/axes/joint_states",
    axis_names: Sequence[str] = ("x", "y", "z"),
    time_offset_s: float = 0.0,
    max_encoder_gap_s: float = DEFAULT_MAX_ENCODER_GAP_S,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[CellPoints, BagReport]:
    """Read bags and synchronise: the common first step of calibrate/compensate/verify."""
    scan, encoders, report = read_cell_bag(bags, profile_topic=profile_topic,
                                           encoder_topic=encoder_topic, axis_names=axis_names,
                                           time_offset_s=0.0, progress=progress)
    pts = synchronise(scan, encoders, time_offset_s=time_offset_s,
                      max_encoder_gap_s=max_encoder_gap_s)
    if pts.scan.n_profiles == 0:
        raise SyncError(
            f"no profile overlaps the encoder record ({pts.n_outside} outside, {pts.n_gap} in gaps "
            f"> {max_encoder_gap_s:g} s); check the encoder topic, the clocks and --time-offset"
        )
    if pts.n_points == 0:
        raise CalibrationError("the synchronised profiles contain no valid point")
    return pts, report


def output_clouds(scan: Scan, points_mm: np.ndarray) -> Iterator[tuple[int, int, int, np.ndarray]]:
    """Per-profile output clouds in the input layout.

    Args:
        scan: the profiles (their stamps, height × width and the pixel of every point).
        points_mm: (N, 3) output points in mm, NaN rows for dropped points.
    Yields:
        (stamp_ns, height, width, xyz (height*width, 3) float32 metres, NaN where invalid).
    """
    pts_m = (np.asarray(points_mm, dtype=np.float64) * 1e-3).astype(np.float32)
    for i in range(scan.n_profiles):
        h, w = int(scan.height[i]), int(scan.width[i])
        out = np.full((h * w, 3), np.nan, dtype=np.float32)
        a, b = scan.offsets[i], scan.offsets[i + 1]
        out[scan.pixel[a:b]] = pts_m[a:b]
        yield int(scan.stamp_ns[i]), h, w, out


# ----------------------------------------------------------------------------- calibration
@dataclass
class CalibrationSettings:
    """What a calibration run needs besides the points (library units: mm, rad).

    The node parameters and the ``iabc calibrate`` options map one to one onto these.
    """

    sphere_radius_mm: float
    sphere_center_mm: tuple = (0.0, 0.0, 0.0)
    emitter_z_mm: float = 80.0
    preset: str = "fast"
    #: Kernel-2 search: 'auto' (the preset's default: halving), 'exhaustive', 'halving'
    search: str = "auto"
    #: Kernel-2 candidates of IABC iterations >= 2: 'auto' (the preset's default: 'finalists'
    #: for paper, 'all' for fast), 'all', 'finalists' (``iabc.IabcConfig.later_candidates``)
    later_candidates: str = "auto"
    #: at most this many finalists carried into the later iterations (None = all)
    max_carried: int | None = None
    max_points: int = 250_000
    cv_folds: int = 3
    max_iterations: int = 5
    seed: int = 0
    workers: int = 1
    dask_scheduler: str | None = None
    residual: str = "tls"
    loss: str = "linear"
    method: str = "trf"
    time_offset_s: float = 0.0
    estimate_time_offset: bool = False
    policy: str = "clip"
    max_angle: float | None = None
    #: an iteration must lower the sphere RMSE by this fraction for IABC to go on (the
    #: paper stops when the RMSE rises; gains after the first iteration are < 1 % here)
    min_improvement: float = 0.01
    #: tabulate the error model on a 4-D grid after calibration (the fast compensation
    #: path, :mod:`iabc_ros.calibration.modeltable`); None = the default grid
    tabulate: bool = True
    table_shape: tuple | None = None

    def validate(self) -> None:
        """Raise CalibrationError with a one-line reason for an impossible setting."""
        if not np.isfinite(self.sphere_radius_mm) or self.sphere_radius_mm <= 0:
            raise CalibrationError(f"sphere radius must be positive, got {self.sphere_radius_mm / 1000:g} m")
        if self.sphere_radius_mm > 500:
            raise CalibrationError(
                f"sphere radius {self.sphere_radius_mm / 1000:g} m is implausible: give metres, not millimetres")
        if self.preset not in ("fast", "paper"):
            raise CalibrationError(f"unknown preset {self.preset!r}: use fast or paper")
        from ..calibration.automl import SEARCH_MODES

        if self.search not in SEARCH_MODES:
            raise CalibrationError(f"unknown search {self.search!r}: use {', '.join(SEARCH_MODES)}")
        if self.later_candidates not in ("auto", "all", "finalists"):
            raise CalibrationError(f"unknown later_candidates {self.later_candidates!r}: use auto, all or finalists")
        if self.max_carried is not None and self.max_carried < 1:
            raise CalibrationError(f"max_carried must be at least 1, got {self.max_carried}")
        if self.max_points < 1000:
            raise CalibrationError(f"max_points must be at least 1000, got {self.max_points}")
        if self.cv_folds < 2:
            raise CalibrationError(f"cv_folds must be at least 2, got {self.cv_folds}")
        if self.max_iterations < 0:
            raise CalibrationError("max_iterations must be >= 0")
        if self.workers < 1 and self.workers != -1:
            raise CalibrationError("workers must be >= 1 (or -1 for all cores)")
        if not 1.0 <= self.emitter_z_mm <= 10_000.0:
            raise CalibrationError(f"emitter_z {self.emitter_z_mm / 1000:g} m is implausible (metres expected)")


@dataclass
class CalibrationOutcome:
    """A finished calibration: the file-ready Calibration, the raw IABC result, a summary."""

    calibration: object  # calibfile.Calibration
    result: object  # iabc.IabcResult
    summary: dict


def _he_summary(he: HandEye, std=None) -> dict:
    from ..core.geometry import matrix_to_quaternion_xyzw

    d = {"translation_m": [float(v) * 1e-3 for v in he.translation],
         "euler_xyz_rad": [float(v) for v in he.angles],
         "quaternion_xyzw": [float(v) for v in matrix_to_quaternion_xyzw(he.rotation)]}
    if std is not None:
        d["std_translation_m"] = [float(v) * 1e-3 for v in np.asarray(std)[:3]]
        d["std_euler_xyz_rad"] = [float(v) for v in np.asarray(std)[3:6]]
    return d


def run_calibration(points: CellPoints, settings: CalibrationSettings, *, progress=None,
                    cancel=None, source: dict | None = None) -> CalibrationOutcome:
    """IABC on synchronised sphere-scan points → a Calibration ready to save.

    Args:
        points: from :func:`synchronise` / :func:`load_cell_points`.
        settings: radius, centre, emitter, AutoML options (mm).
        progress: ``progress(stage, fraction, message)``.
        cancel: ``threading.Event``; set → :class:`~iabc_ros.core.errors.Cancelled`.
        source: optional {bags, profile_topic, encoder_topic, axis_names} for the YAML.
    """
    from ..calibration import calibfile
    from ..calibration.iabc import IabcConfig, run_iabc

    settings.validate()
    cfg = IabcConfig(
        radius=float(settings.sphere_radius_mm), center=tuple(float(v) for v in settings.sphere_center_mm),
        z_l=float(settings.emitter_z_mm), preset=settings.preset, search=settings.search,
        max_points=int(settings.max_points),
        cv_folds=int(settings.cv_folds), max_iterations=int(settings.max_iterations), seed=int(settings.seed),
        workers=int(settings.workers), residual=settings.residual, loss=settings.loss, method=settings.method,
        min_improvement=float(settings.min_improvement),
        estimate_time_offset=bool(settings.estimate_time_offset), time_offset_s=float(settings.time_offset_s),
        later_candidates=settings.later_candidates,
        max_carried=None if settings.max_carried is None else int(settings.max_carried),
    )
    automl = None
    if settings.dask_scheduler:
        automl = _dask_automl(settings.dask_scheduler)
    motion = None
    if settings.estimate_time_offset:
        if points.encoders is None:
            raise CalibrationError("estimate_time_offset needs the encoder track (use synchronise())")
        from ..calibration.timeoffset import PointMotion

        motion = PointMotion.from_scan(points.scan, points.encoders)
    res = run_iabc(points.x_s, points.z_s, points.tool_position, cfg, progress=progress, cancel=cancel,
                   automl=automl, positions_at=motion)

    def std_he(std):
        std = np.asarray(std, dtype=float)
        return HandEye(std[:3], std[3:6])

    iters = [
        calibfile.IterationRecord(
            iteration=r.iteration, rmse=float(r.rmse), hand_eye=r.hand_eye, model_name=r.best_model,
            cv_rmse=r.cv_rmse, n_points=int(r.n_train) or None,
            time_s=float(sum(r.times.values())) if r.times else None,
            note=r.reason or "", extra={"ill_conditioned": bool(r.ill_conditioned),
                                        "kernel1_rmse_m": float(r.kernel1_rmse) * 1e-3,
                                        "time_offset_s": float(r.time_offset_s),
                                        "time_offset_std_s": r.time_offset_std_s,
                                        "kernel2": r.kernel2},
        )
        for r in res.iterations
    ]
    model_info = None
    if res.error_model is not None:
        fr = np.asarray(res.feature_ranges, dtype=float)
        family = next((row.get("family", "") for row in res.leaderboard
                       if row.get("name") == res.best_model_name), "")
        params = next((row.get("params", {}) for row in res.leaderboard
                       if row.get("name") == res.best_model_name), {})
        model_info = calibfile.ErrorModelInfo(
            kind=family or "unknown", name=res.best_model_name or "",
            trained_ranges={n: (float(fr[i, 0]), float(fr[i, 1])) for i, n in enumerate(calibfile.FEATURE_NAMES)},
            policy=settings.policy, max_angle=settings.max_angle, params=params,
        )
    src = source or {}
    best = res.iterations[res.best_iteration]
    table = None
    if res.error_model is not None and settings.tabulate:
        table = _tabulate(res, points, settings, progress)
    cal = calibfile.Calibration(
        hand_eye=res.hand_eye, traditional=res.traditional.hand_eye,
        sphere_radius=settings.sphere_radius_mm, sphere_center=np.asarray(settings.sphere_center_mm, float),
        emitter_z=settings.emitter_z_mm,
        hand_eye_std=std_he(best.std_errors), traditional_std=std_he(res.iterations[0].std_errors),
        rmse_traditional=float(res.rmse_traditional), rmse_final=float(res.rmse_final),
        iterations=iters, time_offset_s=float(res.time_offset_s),
        source=calibfile.SourceInfo(
            bags=[str(b) for b in src.get("bags", [])],
            bag_metadata_sha256=[calibfile.bag_metadata_sha256(b) for b in src.get("bags", [])],
            profile_topic=src.get("profile_topic", "/lds/profile"),
            encoder_topic=src.get("encoder_topic", "/axes/joint_states"),
            axis_names=list(src.get("axis_names", ["x", "y", "z"])),
            n_profiles=int(points.scan.n_profiles), n_points=int(points.n_points),
            extra={"profiles_dropped_outside": points.n_outside, "profiles_dropped_gap": points.n_gap,
                   "preset": settings.preset, "search": settings.search,
                   "later_candidates": settings.later_candidates, "max_carried": settings.max_carried,
                   "seed": settings.seed, "max_points": settings.max_points,
                   "cv_folds": settings.cv_folds, "stop_reason": res.stop_reason,
                   "time_offset": {"estimated": bool(res.time_offset_estimated),
                                   "requested": bool(settings.estimate_time_offset),
                                   "initial_s": float(settings.time_offset_s),
                                   "std_s": res.time_offset_std_s,
                                   "traditional_s": float(res.iterations[0].time_offset_s),
                                   "warning": res.time_offset_warning}},
        ),
        error_model=model_info, model=res.error_model, model_table=table,
    )
    summary = {
        "final": _he_summary(res.hand_eye, best.std_errors),
        "traditional": _he_summary(res.traditional.hand_eye, res.iterations[0].std_errors),
        "rmse_traditional_m": float(res.rmse_traditional) * 1e-3,
        "rmse_final_m": float(res.rmse_final) * 1e-3,
        "rmse_ratio": float(res.rmse_final / res.rmse_traditional) if res.rmse_traditional else None,
        "best_iteration": int(res.best_iteration),
        "best_model": res.best_model_name,
        "n_points": int(points.n_points),
        "n_points_used": int(res.n_points_used),
        "stop_reason": res.stop_reason,
        "time_s": float(res.time_s),
        "ill_conditioned": bool(res.iterations[0].ill_conditioned),
        "time_offset_s": float(res.time_offset_s),
        "time_offset_std_s": res.time_offset_std_s,
        "time_offset_estimated": bool(res.time_offset_estimated),
        "time_offset_warning": res.time_offset_warning,
    }
    return CalibrationOutcome(cal, res, summary)


def _tabulate(res, points: CellPoints, settings: CalibrationSettings, progress=None,
              max_check_points: int = 50_000):
    """Tabulate the winner over its trained ranges and measure the table against the model on
    the training features (the calibration points' Algorithm-1 features with the hand-eye the
    winner was trained with, a seeded subsample)."""
    from ..calibration.features import sphere_features_targets
    from ..calibration.modeltable import DEFAULT_SHAPE, tabulate_model, tabulation_error

    if progress is not None:
        progress("tabulate", 1.0, "tabulating the error model")
    t0 = time.perf_counter()
    table = tabulate_model(res.error_model, np.asarray(res.feature_ranges, dtype=float),
                           tuple(settings.table_shape or DEFAULT_SHAPE))
    t_build = time.perf_counter() - t0
    he_train = res.iterations[max(res.best_iteration - 1, 0)].hand_eye
    n = points.n_points
    rng = np.random.default_rng(settings.seed)
    idx = np.sort(rng.choice(n, size=min(n, max_check_points), replace=False))
    fs = sphere_features_targets(points.x_s[idx], points.z_s[idx], points.tool_position[idx],
                                 he_train, radius=settings.sphere_radius_mm,
                                 z_l=settings.emitter_z_mm,
                                 center=np.asarray(settings.sphere_center_mm, dtype=float))
    err = tabulation_error(table, res.error_model, fs.X[fs.valid])
    err["build_s"] = float(t_build)
    table.info["error"] = err
    return table


def _dask_automl(address: str):
    """Kernel 2 on a Dask cluster through joblib (candidates × folds as tasks)."""
    from functools import partial

    from ..calibration.automl import run_automl

    def automl(*args, **kw):
        try:
            import joblib
            from distributed import Client
        except ImportError as exc:  # pragma: no cover - optional dependency
            raise CalibrationError(f"dask_scheduler is set but dask.distributed is not installed ({exc})")
        try:
            client = Client(address, timeout="10s")
        except OSError as exc:
            raise CalibrationError(f"cannot reach the Dask scheduler {address}: {exc}") from None
        with client:
            n = max(1, sum(client.nthreads().values()))
            with joblib.parallel_backend("dask"):
                kw["n_jobs"] = n
                return run_automl(*args, **kw)

    return partial(automl)


def save_outcome(outcome: CalibrationOutcome, out_dir: str | Path, overwrite: bool = False) -> Path:
    """Write the calibration directory (atomic) with the leaderboard; returns its path."""
    from ..calibration import calibfile

    res = outcome.result
    return calibfile.save_calibration(out_dir, outcome.calibration, model=outcome.calibration.model,
                                      leaderboard=res.leaderboard or None, overwrite=overwrite)


# ----------------------------------------------------------------------------- compensation
def compensate_cell_points(points: CellPoints, calibration, *, traditional: bool = False,
                           normals: str | None = None, use_error_model: bool = True,
                           exact_model: bool = False, threads: int = 1) -> np.ndarray:
    """Algorithm 2 on synchronised points: (N, 3) workpiece-frame points in mm (NaN = dropped).

    ``traditional`` uses the iteration-0 hand-eye and no error model (the baseline);
    ``use_error_model=False`` keeps the final hand-eye but switches the model off.
    ``threads``: threads of the normals and the model lookup (the result does not depend on it).
    The error model is the calibration's tabulated model (``calibration.model_table``, the
    fast path) when there is one, unless ``exact_model`` asks for the model itself (a
    directory written without a table always uses the model itself).
    """
    from ..compensation.compensate import compensate_points

    he = calibration.hand_eye_for(traditional)
    model = None if (traditional or not use_error_model) else calibration.model
    table = getattr(calibration, "model_table", None)
    if model is not None and table is not None and not exact_model:
        model = table
    info = calibration.error_model
    ranges = None
    policy, max_angle = "clip", None
    if model is not None and info is not None:
        from ..calibration.calibfile import FEATURE_NAMES

        if info.trained_ranges:
            ranges = np.array([info.trained_ranges[n] for n in FEATURE_NAMES], dtype=float)
        policy = info.policy or "clip"
        max_angle = info.max_angle
    kw = {}
    if normals:
        kw["normals"] = normals
    res = compensate_points(points.x_s, points.z_s, points.tool_position, points.scan.profile_index(),
                            points.scan.pixel, he, model, z_l=calibration.emitter_z,
                            feature_ranges=ranges, policy=policy, max_angle=max_angle,
                            threads=threads, **kw)
    return res.P_W
