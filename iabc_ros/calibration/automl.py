"""Kernel 2 of IABC: the AutoML competition that models the sensor's systematic error.

Every candidate is a scikit-learn estimator mapping the four local features
``X = (x_s [mm], d_SZ [mm], alpha [rad], beta [rad])`` to the two compensation targets
``Y = (dx_s, dz_s) [mm]`` (true point = measured point + Y). Candidates are scored by k-fold
cross-validation where the score of a fold is **the sphere-fit RMSE of the compensated
validation points** (computed by a caller-supplied ``scorer``), not the regression loss;
the regression RMSE is recorded beside it for the leaderboard. The winner is refit on all
data.

Presets
-------
``paper``  the 108 candidates of the IABC paper / reference notebook (see
           :func:`paper_candidates` for how the count is reached and where the published
           notebook and the paper text disagree).
``fast``   two ray-constrained polynomial-trend + boosted-residual models
           (:class:`~iabc_ros.calibration.estimators.TrendBoostRegressor` in
           :class:`RayConstrainedRegressor`): the trend extrapolates smoothly off the
           sphere's part of the feature space, the trees take the local rest (benchmark
           and the reason in :func:`fast_candidates`).

Search
------
``search='exhaustive'`` cross-validates every candidate on all points (the paper's
GridSearchCV); ``search='halving'`` is successive halving (:func:`run_automl`): all
candidates on a small seeded subsample, functional duplicates dropped, the best third on a
3x larger one, ..., the last few on all points with the exhaustive folds. ``'auto'`` (the
default) = halving for the presets, exhaustive for candidate lists. Both are
seeded and reproducible, and the leaderboard lists every candidate either way.

Parallelism
-----------
``n_jobs=1`` runs everything in this process, in order. ``n_jobs != 1`` fits the
candidate x fold tasks through :class:`joblib.Parallel`, so any joblib backend works
(loky by default; ``with joblib.parallel_backend('dask'): ...`` for a Dask cluster). Only
unfitted estimators, the data and fold indices are sent to workers; the validation
predictions come back and **the scorer runs in the calling process** unless
``score_in_workers=True``, in which case the scorer must be picklable (a module-level
function or an instance of a module-level class; loky also handles closures through
cloudpickle, other backends may not).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import threading
import time
import warnings
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
from sklearn.model_selection import GroupKFold, KFold

from ..core.errors import CalibrationError, Cancelled
from .candidates import Candidate, get_preset
from .features import FEATURES, TARGETS
from .leaderboard import build_leaderboard, jsonable, write_leaderboard_csv

__all__ = [
    "AutoMLResult",
    "run_automl",
    "make_folds",
    "region_groups",
    "REGION_MAX_POINTS",
    "halving_schedule",
    "SEARCH_MODES",
    "finalists",
    "refit_carried",
    "LATER_CANDIDATES_MODES",
    "LATER_CANDIDATES_DEFAULT",
]



# --------------------------------------------------------------------------------------
# A physically constrained estimator
# --------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------
# Candidates
# --------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------
# Folds
# --------------------------------------------------------------------------------------
def make_folds(n: int, cv_folds: int = 3, seed: int = 0,
               groups: "np.ndarray | None" = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """(train_idx, val_idx) pairs: KFold(shuffle, seed), or GroupKFold(shuffle, seed).

    With ``groups`` (e.g. the profile index of each point, or profile blocks) all points of
    a group land in the same fold, so a model cannot score well by memorising errors that
    are shared by neighbouring points (per-profile pose jitter, spikes) rather than being
    a function of the features.
    """
    if cv_folds < 2:
        raise ValueError("cv_folds must be >= 2")
    idx = np.arange(n)
    if groups is None:
        splitter = KFold(n_splits=cv_folds, shuffle=True, random_state=seed)
        it = splitter.split(idx)
    else:
        groups = np.asarray(groups)
        if groups.shape != (n,):
            raise ValueError("groups must be (N,)")
        if np.unique(groups).size < cv_folds:
            raise CalibrationError(f"need at least {cv_folds} groups for {cv_folds}-fold CV")
        splitter = GroupKFold(n_splits=cv_folds, shuffle=True, random_state=seed)
        it = splitter.split(idx, groups=groups)
    return [(np.sort(tr).astype(np.int64), np.sort(va).astype(np.int64)) for tr, va in it]


#: points of the region holdout's subsample
REGION_MAX_POINTS = 40_000


def region_groups(X: np.ndarray, n_regions: int = 3) -> np.ndarray:
    """(N,) region label by quantiles of x_s: with ``n_regions`` = 3 the two outer labels
    are the laser line's ends, the middle one its centre. Each region is one validation fold
    of :func:`_region_choice`, so a candidate is scored where it has seen no data."""
    v = np.asarray(X, dtype=np.float64)[:, 0]
    q = np.quantile(v, np.linspace(0.0, 1.0, n_regions + 1)[1:-1])
    return np.searchsorted(q, v).astype(np.int64)


#: the region holdout's rules (:func:`region_winner`)
REGION_RULES = ("decide", "veto")


def region_winner(rows: list[dict], rule: str = "decide", tolerance: float = 0.35,
                  veto: float = 0.2) -> dict | None:
    """The winner among leaderboard ``rows`` (best CV first, each with ``mean_rmse`` and
    ``region_rmse``) under the region holdout's ``rule``; None when no row qualifies.

    Only rows whose CV score is within ``tolerance`` of the best one's and whose region
    score is finite can win. ``'decide'``: the lowest region score wins. ``'veto'``: rows
    whose region score is more than ``veto`` above the lowest are out, and the best CV score
    among the others wins: the region holdout catches a model that extrapolates badly
    along the line, and no longer decides between models it scores alike (docs/NO_HARM.md,
    "The region holdout's rule").
    """
    if rule not in REGION_RULES:
        raise ValueError(f"region rule must be one of {REGION_RULES}, got {rule!r}")
    rows = [r for r in rows if math.isfinite(r["mean_rmse"])]
    if not rows:
        return None
    best_cv = min(r["mean_rmse"] for r in rows)
    ok = [r for r in rows if r["mean_rmse"] <= (1.0 + tolerance) * best_cv
          and math.isfinite(r.get("region_rmse", math.inf))]
    if not ok:
        return None
    best_region = min(r["region_rmse"] for r in ok)
    if rule == "decide":
        return min(ok, key=lambda r: r["region_rmse"])
    return min((r for r in ok if r["region_rmse"] <= (1.0 + veto) * best_region),
               key=lambda r: r["mean_rmse"])


def _region_choice(leaderboard: list[dict], cands, X, Y, scorer, cv_folds: int, seed: int,
                   top: int, tolerance: float, threads, check_cancel, rule: str = "decide",
                   veto: float = 0.2) -> None:
    """Score the best ``top`` rows on the region holdout (``region_rmse``, mm) and move the
    winner under ``rule`` (:func:`region_winner`) to the front (in place)."""
    rows = [r for r in leaderboard if math.isfinite(r["mean_rmse"])][:max(top, 0)]
    # only those that can win (within the tolerance of the CV's best) are scored
    rows = [r for r in rows if r["mean_rmse"] <= (1.0 + tolerance) * rows[0]["mean_rmse"]] if rows else []
    if len(rows) < 2:
        return
    n = X.shape[0]
    sub = np.arange(n)
    if n > REGION_MAX_POINTS:
        sub = np.sort(np.random.default_rng(seed + 7).choice(n, REGION_MAX_POINTS, replace=False))
    lab = region_groups(X[sub])
    by_name = {c.name: c for c in cands}
    for row in rows:
        scores = []
        for g in np.unique(lab):
            check_cancel()
            tr, va = sub[lab != g], sub[lab == g]
            est = by_name[row["name"]].make()
            e, _ = _fit_counting_warnings(est, X[tr], Y[tr], threads)
            if e is not None:
                scores.append(math.inf)
                continue
            try:
                scores.append(float(scorer(va, np.asarray(est.predict(X[va]), dtype=np.float64))))
            except Exception:  # noqa: BLE001 - a failed fold scores inf, as in the CV
                scores.append(math.inf)
        row["region_rmse"] = float(np.mean(scores)) if all(map(math.isfinite, scores)) else math.inf
        row["region_fold_rmse"] = scores
    win = region_winner(rows, rule, tolerance, veto)
    if win is None:
        return
    if win is not leaderboard[0]:
        win["region_choice"] = True
        how = "chosen by the region holdout" if rule == "decide" else (
            "the CV's best the region holdout did not veto")
        win["note"] = ((win["note"] + "; ") if win.get("note") else "") + (
            f"{how} ({win['region_rmse'] * 1e3:.2f} um against "
            f"{leaderboard[0]['region_rmse'] * 1e3:.2f} um for the CV's best)")
        leaderboard.remove(win)
        leaderboard.insert(0, win)
        for j, r in enumerate(leaderboard):
            r["rank"] = j + 1


# --------------------------------------------------------------------------------------
# The competition
# --------------------------------------------------------------------------------------
@dataclass
class AutoMLResult:
    """Outcome of :func:`run_automl`.

    Attributes:
        best_estimator: the winner refit on all (X, Y); ``predict(X) -> (N, 2)`` mm.
        best_name: its candidate name.
        leaderboard: one dict per candidate, best first: rank, name, family, params,
            mean_rmse, std_rmse, fold_rmse (mm; inf for a failed fold),
            mean_regression_rmse (mm, RMS length of the 2-D residual), fit_time_s and
            score_time_s (mean per fold), n_warnings, warnings ({category: count}), note.
        total_time_s: wall time of the whole run (incl. the refit).
        n_points, cv_folds, seed: what was run.
        warnings: {category: count} over all fits (suppressed, counted).
        search: 'exhaustive' or 'halving' (the mode that ran).
        rounds: per search round {round, n_points, n_candidates, time_s}, then the refit
            ({round: 'refit', ...}); one round for the exhaustive search.
        finalists: names of the candidates that reached the last round, best first (every
            candidate for the exhaustive search; the single finalist of a halving search
            that refits it at once). What IABC carries into its later iterations
            (``iabc.IabcConfig.later_candidates``).
    """

    best_estimator: Any
    best_name: str
    leaderboard: list[dict]
    total_time_s: float
    n_points: int = 0
    cv_folds: int = 3
    seed: int = 0
    warnings: dict = field(default_factory=dict)
    search: str = "exhaustive"
    rounds: list = field(default_factory=list)
    finalists: list = field(default_factory=list)
    #: seconds of the region holdout (0 when off)
    region_time_s: float = 0.0
    #: the region holdout's rule (:func:`region_winner`; '' when off)
    region_rule: str = ""

    @property
    def best(self) -> dict:
        return self.leaderboard[0]

    def leaderboard_csv(self, path: "str | os.PathLike", units: str = "m") -> None:
        """Write the leaderboard as CSV atomically (lengths in metres unless units='mm')."""
        write_leaderboard_csv(self.leaderboard, path, units=units)


def _fit_fold(est, X, Y, train_idx, val_idx, scorer=None, threads=None) -> dict:
    """Worker task: fit on the train fold, predict the validation fold (optionally score).

    Never raises: an exception becomes ``error``; warnings are recorded and counted.
    """
    with _limits(threads):
        return _fit_fold_inner(est, X, Y, train_idx, val_idx, scorer)


def _fit_fold_inner(est, X, Y, train_idx, val_idx, scorer) -> dict:
    out: dict[str, Any] = {"pred": None, "error": None, "fit_time": 0.0, "warnings": {},
                           "score": None, "score_time": 0.0}
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        t0 = time.perf_counter()
        try:
            est.fit(X[train_idx], Y[train_idx])
            pred = np.asarray(est.predict(X[val_idx]), dtype=np.float64)
            if pred.shape != (len(val_idx), 2):
                raise ValueError(f"predict returned shape {pred.shape}, expected ({len(val_idx)}, 2)")
            out["pred"] = pred
        except Exception as e:  # noqa: BLE001 - a failing candidate must not end the run
            out["error"] = f"{type(e).__name__}: {e}".splitlines()[0][:300]
        out["fit_time"] = time.perf_counter() - t0
        if scorer is not None and out["pred"] is not None:
            out["score"], out["score_time"], err = _score(scorer, val_idx, out["pred"])
            if err:
                out["error"] = err
    out["warnings"] = dict(Counter(r.category.__name__ for r in rec))
    return out


def _score(scorer, val_idx, pred) -> tuple[float, float, "str | None"]:
    t0 = time.perf_counter()
    try:
        s = float(scorer(val_idx, pred))
        err = None if math.isfinite(s) else f"scorer returned {s}"
    except Cancelled:
        raise
    except Exception as e:  # noqa: BLE001
        s, err = math.inf, f"scorer failed: {type(e).__name__}: {e}".splitlines()[0][:300]
    if not math.isfinite(s):
        s = math.inf
    return s, time.perf_counter() - t0, err


def _check_inputs(X, Y) -> tuple[np.ndarray, np.ndarray]:
    X = np.ascontiguousarray(X, dtype=np.float64)
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != len(FEATURES):
        raise ValueError(f"X must be (N, {len(FEATURES)}) = x_s, d_sz, alpha, beta; got {X.shape}")
    if Y.shape != (X.shape[0], len(TARGETS)):
        raise ValueError(f"Y must be (N, 2) = dx_s, dz_s; got {Y.shape} for N={X.shape[0]}")
    if not (np.isfinite(X).all() and np.isfinite(Y).all()):
        raise ValueError("X and Y must be finite (drop NaN rows first)")
    return X, Y


#: Search modes of :func:`run_automl`; 'auto' = the preset's default (``DEFAULT_SEARCH``).
SEARCH_MODES = ("auto", "exhaustive", "halving")
#: Default search per preset name ('exhaustive' for a list of candidates).
DEFAULT_SEARCH = {"paper": "halving", "fast": "halving"}
#: Default halving parameters (factor, min_points, final candidates) per preset name.
#: (factor, min_points, final candidates, cross-validate a single finalist on all points)
HALVING_DEFAULTS = {"paper": (3, 8000, 4, True), "fast": (27, 8000, 1, False)}
#: ... for a list of candidates.
HALVING_DEFAULT = (3, 8000, 4, True)


def halving_schedule(n: int, n_candidates: int, factor: int = 3, min_points: int = 8000,
                     final_candidates: int = 4) -> list[tuple[int, int]]:
    """Rounds of the successive-halving search → [(points, candidates), ...].

    The candidate count shrinks by ``factor`` per round (never below
    ``final_candidates``) and the point count grows geometrically from
    ``max(min_points, n / factor**R)`` to ``n`` in the last round (R = rounds − 1). A
    single round (= the exhaustive search) when there are no more candidates than
    ``final_candidates`` or too few points to subsample."""
    if factor < 2:
        raise ValueError("halving factor must be >= 2")
    if final_candidates < 1:
        raise ValueError("halving final_candidates must be >= 1")
    if n_candidates <= final_candidates:
        return [(n, n_candidates)]
    R = max(1, math.ceil(math.log(n_candidates / final_candidates) / math.log(factor) - 1e-9))
    ks = [n_candidates]
    for _ in range(R):
        ks.append(max(final_candidates, math.ceil(ks[-1] / factor)))
    n0 = max(int(min_points), math.ceil(n / factor ** R))
    if n0 >= n:
        return [(n, n_candidates)]
    ns = [int(round(n0 * (n / n0) ** (r / R))) for r in range(R)] + [n]
    return list(zip(ns, ks))


def run_automl(X, Y, scorer: Callable[[np.ndarray, np.ndarray], float], *,
               preset: "str | Sequence[Candidate]" = "fast", cv_folds: int = 3, seed: int = 0,
               n_jobs: int = 1, progress: "Callable[[float, str], None] | None" = None,
               cancel: "threading.Event | None" = None, groups: "np.ndarray | None" = None,
               score_in_workers: bool = False, threads: "int | None" = None,
               min_points: int = 30, search: str = "auto", halving_factor: "int | None" = None,
               halving_min_points: "int | None" = None,
               halving_final: "int | None" = None,
               halving_final_cv: "bool | None" = None, region_top: int = 0,
               region_tolerance: float = 0.35, region_rule: str = "decide",
               region_veto: float = 0.2) -> AutoMLResult:
    """Run the Kernel-2 competition and refit the winner on all data.

    Args:
        X: (N, 4) float64 features (x_s mm, d_SZ mm, alpha rad, beta rad).
        Y: (N, 2) float64 targets (dx_s, dz_s) mm.
        scorer: ``scorer(val_idx (n,) int64, Y_pred (n, 2) mm) -> float``: the compensated
            sphere-fit RMSE (mm) of the validation points ``X[val_idx]``; lower is better.
            A non-finite value or an exception marks that fold as failed (inf).
        preset: 'fast', 'paper', or a list of :class:`Candidate`.
        cv_folds: k of the k-fold CV.
        seed: seeds the folds (estimators use random_state=1); same seed -> same leaderboard.
        n_jobs: 1 = serial in this process; otherwise joblib workers over candidate x fold.
        progress: called as ``progress(fraction in [0, 1], message)`` after each
            candidate x fold and after the refit.
        cancel: a ``threading.Event``; checked between fits, raises ``Cancelled``.
        groups: optional (N,) group labels (e.g. profile blocks) for GroupKFold.
        score_in_workers: evaluate the scorer in the workers (needs a picklable scorer).
        threads: cap on the OpenMP/BLAS threads of each fit (threadpoolctl). None = the
            library default (all cores in this process; loky workers get cores // n_jobs).
            On a busy shared machine 1 avoids OpenMP spin-wait oversubscription, which
            can make HistGradientBoosting fits 5-10x slower.
        min_points: fewer points than this is a CalibrationError.
        search: 'exhaustive' (every candidate, k-fold CV on all points), 'halving'
            (successive halving, below) or 'auto' (``DEFAULT_SEARCH`` of the preset:
            halving for the 'paper' and 'fast' presets, exhaustive for a candidate list).
        halving_factor, halving_min_points, halving_final: the halving schedule (None =
            ``HALVING_DEFAULTS`` of the preset: 3 / 8000 / 4 for 'paper', 27 / 8000 / 1 for
            'fast'; :func:`halving_schedule` gives the nested subsample sizes): every candidate is
            cross-validated on a seeded subsample of ~max(``halving_min_points``,
            N / factor^R) points; fold 1 of every candidate runs first, and a candidate
            whose fold-1 validation predictions equal an earlier candidate's bit for bit is
            a functional duplicate (the paper grid has many: a bias column that the scaler
            zeroes or the trees ignore, interaction_only at degree 1, ElasticNet's alpha=1
            shrinking every coefficient to 0) and is not fitted further; a candidate
            declared ``same_as`` an earlier one (:class:`Candidate`; 31 of the paper grid)
            is not fitted at all. The best
            max(``halving_final``, ceil(distinct / factor)) go on to the next, factor-times
            larger nested subsample, ...; as soon as at most ``halving_final`` are left (or
            when another subsampled round would cost more point-fits than cross-validating
            the extra survivors on all points, i.e. (keep − final)·N < keep·n_next) they
            are cross-validated on **all** points with exactly the folds of the
            exhaustive search, so their leaderboard rows equal the exhaustive ones and the
            winner is the exhaustive winner whenever it survives the earlier rounds (checked
            by ``bench/automl_winner.py``). Ties are broken by grid order in every round, as
            in the exhaustive leaderboard, so an earlier duplicate is the one kept.
        halving_final_cv: with a single finalist, still cross-validate it on all points
            (True) or refit it at once (False: its leaderboard scores stay those of its last
            subsampled round, noted in the row; the choice is the same either way). None =
            the preset's default (True for 'paper' and lists, False for 'fast').
        region_top, region_tolerance: the region holdout (:func:`region_groups`): the best
            ``region_top`` candidates of the CV are also scored on regions of feature space
            they were not trained on (the thirds of x_s: the line's ends are extrapolated
            from its middle and the other end), on a seeded subsample of at most
            :data:`REGION_MAX_POINTS`; among those whose CV score is within
            ``region_tolerance`` (35 %) of the best, the lowest region score wins. A model
            that only looks good on the sphere because it uses one feature as a stand-in
            for another fails there. 0 (the default of this function) = off, the CV alone
            decides; IABC turns it on (``iabc.IabcConfig.region_top``, 3).
        region_rule, region_veto: ``'decide'`` (above) or ``'veto'``: among those within
            the tolerance, candidates whose region score is more than ``region_veto`` (20 %)
            above the lowest are out and the best CV score of the others wins
            (:func:`region_winner`). IABC chooses the rule from the scan's x_s × α coverage
            (``iabc.IabcConfig.region_rule``).
    Returns:
        AutoMLResult (``search``, ``rounds``: per round points, candidates, seconds).
        With halving the leaderboard holds every candidate: the finalists first (scored on
        all points), then those eliminated in each earlier round, their scores from the
        subsample of their last round (``n_points_scored``, ``search_round``, and a note).
    Raises:
        Cancelled, CalibrationError (too few points, every candidate failed), ValueError.
    """
    t_start = time.perf_counter()
    if region_rule not in REGION_RULES:
        raise ValueError(f"region_rule must be one of {REGION_RULES}, got {region_rule!r}")
    X, Y = _check_inputs(X, Y)
    cands = get_preset(preset)
    n = X.shape[0]
    if n < max(min_points, 2 * cv_folds):
        raise CalibrationError(f"AutoML needs at least {max(min_points, 2 * cv_folds)} points, got {n}")
    if search not in SEARCH_MODES:
        raise ValueError(f"search must be one of {', '.join(SEARCH_MODES)}, got {search!r}")
    if search == "auto":
        search = DEFAULT_SEARCH.get(preset, "exhaustive") if isinstance(preset, str) else "exhaustive"
    hd = HALVING_DEFAULTS.get(preset, HALVING_DEFAULT) if isinstance(preset, str) else HALVING_DEFAULT
    halving_factor = hd[0] if halving_factor is None else int(halving_factor)
    halving_min_points = hd[1] if halving_min_points is None else int(halving_min_points)
    halving_final = hd[2] if halving_final is None else int(halving_final)
    halving_final_cv = hd[3] if halving_final_cv is None else bool(halving_final_cv)
    if search == "halving":
        schedule = halving_schedule(n, len(cands), halving_factor, halving_min_points, halving_final)
    else:
        schedule = [(n, len(cands))]
    folds = make_folds(n, cv_folds, seed, groups)
    total_steps = sum(k for _, k in schedule) * cv_folds + 1
    n_done = [0]
    results: dict[tuple[int, int], dict] = {}   # results of each candidate's last round
    warn_total: Counter = Counter()
    rounds: list[dict] = []
    perm = np.random.default_rng(seed).permutation(n) if len(schedule) > 1 else None

    def check_cancel():
        if cancel is not None and cancel.is_set():
            raise Cancelled("AutoML cancelled")

    def run_tasks(r: int, tasks: list[tuple[int, int]], rfolds, n_r: int) -> None:
        tag = f" [round {r}, {n_r} points]" if len(schedule) > 1 else ""

        def finish(ci: int, k: int, res: dict) -> None:
            val_idx = rfolds[k][1]
            if res["pred"] is not None and res["error"] is None and res["score"] is None:
                res["score"], res["score_time"], err = _score(scorer, val_idx, res["pred"])
                if err:
                    res["error"] = err
            if res["pred"] is not None:
                rr = Y[val_idx] - res["pred"]
                res["reg_rmse"] = float(np.sqrt(np.mean(np.sum(rr * rr, axis=1))))
                res["pred_hash"] = hashlib.blake2b(np.ascontiguousarray(res["pred"]).tobytes(),
                                                   digest_size=16).hexdigest()
            else:
                res["reg_rmse"] = math.inf
            if res["error"] is not None or res["score"] is None:
                res["score"] = math.inf
            res["pred"] = None  # free memory
            results[(ci, k)] = res
            warn_total.update(res["warnings"])
            n_done[0] += 1
            if progress is not None:
                msg = (f"{cands[ci].name} fold {k + 1}/{cv_folds}{tag}: "
                       + (f"rmse {res['score'] * 1e3:.2f} um" if math.isfinite(res["score"])
                          else f"failed ({res['error']})"))
                progress(min(n_done[0] / total_steps, 0.999), msg)

        worker_scorer = scorer if score_in_workers else None
        if n_jobs == 1:
            for ci, k in tasks:
                check_cancel()
                tr, va = rfolds[k]
                finish(ci, k, _fit_fold(cands[ci].make(), X, Y, tr, va, worker_scorer, threads))
            return
        from joblib import Parallel, delayed

        check_cancel()

        def jobs():
            return (delayed(_indexed)(ci, k, _fit_fold, cands[ci].make(), X, Y, rfolds[k][0],
                                      rfolds[k][1], worker_scorer, threads) for ci, k in tasks)

        try:
            gen = Parallel(n_jobs=n_jobs, return_as="generator_unordered")(jobs())
        except ValueError:  # a backend without result generators (multiprocessing): all at once
            gen = iter(Parallel(n_jobs=n_jobs)(jobs()))
        try:
            for ci, k, res in gen:
                finish(ci, k, res)
                check_cancel()
        finally:
            if hasattr(gen, "close"):
                with warnings.catch_warnings():  # joblib warns about the tasks it cancels
                    warnings.simplefilter("ignore")
                    gen.close()  # aborts the tasks still queued / running when we leave early

    alive = list(range(len(cands)))
    index = {c.name: i for i, c in enumerate(cands)}
    eliminated: list[list[dict]] = []   # rows of the candidates dropped after each round
    r = 0
    while True:
        n_r = schedule[r][0] if len(alive) > halving_final else n
        final = n_r >= n
        rn = len(rounds) + 1    # rounds are numbered as run (a skipped schedule entry is not)
        t_r = time.perf_counter()
        if final:
            rfolds = folds
        else:
            sub = np.sort(perm[:n_r]).astype(np.int64)
            local = make_folds(n_r, cv_folds, seed, None if groups is None else np.asarray(groups)[sub])
            rfolds = [(sub[tr], sub[va]) for tr, va in local]
        dups: dict[int, int] = {}
        declared: dict[int, int] = {}   # structural duplicates (Candidate.same_as): not fitted
        if final:
            run_tasks(rn, [(ci, k) for ci in alive for k in range(cv_folds)], rfolds, n_r)
        else:
            alive_set = set(alive)
            for ci in alive:
                tw = index.get(cands[ci].same_as) if cands[ci].same_as else None
                if tw is not None and tw < ci and tw in alive_set and not cands[tw].same_as:
                    declared[ci] = tw
            # fold 1 of every candidate first: bitwise-identical validation predictions mark a
            # functional duplicate of an earlier candidate (e.g. a bias column that the
            # scaler zeroes), which is not fitted further
            run_tasks(rn, [(ci, 0) for ci in alive if ci not in declared], rfolds, n_r)
            first: dict[str, int] = {}
            for ci in alive:
                if ci in declared:
                    continue
                h = results[(ci, 0)].get("pred_hash")
                if h is None or not math.isfinite(results[(ci, 0)]["score"]):
                    continue
                if h in first:
                    dups[ci] = first[h]
                else:
                    first[h] = ci
            for ci, tw in declared.items():
                dups[ci] = dups.get(tw, tw)     # the twin's representative
            run_tasks(rn, [(ci, k) for ci in alive if ci not in dups for k in range(1, cv_folds)],
                      rfolds, n_r)
        distinct = [ci for ci in alive if ci not in dups]
        rows = build_leaderboard(cands, results, cv_folds, distinct)
        for row in rows:
            row["search_round"] = rn
            row["n_points_scored"] = int(n_r)
        by_name = {row["name"]: row for row in rows}
        dup_rows = []
        for ci, rep in dups.items():
            row = json.loads(json.dumps(by_name[cands[rep].name]))
            if ci in declared:
                why = (f"structural duplicate of {cands[ci].same_as}, declared by the candidate list); "
                       f"not fitted in round {rn}")
                fit_t = 0.0
            else:
                why = (f"bitwise-identical validation predictions on fold 1 of round {rn}, {n_r} "
                       f"points); not fitted further")
                fit_t = float(results[(ci, 0)]["fit_time"])
            row.update(name=cands[ci].name, family=cands[ci].family, params=jsonable(cands[ci].params),
                       fit_time_s=fit_t, score_time_s=0.0 if ci in declared else row["score_time_s"],
                       note=(f"halving: duplicate of {cands[rep].name} ({why}, "
                             f"scores are those of {cands[rep].name}"))
            dup_rows.append(row)
        rounds.append({"round": rn, "n_points": int(n_r), "n_candidates": len(alive),
                       "n_duplicates": len(dups), "time_s": time.perf_counter() - t_r})
        if final:
            final_rows = rows
            break
        keep = max(halving_final, math.ceil(len(distinct) / halving_factor))
        r_next = min(r + 1, len(schedule) - 1)
        n_next = schedule[r_next][0]
        if n_next < n and (keep - halving_final) * n < keep * n_next:
            # one more subsampled round would cost more than cross-validating the few extra
            # candidates on all points: go to the final round with all `keep` of them
            r_next = len(schedule) - 1
        survivors = rows[:keep]
        out = rows[keep:]
        single = (not halving_final_cv and len(survivors) == 1
                  and math.isfinite(survivors[0]["mean_rmse"]))
        for row in out:
            row["note"] = (f"halving: eliminated after round {rn} (scored on {n_r} points)"
                           + ("; " + row["note"] if row["note"] else ""))
        gone = out + dup_rows
        gone.sort(key=lambda row: (row["mean_rmse"], row["std_rmse"], index[row["name"]]))
        eliminated.append(gone)
        if single:
            survivors[0]["note"] = (f"halving: single finalist, refit on all points without a "
                                    f"full-data CV (scores from round {rn}, {n_r} points)"
                                    + ("; " + survivors[0]["note"] if survivors[0]["note"] else ""))
            final_rows = survivors
            break
        alive = sorted(index[row["name"]] for row in survivors)
        r = r_next
    finalist_names = [row["name"] for row in final_rows if math.isfinite(row["mean_rmse"])]
    leaderboard = final_rows + [row for rows_r in reversed(eliminated) for row in rows_r]
    for i, row in enumerate(leaderboard):
        row["rank"] = i + 1
    all_warn: Counter = Counter(warn_total)

    if region_top:
        check_cancel()
        t_reg = time.perf_counter()
        _region_choice(leaderboard, cands, X, Y, scorer, cv_folds, seed, int(region_top),
                       float(region_tolerance), threads, check_cancel, region_rule,
                       float(region_veto))
        region_s = time.perf_counter() - t_reg
        if leaderboard[0].get("region_choice") and leaderboard[0]["name"] not in finalist_names[:1]:
            # what later IABC iterations carry: the winner first
            # (as many as before: a single finalist stays single)
            w = leaderboard[0]["name"]
            finalist_names = ([w] + [f for f in finalist_names if f != w])[:max(len(finalist_names), 1)]
    else:
        region_s = 0.0

    # refit the winner on all data (next best if the refit itself fails)
    t_refit = time.perf_counter()
    best_est, best_name = None, None
    for row in leaderboard:
        if not math.isfinite(row["mean_rmse"]):
            break
        check_cancel()
        cand = next(c for c in cands if c.name == row["name"])
        est = cand.make()
        e, rec = _fit_counting_warnings(est, X, Y, threads)
        if e is not None:
            row["note"] = (row["note"] + "; " if row["note"] else "") + f"refit failed: {type(e).__name__}: {e}"
            continue
        all_warn.update(rec)
        best_est, best_name = est, cand.name
        break
    if best_est is None:
        notes = "; ".join(f"{r['name']}: {r['note']}" for r in leaderboard[:3])
        raise CalibrationError(f"every AutoML candidate failed ({notes})")
    # the refit winner must be rank 1
    if leaderboard[0]["name"] != best_name:
        i = next(j for j, r in enumerate(leaderboard) if r["name"] == best_name)
        leaderboard.insert(0, leaderboard.pop(i))
        for j, r in enumerate(leaderboard):
            r["rank"] = j + 1
    if progress is not None:
        progress(1.0, f"refit {best_name} on {n} points")
    rounds.append({"round": "refit", "n_points": int(n), "n_candidates": 1,
                   "time_s": time.perf_counter() - t_refit})
    return AutoMLResult(best_estimator=best_est, best_name=best_name, leaderboard=leaderboard,
                        total_time_s=time.perf_counter() - t_start, n_points=n,
                        cv_folds=cv_folds, seed=seed, warnings=dict(all_warn), search=search,
                        rounds=rounds, finalists=finalist_names, region_time_s=region_s,
                        region_rule=region_rule if region_top else "")


def _fit_counting_warnings(est, X, Y, threads) -> tuple[Exception | None, Counter]:
    """Fit ``est`` with ``threads`` BLAS/OpenMP threads; (the exception or None, the warnings
    raised, counted by category)."""
    with warnings.catch_warnings(record=True) as rec, _limits(threads):
        warnings.simplefilter("always")
        try:
            est.fit(X, Y)
            err = None
        except Exception as e:  # noqa: BLE001
            err = e
    return err, Counter(r.category.__name__ for r in rec)


def _limits(threads):
    if threads is None:
        import contextlib

        return contextlib.nullcontext()
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=threads)


def _indexed(ci, k, fn, *args):
    return ci, k, fn(*args)


# --------------------------------------------------------------------------------------
# Carrying finalists into the later IABC iterations
# --------------------------------------------------------------------------------------
#: Kernel-2 candidates of IABC iterations >= 2 (``iabc.IabcConfig.later_candidates``):
#: 'all' = the whole preset again, 'finalists' = only the previous iteration's finalists,
#: 'auto' = ``LATER_CANDIDATES_DEFAULT`` of the preset.
LATER_CANDIDATES_MODES = ("auto", "all", "finalists")
#: ... per preset name ('all' for a candidate list). 'paper': its 108-candidate halving
#: search costs ~300-400 s per iteration on 2 cores and its later iterations only confirm
#: (or swap near-ties among) the finalists of iteration 1, whose features move by
#: micrometres; 'fast': its single finalist is refit without a new search or region
#: holdout (the search and the holdout cost ~15 s per iteration on 184 k points and chose
#: the same model or a near-tie).
LATER_CANDIDATES_DEFAULT = {"paper": "finalists", "fast": "finalists"}


def finalists(result, max_n: "int | None" = None) -> list[str]:
    """Names of a Kernel-2 result's finalists, best first (at most ``max_n``).

    ``result.finalists`` when the result has it (:class:`AutoMLResult`); otherwise (any
    Kernel-2 callable of the IABC contract) every leaderboard row with a finite score."""
    names = list(getattr(result, "finalists", None) or [])
    if not names:
        names = [r["name"] for r in (getattr(result, "leaderboard", None) or [])
                 if math.isfinite(float(r.get("mean_rmse", math.inf)))]
    if max_n is not None:
        if int(max_n) < 1:
            raise ValueError(f"max_n must be >= 1, got {max_n!r}")
        names = names[:int(max_n)]
    return names


def refit_carried(X, Y, candidate: Candidate, row: "dict | None" = None, *,
                  threads: "int | None" = None, cancel: "threading.Event | None" = None,
                  note: str = "") -> AutoMLResult:
    """A competition of one: refit ``candidate`` on all (X, Y) without cross-validation.

    What an IABC iteration that carries a single finalist runs (there is nothing to
    choose, so a CV would only re-measure a score nobody uses). The leaderboard row is a
    copy of ``row`` (the candidate's row of the previous iteration, scores included) with
    ``note`` prepended; ``search`` = 'carried'."""
    t0 = time.perf_counter()
    X, Y = _check_inputs(X, Y)
    if cancel is not None and cancel.is_set():
        raise Cancelled("AutoML cancelled")
    est = candidate.make()
    e, rec = _fit_counting_warnings(est, X, Y, threads)
    if e is not None:
        raise CalibrationError(f"refit of the carried candidate {candidate.name} failed: "
                               f"{type(e).__name__}: {e}".splitlines()[0][:300]) from None
    warn = dict(rec)
    base = json.loads(json.dumps(row, default=float)) if row is not None else {
        "name": candidate.name, "family": candidate.family, "params": jsonable(candidate.params),
        "mean_rmse": math.nan, "std_rmse": math.nan, "fold_rmse": [], "mean_regression_rmse": math.nan,
        "fold_regression_rmse": [], "fit_time_s": 0.0, "score_time_s": 0.0, "n_warnings": 0,
        "warnings": {}, "note": ""}
    base.update(rank=1, name=candidate.name, family=candidate.family,
                note=note + ("; " + base["note"] if base.get("note") else ""))
    t = time.perf_counter() - t0
    return AutoMLResult(best_estimator=est, best_name=candidate.name, leaderboard=[base],
                        total_time_s=t, n_points=X.shape[0], warnings=warn, search="carried",
                        rounds=[{"round": "refit", "n_points": int(X.shape[0]), "n_candidates": 1,
                                 "time_s": t}],
                        finalists=[candidate.name])
