"""Residuals of a verification scan against x_s and α: where on the laser line and at which
incidence angle the compensated points leave the artifact's fitted surface.

The form RMSE of ``iabc verify`` is one number per method; this module shows what it is
made of. For every compensated point of the scan:

* its **residual** — the signed orthogonal distance to the artifact fitted to the points
  the way :func:`iabc_ros.quality.verify.verify_points` fits it (same crop box, same
  trimming): plane (positive on the side of the true normal when one is given), sphere and
  cylinder (positive outside), step gauge (to the face the point belongs to, positive along
  the common normal), :func:`artifact_residuals`;
* its **features** ``(x_s, d_SZ, α, β)`` — computed as the compensation computes them (the
  normals of the ideal-model points with the final hand-eye, the measured x_s, z_s), not
  clipped to the model's trained ranges, :func:`scan_features`. Both methods are plotted
  over the same abscissae, so the panels compare point for point.

The residuals of the points the fit keeps are binned along x_s (mm, position on the laser
line) and α (rad, incidence angle in the laser plane): median and 5–95 % band per bin
(:func:`binned_residuals`, bins with fewer than ``min_count`` points are NaN), over a
scatter of a seeded subsample, traditional and IABC side by side on one scale
(:func:`fig_verification_residuals`). :func:`write_verification_report` writes the figure
as a PNG or as a self-contained HTML page (``iabc verify BAG ... --report OUT.html``).
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .. import __version__
from ..app.compensate import compensate_cell_points
from ..calibration.features import FEATURE_NAMES
from ..compensation.compensate import compensate_points
from ..core.fsutil import atomic_write_bytes, atomic_write_text
from ..core.types import CellPoints
from .report import _CSS, _e, _figure, _img, _png
from .residuals import _subsample
from .verify import ArtifactSpec, VerificationError, crop_box, fit_cylinder, fit_plane, fit_sphere_free, fit_step

__all__ = [
    "PLOTTED_FEATURES",
    "BinnedResiduals",
    "MethodResiduals",
    "VerificationResiduals",
    "artifact_residuals",
    "binned_residuals",
    "scan_features",
    "verification_residuals",
    "verification_residuals_of_points",
    "fig_verification_residuals",
    "write_verification_report",
]

#: (name, column of the feature matrix, unit, axis label) of the plotted features
PLOTTED_FEATURES = (("x_s", 0, "mm", r"$x_s$ (position along the laser line) [mm]"),
                    ("alpha", 2, "rad", r"$\alpha$ (incidence angle in the laser plane) [rad]"))
_UM = "\u00b5m"
_LABEL = {"traditional": "traditional (hand-eye only)", "iabc": "IABC (hand-eye + error model)"}


# ======================================================================================
# Residuals to the fitted artifact
# ======================================================================================
def artifact_residuals(points: np.ndarray, spec: ArtifactSpec, *, box_min=None, box_max=None,
                       trim_sigma: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Signed orthogonal distance (N,) mm of each point to the artifact fitted to ``points``
    (N, 3) mm, and the (N,) mask of the points the fit kept.

    The fit is :func:`~iabc_ros.quality.verify.verify_points`' (crop box, then the trimmed
    orthogonal fit of ``spec.kind``). Points outside the box or not finite are NaN; the
    trimmed ones get their distance too (``kept`` False).
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    inside = crop_box(P, box_min, box_max)
    idx = np.flatnonzero(inside)
    if idx.size < 50:
        raise VerificationError(f"{spec.kind}: only {idx.size} points after cropping; is this the right scan?")
    pts = P[idx]
    r = np.full(len(P), np.nan)
    kept = np.zeros(len(P), dtype=bool)
    if spec.kind == "plane":
        c, n, keep = fit_plane(pts, trim_sigma)
        if spec.plane_normal is not None and n @ np.asarray(spec.plane_normal, dtype=np.float64) < 0:
            n = -n
        ri = (pts - c) @ n
    elif spec.kind == "sphere":
        c, rad, keep = fit_sphere_free(pts, trim_sigma)
        ri = np.linalg.norm(pts - c, axis=1) - rad
    elif spec.kind == "cylinder":
        p0, d, rad, keep = fit_cylinder(pts, trim_sigma)
        w = pts - p0
        ri = np.linalg.norm(w - np.outer(w @ d, d), axis=1) - rad
    elif spec.kind == "step":
        n, d1, d2, k1, k2, _, _ = fit_step(pts, spec.nominal_mm, trim_sigma)
        h = pts @ n
        ri = np.where(np.abs(h - d1) <= np.abs(h - d2), h - d1, h - d2)
        ri[k1] = h[k1] - d1
        ri[k2] = h[k2] - d2
        keep = k1 | k2
    else:  # pragma: no cover - parse_artifact guards
        raise VerificationError(f"unknown artifact {spec.kind}")
    r[idx] = ri
    kept[idx] = keep
    return r, kept


@dataclass
class BinnedResiduals:
    """Residuals (mm) binned over one feature: per bin the median, the 5 and 95 % quantiles
    and the count (NaN statistics where fewer than ``min_count`` points)."""

    feature: str
    unit: str
    edges: np.ndarray
    median: np.ndarray
    p05: np.ndarray
    p95: np.ndarray
    count: np.ndarray
    min_count: int

    @property
    def centre(self) -> np.ndarray:
        return 0.5 * (self.edges[:-1] + self.edges[1:])

    @property
    def peak_to_peak(self) -> float:
        """max − min of the binned medians (mm): the systematic part along the feature."""
        m = self.median[np.isfinite(self.median)]
        return float(m.max() - m.min()) if m.size else float("nan")

    def as_dict(self) -> dict:
        return {"feature": self.feature, "unit": self.unit, "edges": self.edges.tolist(),
                "median_m": (self.median / 1000.0).tolist(), "p05_m": (self.p05 / 1000.0).tolist(),
                "p95_m": (self.p95 / 1000.0).tolist(), "count": self.count.tolist(),
                "peak_to_peak_m": self.peak_to_peak / 1000.0}


def binned_residuals(x: np.ndarray, r: np.ndarray, edges: np.ndarray, *, feature: str = "x",
                     unit: str = "", min_count: int = 30) -> BinnedResiduals:
    """Median and 5–95 % of ``r`` in the bins ``edges`` of ``x`` (non-finite pairs ignored)."""
    x = np.asarray(x, dtype=np.float64).ravel()
    r = np.asarray(r, dtype=np.float64).ravel()
    edges = np.asarray(edges, dtype=np.float64)
    ok = np.isfinite(x) & np.isfinite(r)
    x, r = x[ok], r[ok]
    nb = len(edges) - 1
    b = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, nb - 1)
    inb = (x >= edges[0]) & (x <= edges[-1])
    b, r = b[inb], r[inb]
    med, lo, hi = (np.full(nb, np.nan) for _ in range(3))
    count = np.bincount(b, minlength=nb).astype(np.int64)
    order = np.argsort(b, kind="stable")
    starts = np.r_[0, np.cumsum(count)]
    rs = r[order]
    for k in range(nb):
        if count[k] >= min_count:
            v = rs[starts[k]:starts[k + 1]]
            lo[k], med[k], hi[k] = np.quantile(v, (0.05, 0.5, 0.95))
    return BinnedResiduals(feature, unit, edges, med, lo, hi, count, int(min_count))


def _edges(values: Sequence[np.ndarray], bins: int) -> np.ndarray:
    v = np.concatenate([np.asarray(a, dtype=np.float64)[np.isfinite(a)] for a in values])
    if v.size == 0:
        return np.linspace(-1.0, 1.0, bins + 1)
    lo, hi = np.quantile(v, (0.005, 0.995))
    if not hi > lo:
        lo, hi = lo - 0.5, hi + 0.5
    return np.linspace(lo, hi, bins + 1)


@dataclass
class MethodResiduals:
    """One method's residuals (N,) mm (NaN = cropped / not finite), the fit's kept mask, the
    RMS over the kept points (the form RMSE of ``iabc verify``) and the binned residuals of
    the kept points per plotted feature."""

    method: str
    residual: np.ndarray
    kept: np.ndarray
    rmse_mm: float
    binned: dict

    @property
    def n_used(self) -> int:
        return int(self.kept.sum())


@dataclass
class VerificationResiduals:
    """The features (N, 4) of a verification scan and each method's residuals."""

    spec: ArtifactSpec
    features: np.ndarray
    methods: dict
    info: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """SI summary: per method the RMSE, the points and the binned residuals."""
        return {"artifact": self.spec.kind,
                "methods": {m: {"rmse_m": r.rmse_mm / 1000.0, "n_used": r.n_used,
                                "binned": {k: b.as_dict() for k, b in r.binned.items()}}
                            for m, r in self.methods.items()}}


def verification_residuals(features: np.ndarray, points_by_method: Mapping[str, np.ndarray],
                           spec: ArtifactSpec, *, box_min=None, box_max=None, trim_sigma: float = 4.0,
                           bins: int = 24, min_count: int = 30,
                           info: dict | None = None) -> VerificationResiduals:
    """Fit ``spec`` to each method's points (N, 3) mm (all in the order of ``features``
    (N, 4)) and bin the kept points' residuals over x_s and α on common edges."""
    X = np.asarray(features, dtype=np.float64).reshape(-1, 4)
    raw = {}
    for m, P in points_by_method.items():
        if len(P) != len(X):
            raise VerificationError(f"{m}: {len(P)} points for {len(X)} feature rows")
        raw[m] = artifact_residuals(P, spec, box_min=box_min, box_max=box_max, trim_sigma=trim_sigma)
    out = {}
    edges = {name: _edges([X[k, col] for _, k in raw.values()], bins)
             for name, col, _, _ in PLOTTED_FEATURES}
    for m, (r, k) in raw.items():
        rk = r[k]
        binned = {name: binned_residuals(X[k, col], rk, edges[name], feature=name, unit=unit,
                                         min_count=min_count)
                  for name, col, unit, _ in PLOTTED_FEATURES}
        out[m] = MethodResiduals(m, r, k, float(np.sqrt(np.mean(rk * rk))) if rk.size else float("nan"),
                                 binned)
    return VerificationResiduals(spec, X, out, dict(info or {}))


# ======================================================================================
# From synchronised points: the features and the compensation of each method
# ======================================================================================
class _ZeroModel:
    """Δ = 0: lets :func:`compensate_points` compute the features without correcting."""

    @staticmethod
    def predict(X):
        return np.zeros((len(X), 2))


def scan_features(points: CellPoints, calibration: Any, *, normals: str | None = None,
                  threads: int = 1) -> np.ndarray:
    """(N, 4) features ``(x_s, d_SZ, α, β)`` of the points as the compensation computes them
    (normals of the ideal-model points with the final hand-eye), unclipped; NaN rows where
    no normal could be estimated."""
    res = compensate_points(points.x_s, points.z_s, points.tool_position, points.scan.profile_index(),
                            points.scan.pixel, calibration.hand_eye, _ZeroModel(),
                            z_l=calibration.emitter_z, normals=normals or "organised", threads=threads)
    return np.asarray(res.features, dtype=np.float64)


def verification_residuals_of_points(points: CellPoints, calibration: Any, spec: ArtifactSpec, *,
                                     methods: Sequence[str] = ("traditional", "iabc"), box_mm=None,
                                     compensate_kwargs: dict | None = None, threads: int = 1,
                                     trim_sigma: float = 4.0, bins: int = 24, min_count: int = 30,
                                     info: dict | None = None) -> VerificationResiduals:
    """Compensate ``points`` in memory by each method (:func:`compensate_cell_points`;
    ``compensate_kwargs`` as :meth:`iabc_ros.app.replay.ReplayOptions.compensate_kwargs`
    without ``traditional``), compute the features, fit and bin (:func:`verification_residuals`).
    ``box_mm``: (6,) crop box (min xyz, max xyz) or None."""
    kw = {k: v for k, v in (compensate_kwargs or {}).items() if k != "traditional"}
    P = {m: compensate_cell_points(points, calibration, traditional=(m == "traditional"),
                                   threads=threads, **kw) for m in methods}
    X = scan_features(points, calibration, normals=kw.get("normals"), threads=threads)
    box = {} if box_mm is None else {"box_min": list(box_mm[:3]), "box_max": list(box_mm[3:])}
    return verification_residuals(X, P, spec, trim_sigma=trim_sigma, bins=bins, min_count=min_count,
                                  info=info, **box)


# ======================================================================================
# Figure and page
# ======================================================================================
def fig_verification_residuals(vr: VerificationResiduals, *, max_points: int = 6000,
                               seed: int = 0) -> bytes:
    """PNG: rows = x_s, α; columns = the methods; median + 5–95 % band over a scatter."""
    methods = list(vr.methods)
    fig = _figure(5.6 * len(methods) + 0.6, 8.0)
    axs = np.asarray(fig.subplots(len(PLOTTED_FEATURES), len(methods), sharey=True, squeeze=False))
    allr = np.concatenate([r.residual[r.kept] for r in vr.methods.values()]) * 1e3
    lim = float(np.quantile(np.abs(allr), 0.995)) * 1.1 if allr.size else 1.0
    for j, m in enumerate(methods):
        mr = vr.methods[m]
        kept = np.flatnonzero(mr.kept)
        sub = kept[_subsample(kept.size, max_points, seed)]
        for i, (name, col, unit, label) in enumerate(PLOTTED_FEATURES):
            ax = axs[i, j]
            b = mr.binned[name]
            ax.scatter(vr.features[sub, col], mr.residual[sub] * 1e3, s=1.5, color="0.65", alpha=0.5,
                       linewidths=0, rasterized=True, label=f"points ({sub.size} of {kept.size})")
            c = b.centre
            ax.fill_between(c, b.p05 * 1e3, b.p95 * 1e3, color="tab:blue", alpha=0.25, step=None,
                            label="5–95 % per bin")
            ax.plot(c, b.median * 1e3, "o-", color="tab:blue", ms=3.5, lw=1.8,
                    label=f"median per bin (peak-to-peak {b.peak_to_peak * 1e3:.1f} {_UM})")
            ax.axhline(0.0, color="k", lw=0.8)
            ax.set_xlim(b.edges[0], b.edges[-1])
            ax.set_ylim(-lim, lim)
            ax.set_xlabel(label)
            if j == 0:
                ax.set_ylabel(f"residual to the fitted {vr.spec.kind} [{_UM}]")
            ax.set_title(f"{_LABEL.get(m, m)}: RMSE {mr.rmse_mm * 1e3:.2f} {_UM}", fontsize=10)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"Verification scan: residuals to the fitted {vr.spec.kind} against the point's "
                 f"place on the laser line and its incidence angle")
    return _png(fig)


def _binned_table(vr: VerificationResiduals, name: str, unit: str) -> str:
    methods = list(vr.methods)
    first = vr.methods[methods[0]].binned[name]
    head = "".join(f"<th>{_e(m)} median</th><th>{_e(m)} 5 %</th><th>{_e(m)} 95 %</th><th>{_e(m)} n</th>"
                   for m in methods)
    rows = [f"<table><tr><th>{_e(name)} bin [{_e(unit)}]</th>{head}</tr>"]
    for k in range(len(first.median)):
        cells = []
        for m in methods:
            b = vr.methods[m].binned[name]
            cells += [f"{v * 1e3:.2f}" if np.isfinite(v) else "—" for v in (b.median[k], b.p05[k], b.p95[k])]
            cells.append(str(int(b.count[k])))
        rows.append(f"<tr><td>{first.edges[k]:.3f} … {first.edges[k + 1]:.3f}</td>"
                    + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    rows.append("</table>")
    return "".join(rows)


def _commit() -> str:
    head = Path(__file__).resolve().parents[2] / ".git" / "HEAD"
    try:
        ref = head.read_text(encoding="utf-8").strip()
        if ref.startswith("ref: "):
            ref = (head.parent / ref[5:]).read_text(encoding="utf-8").strip()
        return ref[:12]
    except OSError:
        return "unknown"


def write_verification_report(vr: VerificationResiduals, out: "str | os.PathLike", *,
                              results: Mapping[str, Any] | None = None, seed: int = 0) -> Path:
    """Write the residual figure: ``out`` ending in ``.png`` = the PNG alone, otherwise a
    self-contained HTML page (the PNG embedded, the summary and the binned values as tables).
    ``results``: {method: ArtifactResult} of ``iabc verify`` for the summary table."""
    path = Path(out)
    png = fig_verification_residuals(vr, seed=seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".png":
        return atomic_write_bytes(path, png)
    info = vr.info
    rows = ["<table><tr><th class=\"l\">method</th><th>form RMSE [µm]</th><th>points used</th>"
            + "".join(f"<th>p-p of the medians over {_e(n)} [µm]</th>" for n, *_ in PLOTTED_FEATURES)
            + ("<th>size / offset [mm]</th><th>deviation [µm]</th>" if results else "") + "</tr>"]
    for m, mr in vr.methods.items():
        cells = [f"{mr.rmse_mm * 1e3:.2f}", str(mr.n_used)]
        cells += [f"{mr.binned[n].peak_to_peak * 1e3:.2f}" for n, *_ in PLOTTED_FEATURES]
        if results and m in results:
            r = results[m]
            cells += [f"{r.size_mm:.5f}", f"{r.deviation_mm * 1e3:+.2f}"]
        rows.append(f'<tr><td class="l">{_e(_LABEL.get(m, m))}</td>' + "".join(f"<td>{c}</td>" for c in cells)
                    + "</tr>")
    rows.append("</table>")
    meta = "".join(f'<tr><td class="l">{_e(k)}</td><td class="l">{_e(v)}</td></tr>' for k, v in info.items())
    n_nan = int(np.sum(~np.all(np.isfinite(vr.features), axis=1)))
    page = (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>IABC verification residuals — {_e(vr.spec.label)}</title><style>{_CSS}</style></head><body>"
        f"<h1>Verification residuals: {_e(vr.spec.label)}</h1>"
        + (f"<table>{meta}</table>" if meta else "")
        + "<h2>Summary</h2>" + "".join(rows)
        + "<p>Residual = signed orthogonal distance of each compensated point to the artifact "
          "fitted to that method's points (the fit of <code>iabc verify</code>: crop box, trimming); "
          "only the points the fit keeps are binned. Features as the compensation computes them "
          f"({', '.join(FEATURE_NAMES)}; the final hand-eye's ideal-model normals, not clipped); "
          f"{n_nan} points without a normal have no α.</p>"
        + "<h2>Residuals against x<sub>s</sub> and α</h2>"
        + _img("verification_residuals.png", png, "verification residuals against x_s and alpha")
        + "".join(f"<h3>Binned residuals over {_e(n)} [µm]</h3>{_binned_table(vr, n, u)}"
                  for n, _, u, _ in PLOTTED_FEATURES)
        + f"<p class=\"muted\">generated {time.strftime('%Y-%m-%d %H:%M:%S')} by iabc_ros {_e(__version__)} "
          f"(commit {_e(_commit())}) on {_e(platform.node() or '?')}.</p>"
        + "</body></html>\n")
    atomic_write_text(path, page, newline=None)
    return path
