"""The AutoML leaderboard: its rows, and ``leaderboard.csv`` (written atomically, read back
for the report). Lengths are mm in the rows and metres in the file unless ``units='mm'``."""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections import Counter
from typing import TYPE_CHECKING, Any, Iterable, Sequence

import numpy as np

if TYPE_CHECKING:  # candidates import scikit-learn; the leaderboard file needs none of it
    from .candidates import Candidate
from ..core.fsutil import atomic_write_text

_CSV_COLUMNS = ("rank", "name", "family", "mean_rmse", "std_rmse", "fold_rmse",
                "region_rmse", "mean_regression_rmse", "fit_time_s", "score_time_s", "n_warnings", "note",
                "params", "search_round", "n_points_scored")

#: region_rmse: the region holdout (``automl.region_groups``), empty where not scored
_LENGTH_COLUMNS = {"mean_rmse", "std_rmse", "fold_rmse", "region_rmse", "mean_regression_rmse"}


def write_leaderboard_csv(rows: Iterable[dict], path: "str | os.PathLike", units: str = "m") -> None:
    """Leaderboard rows -> CSV (temp file + fsync + os.replace). Lengths in ``units``."""
    if units not in ("m", "mm"):
        raise ValueError("units must be 'm' or 'mm'")
    f = 1e-3 if units == "m" else 1.0

    def conv(v):
        if isinstance(v, (list, tuple)):
            return json.dumps([float(x) * f if math.isfinite(x) else str(float(x)) for x in v])
        return repr(float(v) * f) if v is not None else ""

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([f"{c}_{units}" if c in _LENGTH_COLUMNS else c for c in _CSV_COLUMNS])
    for r in rows:
        out = []
        for c in _CSV_COLUMNS:
            v = r.get(c)
            if c in _LENGTH_COLUMNS:
                out.append(conv(v))
            elif c == "params":
                out.append(json.dumps(v, sort_keys=True))
            else:
                out.append("" if v is None else v)
        w.writerow(out)
    atomic_write_text(path, buf.getvalue())


def build_leaderboard(cands: "list[Candidate]", results: dict, cv_folds: int,
                       which: "Sequence[int] | None" = None) -> list[dict]:
    rows = []
    for ci in (range(len(cands)) if which is None else which):
        c = cands[ci]
        rs = [results[(ci, k)] for k in range(cv_folds)]
        fold = [float(r["score"]) for r in rs]
        reg = [float(r["reg_rmse"]) for r in rs]
        ok = all(math.isfinite(v) for v in fold)
        w = Counter()
        for r in rs:
            w.update(r["warnings"])
        errs = sorted({r["error"] for r in rs if r["error"]})
        note = "; ".join(errs)
        if w:
            note = (note + "; " if note else "") + ", ".join(f"{v} {k}" for k, v in sorted(w.items()))
        rows.append({
            "rank": 0,
            "name": c.name,
            "family": c.family,
            "params": jsonable(c.params),
            "mean_rmse": float(np.mean(fold)) if ok else math.inf,
            "std_rmse": float(np.std(fold)) if ok else math.inf,
            "fold_rmse": fold,
            "mean_regression_rmse": float(np.mean(reg)) if all(map(math.isfinite, reg)) else math.inf,
            "fold_regression_rmse": reg,
            "fit_time_s": float(np.mean([r["fit_time"] for r in rs])),
            "score_time_s": float(np.mean([r["score_time"] for r in rs])),
            "n_warnings": int(sum(w.values())),
            "warnings": dict(w),
            "note": note,
            "_order": ci,
        })
    rows.sort(key=lambda r: (r["mean_rmse"], r["std_rmse"], r["_order"]))
    for i, r in enumerate(rows):
        r["rank"] = i + 1
        del r["_order"]
    return rows


def jsonable(obj):
    """Params -> plain JSON types (raises TypeError for anything else)."""
    return json.loads(json.dumps(obj, default=lambda o: o.item() if hasattr(o, "item") else repr(o)))


# ======================================================================================
# leaderboard.csv
# ======================================================================================
def _float(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def read_leaderboard(path: "str | os.PathLike") -> list[dict]:
    """Rows of ``leaderboard.csv`` (as written by :func:`iabc_ros.calibration.automl.write_leaderboard_csv`);
    lengths converted to mm whatever the file's unit suffix (``_m`` / ``_mm``)."""
    with open(path, encoding="utf-8", newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        d: dict[str, Any] = {"rank": int(_float(r.get("rank")) or 0) if r.get("rank") else 0,
                             "name": r.get("name", ""), "family": r.get("family", "") or "?",
                             "note": r.get("note", ""), "params": r.get("params", "")}
        for base in ("mean_rmse", "std_rmse", "region_rmse", "mean_regression_rmse"):
            if f"{base}_m" in r:
                d[base] = _float(r[f"{base}_m"]) * 1e3
            elif f"{base}_mm" in r:
                d[base] = _float(r[f"{base}_mm"])
            else:
                d[base] = math.nan
        for k in ("fit_time_s", "score_time_s"):
            d[k] = _float(r.get(k))
        d["raw"] = r
        out.append(d)
    if out and all(d["rank"] for d in out):
        out.sort(key=lambda d: d["rank"])
    return out


def family_summary(rows: list[dict]) -> list[dict]:
    """Per model family: n candidates, n failed, best and median mean-CV RMSE (mm), best name;
    sorted by best RMSE."""
    fam: dict[str, list[dict]] = {}
    for r in rows:
        fam.setdefault(r["family"], []).append(r)
    out = []
    for f, rs in fam.items():
        v = np.array([r["mean_rmse"] for r in rs], dtype=np.float64)
        ok = np.isfinite(v)
        best = rs[int(np.nanargmin(np.where(ok, v, np.nan)))] if ok.any() else None
        out.append({"family": f, "n": len(rs), "n_failed": int((~ok).sum()),
                    "best_rmse": float(v[ok].min()) if ok.any() else math.nan,
                    "median_rmse": float(np.median(v[ok])) if ok.any() else math.nan,
                    "best_name": best["name"] if best else ""})
    out.sort(key=lambda d: (not math.isfinite(d["best_rmse"]), d["best_rmse"]))
    return out
