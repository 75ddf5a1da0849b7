"""The rotary workpiece axis as a job (DESIGN, "Rotary workpiece axis"): calibrate the axis
from sphere stations with a hand-eye calibration, write the calibration with its
``rotary_axis`` section, and compensate synchronised points into the turning frame W.

``iabc calibrate-axis`` runs :func:`calibrate_axis_bags`: the bag's profiles are synchronised
as every job's (:func:`~iabc_ros.app.inputs.load_cell_points`), the rotary joint's track is
read from the same JointState (:mod:`iabc_ros.io.rotary`), the stations are the runs with the
table still, each station's points are compensated in B with the calibration's hand-eye and
error model (:func:`~iabc_ros.app.compensate.compensate_cell_points`), the sphere is fitted
per station and the axis fitted to the centres (:mod:`iabc_ros.calibration.rotary`).
:func:`save_axis_calibration` writes a new directory: the calibration's files as they are
plus ``rotary_axis`` in ``calibration.yaml`` (SI), staged beside the target and renamed
whole; the source directory is not touched.

Lengths mm inside, metres in the file; angles rad.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml

from ..calibration import calibfile
from ..calibration.rotary import (
    AxisFit,
    AxisFitConfig,
    RotaryAxisError,
    StationFit,
    find_stations,
    fit_axis,
    fit_station,
)
from ..calibration.support import (
    DEFAULT_SUPPORT_POLICY,
    SupportStats,
    support_keep,
    support_stats,
)
from ..compensation.rotary import DEFAULT_MAX_BLOCK_TURN, compensate_points_turning, turn_blocks
from ..core.errors import CalibrationError, CalibrationFileError
from ..core.fsutil import atomic_write, fsync_dir
from ..core.rotary import RotaryAxis
from ..core.sync import DEFAULT_MAX_ENCODER_GAP_S
from ..core.types import CellPoints
from ..core import yamlio
from ..io.rotary import (
    RotaryTrack,
    read_rotary_track,
    require_turning,
    rotary_at_profiles,
)
from .compensate import compensate_cell_points, model_choice
from .inputs import load_cell_points

__all__ = ["AxisOutcome", "AxisJobConfig", "select_profiles", "rotary_for_points",
           "calibrate_axis", "calibrate_axis_bags", "rotary_section", "save_axis_calibration",
           "load_rotary_axis", "compensate_cell_points_turning", "turning_window_spans",
           "ROTARY_SECTION"]

ROTARY_SECTION = "rotary_axis"
M = 1000.0  # m -> mm


@dataclass
class AxisJobConfig:
    """Station selection and checks of the axis calibration (mm, rad, s).

    Attributes:
        still_tol: a station's rotary samples stay within this (max − min), rad.
        min_station_s: shortest station.
        min_points: points a station needs to be usable.
        max_station_rmse: a station whose known-radius fit is worse is not usable, mm.
        radius_tolerance: the stations' free-fit radius may differ this much from the given
            one, mm (more: the radius does not fit).
        fit: the axis fit's limits.
    """

    still_tol: float = 2e-5
    min_station_s: float = 0.1
    min_points: int = 500
    max_station_rmse: float = 0.05
    radius_tolerance: float = 0.05
    fit: AxisFitConfig = field(default_factory=AxisFitConfig)


@dataclass
class AxisOutcome:
    """A calibrated axis: the fit, the usable stations, the rest (with why), a summary."""

    axis: RotaryAxis
    fit: AxisFit
    stations: list[StationFit]
    rejected: list[dict]
    summary: dict
    traditional: bool = False


def select_profiles(points: CellPoints, mask: np.ndarray) -> CellPoints:
    """The synchronised points of the profiles where ``mask`` (P,) is true."""
    mask = np.asarray(mask, dtype=bool)
    scan = points.scan.select_profiles(mask)
    prof = points.profile_position[mask]
    return CellPoints(scan, np.repeat(prof, np.diff(scan.offsets), axis=0), prof,
                      points.n_profiles_in, points.n_outside, points.n_gap, points.encoders)


def rotary_for_points(points: CellPoints, track: RotaryTrack, *, time_offset_s: float = 0.0,
                      max_encoder_gap_s: float = DEFAULT_MAX_ENCODER_GAP_S
                      ) -> tuple[CellPoints, np.ndarray, int]:
    """(points of the profiles with a table angle, their (P',) profile angles, profiles
    dropped for want of one) — θ interpolated like the axes at each profile stamp."""
    th, ok = rotary_at_profiles(points.scan.stamp_ns, track, offset_s=time_offset_s,
                                max_gap_s=max_encoder_gap_s)
    if ok.all():
        return points, th, 0
    return select_profiles(points, ok), th[ok], int(np.count_nonzero(~ok))


def calibrate_axis(points: CellPoints, profile_theta: np.ndarray, track: RotaryTrack,
                   calibration: Any, sphere_radius_mm: float, *, traditional: bool = False,
                   config: AxisJobConfig | None = None, time_offset_s: float = 0.0,
                   threads: int = 1, progress: Any = None) -> AxisOutcome:
    """Stations → sphere centres in B → the axis (module docstring).

    Args:
        points: synchronised points; profile_theta: (P,) their table angles (rad).
        track: the rotary joint's samples (the stations are its still runs).
        calibration: the hand-eye calibration (``calibfile.Calibration``).
        sphere_radius_mm: the table sphere's radius.
        traditional: measure with the iteration-0 hand-eye and no error model (baseline).
    Raises:
        RotaryAxisError: see :mod:`iabc_ros.calibration.rotary`.
    """
    cfg = config or AxisJobConfig()
    r = float(sphere_radius_mm)
    if not np.isfinite(r) or r <= 0:
        raise CalibrationError(f"sphere radius must be positive, got {r / M:g} m")
    require_turning(track)
    runs = find_stations(track.stamp_ns, track.theta, still_tol=cfg.still_tol,
                         min_duration_s=cfg.min_station_s)
    t = points.scan.stamp_ns + int(round(time_offset_s * 1e9))
    member = np.full(points.scan.n_profiles, -1, dtype=np.int64)
    for k, st in enumerate(runs):
        member[(t >= st.t_start_ns) & (t <= st.t_end_ns)] = k
    rejected: list[dict] = []
    if not np.any(member >= 0):
        raise RotaryAxisError(f"no profile was recorded while the table stood still ({len(runs)} "
                              "still run(s) of the rotary joint); scan the sphere at stations")
    sub = select_profiles(points, member >= 0)
    sub_member = member[member >= 0]
    if progress is not None:
        progress("compensate", 0.0, f"{sub.n_points} points at {len(runs)} still table angle(s)")
    P = compensate_cell_points(sub, calibration, traditional=traditional, threads=threads)
    per_point = np.repeat(sub_member, np.diff(sub.scan.offsets))
    candidates: list[StationFit] = []
    n_empty = 0
    for k, st in enumerate(runs):
        sel = per_point == k
        n = int(np.count_nonzero(sel))
        if n == 0:
            n_empty += 1  # the table stood still without a scan (e.g. before a turn)
            continue
        why = None
        if n < cfg.min_points:
            why = f"{n} points (< {cfg.min_points})"
        else:
            try:
                candidates.append(fit_station(P[sel], r, st.theta))
            except CalibrationError as exc:
                why = str(exc)
        if why is not None:
            rejected.append({"theta_rad": st.theta, "n_points": n, "reason": why})
    if candidates:
        r_free = float(np.median([f.radius_free for f in candidates]))
        if abs(r_free - r) > cfg.radius_tolerance:
            raise RotaryAxisError(
                f"the sphere on the table measures r = {r_free / M:.6g} m at the stations, not the "
                f"given {r / M:.6g} m (tolerance {cfg.radius_tolerance * 1e3:g} um): check "
                "--sphere-radius (metres)")
    fits: list[StationFit] = []
    for f in candidates:
        if f.rmse > cfg.max_station_rmse:
            rejected.append({"theta_rad": f.theta, "n_points": f.n_points,
                             "reason": f"sphere fit rmse {f.rmse * 1e3:.1f} um > "
                                       f"{cfg.max_station_rmse * 1e3:g} um"})
        else:
            fits.append(f)
    if len(fits) < cfg.fit.min_stations:
        why = "; ".join(f"{np.rad2deg(x['theta_rad']):.2f} deg: {x['reason']}" for x in rejected)
        raise RotaryAxisError(f"{len(fits)} usable station(s) of {len(runs)}; the axis needs at "
                              f"least {cfg.fit.min_stations}" + (f" ({why})" if why else ""))
    if progress is not None:
        progress("fit axis", 0.5, f"{len(fits)} stations")
    fit = fit_axis(fits, cfg.fit)
    axis = RotaryAxis(track.joint, fit.direction, fit.origin, fit.std_direction, fit.std_origin)
    summary = {
        "joint": track.joint, "direction": fit.direction.tolist(),
        "origin_m": (fit.origin / M).tolist(), "std_tilt_rad": fit.std_tilt,
        "std_origin_m": (fit.std_origin / M).tolist(), "residual_rms_m": fit.rms / M,
        "circle_radius_m": fit.circle_radius / M, "coverage_rad": fit.coverage,
        "n_stations": len(fits), "n_rejected": len(rejected), "n_still_unscanned": n_empty,
        "traditional": bool(traditional),
        "prior_sigma_m": cfg.fit.prior_sigma / M,
    }
    return AxisOutcome(axis, fit, fits, rejected, summary, bool(traditional))


def calibrate_axis_bags(bags: Sequence[str | Path], calibration: Any, joint: str,
                        sphere_radius_mm: float, *, input_kwargs: dict,
                        traditional: bool = False, config: AxisJobConfig | None = None,
                        threads: int = 1, progress: Any = None) -> AxisOutcome:
    """Read the bags, the rotary joint, and :func:`calibrate_axis`."""
    points, report = load_cell_points(list(bags), progress=getattr(progress, "bag", None),
                                      **input_kwargs)
    if progress is not None:
        progress("synchronise", 1.0, points.summary())
    track = read_rotary_track(list(bags), joint, input_kwargs.get("encoder_topic",
                                                                  "/axes/joint_states"))
    off = float(input_kwargs.get("time_offset_s", 0.0))
    gap = float(input_kwargs.get("max_encoder_gap_s", DEFAULT_MAX_ENCODER_GAP_S))
    pts, th, n_drop = rotary_for_points(points, track, time_offset_s=off, max_encoder_gap_s=gap)
    if pts.scan.n_profiles == 0:
        raise RotaryAxisError(f"no profile lies inside the record of the rotary joint '{joint}'")
    out = calibrate_axis(pts, th, track, calibration, sphere_radius_mm, traditional=traditional,
                         config=config, time_offset_s=off, threads=threads, progress=progress)
    out.summary["profiles_without_angle"] = n_drop
    out.summary["source"] = {"bags": [str(b) for b in bags],
                             "profile_topic": input_kwargs.get("profile_topic"),
                             "encoder_topic": input_kwargs.get("encoder_topic"),
                             "time_offset_s": off}
    return out


# ----------------------------------------------------------------------------- the file
def rotary_section(outcome: AxisOutcome) -> dict:
    """The ``rotary_axis`` section of calibration.yaml (SI: metres, radians)."""
    f = outcome.fit
    stations = [{"theta_rad": float(s.theta), "center_base_m": (s.center / M).tolist(),
                 "residual_m": (s.residual / M).tolist(), "rmse_m": s.rmse / M,
                 "radius_free_m": s.radius_free / M, "n_points": int(s.n_points),
                 "n_used": int(s.n_used)} for s in outcome.stations]
    return {
        "joint": outcome.axis.joint,
        "convention": ("P_workpiece = Rot(direction, theta)^T (P_base - origin); theta = the "
                       "joint position (rad), right-handed about direction; at theta = 0 the "
                       "workpiece axes are the base axes"),
        "direction": f.direction.tolist(),
        "origin_m": (f.origin / M).tolist(),
        "sphere_center_workpiece_m": (f.center_w / M).tolist(),
        "circle_radius_m": f.circle_radius / M,
        "std_errors": {"direction": f.std_direction.tolist(), "tilt_rad": f.std_tilt,
                       "origin_m": (f.std_origin / M).tolist(), "dof": int(f.dof)},
        "prior": {"center_sigma_m": outcome.summary.get("prior_sigma_m"),
                  "tilt_rad": f.prior_std_tilt, "origin_m": f.prior_std_origin / M},
        "residual_rms_m": f.rms / M,
        "coverage_rad": f.coverage,
        "hand_eye": "traditional" if outcome.traditional else "final",
        "stations": stations,
        "rejected_stations": [dict(x) for x in outcome.rejected],
        "source": dict(outcome.summary.get("source") or {}),
        "created": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def _plain(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple, np.ndarray)):
        return [_plain(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    return o


def save_axis_calibration(calibration_dir: str | Path, out_dir: str | Path,
                          outcome: AxisOutcome, *, overwrite: bool = False) -> Path:
    """DIR's files + the ``rotary_axis`` section → ``out_dir`` (staged, renamed whole).

    Raises:
        CalibrationFileError: DIR is not a calibration, out_dir exists (without overwrite)
            or is DIR itself, the write failed.
    """
    src = Path(calibration_dir).absolute()
    out = Path(out_dir).absolute()
    ypath = src / calibfile.CALIBRATION_YAML
    if not ypath.is_file():
        raise CalibrationFileError(f"{ypath} is missing")
    if out == src:
        raise CalibrationFileError("--out must be a new directory, not the calibration itself")
    if out.exists() and not overwrite:
        raise CalibrationFileError(f"{out} already exists (use --overwrite)")
    text = ypath.read_text(encoding="utf-8")
    doc = yamlio.safe_load(text)
    if not isinstance(doc, dict):
        raise CalibrationFileError(f"{ypath} is empty or not a mapping")
    doc[ROTARY_SECTION] = _plain(rotary_section(outcome))
    header = "".join(line + "\n" for line in text.splitlines() if line.startswith("#"))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        stage = tmp / out.name
        shutil.copytree(src, stage, symlinks=True)
        with atomic_write(stage / calibfile.CALIBRATION_YAML) as f:
            f.write(header + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None,
                                            width=100))
        calibfile.load_calibration(stage, load_model=False)   # still a valid calibration
        load_rotary_axis(stage)
        fsync_dir(stage)
        if out.exists():
            old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(out, old)
            try:
                os.rename(stage, out)
            except BaseException:
                os.rename(old, out)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(stage, out)
        fsync_dir(out.parent)
    except OSError as e:
        raise CalibrationFileError(f"cannot write {out}: {e}") from e
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def load_rotary_axis(calibration_dir: str | Path) -> RotaryAxis | None:
    """The ``rotary_axis`` section of a calibration directory (mm), None without one.

    Raises:
        CalibrationFileError: a section without a joint name, a unit direction or 3 numbers
            for the origin.
    """
    ypath = Path(calibration_dir) / calibfile.CALIBRATION_YAML
    try:
        doc = yamlio.safe_load(ypath.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as e:
        raise CalibrationFileError(f"cannot read {ypath}: {e}") from None
    sec = doc.get(ROTARY_SECTION) if isinstance(doc, dict) else None
    if sec is None:
        return None
    try:
        joint = str(sec["joint"])
        u = np.asarray(sec["direction"], dtype=np.float64)
        a = np.asarray(sec["origin_m"], dtype=np.float64) * M
    except (KeyError, TypeError, ValueError):
        raise CalibrationFileError(f"{ypath}: '{ROTARY_SECTION}' needs joint, direction and "
                                   "origin_m") from None
    if not joint or u.shape != (3,) or a.shape != (3,) or not np.all(np.isfinite(u)) \
            or not np.all(np.isfinite(a)) or abs(np.linalg.norm(u) - 1.0) > 1e-6:
        raise CalibrationFileError(f"{ypath}: '{ROTARY_SECTION}' needs a joint name, a unit "
                                   "direction and 3 finite numbers origin_m")
    std = sec.get("std_errors") or {}
    su = std.get("direction")
    sa = std.get("origin_m")
    return RotaryAxis(joint, u, a, None if su is None else np.asarray(su, float),
                      None if sa is None else np.asarray(sa, float) * M,
                      info={"residual_rms_mm": (sec.get("residual_rms_m") or 0.0) * M})


# ----------------------------------------------------------------------------- compensation
def compensate_cell_points_turning(points: CellPoints, theta: np.ndarray, calibration: Any,
                                   axis: RotaryAxis, *, traditional: bool = False,
                                   normals: str | None = None, use_error_model: bool = True,
                                   exact_model: bool = False, threads: int = 1,
                                   normal_options: dict | None = None,
                                   support_policy: str | None = None,
                                   stats: SupportStats | None = None,
                                   count_profiles: tuple[int, int] | None = None) -> np.ndarray:
    """(N, 3) points in the turning workpiece frame W, mm (NaN = dropped): Algorithm 2 with
    normals in W (:mod:`iabc_ros.compensation.rotary`) and the model chosen as
    :func:`~iabc_ros.app.compensate.compensate_cell_points` chooses it.

    With a model that has a feature support (``calibration.support``), the points outside it
    get ``support_policy`` (None = the calibration's) as in ``compensate_cell_points``: the
    points that lose their correction are the ideal-model points in W; ``stats`` gets the
    counts (of the profiles ``count_profiles`` [a, b) of ``points`` only, when given).

    Args:
        points: synchronised points; theta: (P,) angle per profile or (N,) per point, rad.
        axis: the calibrated rotary axis.
        normal_options: passed to each block's normal estimator.
    """
    th = np.asarray(theta, dtype=np.float64).ravel()
    if th.shape[0] == points.scan.n_profiles and th.shape[0] != points.n_points:
        th = np.repeat(th, np.diff(points.scan.offsets))
    elif th.shape[0] != points.n_points:
        raise CalibrationError("compensate: one table angle per profile or per point is needed")
    he = calibration.hand_eye_for(traditional)
    model, ranges, policy, max_angle = model_choice(calibration, traditional, use_error_model,
                                                    exact_model)
    pi = points.scan.profile_index()
    res = compensate_points_turning(points.x_s, points.z_s, points.tool_position, th,
                                    pi, points.scan.pixel, he, axis,
                                    model, z_l=calibration.emitter_z,
                                    normals=normals or "organised", feature_ranges=ranges,
                                    policy=policy, max_angle=max_angle,
                                    normal_options=normal_options, threads=threads)
    support = getattr(calibration, "support", None)
    if model is None or support is None or res.features is None:
        return res.P_W
    # compensate_points' support step, on the features as predicted (NaN: no normal)
    info = calibration.error_model
    sp = support_policy or (info.support_policy if info is not None else DEFAULT_SUPPORT_POLICY)
    has_normal = np.all(np.isfinite(res.features), axis=1)
    keep, inside = support_keep(support, res.features, pi, has_normal, sp)
    if stats is not None:
        sel = None
        if count_profiles is not None:
            sel = (pi >= count_profiles[0]) & (pi < count_profiles[1])
        stats.add(support_stats(keep, inside, has_normal, pi, sp, sel))
    revert = ~keep
    if policy == "nan":
        revert &= ~res.out_of_range
    P = res.P_W
    if revert.any():
        P[revert] = res.P_W_ideal[revert]
    return P


def _profile_angles(theta: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """The angle per profile as :func:`~iabc_ros.compensation.rotary.compensate_points_turning`
    blocks them: over the profiles from the first to the last with points, a profile
    without points taking the angle of the nearest one before it with points (or after)."""
    has = np.asarray(counts) > 0
    idx = np.flatnonzero(has)
    if idx.size == 0:
        return np.zeros(0)
    lo, hi = int(idx[0]), int(idx[-1]) + 1
    th = np.where(has[lo:hi], np.asarray(theta, np.float64)[lo:hi], np.nan)
    k = np.where(has[lo:hi], np.arange(hi - lo), 0)
    np.maximum.accumulate(k, out=k)
    return th[k]


def turning_window_spans(theta: np.ndarray, counts: np.ndarray, window_points: int,
                         context: int, max_block_turn: float = DEFAULT_MAX_BLOCK_TURN
                         ) -> list[tuple[int, int]]:
    """Windows [a, b) of profiles of about ``window_points`` points each whose turning
    compensation, with ``context`` profiles on each side, equals that of the whole scan bit
    for bit (the streaming replay, :mod:`iabc_ros.app.replay`).

    The organised normals in W run block by block of table angle, the blocks
    (:func:`~iabc_ros.compensation.rotary.turn_blocks`) taken in order from the first
    profile given, each with its context. A window therefore starts only at a block start
    of the whole scan where its own blocks start too, counted from its first context
    profile: a profile with points at which the blocks of the window's context profiles
    and it restart. Elsewhere the window grows on; a block (a table standing still for the
    whole scan, say) is never cut.

    Args:
        theta: (P,) table angle of each profile, rad; counts: (P,) points of each profile.
    """
    counts = np.asarray(counts, dtype=np.int64)
    theta = np.asarray(theta, dtype=np.float64)
    n = counts.shape[0]
    has = np.flatnonzero(counts > 0)
    if n == 0 or has.size == 0:
        return [(0, n)] if n else []
    first = int(has[0])
    starts = [a + first for a, _ in turn_blocks(_profile_angles(theta, counts), max_block_turn)]
    m = max(int(context), 0)

    def exact_cut(A: int) -> bool:
        if counts[A] == 0:
            return False
        lo = max(A - m, 0)
        blocks = turn_blocks(_profile_angles(theta[lo:A + 1], counts[lo:A + 1]), max_block_turn)
        lead = int(np.flatnonzero(counts[lo:A + 1] > 0)[0])
        return blocks[-1][0] + lead == A - lo

    offsets = np.concatenate([[0], np.cumsum(counts)])
    spans = []
    a = 0
    for A in starts[1:]:
        if offsets[A] - offsets[a] >= window_points and exact_cut(A):
            spans.append((a, A))
            a = A
    spans.append((a, n))
    return spans
