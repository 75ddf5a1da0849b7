"""A calibration job: synchronised sphere-scan points → IABC → a calibration directory.

Shared by ``iabc calibrate`` and the calibration node: the same points and settings give the
same calibration, bit for bit. Kernel 2 runs locally or on a Dask cluster
(``dask_scheduler``).
"""

from __future__ import annotations

import os
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from datetime import datetime, timezone
from functools import partial
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from ..calibration import calibfile
from ..calibration.automl import run_automl
from ..calibration.features import FEATURE_NAMES, sphere_features_targets
from ..calibration.iabc import IabcConfig, run_iabc
from ..calibration.modeltable import (DEFAULT_SHAPE, UNSEEN_MIN_COUNT, fill_between_layers,
                                      fill_unseen_along_line,
                                      tabulate_model, tabulation_error)
from ..calibration.timeoffset import PointMotion
from ..core.errors import CalibrationError, Cancelled, IabcError
from ..core.geometry import matrix_to_quaternion_xyzw
from ..core.types import CellPoints, HandEye
from ..live.capture import EncoderStore, ProfileStore
from .inputs import capture_cell_points
from .settings import CalibrationSettings, InputSettings

__all__ = ["CalibrationOutcome", "run_calibration", "save_outcome", "CaptureJob",
           "calibrate_capture", "default_output_dir", "link_latest", "utc_stamp"]


@dataclass
class CalibrationOutcome:
    """A finished calibration: the file-ready Calibration, the raw IABC result, a summary."""

    calibration: object  # calibfile.Calibration
    result: object  # iabc.IabcResult
    summary: dict


def _he_summary(he: HandEye, std=None) -> dict:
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
        cv_groups=settings.cv_groups, trim_sigma=settings.trim_sigma,
    )
    automl = None
    if settings.dask_scheduler:
        automl = _dask_automl(settings.dask_scheduler)
    motion = None
    if settings.estimate_time_offset:
        if points.encoders is None:
            raise CalibrationError("estimate_time_offset needs the encoder track (use synchronise())")
        motion = PointMotion.from_scan(points.scan, points.encoders)
    res = run_iabc(points.x_s, points.z_s, points.tool_position, cfg, progress=progress, cancel=cancel,
                   automl=automl, positions_at=motion, profile_index=points.scan.profile_index())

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
                                        "kernel2": r.kernel2, "n_trimmed": int(r.n_trimmed),
                                        "rmse_heldout_m": _si(r.rmse_heldout)},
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
            trained_ranges={n: (float(fr[i, 0]), float(fr[i, 1])) for i, n in enumerate(FEATURE_NAMES)},
            policy=settings.policy, max_angle=settings.max_angle, params=params,
            support_policy=settings.support_policy,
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
                   "cv_folds": settings.cv_folds, "cv_groups": settings.cv_groups,
                   "trim_sigma": settings.trim_sigma, "stop_reason": res.stop_reason,
                   "rmse_heldout": {"traditional_m": _si(res.rmse_heldout_traditional),
                                    "final_m": _si(res.rmse_heldout_final)},
                   "expected_uncertainty": _expected(res),
                   "region_holdout": _region(res),
                   "time_offset": {"estimated": bool(res.time_offset_estimated),
                                   "requested": bool(settings.estimate_time_offset),
                                   "initial_s": float(settings.time_offset_s),
                                   "std_s": res.time_offset_std_s,
                                   "traditional_s": float(res.iterations[0].time_offset_s),
                                   "warning": res.time_offset_warning}},
        ),
        error_model=model_info, model=res.error_model, model_table=table,
        frames=dict(settings.frames), support=res.support if res.error_model is not None else None,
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
        "n_trimmed": int(best.n_trimmed),
        # not trained on: the held-out profile blocks, and the winner's grouped CV
        "rmse_heldout_traditional_m": _si(res.rmse_heldout_traditional),
        "rmse_heldout_final_m": _si(res.rmse_heldout_final),
        "expected_uncertainty_m": _expected(res),
        "region_holdout": _region(res),
        "support": (None if cal.support is None else
                    {**cal.support.describe(), "policy": settings.support_policy}),
        "unseen_fill": None if table is None else dict(table.info.get("unseen_fill") or {}),
    }
    return CalibrationOutcome(cal, res, summary)


def _region(res) -> dict:
    """Kernel 2's region holdout: its rule ('decide' / 'veto', '' when off) and the scan's
    x_s × α occupancy on Kernel 2's first features (what ``region_rule='auto'`` chooses
    the rule from; None when the region holdout is off)."""
    occ = getattr(res, "x_alpha_occupancy", None)
    return {"rule": getattr(res, "region_rule", ""),
            "x_alpha_occupancy": None if occ is None else float(occ)}


def _si(mm: float | None) -> float | None:
    return None if mm is None else float(mm) * 1e-3


def _expected(res) -> dict | None:
    """The compensation uncertainty the calibration expects: the winner's grouped-CV sphere
    RMSE of points it was not trained on (mean and spread over the folds), metres."""
    row = next((r for r in res.leaderboard if r.get("name") == res.best_model_name), None)
    if row is None or not np.isfinite(row.get("mean_rmse", np.nan)):
        return None
    # the held-out blocks' RMSE when there are some (the whole compensation, Kernel 1 included),
    # else the CV's; the spread over the CV folds either way
    heldout = res.rmse_heldout_final
    return {"rmse_m": _si(heldout if heldout is not None else row["mean_rmse"]),
            "source": "held-out profile blocks" if heldout is not None else "grouped CV",
            "cv_rmse_m": _si(row["mean_rmse"]), "spread_m": _si(row.get("std_rmse") or 0.0),
            "region_rmse_m": _si(row.get("region_rmse")),
            "folds": "blocks of profiles" if res.cv_groups == "blocks" else "random points"}


def _tabulate(res, points: CellPoints, settings: CalibrationSettings, progress=None,
              max_check_points: int = 50_000):
    """Tabulate the winner over its trained ranges and measure the table against the model on
    the training features (the calibration points' Algorithm-1 features with the hand-eye the
    winner was trained with, a seeded subsample)."""
    if progress is not None:
        progress("tabulate", 1.0, "tabulating the error model")
    t0 = time.perf_counter()
    table = tabulate_model(res.error_model, np.asarray(res.feature_ranges, dtype=float),
                           tuple(settings.table_shape or DEFAULT_SHAPE))
    Xt = getattr(res, "train_features", None)
    if settings.unseen_fill in ("line", "layers") and Xt is not None and len(Xt):
        # the bar is the whole scan's: scaled to the share of it Kernel 2 drew from
        share = res.n_points_used / max(res.n_points_in, 1)
        bar = max(1.0, UNSEEN_MIN_COUNT * share)
        table, fill = fill_unseen_along_line(table, Xt[:, 0], Xt[:, 2], min_count=bar)
        info = {"fill": "line", **fill}
        if settings.unseen_fill == "layers":
            table, between = fill_between_layers(table, Xt, min_count=bar)
            info = {"fill": "layers", **fill, "between_layers": between}
        table.info["unseen_fill"] = info
    else:
        table.info["unseen_fill"] = {"fill": "model", "cells": 0}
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
    res = outcome.result
    return calibfile.save_calibration(out_dir, outcome.calibration, model=outcome.calibration.model,
                                      leaderboard=res.leaderboard or None, overwrite=overwrite)


# ----------------------------------------------------------------------------- the node's job
def default_output_dir() -> Path:
    """``$ROS_HOME/iabc`` (``~/.ros/iabc``): where the calibration node writes by default."""
    ros_home = os.environ.get("ROS_HOME") or os.path.join(os.path.expanduser("~"), ".ros")
    return Path(ros_home) / "iabc"


def utc_stamp() -> str:
    """A sortable UTC time for directory names (``20261220T180809_123456Z``)."""
    return datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S_%fZ")


def link_latest(root: Path, target: Path) -> None:
    """``root/latest`` -> ``target`` (relative), replaced atomically; best effort."""
    link = root / "latest"
    tmp = root / f".latest.{os.getpid()}.{threading.get_ident()}"
    try:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(target.name, tmp)
        os.replace(tmp, link)
    except OSError:
        pass


@dataclass
class CaptureJob:
    """The outcome of :func:`calibrate_capture`: the state (``done`` | ``failed`` |
    ``cancelled``), the ``~/result`` JSON document and the synchronised points (None when the
    job failed before synchronising)."""

    state: str
    result: dict
    points: CellPoints | None = None


def calibrate_capture(profiles: ProfileStore, encoders: EncoderStore, params: Mapping[str, Any],
                      *, cancel: threading.Event, progress: Any = None,
                      capture_bag: str | None = None,
                      before_save: Callable[[CalibrationOutcome, CellPoints], Any] | None = None,
                      ) -> CaptureJob:
    """The calibration node's ``~/calibrate``: a frozen capture → IABC → a new directory
    ``<output_dir>/calibration_<UTC time>`` (and ``<output_dir>/latest`` pointing at it).

    ``params`` are the node's parameter values (SI, :data:`~iabc_ros.app.settings.OPTIONS`).
    ``before_save(outcome, points)`` may add to the outcome's summary and source before it
    is written (the node attaches the coverage check there, as ``iabc calibrate`` does).
    Never raises for bad data: the reason is in ``result["error"]`` (``state`` failed).
    """
    t0 = time.monotonic()
    result: dict = {"success": False}
    state = "failed"
    points = None
    inputs = InputSettings.from_values(params)
    try:
        if progress is not None:
            progress("synchronise", 0.0, "synchronising the buffer")
        points = capture_cell_points(profiles, encoders, profile_topic=inputs.profile_topic,
                                     encoder_topic=inputs.encoder_topic,
                                     **{k: v for k, v in inputs.load_kwargs().items()
                                        if k in ("time_offset_s", "max_encoder_gap_s")})
        if cancel.is_set():
            raise Cancelled("cancelled")
        source = {"bags": [capture_bag] if capture_bag else [],
                  "profile_topic": inputs.profile_topic, "encoder_topic": inputs.encoder_topic,
                  "axis_names": list(inputs.axis_names)}
        outcome = run_calibration(points, CalibrationSettings.from_values(params),
                                  progress=progress, cancel=cancel, source=source)
        if cancel.is_set():
            raise Cancelled("cancelled")
        if before_save is not None:
            try:
                before_save(outcome, points)
            except Exception as exc:  # noqa: BLE001 - an extra check never loses the calibration
                print(f"iabc: warning: {exc}", file=sys.stderr)
        out_root = Path(os.path.expanduser(params.get("output_dir") or "")) \
            if params.get("output_dir") else default_output_dir()
        path = Path(save_outcome(outcome, out_root / f"calibration_{utc_stamp()}"))
        link_latest(out_root, path)
        state = "done"
        result = {"success": True, "output_dir": str(path), "summary": outcome.summary}
    except Cancelled:
        state = "cancelled"
        result = {"success": False, "error": "cancelled"}
    except IabcError as exc:
        result = {"success": False, "error": str(exc)}
    except Exception as exc:  # noqa: BLE001 - report every failure, keep the node up
        traceback.print_exc(file=sys.stderr)
        result = {"success": False, "error": f"{type(exc).__name__}: {exc}"}
    result.update({
        "state": state, "duration_s": round(time.monotonic() - t0, 3),
        "profiles": profiles.n_profiles, "points": profiles.n_points,
        "encoder_samples": len(encoders),
        "profiles_synchronised": None if points is None else points.scan.n_profiles,
        "points_synchronised": None if points is None else points.n_points,
        "outside": None if points is None else points.n_outside,
        "gap": None if points is None else points.n_gap,
        "capture_bag": capture_bag,
        "finished": datetime.now(timezone.utc).isoformat(),
    })
    return CaptureJob(state, result, points)
