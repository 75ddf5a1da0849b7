"""Coverage check of calibration data (paper §3.3, "data quality"): ``iabc coverage``.

The error model is only as good as the variety of its training data: every pixel of the
laser line should see the sphere at many depths (x_s × d_SZ) and many incidence angles
(α × β). This module measures that on the features of Algorithm 1 and says, before a long
calibration, whether the scan is good enough and what to add if it is not.

Features need a hand-eye: :func:`check_coverage` solves Kernel 1 from its deterministic
cold start (:func:`iabc_ros.calibration.kernel1.solve_hand_eye`) on a seeded subsample, then computes
the features of all points with :func:`iabc_ros.calibration.features.sphere_features_targets` (sphere
normals from the given centre). A hand-eye can also be passed in (no solve).

Checks and thresholds (:class:`CoverageConfig`, all adjustable)
    * **points**: at least ``min_points`` (1000) valid points, else *fail*.
    * **x_s × d_SZ occupancy**: ``bins_xd`` (10 × 10) bins over the field of view
      x_s ∈ ±``fov_half_width`` (7.5 mm) × the measuring range d_SZ ∈ ``d_sz_range``
      (72 … 88 mm, LJ-V7060); a bin is *occupied* with ≥ ``min_count`` points (20 — the
      smallest leaf of scikit-learn's HistGradientBoosting, the winning family, is 20
      samples: a bin with fewer cannot get a leaf of its own). Fewer than ``min_occupied``
      (80 %) occupied bins → *warn*.
    * **α × β occupancy**: ``bins_ab`` (10 × 10) bins over ±``angle_range`` (1.0 rad),
      same ``min_count`` / ``min_occupied``.
    * **spans** (robust: the 0.5 … 99.5 % quantiles): x_s and d_SZ must cover at least
      ``min_span_fraction`` (80 %) of the field of view / measuring range; α and β must
      reach ±``angle_extent`` (0.7 rad, the range the paper trusts the model in). Short
      spans → *warn*.
    * **joint pairs** (``joint_pairs``: x_s × α, d_SZ × α, x_s × β): the same occupancy,
      10 × 10 bins (x_s × α: ``bins_x_alpha``, 20 × 20), with the angles over
      ±``angle_extent``. A sphere ties the features
      together — the ends of the laser line see it only at grazing angles unless the path
      puts the sphere's crown under every part of the line — so every feature can span its
      whole range while whole combinations are never seen: a plate seen head-on at the line's
      ends (|α| < 0.1 rad at |x_s| ≈ 7 mm) falls into such a hole, and a model can only
      extrapolate there. Fewer than ``min_occupied`` occupied bins of a pair → *warn*, with
      the empty region named. (The error model applies its stated out-of-support policy to
      points in those holes; this check tells before calibrating that there will be some.)
      Why x_s × α is binned finer: a path puts the crown under the line at a few places
      (6.5 mm apart on 5 × 5 arcs, 4.3 mm on 7 × 5, 2.9 mm on 10 × 5); between them the
      sphere shows only |α| ≥ asin(gap / 2R), and a plate seen head-on needs α ≈ 0 at
      every x_s. Measured with a real LJ-V7060 error table (docs/NO_HARM.md): 7 and 2 of 18
      faces came out less flat than with the hand-eye alone after 5 × 5 and 7 × 5 paths,
      none after 11 × 5; at 20 × 20 bins these paths occupy 45 / 70 / 94 % (10 × 5: 89 %),
      at 10 × 10 bins 63 / 95 / 100 %, which did not tell 7 × 5 from 11 × 5.
    * points outside the binned ranges are counted (x_s outside the FOV is normal at the
      far end of the range, where the fan is wider) but do not fail anything.

Verdict: ``ok`` (calibrate), ``warn`` (the hand-eye will be fine but the error model may
be unreliable — each reason says what to add to the path), ``fail`` (cannot calibrate:
too few points, or Kernel 1 cannot solve the hand-eye from this motion).

The command line (``iabc coverage``) is :mod:`iabc_ros.cli.quality`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Sequence

import numpy as np

from ..calibration.features import (FEATURE_LABELS, FEATURE_NAMES, FEATURE_UNITS,
                                    sphere_features_targets)
from ..calibration.kernel1 import solve_hand_eye
from ..calibration.support import (PAIR_MIN_COUNT, PAIR_MIN_OCCUPIED, X_ALPHA_ANGLE_EXTENT,
                                   X_ALPHA_BINS, X_ALPHA_HALF_WIDTH, pair_occupancy)
from ..core.errors import CalibrationError
from ..core.types import HandEye

__all__ = [
    "PairOccupancy",
    "CoverageConfig",
    "CoverageReport",
    "coverage_report",
    "check_coverage",
    "plot_coverage",
    "attach_coverage",
    "coverage_summary_line",
]


@dataclass
class CoverageConfig:
    """Bins and thresholds of the coverage check (library units: mm, rad)."""

    fov_half_width: float = X_ALPHA_HALF_WIDTH
    d_sz_range: tuple[float, float] = (72.0, 88.0)
    angle_range: float = 1.0
    bins_xd: tuple[int, int] = (10, 10)
    bins_ab: tuple[int, int] = (10, 10)
    min_count: int = PAIR_MIN_COUNT
    min_occupied: float = PAIR_MIN_OCCUPIED
    min_span_fraction: float = 0.8
    angle_extent: float = X_ALPHA_ANGLE_EXTENT
    min_points: int = 1000
    quantile: float = 0.005
    #: pairs of features whose joint occupancy is checked (angles over ±angle_extent)
    joint_pairs: tuple = (("x_s", "alpha"), ("d_sz", "alpha"), ("x_s", "beta"))
    bins_pairs: int = 10
    #: bins per axis of the x_s × α pair: finer (0.75 mm × 0.07 rad), the gaps between the
    #: sphere's crowns along the line are what a plate seen head-on falls into
    bins_x_alpha: int = X_ALPHA_BINS

    def to_dict(self) -> dict:
        return {f.name: ([list(x) if isinstance(x, tuple) else x for x in v]
                         if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in fields(self)}


@dataclass
class PairOccupancy:
    """Joint occupancy of two features: counts over ``edges_i`` × ``edges_j`` bins and the
    fraction of bins with ≥ ``min_count`` points."""

    names: tuple
    counts: np.ndarray
    edges_i: np.ndarray
    edges_j: np.ndarray
    occupied: float

    @property
    def key(self) -> str:
        return f"{self.names[0]}×{self.names[1]}"


@dataclass
class CoverageReport:
    """Outcome of :func:`coverage_report` / :func:`check_coverage` (library units).

    Attributes:
        verdict: 'ok' | 'warn' | 'fail'.
        reasons: one line per problem, each with the remedy.
        n_points: points given; n_valid: points with valid features.
        spans: {feature: (min, max)} over the valid points.
        robust_spans: {feature: (q, 1 − q) quantiles}.
        counts_xd: (nx, nd) point counts over x_s × d_SZ; edges_x, edges_d their bin edges.
        counts_ab: (na, nb) counts over α × β; edges_a, edges_b.
        occupied_xd, occupied_ab: fraction of bins with ≥ min_count points.
        outside_xd, outside_ab: valid points outside the binned ranges.
        hand_eye: the hand-eye the features were computed with (None when X was given).
        hand_eye_rmse: Kernel 1's TLS RMSE, mm (nan when not solved here).
        config: the thresholds used.
    """

    verdict: str
    reasons: list = field(default_factory=list)
    n_points: int = 0
    n_valid: int = 0
    spans: dict = field(default_factory=dict)
    robust_spans: dict = field(default_factory=dict)
    counts_xd: np.ndarray | None = None
    edges_x: np.ndarray | None = None
    edges_d: np.ndarray | None = None
    counts_ab: np.ndarray | None = None
    edges_a: np.ndarray | None = None
    edges_b: np.ndarray | None = None
    occupied_xd: float = 0.0
    occupied_ab: float = 0.0
    outside_xd: int = 0
    outside_ab: int = 0
    hand_eye: HandEye | None = None
    hand_eye_rmse: float = float("nan")
    config: CoverageConfig = field(default_factory=CoverageConfig)
    #: joint occupancy of ``config.joint_pairs`` ({"x_s×alpha": PairOccupancy, ...})
    pairs: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.verdict == "ok"

    def summary(self) -> str:
        """One line (for logs and the node's status)."""
        s = (f"coverage {self.verdict}: {self.n_valid} points, x_s×d_SZ {100 * self.occupied_xd:.0f} %, "
             f"α×β {100 * self.occupied_ab:.0f} % of bins with ≥ {self.config.min_count} points")
        if self.reasons:
            s += "; " + self.reasons[0] + (f" (+{len(self.reasons) - 1} more)" if len(self.reasons) > 1 else "")
        return s

    def to_dict(self) -> dict:
        """JSON-able summary in SI (m, rad) — for ``~/status`` and ``--json``."""
        def span_si(d):
            return {"x_s_m": [v * 1e-3 for v in d["x_s"]], "d_sz_m": [v * 1e-3 for v in d["d_sz"]],
                    "alpha_rad": list(d["alpha"]), "beta_rad": list(d["beta"])} if d else {}

        cfg = self.config
        return {
            "verdict": self.verdict,
            "reasons": list(self.reasons),
            "n_points": int(self.n_points),
            "n_valid": int(self.n_valid),
            "spans": span_si(self.spans),
            "robust_spans": span_si(self.robust_spans),
            "occupied_fraction": {"x_s_d_sz": float(self.occupied_xd), "alpha_beta": float(self.occupied_ab),
                                  **{k.replace("×", "_"): float(v.occupied) for k, v in self.pairs.items()}},
            "outside": {"x_s_d_sz": int(self.outside_xd), "alpha_beta": int(self.outside_ab)},
            "counts_x_s_d_sz": None if self.counts_xd is None else self.counts_xd.astype(int).tolist(),
            "counts_alpha_beta": None if self.counts_ab is None else self.counts_ab.astype(int).tolist(),
            "hand_eye": None if self.hand_eye is None else {
                "translation_m": [v * 1e-3 for v in self.hand_eye.translation.tolist()],
                "euler_xyz_rad": self.hand_eye.angles.tolist()},
            "hand_eye_rmse_m": None if not math.isfinite(self.hand_eye_rmse) else self.hand_eye_rmse * 1e-3,
            "thresholds": {"fov_half_width_m": cfg.fov_half_width * 1e-3,
                           "d_sz_range_m": [v * 1e-3 for v in cfg.d_sz_range],
                           "angle_range_rad": cfg.angle_range, "bins_x_s_d_sz": list(cfg.bins_xd),
                           "bins_alpha_beta": list(cfg.bins_ab), "min_count": cfg.min_count,
                           "min_occupied": cfg.min_occupied, "min_span_fraction": cfg.min_span_fraction,
                           "angle_extent_rad": cfg.angle_extent, "min_points": cfg.min_points},
        }

    def format(self, indent: str = "") -> str:
        """A few human-readable lines."""
        cfg = self.config
        out = [f"{indent}verdict: {self.verdict.upper()}  ({self.n_valid} of {self.n_points} points with features)"]
        if self.hand_eye is not None:
            t, a = self.hand_eye.translation, self.hand_eye.angles
            out.append(f"{indent}hand-eye (Kernel 1 cold start): t = ({t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}) mm, "
                       f"abc = ({a[0]:.5f}, {a[1]:.5f}, {a[2]:.5f}) rad"
                       + (f", sphere RMSE {self.hand_eye_rmse * 1e3:.2f} µm" if math.isfinite(self.hand_eye_rmse) else ""))
        if self.robust_spans:
            rs = self.robust_spans
            out.append(f"{indent}spans (0.5–99.5 %): x_s {rs['x_s'][0]:.2f} … {rs['x_s'][1]:.2f} mm, "
                       f"d_SZ {rs['d_sz'][0]:.2f} … {rs['d_sz'][1]:.2f} mm, "
                       f"α {rs['alpha'][0]:.2f} … {rs['alpha'][1]:.2f} rad, "
                       f"β {rs['beta'][0]:.2f} … {rs['beta'][1]:.2f} rad")
            out.append(f"{indent}occupied bins (≥ {cfg.min_count} points): x_s × d_SZ "
                       f"{100 * self.occupied_xd:.0f} % of {cfg.bins_xd[0]}×{cfg.bins_xd[1]}, α × β "
                       f"{100 * self.occupied_ab:.0f} % of {cfg.bins_ab[0]}×{cfg.bins_ab[1]} "
                       f"(need {100 * cfg.min_occupied:.0f} %)")
            if self.pairs:
                out.append(f"{indent}joint (angles within ±{cfg.angle_extent:g} rad): " + _pairs_text(
                    (v.names, v.occupied, v.counts.shape) for v in self.pairs.values()))
        for r in self.reasons:
            out.append(f"{indent}- {r}")
        return "\n".join(out)


def _empty_runs(mask: np.ndarray, edges: np.ndarray) -> list[tuple[float, float]]:
    """Contiguous runs of True in mask → [(lo, hi)] in edge units."""
    runs, i, n = [], 0, mask.shape[0]
    while i < n:
        if mask[i]:
            j = i
            while j + 1 < n and mask[j + 1]:
                j += 1
            runs.append((float(edges[i]), float(edges[j + 1])))
            i = j + 1
        else:
            i += 1
    return runs


def _fmt_runs(runs, unit: str, nd: int = 1) -> str:
    return ", ".join(f"{a:.{nd}f}…{b:.{nd}f} {unit}" for a, b in runs)


def coverage_report(X: np.ndarray, config: CoverageConfig | None = None, *, n_points: int | None = None,
                    hand_eye: HandEye | None = None, hand_eye_rmse: float = float("nan"),
                    **overrides) -> CoverageReport:
    """Coverage of Algorithm-1 features ``X`` (N, 4) = [x_s mm, d_SZ mm, α rad, β rad].

    Rows with non-finite values are ignored. ``overrides`` set :class:`CoverageConfig`
    fields (e.g. ``min_count=50``). See the module docstring for the checks.
    """
    cfg = config if config is not None else CoverageConfig()
    if overrides:
        cfg = CoverageConfig(**{**cfg.__dict__, **overrides})
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 4:
        raise ValueError("coverage_report: X must be (N, 4) = [x_s, d_SZ, alpha, beta]")
    Xv = X[np.all(np.isfinite(X), axis=1)]
    n = int(X.shape[0] if n_points is None else n_points)
    rep = CoverageReport("ok", [], n, int(Xv.shape[0]), config=cfg, hand_eye=hand_eye,
                         hand_eye_rmse=hand_eye_rmse)
    if Xv.shape[0] < cfg.min_points:
        rep.verdict = "fail"
        rep.reasons.append(f"only {Xv.shape[0]} points with valid sphere features (need {cfg.min_points}): "
                           "is the sphere in view, the radius right, the encoder synchronised?")
        if Xv.shape[0] == 0:
            return rep
    names = FEATURE_NAMES
    q = cfg.quantile
    rep.spans = {k: (float(Xv[:, i].min()), float(Xv[:, i].max())) for i, k in enumerate(names)}
    qs = np.quantile(Xv, [q, 1.0 - q], axis=0)
    rep.robust_spans = {k: (float(qs[0, i]), float(qs[1, i])) for i, k in enumerate(names)}

    w, (d0, d1), A = cfg.fov_half_width, cfg.d_sz_range, cfg.angle_range
    rep.edges_x = np.linspace(-w, w, cfg.bins_xd[0] + 1)
    rep.edges_d = np.linspace(d0, d1, cfg.bins_xd[1] + 1)
    rep.edges_a = np.linspace(-A, A, cfg.bins_ab[0] + 1)
    rep.edges_b = np.linspace(-A, A, cfg.bins_ab[1] + 1)
    rep.counts_xd = np.histogram2d(Xv[:, 0], Xv[:, 1], bins=(rep.edges_x, rep.edges_d))[0]
    rep.counts_ab = np.histogram2d(Xv[:, 2], Xv[:, 3], bins=(rep.edges_a, rep.edges_b))[0]
    rep.outside_xd = int(Xv.shape[0] - rep.counts_xd.sum())
    rep.outside_ab = int(Xv.shape[0] - rep.counts_ab.sum())
    occ_xd = rep.counts_xd >= cfg.min_count
    occ_ab = rep.counts_ab >= cfg.min_count
    rep.occupied_xd = float(occ_xd.mean())
    rep.occupied_ab = float(occ_ab.mean())

    warn: list[str] = []
    rx, rd, ra, rb = (rep.robust_spans[k] for k in names)
    # spans: x_s, d_SZ as a fraction of the nominal range (clipped to it)
    fx = (min(rx[1], w) - max(rx[0], -w)) / (2 * w)
    if fx < cfg.min_span_fraction:
        warn.append(f"x_s only spans {rx[0]:.1f}…{rx[1]:.1f} mm of the ±{w:g} mm field of view: "
                    "the sphere is not seen along the whole laser line — add sweeps at more offsets "
                    "along the line (wider x_span)")
    fd = (min(rd[1], d1) - max(rd[0], d0)) / (d1 - d0)
    if fd < cfg.min_span_fraction:
        warn.append(f"d_SZ only spans {rd[0]:.1f}…{rd[1]:.1f} mm of the {d0:g}…{d1:g} mm measuring range: "
                    "add depth layers (sphere crown at more z_s heights, n_z / crown depths)")
    E = cfg.angle_extent
    if ra[0] > -E or ra[1] < E:
        warn.append(f"α only spans {ra[0]:.2f}…{ra[1]:.2f} rad (need ±{E:g}): add sweeps at other "
                    "offsets along the laser line (X offsets), so each pixel sees the sphere's flanks "
                    "left and right of the crown")
    if rb[0] > -E or rb[1] < E:
        warn.append(f"β only spans {rb[0]:.2f}…{rb[1]:.2f} rad (need ±{E:g}): make the sweeps across "
                    "the laser line longer (y_span) so the laser plane cuts the sphere far before and "
                    "after its centre")
    # occupancy, with the empty rows / columns named
    if rep.occupied_xd < cfg.min_occupied:
        empty_d = occ_xd.mean(axis=0) < 0.5
        empty_x = (occ_xd[:, ~empty_d].mean(axis=1) < 0.5) if (~empty_d).any() else np.zeros(0, bool)
        where = []
        if empty_d.any():
            where.append("d_SZ " + _fmt_runs(_empty_runs(empty_d, rep.edges_d), "mm"))
        if empty_x.any():
            where.append("x_s " + _fmt_runs(_empty_runs(empty_x, rep.edges_x), "mm"))
        warn.append(f"x_s × d_SZ: only {occ_xd.sum()} of {occ_xd.size} bins hold ≥ {cfg.min_count} points "
                    f"(need {100 * cfg.min_occupied:.0f} %)"
                    + (f"; thin at {'; '.join(where)}" if where else "")
                    + ": add depth layers / offsets so every pixel sees the sphere at every depth")
    if rep.occupied_ab < cfg.min_occupied:
        empty_a = occ_ab.mean(axis=1) < 0.5
        empty_b = (occ_ab[~empty_a].mean(axis=0) < 0.5) if (~empty_a).any() else np.zeros(0, bool)
        where = []
        if empty_a.any():
            where.append("α " + _fmt_runs(_empty_runs(empty_a, rep.edges_a), "rad", 2))
        if empty_b.any():
            where.append("β " + _fmt_runs(_empty_runs(empty_b, rep.edges_b), "rad", 2))
        warn.append(f"α × β: only {occ_ab.sum()} of {occ_ab.size} bins hold ≥ {cfg.min_count} points "
                    f"(need {100 * cfg.min_occupied:.0f} %)"
                    + (f"; thin at {'; '.join(where)}" if where else "")
                    + ": add offsets along the line (α) and longer sweeps across it (β)")
    warn.extend(_joint_pairs(rep, Xv, cfg))
    rep.reasons.extend(warn)
    if rep.verdict != "fail" and warn:
        rep.verdict = "warn"
    return rep


_LABEL = dict(zip(FEATURE_NAMES, FEATURE_LABELS))
_UNIT = dict(zip(FEATURE_NAMES, FEATURE_UNITS))


def _pairs_text(pairs) -> str:
    """'x_s × α 89 % of 20×20, …' of ((name_a, name_b), occupied fraction, bins or None)."""
    return ", ".join(f"{_LABEL[a]} × {_LABEL[b]} {100 * occ:.0f} %"
                     + (f" of {shape[0]}×{shape[1]}" if shape else "") for (a, b), occ, shape in pairs)


_REMEDY = {
    "x_s": "put the sphere's crown under every part of the laser line: sweeps along the line "
           "(iabc plan-path --lengthwise NB NZ, on by default) or more offsets along the line "
           "(--layers NX NZ with a larger NX)",
    "d_sz": "add depth layers, so that every incidence angle is seen at every depth",
}


def _pair_bins(cfg: CoverageConfig, a: str, b: str) -> int:
    return int(cfg.bins_x_alpha if (a, b) == ("x_s", "alpha") else cfg.bins_pairs)


def _edges(cfg: CoverageConfig, name: str, bins: int) -> np.ndarray:
    n = int(bins) + 1
    if name == "x_s":
        return np.linspace(-cfg.fov_half_width, cfg.fov_half_width, n)
    if name == "d_sz":
        return np.linspace(*cfg.d_sz_range, n)
    return np.linspace(-cfg.angle_extent, cfg.angle_extent, n)


def _joint_pairs(rep: CoverageReport, Xv: np.ndarray, cfg: CoverageConfig) -> list[str]:
    """Fill ``rep.pairs``; the warnings of the sparse ones (the emptiest region named)."""
    col = {n: i for i, n in enumerate(FEATURE_NAMES)}
    warn = []
    for a, b in cfg.joint_pairs:
        nb = _pair_bins(cfg, a, b)
        ea, eb = _edges(cfg, a, nb), _edges(cfg, b, nb)
        H, frac = pair_occupancy(Xv[:, col[a]], Xv[:, col[b]], ea, eb, cfg.min_count)
        occ = H >= cfg.min_count
        po = PairOccupancy((a, b), H, ea, eb, frac)
        rep.pairs[po.key] = po
        if po.occupied >= cfg.min_occupied:
            continue
        # the rows of the first feature with the fewest occupied bins of the second
        per_row = occ.mean(axis=1)
        thin = per_row < min(0.5, float(np.quantile(per_row, 0.34)) + 1e-9)
        where = _fmt_runs(_empty_runs(thin, ea), _UNIT[a], 1 if _UNIT[a] == "mm" else 2)
        warn.append(f"{_LABEL[a]} × {_LABEL[b]}: only {occ.sum()} of {occ.size} bins hold ≥ "
                    f"{cfg.min_count} points (need {100 * cfg.min_occupied:.0f} %; {_LABEL[b]} "
                    f"within ±{cfg.angle_extent:g} rad)" + (f", thinnest at {_LABEL[a]} {where}" if where else "")
                    + f": a surface seen there is outside the model's data — {_REMEDY.get(a, _REMEDY['x_s'])}")
    return warn


def check_coverage(x_s: np.ndarray, z_s: np.ndarray, tool_position: np.ndarray, *,
                   sphere_radius: float, sphere_center: Sequence[float] = (0.0, 0.0, 0.0),
                   emitter_z: float = 80.0, hand_eye: HandEye | None = None,
                   config: CoverageConfig | None = None, max_solve_points: int = 100_000,
                   seed: int = 0, **overrides) -> CoverageReport:
    """Coverage of raw sphere-scan points (mm): hand-eye (given, or Kernel 1 cold start on
    a seeded subsample of ``max_solve_points``), Algorithm-1 features of every point, then
    :func:`coverage_report`. Never raises for bad data: a failed solve is a 'fail' verdict
    with Kernel 1's reason."""
    cfg = config if config is not None else CoverageConfig()
    if overrides:
        cfg = CoverageConfig(**{**cfg.__dict__, **overrides})
    x_s = np.asarray(x_s, dtype=np.float64).ravel()
    z_s = np.asarray(z_s, dtype=np.float64).ravel()
    p = np.asarray(tool_position, dtype=np.float64).reshape(-1, 3)
    n = int(x_s.shape[0])
    c = np.asarray(sphere_center, dtype=np.float64).reshape(3)
    rmse = float("nan")
    if n < cfg.min_points:
        return CoverageReport("fail", [f"only {n} points (need {cfg.min_points}): is the sphere in view?"],
                              n, 0, config=cfg)
    if hand_eye is None:
        idx = np.arange(n)
        if n > max_solve_points:
            idx = np.sort(np.random.default_rng(seed).choice(n, size=max_solve_points, replace=False))
        try:
            k1 = solve_hand_eye(x_s[idx], z_s[idx], p[idx], radius=float(sphere_radius), center=c,
                                seed=seed)
        except CalibrationError as e:
            return CoverageReport("fail", [f"the hand-eye cannot be solved from this scan ({e}); "
                                           "scan the sphere with sweeps at several offsets and depths "
                                           "(iabc plan-path)"], n, 0, config=cfg)
        hand_eye, rmse = k1.hand_eye, float(k1.rmse)
    try:
        fs = sphere_features_targets(x_s, z_s, p, hand_eye, radius=float(sphere_radius),
                                     z_l=float(emitter_z), center=c)
    except CalibrationError as e:
        return CoverageReport("fail", [f"features cannot be computed ({e})"], n, 0, config=cfg,
                              hand_eye=hand_eye, hand_eye_rmse=rmse)
    X = fs.X[fs.valid]
    return coverage_report(X, cfg, n_points=n, hand_eye=hand_eye, hand_eye_rmse=rmse)


# --------------------------------------------------------------------------------------
# Plot (also used by the report)
# --------------------------------------------------------------------------------------
def plot_coverage(rep: CoverageReport, ax_xd=None, ax_ab=None, fig=None):
    """Two occupancy heat maps (log colour; bins below min_count hatched). Returns the figure."""
    # deferred: matplotlib is heavy and only the plots need it
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    if ax_xd is None or ax_ab is None:
        fig = Figure(figsize=(11, 4.6), layout="constrained")
        ax_xd, ax_ab = fig.subplots(1, 2)
    elif fig is None:
        fig = ax_xd.figure
    k = rep.config.min_count
    for ax, H, ex, ey, xl, yl, title, occ in (
            (ax_xd, rep.counts_xd, rep.edges_x, rep.edges_d, r"$x_s$ [mm]", r"$d_{SZ}$ [mm]",
             r"$x_s \times d_{SZ}$", rep.occupied_xd),
            (ax_ab, rep.counts_ab, rep.edges_a, rep.edges_b, r"$\alpha$ [rad]", r"$\beta$ [rad]",
             r"$\alpha \times \beta$", rep.occupied_ab)):
        if H is None:
            ax.text(0.5, 0.5, "no features", ha="center", va="center", transform=ax.transAxes)
            ax.set_title(title)
            continue
        Hp = np.where(H > 0, H, np.nan)
        vmax = max(float(np.nanmax(Hp)) if np.isfinite(Hp).any() else 1.0, 2.0)
        m = ax.pcolormesh(ex, ey, Hp.T, cmap="viridis", norm=LogNorm(vmin=1, vmax=vmax), shading="flat")
        thin = H < k
        for i, j in zip(*np.nonzero(thin)):
            ax.add_patch(Rectangle((ex[i], ey[j]), ex[i + 1] - ex[i], ey[j + 1] - ey[j], fill=False,
                                       hatch="xx", edgecolor="tab:red", linewidth=0.0))
        ax.set_xlim(ex[0], ex[-1])
        ax.set_ylim(ey[0], ey[-1])
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_title(f"{title}: {100 * occ:.0f} % of bins with ≥ {k} points (hatched: fewer)")
        cb = fig.colorbar(m, ax=ax)
        cb.set_label("points per bin")
    return fig


def attach_coverage(outcome, points, config: CoverageConfig | None = None) -> dict | None:
    """The coverage check on a calibration's own points, with its calibrated hand-eye (what
    the error model was trained on): {verdict, reasons, occupied_fraction}, also put into
    ``outcome.summary['coverage']`` and the calibration's ``source.extra['coverage']`` (so
    ``iabc calibrate`` prints it and calibration.yaml keeps it). None (and nothing added)
    when the features cannot be computed.

    Args:
        outcome: an :class:`iabc_ros.app.calibrate.CalibrationOutcome`.
        points: the :class:`~iabc_ros.core.types.CellPoints` it was calibrated on.
    """
    cal = outcome.calibration
    try:
        fs = sphere_features_targets(points.x_s, points.z_s, points.tool_position, cal.hand_eye,
                                     radius=cal.sphere_radius, z_l=cal.emitter_z,
                                     center=np.asarray(cal.sphere_center, dtype=float))
    except CalibrationError:
        return None
    rep = coverage_report(fs.X[fs.valid], config, n_points=points.n_points)
    out = {"verdict": rep.verdict, "reasons": list(rep.reasons),
           "occupied_fraction": {k: round(float(v), 4) for k, v in
                                 rep.to_dict()["occupied_fraction"].items()}}
    outcome.summary["coverage"] = out
    if cal.source is not None:
        cal.source.extra["coverage"] = out
    return out


def coverage_summary_line(cov: dict) -> str:
    """One line of what :func:`attach_coverage` found: 'coverage of the sphere scan: OK (joint
    x_s × α 89 %, …)' (the reasons are ``cov['reasons']``)."""
    occ = cov.get("occupied_fraction", {})
    pairs = [((a, b), occ[f"{a}_{b}"], None) for a, b in CoverageConfig.joint_pairs if f"{a}_{b}" in occ]
    return (f"coverage of the sphere scan: {str(cov.get('verdict', '?')).upper()}"
            + (f" (joint {_pairs_text(pairs)})" if pairs else ""))
