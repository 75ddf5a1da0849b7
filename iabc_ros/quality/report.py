"""The human report of a calibration: :func:`write_report` (figures + HTML).

Writes ``DIR/report.html`` — one self-contained page (PNGs embedded as base64 data URIs,
no external resources: it opens offline, attached to an e-mail, in a ticket) — and the same
PNGs in ``DIR/report/`` (the HTML atomically through :mod:`iabc_ros.core.fsutil`, the PNG
folder staged and swapped in whole). Everything on the page comes from the calibration
directory:

* ``calibration.yaml`` — hand-eye, RMSE traditional vs final, the iteration table (paper
  Fig. 9 / Table 4), the error model's trained ranges;
* ``leaderboard.csv`` — AutoML leaderboard: best / median RMSE per model family and the
  top N candidates (paper Table 3 / Table A5), read by :func:`read_leaderboard`;
* ``residuals.npz`` (:mod:`iabc_ros.quality.residuals`) — a seeded subsample of the
  calibration points with their residuals before / after: residual histograms, the sphere
  points coloured by residual, the feature coverage (x_s × d_SZ and α × β occupancy,
  :mod:`iabc_ros.quality.coverage`);
* ``error_model.skops`` (loaded through :func:`iabc_ros.calibration.calibfile.load_calibration`, so
  sha256 and trusted types are checked) — single-feature PDP + ICE plots for Δx_s and Δz_s
  over each feature (paper Fig. 10) and two-feature PDPs (Figs. 11–12), computed by
  :mod:`iabc_ros.quality.pdp`.

A missing piece (no model, no leaderboard, no residuals file, an unreadable file) is said
on the page; the rest of the report is still written. Only a missing / unreadable
``calibration.yaml`` is an error. The command line (``iabc report DIR``) is
:mod:`iabc_ros.cli.quality`.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import math
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..calibration.calibfile import CALIBRATION_YAML, LEADERBOARD_FILE, load_calibration
from ..calibration.features import (
    FEATURE_LABELS,
    FEATURE_NAMES,
    FEATURE_UNITS,
    sphere_features_targets,
)
from ..calibration.leaderboard import family_summary, read_leaderboard
from ..core import yamlio
from ..core.errors import CalibrationFileError
from ..core.fsutil import atomic_write_text
from .coverage import coverage_report, plot_coverage
from .pdp import partial_dependence_2d, partial_dependence_ice
from .residuals import (
    RESIDUALS_FILE,
    Residuals,
    _subsample,
    compute_residuals,
    load_residuals,
)

__all__ = [
    "REPORT_HTML",
    "REPORT_DIR",
    "write_report",
]

REPORT_HTML = "report.html"
REPORT_DIR = "report"

FEATURE_TEX = (r"$x_s$", r"$d_{SZ}$", r"$\alpha$", r"$\beta$")
TARGET_TEX = (r"$\Delta x_s$", r"$\Delta z_s$")
_UM = "\u00b5m"

Progress = Callable[[str, float, str], None]


# ======================================================================================
# Figures (matplotlib's object API with the Agg canvas: no pyplot, thread-safe)
# ======================================================================================
def _figure(w: float, h: float, layout: str | None = "constrained"):
    from matplotlib.figure import (
        Figure,  # deferred: matplotlib is heavy, the report's only user
    )

    return Figure(figsize=(w, h), layout=layout)


def _png(fig, dpi: int = 100) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def _fig_iterations(calib) -> bytes:
    its = sorted(calib.iterations, key=lambda r: r.iteration)
    fig = _figure(7.5, 4.2)
    ax = fig.subplots()
    k = [r.iteration for r in its]
    v = [r.rmse * 1e3 for r in its]
    ax.plot(k, v, "o-", color="tab:blue", lw=1.8, ms=7, label="sphere-fit RMSE (calibration data)")
    cv = [(r.iteration, r.cv_rmse * 1e3) for r in its if r.cv_rmse is not None]
    if cv:
        ax.plot([a for a, _ in cv], [b for _, b in cv], "s", mfc="none", color="tab:orange", ms=7,
                label="AutoML mean CV RMSE of the winner")
    if calib.rmse_traditional is not None:
        ax.axhline(calib.rmse_traditional * 1e3, color="grey", ls="--", lw=1,
                   label=f"traditional (iteration 0): {calib.rmse_traditional * 1e3:.2f} {_UM}")
    if calib.rmse_final is not None:
        best = min(its, key=lambda r: abs(r.rmse - calib.rmse_final)) if its else None
        if best is not None:
            ax.plot([best.iteration], [best.rmse * 1e3], "*", color="tab:red", ms=16, zorder=5,
                    label=f"final (iteration {best.iteration}): {calib.rmse_final * 1e3:.2f} {_UM}")
    for a, b in zip(k, v):
        ax.annotate(f"{b:.2f}", (a, b), textcoords="offset points", xytext=(0, 9), ha="center", fontsize=9)
    ax.set_xticks(k)
    ax.set_xlabel("IABC iteration (0 = Kernel 1 alone, the traditional method)")
    ax.set_ylabel(f"RMSE [{_UM}]")
    ax.set_title("Sphere-fit RMSE per iteration (cf. paper Fig. 9)")
    lo = min(v + [b for _, b in cv]) if v else 0.0
    ax.set_ylim(bottom=max(0.0, lo * 0.8 - 0.5) if v else 0.0, top=(max(v + [b for _, b in cv]) * 1.15) if v else 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="center right")
    return _png(fig)


def _fig_leaderboard(fams: list[dict], rows: list[dict], trad_mm: float | None, top: int) -> bytes:
    fig = _figure(11.5, max(3.4, 0.5 * max(len(fams), min(top, len(rows)) / 2.0) + 2.2))
    ax1, ax2 = fig.subplots(1, 2, width_ratios=[1, 1.3])
    cmap = {f["family"]: f"C{i % 10}" for i, f in enumerate(fams)}
    f_ok = [f for f in fams if math.isfinite(f["best_rmse"])]
    y = np.arange(len(f_ok))
    cols = [cmap[f["family"]] for f in f_ok]
    ax1.barh(y - 0.2, [f["best_rmse"] * 1e3 for f in f_ok], 0.4, color=cols, label="best candidate")
    ax1.barh(y + 0.2, [f["median_rmse"] * 1e3 for f in f_ok], 0.4, color=cols, alpha=0.4,
             hatch="//", edgecolor="white", label="median over the family")
    ax1.set_yticks(y, [f"{f['family']} ({f['n']})" for f in f_ok])
    ax1.invert_yaxis()
    if trad_mm is not None:
        ax1.axvline(trad_mm * 1e3, color="k", ls="--", lw=1, label=f"traditional {trad_mm * 1e3:.2f} {_UM}")
    ax1.set_xlabel(f"mean CV sphere-fit RMSE [{_UM}]")
    ax1.set_title("By model family (number of candidates)")
    ax1.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)
    ax1.grid(axis="x", alpha=0.3)
    tr = [r for r in rows if math.isfinite(r["mean_rmse"])][:top]
    y2 = np.arange(len(tr))
    ax2.barh(y2, [r["mean_rmse"] * 1e3 for r in tr],
             xerr=[r["std_rmse"] * 1e3 if math.isfinite(r["std_rmse"]) else 0 for r in tr],
             color=[cmap.get(r["family"], "grey") for r in tr], capsize=2)
    ax2.set_yticks(y2, [f"{r['rank']}. {r['name'][:40]}" for r in tr], fontsize=8)
    ax2.invert_yaxis()
    if trad_mm is not None:
        ax2.axvline(trad_mm * 1e3, color="k", ls="--", lw=1)
    if tr:
        vals = [r["mean_rmse"] * 1e3 for r in tr]
        lo, hi = min(vals), max(vals + ([trad_mm * 1e3] if trad_mm else []))
        pad = 0.08 * (hi - lo) + 0.2
        ax2.set_xlim(max(0.0, lo - 2 * pad), hi + pad)
    ax2.set_xlabel(f"mean CV sphere-fit RMSE ± std over the folds [{_UM}]")
    ax2.set_title(f"Top {len(tr)} candidates (cf. paper Table 3), colour = family")
    ax2.grid(axis="x", alpha=0.3)
    return _png(fig)


def _rms(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a * a))) if a.size else math.nan


def _fig_histograms(res: Residuals) -> bytes:
    rt, rf = res.residual_traditional * 1e3, res.residual_final * 1e3
    both = np.concatenate([rt[np.isfinite(rt)], rf[np.isfinite(rf)]])
    lim = float(np.quantile(np.abs(both), 0.995)) if both.size else 1.0
    bins = np.linspace(-lim, lim, 81)
    fig = _figure(7.5, 4.2)
    ax = fig.subplots()
    for a, lab, col in ((rt, "traditional (iteration 0)", "tab:grey"), (rf, "IABC (final)", "tab:blue")):
        a = a[np.isfinite(a)]
        ax.hist(np.clip(a, -lim, lim), bins=bins, histtype="stepfilled", alpha=0.35, color=col)
        ax.hist(np.clip(a, -lim, lim), bins=bins, histtype="step", lw=1.5, color=col,
                label=f"{lab}: RMSE {_rms(a):.2f} {_UM}, n = {a.size}")
    ax.set_xlabel(f"residual to the known-radius sphere fit, ‖P_W − c‖ − r [{_UM}] (clipped to ±{lim:.1f})")
    ax.set_ylabel("points")
    ax.set_title("Residuals of the calibration points before / after compensation")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _png(fig)


def _fig_sphere(res: Residuals, calib, max_points: int = 20_000, seed: int = 0) -> bytes:
    he = calib.hand_eye
    R = he.rotation
    k = _subsample(res.n, max_points, seed)
    P = (res.tool_position[k] + he.translation + np.outer(res.x_s[k], R[:, 0])
         + np.outer(res.z_s[k], R[:, 2]))
    c = calib.sphere_center
    P = P - c
    fig = _figure(12, 7.6)
    axs = fig.subplots(2, 2, width_ratios=[1.0, 1.15])
    for row, (full, lab) in enumerate(((res.residual_traditional, "traditional (iteration 0)"),
                                       (res.residual_final, "IABC (final)"))):
        vals = full[k] * 1e3
        fin = np.abs(vals[np.isfinite(vals)])
        lim = max(float(np.quantile(fin, 0.99)) if fin.size else 1.0, 1e-3)
        m = None
        for col, (i, j, view) in enumerate(((0, 1, "top view"), (0, 2, "side view"))):
            ax = axs[row, col]
            o = np.argsort(P[:, 2] if col == 0 else -P[:, 1])  # nearer points drawn last
            m = ax.scatter(P[o, i], P[o, j], c=vals[o], s=1.5, cmap="coolwarm", vmin=-lim, vmax=lim,
                           rasterized=True, linewidths=0)
            ax.set_aspect("equal")
            ax.set_xlabel(f"{'XYZ'[i]} − c_{'xyz'[i]} [mm]")
            ax.set_ylabel(f"{'XYZ'[j]} − c_{'xyz'[j]} [mm]")
            ax.set_title(f"{lab}, {view}: RMSE {_rms(full * 1e3):.2f} {_UM}", fontsize=10)
            ax.grid(alpha=0.2)
        cb = fig.colorbar(m, ax=axs[row, :].tolist(), shrink=0.9)
        cb.set_label(f"residual [{_UM}] (±{lim:.1f})")
    fig.suptitle("Calibration sphere points in the workpiece frame (final hand-eye) coloured by sphere "
                 "residual; colour scale per row")
    return _png(fig)


def _fig_coverage(rep) -> bytes:
    fig = _figure(11, 4.6)
    ax1, ax2 = fig.subplots(1, 2)
    plot_coverage(rep, ax1, ax2, fig)
    fig.suptitle(f"Feature coverage of the calibration points: {rep.verdict.upper()}")
    return _png(fig)


def _fig_pdp(pd: list[dict]) -> bytes:
    fig = _figure(13, 6.2, None)  # constrained layout costs seconds for 8 panels
    axs = fig.subplots(2, 4)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.09, top=0.9, wspace=0.28, hspace=0.42)
    for j, d in enumerate(pd):
        g = d["grid"]
        for t in range(2):
            ax = axs[t, j]
            ice = d["ice"][:, :, t] * 1e3
            ax.plot(g, ice, color="tab:blue", alpha=0.18, lw=0.8)
            ax.plot(g, d["pdp"][:, t] * 1e3, color="tab:red", lw=2.4, label="PDP (mean)")
            ax.plot([], [], color="tab:blue", alpha=0.5, lw=0.8, label=f"ICE ({ice.shape[1]} points)")
            y0, y1 = ax.get_ylim()
            ax.vlines(d["deciles"], y0, y0 + 0.04 * (y1 - y0), color="k", lw=0.8)
            ax.set_ylim(y0, y1)
            ax.set_xlabel(f"{FEATURE_TEX[j]} [{FEATURE_UNITS[j]}]")
            if j == 0:
                ax.set_ylabel(f"{TARGET_TEX[t]} [{_UM}]")
            ax.set_title(f"({'abcdefgh'[4 * t + j]}) {TARGET_TEX[t]} vs {FEATURE_TEX[j]}", fontsize=10)
            ax.grid(alpha=0.3)
            if j == 0 and t == 0:
                ax.legend(fontsize=7, loc="best")
    fig.suptitle("Single-feature partial dependence and ICE of the error model (cf. paper Fig. 10); "
                 "ticks: deciles of the data")
    return _png(fig)


def _fig_pdp2(pd2: list[dict], t: int) -> bytes:
    fig = _figure(13, 7, None)
    axs = fig.subplots(2, 3).ravel()
    fig.subplots_adjust(left=0.055, right=0.96, bottom=0.08, top=0.91, wspace=0.55, hspace=0.32)
    for k, d in enumerate(pd2):
        ax = axs[k]
        i, j = d["pair"]
        Z = d["pdp"][:, :, t].T * 1e3
        cs = ax.contourf(d["grid_i"], d["grid_j"], Z, levels=14, cmap="viridis")
        ax.contour(d["grid_i"], d["grid_j"], Z, levels=7, colors="k", linewidths=0.4)
        cb = fig.colorbar(cs, ax=ax)
        cb.set_label(f"{TARGET_TEX[t]} [{_UM}]")
        ax.set_xlabel(f"{FEATURE_TEX[i]} [{FEATURE_UNITS[i]}]")
        ax.set_ylabel(f"{FEATURE_TEX[j]} [{FEATURE_UNITS[j]}]")
        ax.set_title(f"({'abcdef'[k]}) {FEATURE_TEX[i]} × {FEATURE_TEX[j]}", fontsize=10)
    fig.suptitle(f"Two-feature partial dependence of {TARGET_TEX[t]} (cf. paper Fig. {11 + t})")
    return _png(fig)


# ======================================================================================
# HTML
# ======================================================================================
_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:2em auto;max-width:1150px;
color:#222;padding:0 1em}
h1{font-size:1.6em;margin-bottom:.2em}h2{border-bottom:2px solid #ddd;padding-bottom:.2em;margin-top:1.8em}
table{border-collapse:collapse;margin:.6em 0;font-size:.92em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}th{background:#f3f3f3}
td.l,th.l{text-align:left}.note{background:#fff6d9;border-left:4px solid #e0b000;padding:.5em .8em;margin:.6em 0}
.bad{background:#fde2e2;border-left-color:#c00}.ok{background:#e3f6e3;border-left-color:#2a2}
img{max-width:100%;border:1px solid #eee;margin:.4em 0}.muted{color:#777;font-size:.9em}
.cards{display:flex;gap:1em;flex-wrap:wrap}.card{border:1px solid #ddd;border-radius:6px;padding:.6em 1em;
min-width:11em}.card .v{font-size:1.5em;font-weight:600}
"""


def _e(s: Any) -> str:
    return html.escape(str(s), quote=True)


def _num(value_si: Any, key: str, scale: float = 1e6, fmt: str = "{:.3f}", unit: str = _UM) -> str:
    """A number for the page: shown scaled; the file's value kept in data-value (SI)."""
    if value_si is None or (isinstance(value_si, float) and not math.isfinite(value_si)):
        return f'<span class="num" data-key="{_e(key)}" data-value="">n/a</span>'
    v = float(value_si)
    return (f'<span class="num" data-key="{_e(key)}" data-value="{v!r}">'
            f'{_e(fmt.format(v * scale))}{(" " + unit) if unit else ""}</span>')


def _img(name: str, data: bytes, alt: str) -> str:
    b = base64.b64encode(data).decode("ascii")
    return f'<img src="data:image/png;base64,{b}" alt="{_e(alt)}" title="{_e(name)}">'


def _note(text: str, cls: str = "") -> str:
    return f'<div class="note {cls}">{text}</div>'


def _get(doc: Any, path: str, default=None):
    cur = doc
    for p in path.split("."):
        if not isinstance(cur, dict) or p not in cur:
            return default
        cur = cur[p]
    return cur


def _hand_eye_table(doc: dict, calib) -> str:
    rows = []
    names = [("t_x", "mm"), ("t_y", "mm"), ("t_z", "mm"), ("a", "rad"), ("b", "rad"), ("c", "rad")]
    for which in ("final", "traditional"):
        t = _get(doc, f"hand_eye.{which}.translation_m") or [None] * 3
        a = _get(doc, f"hand_eye.{which}.euler_xyz_rad") or [None] * 3
        st = _get(doc, f"hand_eye.{which}.std_errors.translation_m") or [None] * 3
        sa = _get(doc, f"hand_eye.{which}.std_errors.euler_xyz_rad") or [None] * 3
        cells = [_num(t[i], f"hand_eye.{which}.translation_m[{i}]", 1e3, "{:.4f}", "") for i in range(3)]
        cells += [_num(a[i], f"hand_eye.{which}.euler_xyz_rad[{i}]", 1.0, "{:.6f}", "") for i in range(3)]
        scells = [_num(st[i], f"hand_eye.{which}.std_errors.translation_m[{i}]", 1e6, "{:.3f}", _UM)
                  for i in range(3)]
        scells += [_num(sa[i], f"hand_eye.{which}.std_errors.euler_xyz_rad[{i}]", 1e6, "{:.2f}", "µrad")
                   for i in range(3)]
        lab = "IABC (final)" if which == "final" else "traditional (iteration 0)"
        rows.append(f'<tr><td class="l">{lab}</td>' + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
        rows.append('<tr><td class="l muted">± std error</td>'
                    + "".join(f'<td class="muted">{c}</td>' for c in scells) + "</tr>")
    head = "".join(f"<th>{n} [{u}]</th>" for n, u in names)
    return (f'<table><tr><th class="l">tool_T_lds</th>{head}</tr>{"".join(rows)}</table>'
            '<p class="muted">P_tool = t + Rx(a)·Ry(b)·Rz(c)·P_lds. Standard errors are statistical '
            "only (noise), not the systematic sensor error.</p>")


def _iteration_table(doc: dict) -> str:
    its = _get(doc, "iterations") or []
    out = ['<table><tr><th>iteration</th><th>RMSE</th><th>CV RMSE</th><th class="l">model</th>'
           '<th>points</th><th>time [s]</th><th class="l">note</th></tr>']
    for k, it in enumerate(its):
        out.append(
            f"<tr><td>{_e(it.get('iteration'))}</td>"
            f"<td>{_num(it.get('rmse_m'), f'iterations[{k}].rmse_m')}</td>"
            f"<td>{_num(it.get('cv_rmse_m'), f'iterations[{k}].cv_rmse_m')}</td>"
            f"<td class=\"l\">{_e(it.get('model') or '—')}</td><td>{_e(it.get('n_points') or '')}</td>"
            f"<td>{_fixed(it.get('time_s'), 1)}</td>"
            f"<td class=\"l\">{_e(it.get('note') or '')}</td></tr>")
    out.append("</table>")
    return "".join(out)


def _fixed(v, nd: int) -> str:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return ""
    return f"{v:.{nd}f}" if math.isfinite(v) else ""


def _mm_um(v_mm: float) -> str:
    return "n/a" if not math.isfinite(v_mm) else f"{v_mm * 1e3:.3f}"


def _leaderboard_tables(fams, rows, top) -> str:
    out = ['<table><tr><th class="l">family</th><th>candidates</th><th>failed</th>'
           f'<th>best RMSE [{_UM}]</th><th>median RMSE [{_UM}]</th><th class="l">best candidate</th></tr>']
    for f in fams:
        out.append(f'<tr><td class="l">{_e(f["family"])}</td><td>{f["n"]}</td><td>{f["n_failed"]}</td>'
                   f'<td>{_mm_um(f["best_rmse"])}</td><td>{_mm_um(f["median_rmse"])}</td>'
                   f'<td class="l">{_e(f["best_name"])}</td></tr>')
    out.append("</table>")
    out.append(f'<table><tr><th>rank</th><th class="l">candidate</th><th class="l">family</th>'
               f'<th>mean CV RMSE [{_UM}]</th><th>std [{_UM}]</th><th>regression RMSE [{_UM}]</th>'
               '<th>fit time / fold [s]</th><th class="l">note</th></tr>')
    for r in rows[:top]:
        out.append(f'<tr><td>{r["rank"]}</td><td class="l">{_e(r["name"])}</td>'
                   f'<td class="l">{_e(r["family"])}</td><td>{_mm_um(r["mean_rmse"])}</td>'
                   f'<td>{_mm_um(r["std_rmse"])}</td><td>{_mm_um(r["mean_regression_rmse"])}</td>'
                   f'<td>{_fixed(r["fit_time_s"], 2)}</td>'
                   f'<td class="l">{_e(r["note"])}</td></tr>')
    out.append("</table>")
    return "".join(out)


def _ranges_table(doc: dict) -> str:
    tr = _get(doc, "error_model.trained_ranges") or {}
    out = ['<table><tr><th class="l">feature</th><th>min</th><th>max</th></tr>']
    for name, tex, unit in zip(FEATURE_NAMES, FEATURE_LABELS, FEATURE_UNITS):
        r = tr.get(name) or {}
        if unit == "mm":
            lo = _num(r.get("min_m"), f"error_model.trained_ranges.{name}.min_m", 1e3, "{:.3f}", "mm")
            hi = _num(r.get("max_m"), f"error_model.trained_ranges.{name}.max_m", 1e3, "{:.3f}", "mm")
        else:
            lo = _num(r.get("min_rad"), f"error_model.trained_ranges.{name}.min_rad", 1.0, "{:.3f}", "rad")
            hi = _num(r.get("max_rad"), f"error_model.trained_ranges.{name}.max_rad", 1.0, "{:.3f}", "rad")
        out.append(f'<tr><td class="l">{tex}</td><td>{lo}</td><td>{hi}</td></tr>')
    out.append("</table>")
    return "".join(out)


# ======================================================================================
# The report
# ======================================================================================
def write_report(cal_dir: "str | os.PathLike", points: Any = None, *, out: "str | os.PathLike | None" = None,
                 top: int = 10, pdp: bool = True, pdp_samples: int = 500, seed: int = 0,
                 progress: Progress | None = None) -> Path:
    """Write ``report.html`` (+ PNGs in ``report/``) for a calibration directory.

    Args:
        cal_dir: the calibration directory.
        points: the calibration points: a :class:`Residuals`, or anything with ``x_s``,
            ``z_s``, ``tool_position`` in mm (e.g. :class:`iabc_ros.core.types.CellPoints`;
            residuals are then recomputed with :func:`compute_residuals`); None = read
            ``residuals.npz`` from the directory.
        out: the HTML file (default ``cal_dir/report.html``); the PNGs go into
            ``report/`` beside it.
        top: leaderboard rows shown.
        pdp: compute the PDP / ICE plots (needs the model).
        pdp_samples: rows of the PDP / ICE subsample.
        seed: subsample seed.
        progress: ``progress(stage, fraction, message)``.
    Returns:
        the HTML path.
    Raises:
        CalibrationFileError: the directory or its calibration.yaml is missing / unreadable.
    """
    prog = progress or (lambda *a, **k: None)
    t0 = time.perf_counter()
    d = Path(cal_dir)
    notes_model = ""
    try:
        calib = load_calibration(d, load_model=True)
    except CalibrationFileError as e:
        if not (d / CALIBRATION_YAML).is_file():
            raise
        # the YAML is fine but the model is refused: report without it, and say why
        calib = load_calibration(d, load_model=False)
        notes_model = f"The error model could not be loaded: {_e(e)}"
    doc = yamlio.safe_load((d / CALIBRATION_YAML).read_text(encoding="utf-8"))
    html_path = Path(out) if out is not None else d / REPORT_HTML
    figs: dict[str, bytes] = {}
    sections: list[str] = []
    prog("report", 0.05, "calibration loaded")

    # ---- summary -------------------------------------------------------------------
    src = doc.get("source") or {}
    bags = ", ".join(_e(b) for b in (src.get("bags") or [])) or "—"
    ratio = _get(doc, "rmse.ratio")
    improvement = "n/a" if ratio is None else f"{100 * (1 - float(ratio)):.1f} %"
    em = doc.get("error_model")
    summary = [
        '<div class="cards">',
        f'<div class="card">traditional RMSE<div class="v">{_num(_get(doc, "rmse.traditional_m"), "rmse.traditional_m")}</div></div>',
        f'<div class="card">IABC final RMSE<div class="v">{_num(_get(doc, "rmse.final_m"), "rmse.final_m")}</div></div>',
        f'<div class="card">improvement<div class="v"><span class="num" data-key="rmse.ratio" '
        f'data-value="{"" if ratio is None else repr(float(ratio))}">{improvement}</span></div></div>',
        f'<div class="card">iterations<div class="v">{len(doc.get("iterations") or [])}</div></div>',
        f'<div class="card">error model<div class="v" style="font-size:1em">'
        f'{_e(em.get("name") or em.get("kind")) if isinstance(em, dict) else "none"}</div></div>',
        "</div>",
        "<table>",
        f'<tr><td class="l">directory</td><td class="l">{_e(d.absolute())}</td></tr>',
        f'<tr><td class="l">created</td><td class="l">{_e(doc.get("created") or "?")} '
        f'(iabc_ros {_e(_get(doc, "software.version", "?"))})</td></tr>',
        f'<tr><td class="l">source bags</td><td class="l">{bags}</td></tr>',
        f'<tr><td class="l">points</td><td class="l">{_e(src.get("n_points") or "?")} in '
        f'{_e(src.get("n_profiles") or "?")} profiles</td></tr>',
        f'<tr><td class="l">sphere</td><td class="l">r = '
        f'{_num(_get(doc, "artifact.radius_m"), "artifact.radius_m", 1e3, "{:.4f}", "mm")}, centre '
        f'({", ".join(f"{float(v) * 1e3:.4f}" for v in (_get(doc, "artifact.center_m") or []))}) mm</td></tr>',
        f'<tr><td class="l">emission point z_L</td><td class="l">'
        f'{_num(_get(doc, "sensor.emitter_z_m"), "sensor.emitter_z_m", 1e3, "{:.3f}", "mm")}</td></tr>',
        "</table>",
        "<h3>Hand-eye</h3>", _hand_eye_table(doc, calib),
    ]
    sections.append("".join(summary))

    # ---- iterations (Fig. 9) -----------------------------------------------------------
    s = ["<h2>1. RMSE per iteration</h2>"]
    if calib.iterations:
        figs["rmse_iterations.png"] = _fig_iterations(calib)
        s.append(_img("rmse_iterations.png", figs["rmse_iterations.png"], "RMSE per iteration"))
    else:
        s.append(_note("calibration.yaml has no iteration table."))
    s.append(_iteration_table(doc))
    sections.append("".join(s))
    prog("report", 0.15, "iterations")

    # ---- leaderboard (Table 3) ---------------------------------------------------------
    s = ["<h2>2. AutoML leaderboard</h2>"]
    lb_name = doc.get("leaderboard") or LEADERBOARD_FILE
    lb_path = d / str(lb_name)
    if os.path.basename(str(lb_name)) != str(lb_name):
        s.append(_note(f"leaderboard file name {_e(lb_name)} is not a file in the directory; ignored.", "bad"))
    elif not lb_path.is_file():
        s.append(_note(f"No leaderboard ({_e(lb_name)} is not in the calibration directory): "
                       "a hand-eye-only calibration, or the leaderboard was not kept."))
    else:
        try:
            rows = read_leaderboard(lb_path)
        except (OSError, csv.Error, UnicodeDecodeError) as e:
            rows = None
            s.append(_note(f"{_e(lb_name)} cannot be read: {_e(e)}", "bad"))
        if rows is not None and not rows:
            s.append(_note(f"{_e(lb_name)} is empty."))
        elif rows:
            fams = family_summary(rows)
            figs["leaderboard.png"] = _fig_leaderboard(fams, rows, calib.rmse_traditional, top)
            s.append(_img("leaderboard.png", figs["leaderboard.png"], "leaderboard by family"))
            s.append(f"<p>{len(rows)} candidates in {len(fams)} families, scored by the sphere-fit "
                     "RMSE of the compensated validation folds (mean over the CV folds).</p>")
            s.append(_leaderboard_tables(fams, rows, top))
    sections.append("".join(s))
    prog("report", 0.25, "leaderboard")

    # ---- residuals ---------------------------------------------------------------------
    res = None
    res_note = ""
    if isinstance(points, Residuals):
        res = points
    elif points is not None:
        try:
            res = compute_residuals(calib, points.x_s, points.z_s, points.tool_position, seed=seed)
            res_note = "Residuals recomputed by the report from the given points."
        except Exception as e:  # noqa: BLE001 - the report must still be written
            res_note = f"Residuals could not be computed from the given points: {_e(e)}"
    else:
        try:
            res = load_residuals(d)
            if res is None:
                res_note = (f"No {RESIDUALS_FILE} in the calibration directory: residual histograms, "
                            "sphere plot and coverage need the calibration points "
                            "(written by <code>iabc calibrate</code>; or "
                            "<code>iabc report DIR --bags BAG...</code> recomputes them).")
        except CalibrationFileError as e:
            res_note = f"{RESIDUALS_FILE} cannot be used: {_e(e)}"
    s = ["<h2>3. Residuals of the calibration points</h2>"]
    if res_note:
        s.append(_note(res_note, "" if res is not None else "bad" if "cannot" in res_note else ""))
    if res is not None and res.n > 0:
        s.append(f'<p class="muted">{res.n} points shown (seeded subsample of {res.n_total}, seed {res.seed}).</p>')
        figs["residual_histogram.png"] = _fig_histograms(res)
        s.append(_img("residual_histogram.png", figs["residual_histogram.png"], "residual histograms"))
        figs["sphere_residuals.png"] = _fig_sphere(res, calib)
        s.append(_img("sphere_residuals.png", figs["sphere_residuals.png"], "sphere points by residual"))
    sections.append("".join(s))
    prog("report", 0.45, "residuals")

    # ---- coverage ----------------------------------------------------------------------
    s = ["<h2>4. Feature coverage</h2>"]
    X = None
    if res is not None:
        X = res.features
        if X is None and res.n > 0:
            fs = sphere_features_targets(res.x_s, res.z_s, res.tool_position, calib.hand_eye,
                                         radius=calib.sphere_radius, z_l=calib.emitter_z,
                                         center=calib.sphere_center)
            X = fs.X
    if X is None:
        s.append(_note("No features (needs the calibration points, see section 3)."))
    else:
        rep = coverage_report(X, min_points=1)
        figs["coverage.png"] = _fig_coverage(rep)
        cls = {"ok": "ok", "warn": "", "fail": "bad"}[rep.verdict]
        s.append(_note(f"<b>{rep.verdict.upper()}</b>: x_s × d_SZ {100 * rep.occupied_xd:.0f} %, "
                       f"α × β {100 * rep.occupied_ab:.0f} % of bins with ≥ {rep.config.min_count} points "
                       f"(of the {res.n} points shown; need {100 * rep.config.min_occupied:.0f} %)."
                       + "".join(f"<br>– {_e(r)}" for r in rep.reasons), cls))
        s.append(_img("coverage.png", figs["coverage.png"], "coverage heat maps"))
    sections.append("".join(s))
    prog("report", 0.6, "coverage")

    # ---- error model -------------------------------------------------------------------
    s = ["<h2>5. Error model</h2>"]
    if not isinstance(em, dict):
        s.append(_note("No error model: a hand-eye-only calibration (PDP / ICE plots need a model)."))
    else:
        s.append(f'<p>{_e(em.get("name") or "")} (family {_e(em.get("kind"))}), file '
                 f'<code>{_e(em.get("file"))}</code>, sha256 <code>{_e(str(em.get("sha256"))[:16])}…</code>; '
                 f'policy outside the trained ranges: <b>{_e(em.get("policy"))}</b>, trusted '
                 f'|α|, |β| ≤ {_e(em.get("max_angle_rad"))} rad.</p>')
        s.append("<h3>Trained feature ranges</h3>" + _ranges_table(doc))
        if notes_model:
            s.append(_note(notes_model, "bad"))
        elif calib.model is None:
            s.append(_note("The model was not loaded."))
        elif pdp:
            Xp, src_note = None, ""
            if X is not None:
                Xp = X
            elif calib.error_model is not None and calib.error_model.trained_ranges:
                rng = np.random.default_rng(seed)
                lo = np.array([calib.error_model.trained_ranges[f][0] for f in FEATURE_NAMES])
                hi = np.array([calib.error_model.trained_ranges[f][1] for f in FEATURE_NAMES])
                Xp = lo + (hi - lo) * rng.random((pdp_samples, 4))
                src_note = ("No calibration points: the PDP / ICE rows are sampled uniformly in the "
                            "trained ranges (unrealistic feature combinations are included).")
            if Xp is None:
                s.append(_note("No data to sample the PDP / ICE plots from."))
            else:
                try:
                    tp = time.perf_counter()
                    pd1 = partial_dependence_ice(calib.model, Xp, n_samples=pdp_samples, seed=seed)
                    pd2 = partial_dependence_2d(calib.model, Xp, n_samples=min(100, pdp_samples), seed=seed)
                    tp = time.perf_counter() - tp
                    figs["pdp_ice.png"] = _fig_pdp(pd1)
                    figs["pdp2d_dx_s.png"] = _fig_pdp2(pd2, 0)
                    figs["pdp2d_dz_s.png"] = _fig_pdp2(pd2, 1)
                    if src_note:
                        s.append(_note(src_note))
                    s.append(f'<p class="muted">PDP / ICE over {min(pdp_samples, Xp.shape[0])} sampled rows, '
                             f'2-D PDPs over {min(100, pdp_samples, Xp.shape[0])} ({tp:.1f} s).</p>')
                    s.append("<h3>Single-feature PDP + ICE (paper Fig. 10)</h3>")
                    s.append(_img("pdp_ice.png", figs["pdp_ice.png"], "PDP and ICE"))
                    s.append("<h3>Two-feature PDPs (paper Figs. 11–12)</h3>")
                    s.append(_img("pdp2d_dx_s.png", figs["pdp2d_dx_s.png"], "2-D PDP dx_s"))
                    s.append(_img("pdp2d_dz_s.png", figs["pdp2d_dz_s.png"], "2-D PDP dz_s"))
                except Exception as e:  # noqa: BLE001 - a foreign estimator must not kill the report
                    s.append(_note(f"PDP / ICE failed: {_e(type(e).__name__)}: {_e(e)}", "bad"))
    sections.append("".join(s))
    prog("report", 0.9, "error model")

    page = (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>IABC calibration report — {_e(d.name)}</title><style>{_CSS}</style></head><body>"
        f"<h1>IABC calibration report</h1><p class=\"muted\">{_e(d.absolute())} — generated "
        f"{time.strftime('%Y-%m-%d %H:%M:%S')} in {time.perf_counter() - t0:.1f} s. Lengths in mm, "
        f"errors in {_UM}, angles in rad. Self-contained: the images are embedded.</p>"
        + "".join(f"<section>{x}</section>" for x in sections)
        + "</body></html>\n")

    # ---- write: PNGs into report/ (swapped in whole), then the HTML ---------------------
    png_dir = html_path.parent / REPORT_DIR
    html_path.parent.mkdir(parents=True, exist_ok=True)
    tmpd = Path(tempfile.mkdtemp(prefix=f".{REPORT_DIR}.tmp-", dir=html_path.parent))
    try:
        for name, data in figs.items():
            (tmpd / name).write_bytes(data)
        old = None
        if png_dir.exists():
            old = html_path.parent / f".{REPORT_DIR}.old-{os.getpid()}-{int(time.time() * 1e6)}"
            os.rename(png_dir, old)
        os.rename(tmpd, png_dir)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmpd, ignore_errors=True)
        raise
    atomic_write_text(html_path, page, newline=None)
    prog("report", 1.0, f"{html_path} ({len(figs)} plots, {time.perf_counter() - t0:.1f} s)")
    return html_path
