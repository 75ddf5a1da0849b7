"""The IABC iteration (DESIGN §1): Kernel 1 (analytical) ⇄ Kernel 2 (AutoML).

Iteration 0 = Kernel 1 alone on the raw points (the traditional method): its hand-eye,
standard errors and RMSE are recorded. Then, for k = 1, 2, …:

1. features and targets (Algorithm 1) from the hand-eye of iteration k−1 on the RAW points;
2. Kernel 2 (``run_automl``) on (X, Y) of the valid points, every candidate scored by the
   compensated sphere-fit RMSE of its validation folds (the scorer built here). With
   ``IabcConfig.later_candidates = 'finalists'`` (the 'paper' preset's default) only
   iteration 1 searches the whole preset; iteration k >= 2 cross-validates the finalists of
   iteration k−1 (``preset=`` a list of candidates) on all points, or refits a single one;
3. the best estimator compensates every point;
4. Kernel 1 again on the compensated points, started from the hand-eye of k−1;
5. RMSE_k = known-radius sphere-fit RMSE of the compensated points with the new hand-eye.

The loop stops when RMSE_k no longer falls below the best so far (by ``min_improvement``,
relative) or after ``max_iterations``; the best iteration is kept (iteration 0 if no model
helps: then there is no error model).

Kernel 2 contract (``iabc_ros.calibration.automl.run_automl``, or any callable passed as ``automl=``)::

    run_automl(X (N, 4), Y (N, 2), scorer, *, preset, cv_folds, seed, n_jobs,
               progress=callable(fraction, message) | None,
               cancel=threading.Event | None) -> result
    result.best_estimator  # fitted on all (X, Y); predict(X) -> (N, 2) mm
    result.leaderboard     # list[dict]: name, family, params, mean_rmse, std_rmse,
                           #             fit_time_s, rank, ...
    result.best_name       # str
    scorer(val_idx (n,) int, Y_pred (n, 2)) -> float   # compensated sphere RMSE, mm

Points: everything runs on a seeded subsample of at most ``max_points`` (Kernel 1 too, as
in the paper's 250 k experiments).

Time offset (``IabcConfig.estimate_time_offset``, issue #8): every Kernel-1 solve (iteration
0 and each later one) also solves the constant profile-stamp offset δ — tool position at
profile stamp + δ (stamps LATE by L → δ = −L) — through
:func:`iabc_ros.calibration.timeoffset.solve_hand_eye_time_offset`: linearised with the tool velocity,
then p_T re-interpolated exactly at the new δ by the caller's ``positions_at`` (e.g.
``timeoffset.PointMotion.from_scan(scan, encoders)``) and re-solved, ≤
``time_offset_rounds`` rounds. The next iteration's features, targets, scorer and RMSE use
the positions at the current δ. Without ``positions_at`` the linear model
``p + v (δ − δ₀)`` stands in for the re-interpolation. When δ is not observable (the motion
does not reverse, or δ correlates with the hand-eye) the run proceeds with δ fixed at
``time_offset_s`` and says so in ``IabcResult.time_offset_warning``.
"""

from __future__ import annotations

import functools
import inspect
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from threadpoolctl import threadpool_limits

from ..core.errors import CalibrationError, Cancelled
from ..core.geometry import lds_to_workpiece
from ..core.types import HandEye
from .features import feature_ranges, sphere_features_targets
from .fitting import fit_sphere
from .kernel1 import Kernel1Result, solve_hand_eye
from .robust import trim_targets
from .support import PAIR_MIN_COUNT, PAIR_MIN_OCCUPIED, FeatureSupport, x_alpha_occupancy

__all__ = ["IabcConfig", "IterationRecord", "IabcResult", "run_iabc", "make_sphere_scorer"]

ProgressFn = Callable[[str, float, str], None]


@dataclass
class IabcConfig:
    """Options of :func:`run_iabc` (mm, rad).

    Attributes:
        radius: calibration sphere radius, mm (required).
        center: sphere centre in W, mm (only t − c is observable; default the origin).
        z_l: z of the virtual emission point in S, mm.
        preset: Kernel-2 preset, 'fast' or 'paper'.
        search: Kernel-2 search, 'auto' (the preset's default: halving for both presets),
            'exhaustive' or 'halving' (``automl.run_automl``).
        max_points: subsample budget (seeded), the paper's 250 k.
        cv_folds: k of the k-fold CV in Kernel 2.
        max_iterations: IABC iterations after iteration 0.
        seed: subsample / CV seed.
        workers: n_jobs of Kernel 2.
        residual, loss, method: Kernel-1 options ('tls'|'lls', 'linear'|'huber', 'trf'|'lm').
        min_improvement: relative RMSE decrease an iteration must achieve to continue.
        min_valid_points: fewest valid training points for Kernel 2.
        estimate_time_offset: also solve the profile time offset δ in Kernel 1 (module
            docstring); needs ``tool_velocity`` or ``positions_at`` in :func:`run_iabc`.
        time_offset_s: the offset (s) at which ``tool_position`` was interpolated (the user's
            fixed ``--time-offset``): the initial δ, and the δ used when it is not estimated
            or not observable.
        time_offset_rounds: fixed-point rounds (re-interpolation + re-solve) per Kernel-1 solve.
        velocity_half_window_s: half window of the central difference when the velocity is
            derived from ``positions_at`` (callables without a ``velocity_at`` method).
        later_candidates: Kernel-2 candidates of iterations >= 2: 'all' (the whole preset
            again, with ``search``), 'finalists' (only the previous iteration's finalists —
            the candidates of its last search round, best first, at most ``max_carried`` —
            cross-validated on all points with the exhaustive folds; a single one is refit
            without CV) or 'auto' (``automl.LATER_CANDIDATES_DEFAULT``: 'finalists' for
            both presets). Between iterations the features move by
            micrometres, so the later searches of the whole grid only re-rank the same
            finalists; the leaderboard of the best iteration keeps every candidate (the
            carried rows first, then the others with their earlier scores and a note).
        max_carried: at most this many finalists are carried (None = all of them).
        cv_groups: Kernel 2's CV folds: 'blocks' (default: whole blocks of
            ``cv_block_profiles`` profiles land in one fold, from :func:`run_iabc`'s
            ``profile_index``; without it, blocks of consecutive points of the same mean
            size) or 'random' (points; the paper's KFold). Random folds reward a model for
            memorising what neighbouring points share (a profile's pose jitter, the sphere's
            x_s-α coupling along a sweep); grouped folds score it on profiles it has not seen.
        cv_block_profiles: profiles per block.
        trim_sigma: before Kernel 2, drop training targets more than this many robust
            sigmas off a quick model (:func:`iabc_ros.calibration.robust.trim_targets`:
            spikes, multiple reflections, dust); None = keep all. Counted per iteration.
        region_top: Kernel 2's region holdout (``automl.run_automl``): the best this many
            candidates of the CV are also scored on thirds of x_s they were not trained on,
            and among those within 35 % of the best CV score the lowest region score wins
            (``region_rule`` 'decide') or the best CV score of those it does not veto
            ('veto'); 0 = the CV alone.
        region_rule: 'veto' (default), 'decide' or 'auto' (``automl.region_winner``).
            'veto': the region holdout rules out the candidates that extrapolate badly
            along the line and the CV decides among the others, on every path. 'auto' (the
            default until 2026-12-21) lets the region holdout decide where the scan's joint
            x_s × α coverage (the bins of ``iabc coverage``,
            :func:`iabc_ros.calibration.support.x_alpha_occupancy`, on Kernel 2's first
            features) is under ``region_cover`` (80 %, the check's bar) and only veto at or
            above it. Since the table fills the unseen x_s × α cells near normal incidence
            along the line (``calibration.modeltable.fill_unseen_along_line``), the model's
            own extrapolation there is no longer used, and 'veto' left fewer criteria unmet
            after short paths too (docs/NO_HARM.md, "The region holdout's rule").
        region_cover: the x_s × α occupancy at which 'auto' turns to 'veto'.
        holdout_fraction: this fraction of the CV groups (profile blocks; points with
            random folds) is never trained on: the stop rule compares the sphere RMSE of these
            held-out points between iterations, and it is reported beside the RMSE of all
            points (which a model can lower by fitting the scan itself). 0 = the stop rule
            on all points (the paper's).
        fit_threads: OpenMP / BLAS threads of the fits in this process (threadpoolctl; None =
            the libraries' default). 1 by default: on a 2-core machine a HistGradientBoosting
            fit of the fast preset took 0.12 s with one thread and 0.86 s with two (5 k
            points; 0.50 against 1.33 s on 150 k), OpenMP's threads spinning against each other.
        support_bins, support_min_count, support_dilate: the feature support recorded with
            the model (:class:`iabc_ros.calibration.support.FeatureSupport`).
    """

    radius: float
    center: tuple = (0.0, 0.0, 0.0)
    z_l: float = 80.0
    preset: str = "fast"
    search: str = "auto"
    max_points: int = 250_000
    cv_folds: int = 3
    max_iterations: int = 5
    seed: int = 0
    workers: int = 1
    residual: str = "tls"
    loss: str = "linear"
    method: str = "trf"
    min_improvement: float = 0.01
    min_valid_points: int = 1000
    estimate_time_offset: bool = False
    time_offset_s: float = 0.0
    time_offset_rounds: int = 3
    velocity_half_window_s: float = 0.002
    later_candidates: str = "auto"
    max_carried: int | None = None
    cv_groups: str = "blocks"
    cv_block_profiles: int = 50
    trim_sigma: float | None = 6.0
    region_top: int = 3
    region_rule: str = "veto"
    region_cover: float = PAIR_MIN_OCCUPIED
    holdout_fraction: float = 0.15
    fit_threads: int | None = 1
    support_bins: int = 12
    support_min_count: int = 10
    support_dilate: int = 1


@dataclass
class IterationRecord:
    """One row of the per-iteration table."""

    iteration: int
    rmse: float                 # known-radius sphere-fit RMSE of the (compensated) points, mm
    kernel1_rmse: float         # TLS RMSE of Kernel 1 (centre fixed), mm
    hand_eye: HandEye
    std_errors: np.ndarray
    best_model: str | None = None
    cv_rmse: float | None = None
    n_train: int = 0
    times: dict = field(default_factory=dict)
    ill_conditioned: bool = False
    reason: str = ""
    time_offset_s: float = 0.0          # δ used by this iteration's Kernel 1, s
    time_offset_std_s: float | None = None  # its std error (None = not estimated)
    kernel2: str = ""                   # what Kernel 2 ran ('' for iteration 0)
    n_trimmed: int = 0                  # training targets dropped by the robust trimming
    rmse_heldout: float | None = None   # sphere RMSE of the held-out points (not trained on), mm

    def as_dict(self) -> dict:
        return {
            "iteration": self.iteration,
            "rmse_mm": float(self.rmse),
            "kernel1_rmse_mm": float(self.kernel1_rmse),
            "translation_mm": [float(v) for v in self.hand_eye.translation],
            "angles_rad": [float(v) for v in self.hand_eye.angles],
            "std_errors": [float(v) for v in self.std_errors],
            "best_model": self.best_model,
            "cv_rmse_mm": None if self.cv_rmse is None else float(self.cv_rmse),
            "n_train": int(self.n_train),
            "times_s": {k: float(v) for k, v in self.times.items()},
            "ill_conditioned": bool(self.ill_conditioned),
            "reason": self.reason,
            "time_offset_s": float(self.time_offset_s),
            "time_offset_std_s": None if self.time_offset_std_s is None else float(self.time_offset_std_s),
            "kernel2": self.kernel2,
            "n_trimmed": int(self.n_trimmed),
            "rmse_heldout_mm": None if self.rmse_heldout is None else float(self.rmse_heldout),
        }


@dataclass
class IabcResult:
    """Outcome of :func:`run_iabc`.

    Attributes:
        hand_eye: final (best iteration) hand-eye.
        error_model: best iteration's estimator (None when iteration 0 is best).
        best_iteration: index into ``iterations``.
        iterations: per-iteration records (0 = traditional).
        traditional: the iteration-0 Kernel-1 result.
        final_kernel1: the Kernel-1 result of the best iteration.
        rmse_traditional, rmse_final: sphere RMSE (mm) of iteration 0 and of the best.
        feature_ranges: (4, 2) trained [min, max] of the best model's features (None without model).
        leaderboard: Kernel-2 leaderboard of the best iteration ([] without model).
        best_model_name: its name (None without model).
        n_points_in, n_points_used: before / after subsampling.
        stop_reason: why the loop ended.
        time_s: total wall time.
        time_offset_s: final δ, s (the best iteration's; ``config.time_offset_s`` when not
            estimated) — tool position at profile stamp + δ.
        time_offset_std_s: its standard error, s (None when not estimated).
        time_offset_estimated: δ was solved (requested and observable).
        time_offset_warning: why δ was requested but not estimated ('' otherwise).
        support: the best model's feature support (None without model).
        rmse_heldout_traditional, rmse_heldout_final: sphere RMSE (mm) of the held-out points
            (``IabcConfig.holdout_fraction``) at iteration 0 and at the best (None when off).
        region_rule: the region holdout's rule Kernel 2 ran with ('' when off);
            x_alpha_occupancy: the scan's x_s × α occupancy on Kernel 2's first features
            (what 'auto' reads; None when the region holdout is off).
        train_features: (M, 4) the best model's Kernel-2 training features (x_s, d_SZ, α,
            β; mm, rad), drawn from ``n_points_used`` of the scan's ``n_points_in`` points
            (None without model).
    """

    hand_eye: HandEye
    error_model: Any
    best_iteration: int
    iterations: list[IterationRecord]
    traditional: Kernel1Result
    final_kernel1: Kernel1Result
    rmse_traditional: float
    rmse_final: float
    feature_ranges: np.ndarray | None
    leaderboard: list[dict]
    best_model_name: str | None
    n_points_in: int
    n_points_used: int
    stop_reason: str
    time_s: float
    automl_results: list = field(default_factory=list, repr=False)
    time_offset_s: float = 0.0
    time_offset_std_s: float | None = None
    time_offset_estimated: bool = False
    time_offset_warning: str = ""
    support: Any = None
    rmse_heldout_traditional: float | None = None
    rmse_heldout_final: float | None = None
    cv_groups: str = "blocks"
    region_rule: str = ""
    x_alpha_occupancy: float | None = None
    train_features: np.ndarray | None = field(default=None, repr=False)

    @property
    def traditional_hand_eye(self) -> HandEye:
        return self.traditional.hand_eye

    def table(self) -> list[dict]:
        return [r.as_dict() for r in self.iterations]


def _sphere_rmse(x_s, z_s, p, he: HandEye, radius: float) -> float:
    return fit_sphere(lds_to_workpiece(x_s, z_s, p, he), radius=radius).rmse


def make_sphere_scorer(x_s: np.ndarray, z_s: np.ndarray, tool_position: np.ndarray,
                       hand_eye: HandEye, radius: float) -> Callable[[np.ndarray, np.ndarray], float]:
    """Kernel-2 scorer: compensated known-radius sphere-fit RMSE (mm) of validation points.

    ``scorer(val_idx, Y_pred)`` compensates the points ``val_idx`` (indices into the arrays
    given here, i.e. into Kernel 2's X / Y) with ``Y_pred`` (Δx_s, Δz_s), maps them to W with
    ``hand_eye`` and fits a sphere of the known radius (free centre) → RMSE.
    """
    x_s = np.asarray(x_s, dtype=np.float64)
    z_s = np.asarray(z_s, dtype=np.float64)
    p = np.asarray(tool_position, dtype=np.float64)
    he = HandEye(hand_eye.translation.copy(), hand_eye.angles.copy())
    R = he.rotation
    base = p + he.translation

    def scorer(val_idx: np.ndarray, Y_pred: np.ndarray) -> float:
        idx = np.asarray(val_idx, dtype=np.int64)
        d = np.asarray(Y_pred, dtype=np.float64).reshape(-1, 2)
        if d.shape[0] != idx.shape[0] or not np.all(np.isfinite(d)):
            return float("inf")
        xc = x_s[idx] + d[:, 0]
        zc = z_s[idx] + d[:, 1]
        P = base[idx] + np.outer(xc, R[:, 0]) + np.outer(zc, R[:, 2])
        return float(fit_sphere(P, radius=radius).rmse)

    return scorer


def _check_cancel(cancel):
    if cancel is not None and cancel.is_set():
        raise Cancelled("IABC cancelled")


def _valid_model(result) -> bool:
    return getattr(result, "best_estimator", None) is not None and hasattr(result.best_estimator, "predict")


def _run_iabc(x_s: np.ndarray, z_s: np.ndarray, tool_position: np.ndarray, config: IabcConfig, *,
             progress: ProgressFn | None = None, cancel: threading.Event | None = None,
             automl: Callable | None = None, tool_velocity: np.ndarray | None = None,
             positions_at: Callable[[float], np.ndarray] | None = None,
             profile_index: np.ndarray | None = None) -> IabcResult:
    """Run IABC on sphere-scan points.

    Args:
        x_s, z_s: (N,) measured sensor coordinates, mm.
        tool_position: (N, 3) p_T per point, mm (the caller interpolates them from Scan + sync).
        config: :class:`IabcConfig`.
        progress: ``progress(stage, fraction, message)``; stage in {'subsample', 'kernel1',
            'features', 'automl', 'compensate', 'done'}; fraction of the whole run in [0, 1]
            (monotone; the run may end early).
        cancel: a ``threading.Event``; checked between stages (and inside Kernel 2) →
            :class:`~iabc_ros.core.errors.Cancelled`.
        automl: Kernel 2 callable (default ``iabc_ros.calibration.automl.run_automl``), module docstring.
        tool_velocity: (N, 3) tool velocity per point at ``config.time_offset_s``, mm/s
            (only with ``estimate_time_offset``; derived from ``positions_at`` when omitted).
        positions_at: callable δ (s) → (N, 3) tool positions of all N input points at
            profile stamp + δ, mm (``timeoffset.PointMotion``; its ``velocity_at`` method, if
            any, gives the velocities); ``positions_at(config.time_offset_s)`` must equal
            ``tool_position``. Only with ``estimate_time_offset``.
        profile_index: (N,) profile of each point (``Scan.profile_index()``), for the
            'blocks' CV folds (``config.cv_groups``).
    Returns:
        :class:`IabcResult`.
    Raises:
        CalibrationError (bad input, no sphere, …), Cancelled.
    """
    t_start = time.perf_counter()
    cfg = config
    if automl is None:
        from .automl import run_automl as automl
    later = _later_candidates_mode(cfg)
    max_it = max(int(cfg.max_iterations), 0)
    state = {"frac": 0.0}

    def report(stage: str, frac: float, msg: str) -> None:
        state["frac"] = max(state["frac"], min(1.0, float(frac)))
        if progress is not None:
            progress(stage, state["frac"], msg)

    def it_frac(k: int, within: float) -> float:
        # iteration 0 takes 5 %; iterations 1..max share the rest
        if max_it == 0:
            return within
        return 0.05 + 0.95 * ((k - 1) + within) / max_it

    x_s = np.asarray(x_s, dtype=np.float64).ravel()
    z_s = np.asarray(z_s, dtype=np.float64).ravel()
    p = np.asarray(tool_position, dtype=np.float64)
    n_in = x_s.shape[0]
    if p.ndim != 2 or p.shape != (n_in, 3) or z_s.shape[0] != n_in:
        raise CalibrationError("IABC: x_s, z_s and tool_position (N, 3) disagree in shape")
    _check_cancel(cancel)
    from .automl import REGION_RULES

    if cfg.region_rule not in ("auto", *REGION_RULES):
        raise CalibrationError(
            f"IABC: region_rule must be one of {('auto', *REGION_RULES)}, got {cfg.region_rule!r}")
    report("subsample", 0.0, f"{n_in} points")
    groups = _cv_groups(cfg, n_in, profile_index)
    idx = None
    if n_in > cfg.max_points:
        idx = np.sort(np.random.default_rng(cfg.seed).choice(n_in, size=int(cfg.max_points), replace=False))
        x_s, z_s, p = x_s[idx], z_s[idx], p[idx]
        groups = None if groups is None else groups[idx]
    n = x_s.shape[0]
    held = _holdout(cfg, n, groups)   # (n,) bool: never trained on (None = off)
    takes_groups = _accepts(automl, "groups")
    region_kw = {"region_top": int(cfg.region_top)} if cfg.region_top and _accepts(automl, "region_top") else {}
    # a Kernel-2 callable without ``region_rule`` runs its own rule
    pass_rule = bool(region_kw) and _accepts(automl, "region_rule")
    if pass_rule and cfg.region_rule != "auto":
        region_kw["region_rule"] = cfg.region_rule
    x_alpha_occ = None
    k1_opts = dict(radius=cfg.radius, center=cfg.center, residual=cfg.residual, loss=cfg.loss,
                   method=cfg.method, seed=cfg.seed)

    # ---------------------------------------------------------------- time offset
    dt_fixed = float(cfg.time_offset_s)
    if not np.isfinite(dt_fixed):
        raise CalibrationError(f"IABC: time_offset_s must be finite, got {cfg.time_offset_s!r}")
    dt_solver = None  # (x_s, z_s, init, dt) -> (Kernel1Result, positions at its δ)
    dt_warning = ""
    if cfg.estimate_time_offset:
        dt_solver, dt_warning = _time_offset_solver(cfg, n_in, idx, p, tool_velocity, positions_at, k1_opts)

    def kernel1(xs, zs, p_cur, init, dt_cur, **extra):
        """Kernel 1 (with δ when estimated) → (result, positions at the result's δ)."""
        if dt_solver is None:
            return solve_hand_eye(xs, zs, p_cur, init=init, **extra, **k1_opts), p_cur
        return dt_solver(xs, zs, init, dt_cur, extra)

    # ---------------------------------------------------------------- iteration 0
    _check_cancel(cancel)
    report("kernel1", 0.0, "iteration 0: Kernel 1 (traditional hand-eye)")
    t0 = time.perf_counter()
    k1_0, p = kernel1(x_s, z_s, p, None, dt_fixed)
    if dt_solver is not None and not k1_0.time_offset_estimated:
        # not observable: proceed with δ fixed (the six-parameter solve is already done)
        dt_warning = k1_0.time_offset_reason or "time offset not observable"
        dt_solver = None
    dt_prev = float(k1_0.time_offset_s) if dt_solver is not None else dt_fixed
    t_k1 = time.perf_counter() - t0
    rmse0 = _sphere_rmse(x_s, z_s, p, k1_0.hand_eye, cfg.radius)
    held0 = None if held is None else _sphere_rmse(x_s[held], z_s[held], p[held], k1_0.hand_eye,
                                                   cfg.radius)
    rec0 = IterationRecord(0, rmse0, k1_0.rmse, k1_0.hand_eye, k1_0.std_errors,
                           times={"kernel1_s": t_k1, "total_s": time.perf_counter() - t0},
                           ill_conditioned=k1_0.ill_conditioned, reason=k1_0.reason,
                           time_offset_s=dt_prev, time_offset_std_s=_dt_std(k1_0),
                           rmse_heldout=held0)
    records = [rec0]
    dt_msg = (f", time offset {dt_prev * 1e3:+.4f} ms" if dt_solver is not None else "")
    report("kernel1", it_frac(1, 0.0) if max_it else 1.0,
           f"iteration 0: RMSE {rmse0 * 1e3:.2f} um{dt_msg}")
    if dt_warning:
        report("kernel1", it_frac(1, 0.0) if max_it else 1.0, f"warning: {dt_warning}")

    best = {"k": 0, "rmse": rmse0, "held": held0, "he": k1_0.hand_eye, "k1": k1_0, "model": None,
            "ranges": None, "leaderboard": [], "name": None, "dt": dt_prev}
    automl_results = []
    full_lb: list[dict] = []   # leaderboard of the last iteration that ran the whole preset
    full_k = 0
    carried: list = []         # Candidates carried into the next iteration ([] = whole preset)
    carried_rows: dict = {}
    he_prev = k1_0.hand_eye
    stop_reason = "max_iterations reached" if max_it else "max_iterations = 0"
    for k in range(1, max_it + 1):
        t_it = time.perf_counter()
        times: dict = {}
        # 1. targets from the current hand-eye on the RAW points
        _check_cancel(cancel)
        report("features", it_frac(k, 0.0), f"iteration {k}: features and targets")
        t0 = time.perf_counter()
        fs = sphere_features_targets(x_s, z_s, p, he_prev, radius=cfg.radius, z_l=cfg.z_l)
        times["features_s"] = time.perf_counter() - t0
        valid = np.flatnonzero(fs.valid if held is None else fs.valid & ~held)
        if valid.size < cfg.min_valid_points:
            raise CalibrationError(
                f"IABC: only {valid.size} points meet the ideal sphere (need {cfg.min_valid_points})")
        n_trimmed = 0
        if cfg.trim_sigma:
            tr = trim_targets(fs.X[valid], fs.Y[valid], float(cfg.trim_sigma), seed=cfg.seed)
            valid, n_trimmed = valid[tr.keep], tr.n_trimmed
            times["trim_s"] = time.perf_counter() - t0 - times["features_s"]
        Xv, Yv = fs.X[valid], fs.Y[valid]
        if pass_rule and x_alpha_occ is None:
            auto_rule, x_alpha_occ = _region_rule(cfg, fs.X[fs.valid], n, n_in)
            region_kw.setdefault("region_rule", auto_rule)
        scorer = make_sphere_scorer(x_s[valid], z_s[valid], p[valid], he_prev, cfg.radius)
        group_kw = {"groups": groups[valid]} if groups is not None and takes_groups else {}

        # 2. Kernel 2
        _check_cancel(cancel)
        report("automl", it_frac(k, 0.05), f"iteration {k}: Kernel 2 on {valid.size} points")

        def automl_progress(fraction: float, message: str = "", _k=k) -> None:
            report("automl", it_frac(_k, 0.05 + 0.85 * float(fraction)), f"iteration {_k}: {message}")

        t0 = time.perf_counter()
        if not carried:
            # 'auto' is not passed on, so any Kernel-2 callable of the contract above works
            search_kw = {} if cfg.search == "auto" else {"search": cfg.search}
            res = automl(Xv, Yv, scorer, preset=cfg.preset, cv_folds=cfg.cv_folds, seed=cfg.seed,
                         n_jobs=cfg.workers, progress=automl_progress, cancel=cancel, **search_kw,
                         **group_kw, **region_kw)
            kernel2 = f"whole preset ({_n_candidates(cfg.preset, res)} candidates)"
        elif len(carried) == 1:
            from .automl import refit_carried

            c = carried[0]
            res = refit_carried(Xv, Yv, c, carried_rows.get(c.name), cancel=cancel,
                                note=(f"carried from iteration {k - 1} (its only finalist): refit on "
                                      f"the iteration-{k} data without CV, scores of iteration {k - 1}"))
            kernel2 = f"carried finalist of iteration {k - 1}, refit without CV"
        else:
            # a list of candidates: run_automl cross-validates all of them on all points
            # with the exhaustive folds (= the final round of a halving search)
            res = automl(Xv, Yv, scorer, preset=list(carried), cv_folds=cfg.cv_folds, seed=cfg.seed,
                         n_jobs=cfg.workers, progress=automl_progress, cancel=cancel, **group_kw,
                         **region_kw)
            kernel2 = f"{len(carried)} carried finalists of iteration {k - 1}"
        times["automl_s"] = time.perf_counter() - t0
        if not _valid_model(res):
            raise CalibrationError(f"IABC: Kernel 2 returned no usable estimator in iteration {k}")
        automl_results.append(res)
        model = res.best_estimator
        lb = list(getattr(res, "leaderboard", []) or [])
        if not carried:
            full_lb, full_k = lb, k
        else:
            lb = _merge_leaderboards(lb, full_lb, k, full_k)
        carried, carried_rows = _carry(later, cfg, res, lb)
        name = getattr(res, "best_name", None) or (lb[0].get("name") if lb else type(model).__name__)
        cv_rmse = lb[0].get("mean_rmse") if lb else None

        # 3. compensate every point (features are finite for all points)
        _check_cancel(cancel)
        report("compensate", it_frac(k, 0.92), f"iteration {k}: compensating with {name}")
        t0 = time.perf_counter()
        ok = np.all(np.isfinite(fs.X), axis=1)
        delta = np.zeros((n, 2))
        delta[ok] = np.asarray(model.predict(fs.X[ok]), dtype=np.float64).reshape(-1, 2)
        if not np.all(np.isfinite(delta)):
            raise CalibrationError(f"IABC: the error model of iteration {k} predicts NaN/Inf")
        xc = x_s + delta[:, 0]
        zc = z_s + delta[:, 1]
        times["compensate_s"] = time.perf_counter() - t0

        # 4. Kernel 1 from the current hand-eye on the compensated points
        _check_cancel(cancel)
        report("kernel1", it_frac(k, 0.95), f"iteration {k}: Kernel 1 on compensated points")
        t0 = time.perf_counter()
        k1, p_k = kernel1(xc, zc, p, he_prev, dt_prev, check_radius=False)
        dt_k = float(k1.time_offset_s) if dt_solver is not None else dt_fixed
        times["kernel1_s"] = time.perf_counter() - t0
        # 5. RMSE of the compensated sphere
        rmse = _sphere_rmse(xc, zc, p_k, k1.hand_eye, cfg.radius)
        rmse_h = None if held is None else _sphere_rmse(xc[held], zc[held], p_k[held], k1.hand_eye,
                                                        cfg.radius)
        times["total_s"] = time.perf_counter() - t_it
        records.append(IterationRecord(k, rmse, k1.rmse, k1.hand_eye, k1.std_errors, best_model=name,
                                       cv_rmse=cv_rmse, n_train=int(valid.size), times=times,
                                       ill_conditioned=k1.ill_conditioned, reason=k1.reason,
                                       time_offset_s=dt_k, time_offset_std_s=_dt_std(k1),
                                       kernel2=kernel2, n_trimmed=n_trimmed, rmse_heldout=rmse_h))
        dt_msg = (f", time offset {dt_k * 1e3:+.4f} ms" if dt_solver is not None else "")
        report("kernel1", it_frac(k, 1.0), f"iteration {k}: RMSE {rmse * 1e3:.2f} um ({name}){dt_msg}")
        # the stop rule: on the held-out points when there are any (a model can always
        # lower the RMSE of the points it was trained on)
        score, best_score = (rmse, best["rmse"]) if held is None else (rmse_h, best["held"])
        if score < best_score * (1.0 - cfg.min_improvement):
            best.update(k=k, rmse=rmse, held=rmse_h, he=k1.hand_eye, k1=k1, model=model,
                        ranges=feature_ranges(Xv), leaderboard=lb, name=name, dt=dt_k,
                        support=FeatureSupport.from_features(
                            Xv, cfg.support_bins, cfg.support_min_count, cfg.support_dilate),
                        features=Xv)
            he_prev = k1.hand_eye
            dt_prev, p = dt_k, p_k
        else:
            what = "RMSE" if held is None else "held-out RMSE"
            stop_reason = (f"{what} stopped falling at iteration {k} "
                           f"({score * 1e3:.3f} um vs best {best_score * 1e3:.3f} um)")
            break
    report("done", 1.0, f"best iteration {best['k']}: RMSE {best['rmse'] * 1e3:.2f} um "
                        f"(traditional {rmse0 * 1e3:.2f} um)")
    return IabcResult(
        hand_eye=best["he"], error_model=best["model"], best_iteration=best["k"], iterations=records,
        traditional=k1_0, final_kernel1=best["k1"], rmse_traditional=rmse0, rmse_final=best["rmse"],
        feature_ranges=best["ranges"], leaderboard=best["leaderboard"], best_model_name=best["name"],
        n_points_in=n_in, n_points_used=n, stop_reason=stop_reason,
        time_s=time.perf_counter() - t_start, automl_results=automl_results,
        time_offset_s=float(best["dt"]), time_offset_std_s=_dt_std(best["k1"]),
        time_offset_estimated=dt_solver is not None, time_offset_warning=dt_warning,
        support=best.get("support"), rmse_heldout_traditional=held0, cv_groups=cfg.cv_groups,
        rmse_heldout_final=best["held"],
        region_rule=region_kw.get("region_rule", "decide" if region_kw else ""),
        x_alpha_occupancy=x_alpha_occ, train_features=best.get("features"))


def _region_rule(cfg: IabcConfig, X: np.ndarray, n_used: int, n_in: int) -> tuple[str, float]:
    """('decide' | 'veto', the x_s × α occupancy) for ``region_rule='auto'``, from the
    features ``X`` of the ``n_used`` points Kernel 2 draws from the scan's ``n_in``: a bin's
    count bar is scaled by that fraction, so the occupancy is the coverage check's on the
    whole scan."""
    min_count = max(1, int(round(PAIR_MIN_COUNT * n_used / max(n_in, 1))))
    occ = x_alpha_occupancy(X, min_count)
    return ("veto" if occ >= float(cfg.region_cover) else "decide"), occ


def _later_candidates_mode(cfg: IabcConfig) -> str:
    from .automl import LATER_CANDIDATES_DEFAULT, LATER_CANDIDATES_MODES

    mode = cfg.later_candidates
    if mode not in LATER_CANDIDATES_MODES:
        raise CalibrationError(f"IABC: later_candidates must be one of {', '.join(LATER_CANDIDATES_MODES)}, "
                               f"got {mode!r}")
    if cfg.max_carried is not None and int(cfg.max_carried) < 1:
        raise CalibrationError(f"IABC: max_carried must be >= 1 (or None), got {cfg.max_carried!r}")
    if mode == "auto":
        mode = LATER_CANDIDATES_DEFAULT.get(cfg.preset, "all") if isinstance(cfg.preset, str) else "all"
    return mode


def _n_candidates(preset, res) -> int:
    if not isinstance(preset, str):
        return len(list(preset))
    return len(getattr(res, "leaderboard", None) or []) or 0


def _carry(mode: str, cfg: IabcConfig, res, lb: list[dict]) -> tuple[list, dict]:
    """The candidates the next iteration competes with ([] = the whole preset) and their rows.

    Only candidates of the preset can be carried: a Kernel-2 callable whose names are not
    the preset's (a stand-in) gets the whole preset again."""
    if mode != "finalists":
        return [], {}
    from .automl import finalists
    from .candidates import get_preset

    names = finalists(res, cfg.max_carried)
    try:
        by_name = {c.name: c for c in get_preset(cfg.preset)}
    except (TypeError, ValueError):
        return [], {}
    if not names or any(n not in by_name for n in names):
        return [], {}
    rows = {r["name"]: r for r in lb if r.get("name") in names}
    return [by_name[n] for n in names], rows


def _merge_leaderboards(carried_lb: list[dict], full_lb: list[dict], k: int, full_k: int) -> list[dict]:
    """The carried candidates' rows of iteration k first, then every other candidate of the
    last whole-preset leaderboard (iteration ``full_k``) with its scores and a note."""
    have = {r.get("name") for r in carried_lb}
    out = [dict(r) for r in carried_lb]
    for r in full_lb:
        if r.get("name") in have:
            continue
        row = dict(r)
        note = f"not re-run in iteration {k}: scores of iteration {full_k}"
        row["note"] = note + ("; " + row["note"] if row.get("note") else "")
        out.append(row)
    for i, r in enumerate(out):
        r["rank"] = i + 1
    return out


def _dt_std(k1: Kernel1Result) -> float | None:
    return float(k1.time_offset_std_s) if k1.time_offset_estimated else None


def _time_offset_solver(cfg: IabcConfig, n_in: int, idx, p: np.ndarray, tool_velocity, positions_at,
                        k1_opts: dict):
    """The Kernel-1-with-δ callable of :func:`run_iabc` (on the subsample) and a warning.

    Returns (solver or None, warning): None with the reason when the velocities show that δ
    is not observable (checked once, up front)."""
    from .motion import check_observability
    from .timeoffset import solve_hand_eye_time_offset, velocity_from_positions

    dt0 = float(cfg.time_offset_s)
    sub = (lambda a: a) if idx is None else (lambda a: a[idx])

    def checked(a, what: str) -> np.ndarray:
        a = np.asarray(a, dtype=np.float64)
        if a.shape != (n_in, 3):
            raise CalibrationError(f"IABC: {what} must be ({n_in}, 3), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise CalibrationError(f"IABC: {what} contains NaN or Inf")
        return sub(a)

    if positions_at is not None:
        def pos_at(d):
            return checked(positions_at(float(d)), "positions_at(offset)")

        if hasattr(positions_at, "velocity_at"):
            def vel_at(d):
                return checked(positions_at.velocity_at(float(d)), "positions_at.velocity_at(offset)")
        else:
            def vel_at(d):
                return checked(velocity_from_positions(positions_at, d, cfg.velocity_half_window_s),
                               "velocity from positions_at")
        p0 = pos_at(dt0)
        if np.max(np.abs(p0 - p), initial=0.0) > 1e-6:
            raise CalibrationError(
                "IABC: positions_at(time_offset_s) disagrees with tool_position (by "
                f"{np.max(np.abs(p0 - p)):.3g} mm): build both at the same offset")
        v0 = checked(tool_velocity, "tool_velocity") if tool_velocity is not None else vel_at(dt0)
    elif tool_velocity is not None:
        v_lin = checked(tool_velocity, "tool_velocity")
        p_lin = p.copy()

        def pos_at(d):  # no re-interpolation available: the linear model stands in
            return p_lin + v_lin * (float(d) - dt0)

        def vel_at(d):
            return v_lin
        v0 = v_lin
    else:
        raise CalibrationError("IABC: estimate_time_offset needs tool_velocity or positions_at "
                               "(e.g. timeoffset.PointMotion.from_scan(scan, encoders))")
    ok, why = check_observability(v0)
    if not ok:
        return None, why
    opts = {k: v for k, v in k1_opts.items() if k != "radius"}

    def solver(xs, zs, init, dt, extra):
        return solve_hand_eye_time_offset(xs, zs, pos_at, radius=cfg.radius, time_offset_init=dt,
                                          velocity_at=vel_at, init=init,
                                          rounds=cfg.time_offset_rounds, **extra, **opts)

    return solver, ""


def _cv_groups(cfg: IabcConfig, n: int, profile_index: np.ndarray | None) -> np.ndarray | None:
    """(n,) CV group label of every input point for ``cfg.cv_groups`` (None = random folds)."""
    if cfg.cv_groups == "random":
        return None
    if cfg.cv_groups != "blocks":
        raise CalibrationError(f"IABC: cv_groups must be 'blocks' or 'random', got {cfg.cv_groups!r}")
    block = max(int(cfg.cv_block_profiles), 1)
    if profile_index is not None:
        pi = np.asarray(profile_index, dtype=np.int64).ravel()
        if pi.shape[0] != n:
            raise CalibrationError("IABC: profile_index must have one entry per point")
        return (pi - pi.min()) // block if n else pi
    # no profiles given: blocks of consecutive points (the points come in profile order) of
    # ~``block`` profiles of 800 points, and at least 6 blocks per fold
    per_block = min(block * 800, max(n // (6 * max(int(cfg.cv_folds), 1)), 1))
    return np.arange(n, dtype=np.int64) // per_block


def _accepts(fn: Callable, name: str) -> bool:
    """``fn`` takes the keyword ``name`` (or ``**kwargs``)."""
    try:
        ps = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(q.name == name or q.kind is inspect.Parameter.VAR_KEYWORD for q in ps)


def _holdout(cfg: IabcConfig, n: int, groups: np.ndarray | None) -> np.ndarray | None:
    """(n,) bool: the points never trained on — a seeded ``cfg.holdout_fraction`` of the CV
    groups (whole profile blocks), or of the points with random folds; None when off."""
    f = float(cfg.holdout_fraction)
    if not f > 0.0 or n == 0:
        return None
    if not f < 0.5:
        raise CalibrationError(f"IABC: holdout_fraction must be in [0, 0.5), got {f}")
    rng = np.random.default_rng(cfg.seed + 11)
    if groups is None:
        return rng.random(n) < f
    u = np.unique(groups)
    if u.size < 10:       # too few blocks to spare some: no held-out set
        return None
    pick = rng.choice(u, size=max(1, int(round(f * u.size))), replace=False)
    return np.isin(groups, pick)


@functools.wraps(_run_iabc)
def run_iabc(*args: Any, **kwargs: Any) -> IabcResult:
    cfg = kwargs.get("config", args[3] if len(args) > 3 else None)
    threads = getattr(cfg, "fit_threads", None)
    if threads is None:
        return _run_iabc(*args, **kwargs)
    with threadpool_limits(int(threads)):
        return _run_iabc(*args, **kwargs)
