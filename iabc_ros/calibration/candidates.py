"""Kernel 2's candidates: the paper's 108 and the ``fast`` preset, as factories of unfitted
scikit-learn estimators (:class:`Candidate`), and the preset lookup."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import Any, Callable, Sequence

from sklearn.ensemble import HistGradientBoostingRegressor
from sklearn.linear_model import ElasticNet, LinearRegression
from sklearn.multioutput import MultiOutputRegressor
from sklearn.neural_network import MLPRegressor
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import PolynomialFeatures, StandardScaler
from sklearn.svm import LinearSVR

from .estimators import RANDOM_STATE, RayConstrainedRegressor, TrendBoostRegressor


@dataclass(frozen=True)
class Candidate:
    """One competitor: a name, a family and a factory for a fresh unfitted estimator.

    ``make`` is called once per fold and once for the refit; the estimator it returns is
    what gets sent to a worker (the factory itself never is, so a lambda is fine).
    ``params`` (JSON-able) is what the leaderboard shows.
    ``same_as``: the name of an EARLIER candidate of the same list that this one equals by
    construction (bit-identical predictions on any data, e.g. PolynomialFeatures of degree 1
    with and without ``interaction_only``). The halving search does not fit it at all (it
    is listed as a duplicate with its twin's scores); the exhaustive search ignores it.
    """

    name: str
    family: str
    make: Callable[[], Any]
    params: dict = field(default_factory=dict)
    same_as: "str | None" = None


def _poly(degree: int, interaction_only: bool, include_bias: bool) -> PolynomialFeatures:
    return PolynomialFeatures(degree=degree, interaction_only=interaction_only,
                              include_bias=include_bias)


def _make_linear(degree, interaction_only, include_bias, fit_intercept):
    return Pipeline([("poly", _poly(degree, interaction_only, include_bias)),
                     ("scaler", StandardScaler()),
                     ("reg", LinearRegression(fit_intercept=fit_intercept))])


def _make_elasticnet(degree, interaction_only, include_bias, l1_ratio):
    # sklearn's ElasticNet fits the two targets independently (same as MultiOutputRegressor)
    return Pipeline([("poly", _poly(degree, interaction_only, include_bias)),
                     ("scaler", StandardScaler()),
                     ("reg", ElasticNet(l1_ratio=l1_ratio, random_state=RANDOM_STATE))])


def _make_svr(C, epsilon):
    return Pipeline([("scaler", StandardScaler()),
                     ("reg", MultiOutputRegressor(LinearSVR(C=C, epsilon=epsilon,
                                                            random_state=RANDOM_STATE)))])


def _make_mlp(hidden, max_iter):
    return Pipeline([("scaler", StandardScaler()),
                     ("reg", MultiOutputRegressor(MLPRegressor(
                         hidden_layer_sizes=(hidden,), max_iter=max_iter, activation="relu",
                         solver="adam", learning_rate_init=0.001, alpha=0.0001,
                         random_state=RANDOM_STATE)))])


def _make_hgbm(degree, interaction_only, include_bias, l2_regularization):
    # no scaler: tree splits are invariant to per-feature affine maps
    return Pipeline([("poly", _poly(degree, interaction_only, include_bias)),
                     ("reg", MultiOutputRegressor(HistGradientBoostingRegressor(
                         l2_regularization=l2_regularization, random_state=RANDOM_STATE)))])


def _fmt(v) -> str:
    return str(int(v)) if isinstance(v, bool) else f"{v:g}"


def paper_candidates() -> list[Candidate]:
    """The paper's 108 candidates, in the reference notebook's grid order.

    How the count is reached (grid of the authors' notebook ``main_of_IABC.ipynb``,
    ``ens()``; PolynomialFeatures grid = degree {1,2,3} x interaction_only {T,F} x
    include_bias {T,F} = 12 settings):

    ====================  =========================================  =====
    Linear                12 poly x fit_intercept {True, False}         24
    ElasticNet            12 poly x l1_ratio {0.1, 0.5, 0.8}            36
    LinearSVR             C {0.1, 1} x epsilon {0.01, 0.1}               4
    MLP                   hidden {10, 50, 100, 200} x max_iter {500, 1000}  8
    HistGradientBoosting  12 poly x l2_regularization {0, 0.01, 0.1}    36
    ====================  =========================================  =====
    total 108. The ``fit_intercept`` factor of the Linear family is not in the paper's
    text but is what makes 108.

    Readings where the sources disagree:
    - MLP hidden sizes are 10/50/100/200 (notebook; the paper's "[10,50,20,200]" is a typo).
    - MLP and SVR use the raw four features (paper text and DESIGN). The published
      notebook's pipeline keeps a default ``PolynomialFeatures()`` step for them
      (degree 2 with bias), which contradicts its own paper; we follow the text.
    - random_state = 1 everywhere (paper); the notebook used 0 for ElasticNet, LinearSVR
      and MLP.
    - Scaling: StandardScaler after the polynomial features for Linear/ElasticNet and
      before SVR/MLP (as the notebook); no scaler for HGBM (trees are invariant).
    - Single-output regressors are fitted per target (MultiOutputRegressor), MLP too as in
      the notebook; LinearRegression and ElasticNet fit both targets natively (same maths).
    - Everything else is scikit-learn's default (ElasticNet alpha=1, LinearSVR
      max_iter=1000, MLP adam/relu/lr 0.001/alpha 1e-4, HGBM max_iter=100 with early
      stopping 'auto').
    Note that the grid contains functional duplicates (degree 1 with and without
    interaction_only; a bias column is constant and thus zeroed by the scaler / ignored
    by trees): 108 distinct parameter sets, fewer distinct models.
    """
    # GridSearchCV order of the notebook (ParameterGrid sorts the keys: degree, include_bias,
    # interaction_only, then the regressor's parameter), so ``params['paper_id']`` is the
    # paper's "model Id" (Table A5); Id 107 = HGBM, degree 3, no interaction-only, no bias,
    # l2 0.1, the paper's winner.
    polys = [(d, io, b) for d in (1, 2, 3) for b in (True, False) for io in (True, False)]
    out: list[Candidate] = []
    twins: dict[str, str] = {}   # structural duplicates (Candidate.same_as), see below

    def poly_params(d, io, b):
        return {"degree": d, "interaction_only": io, "include_bias": b}

    def poly_tag(d, io, b):
        return f"d{d}_io{_fmt(io)}_b{_fmt(b)}"

    # Structural duplicates, declared so that the halving search does not fit them at all
    # (the exhaustive search still does, as GridSearchCV): (1) degree 1 with
    # interaction_only=False produces exactly the columns of interaction_only=True (there
    # are no powers to drop), in every family; (2) HistGradientBoosting ignores a constant
    # column (one bin, never a split candidate; the other columns keep their order, bins
    # and tie-breaking), so include_bias does not change its trees. Both were found as
    # bitwise duplicates on fold 1 in every measured run and give identical fold scores in
    # the exhaustive run (docs/PERFORMANCE.md); the fold-1 check still runs for the rest.
    for d, io, b in polys:
        for fi in (True, False):
            out.append(Candidate(f"linear_{poly_tag(d, io, b)}_fi{_fmt(fi)}", "linear",
                                 partial(_make_linear, d, io, b, fi),
                                 {**poly_params(d, io, b), "fit_intercept": fi}))
            if d == 1 and not io:
                twins[out[-1].name] = f"linear_{poly_tag(d, True, b)}_fi{_fmt(fi)}"
    for d, io, b in polys:
        for l1 in (0.1, 0.5, 0.8):
            out.append(Candidate(f"elasticnet_{poly_tag(d, io, b)}_l1r{_fmt(l1)}", "elasticnet",
                                 partial(_make_elasticnet, d, io, b, l1),
                                 {**poly_params(d, io, b), "l1_ratio": l1}))
            if d == 1 and not io:
                twins[out[-1].name] = f"elasticnet_{poly_tag(d, True, b)}_l1r{_fmt(l1)}"
    for C in (0.1, 1.0):
        for eps in (0.01, 0.1):
            out.append(Candidate(f"svr_C{_fmt(C)}_eps{_fmt(eps)}", "svr",
                                 partial(_make_svr, C, eps), {"C": C, "epsilon": eps}))
    for h in (10, 50, 100, 200):
        for it in (500, 1000):
            out.append(Candidate(f"mlp_h{h}_it{it}", "mlp", partial(_make_mlp, h, it),
                                 {"hidden_layer_sizes": [h], "max_iter": it}))
    for d, io, b in polys:
        for l2 in (0.0, 0.01, 0.1):
            out.append(Candidate(f"hgbm_{poly_tag(d, io, b)}_l2_{_fmt(l2)}", "hgbm",
                                 partial(_make_hgbm, d, io, b, l2),
                                 {**poly_params(d, io, b), "l2_regularization": l2}))
            io_twin = True if d == 1 else io      # the first of the group in grid order
            if (io_twin, True) != (io, b):
                twins[out[-1].name] = f"hgbm_{poly_tag(d, io_twin, True)}_l2_{_fmt(l2)}"
    return [Candidate(c.name, c.family, c.make, {**c.params, "paper_id": i}, same_as=twins.get(c.name))
            for i, c in enumerate(out)]


def _make_fast_trend_ray(degree: int, max_iter: int, max_leaf_nodes: int, learning_rate: float,
                         l2_regularization: float):
    return RayConstrainedRegressor(TrendBoostRegressor(
        degree=degree, max_iter=max_iter, max_leaf_nodes=max_leaf_nodes,
        learning_rate=learning_rate, l2_regularization=l2_regularization,
        random_state=RANDOM_STATE))


def fast_candidates() -> list[Candidate]:
    """The ``fast`` preset: ray-constrained polynomial trend + boosted residual trees.

    Each candidate is a :class:`~iabc_ros.calibration.estimators.TrendBoostRegressor` (ridge on the
    degree-d polynomial of the standardised features, then HistGradientBoosting with early
    stopping on the residual) inside :class:`RayConstrainedRegressor` (dz_s only, dx_s from
    the ray, exact for Algorithm 1's targets; the target standardised).

    Why a trend first (issue #3; module docstring of ``iabc_ros.calibration.estimators``): the sphere
    cannot separate a rotation of the sensor about its X axis from a β·depth term of the
    field, so the model must carry part of the hand-eye's error, and it must carry it
    *smoothly* off the sphere's thin part of the feature space. Measured on the project's
    simulator (fast preset alone, same calibration scan; deviation of the held-out step
    gauge tilted 0.13 rad out of the laser plane, traditional −5.15 µm):

    ==============================  ================  ==========================
    error model                      sphere RMSE       step gauge pos2 deviation
    ==============================  ================  ==========================
    pure HGBM (previous fast)        2.644 um          −1.93 um (|ratio| 0.376)
    HGBM 1000 it / 63 leaves resid.  2.611 um          +2.88 um (overfits)
    trend-4 + HGBM 300 / 31 (this)   2.670 um          +0.19 um (0.04)
    trend-5 alone                    2.766 um          −0.02 um
    ==============================  ================  ==========================

    With a real LJ-V7060 error table as the simulated field (a local experiment; the table
    is not part of the project) trend-4 + trees gave 2.84 um against 2.88 um for pure
    HGBM, while the trend alone underfit (5.6 um): the trees are needed for a real sensor,
    the trend for extrapolation. The higher-capacity residual trees win the sphere CV and
    lose on other surfaces, so they are not offered. The degree-2 candidate with small
    trees is the fallback for small or noisy scans.

    Off the sphere (issue "no harm"; docs/NO_HARM.md): the degree-4 trend uses x_s as a
    stand-in for α, because on a sphere the two are tied, and on a plate seen head-on it
    extrapolates a grazing-angle correction (plates 2-4x worse than the hand-eye alone after
    a short path). It wins random CV folds and loses grouped ones. Measured on the
    project's realistic field and on a real LJ-V7060 table (sphere-fit RMSE of the
    validation folds, µm, 100 k points of a 5 × 5 path; 2026-12-19, 2 cores):

    ==========================  ==============  ==============  ==============  ==============
    candidate                   random (real)   blocks (real)   random (sim.)   blocks (sim.)
    ==========================  ==============  ==============  ==============  ==============
    trend4 + trees 300/31       2.74            3.58            2.63            3.04
    trend2 + trees 300/31       2.74            3.51            2.65            2.97
    trend2 + trees 100/15       3.57            4.33            2.91            3.37
    ==========================  ==============  ==============  ==============  ==============

    and on a short 3 × 2 path (blocks): trend4 191.8 µm against trend2 5.6 µm. So the
    degree-2 trend with the full trees comes first (ties go to the first candidate), the
    degree-4 one stays in the competition under the grouped folds, and the small one is
    the fallback for small or noisy scans.
    """
    grid = [
        # (trend degree, max_iter, max_leaf_nodes, learning_rate, l2)
        (2, 300, 31, 0.1, 0.1),   # the default winner under grouped folds
        (4, 300, 31, 0.1, 0.1),   # the winner of random folds on a full scan (extrapolates)
        (2, 100, 15, 0.1, 1.0),   # small and smooth: the fallback for small or noisy data
    ]
    out = []
    for d, it, leaves, lr, l2 in grid:
        out.append(Candidate(f"trend{d}_hgbm_ray_it{it}_leaves{leaves}_lr{lr:g}", "trend_hgbm_ray",
                             partial(_make_fast_trend_ray, d, it, leaves, lr, l2),
                             {"trend_degree": d, "max_iter": it, "max_leaf_nodes": leaves,
                              "learning_rate": lr, "l2_regularization": l2,
                              "early_stopping": True, "ray_constrained": True}))
    return out


PRESETS: dict[str, Callable[[], list[Candidate]]] = {"paper": paper_candidates,
                                                     "fast": fast_candidates}


def get_preset(preset: "str | Sequence[Candidate]") -> list[Candidate]:
    """Resolve a preset name or a list of candidates; names must be unique."""
    if isinstance(preset, str):
        try:
            cands = PRESETS[preset]()
        except KeyError:
            raise ValueError(f"unknown AutoML preset {preset!r} (known: {', '.join(PRESETS)})") from None
    else:
        cands = list(preset)
        if not all(isinstance(c, Candidate) for c in cands):
            raise TypeError("preset must be a preset name or a list of Candidate")
    if not cands:
        raise ValueError("no AutoML candidates")
    names = [c.name for c in cands]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"duplicate candidate names: {', '.join(dup)}")
    return cands
