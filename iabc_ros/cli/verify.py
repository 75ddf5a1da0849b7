"""``iabc verify``: compensate a verification scan with IABC and with the traditional
hand-eye, fit the reference artifact (:mod:`iabc_ros.quality.verify`), print both."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..app.compensate import compensate_cell_points
from ..app.inputs import load_cell_points
from ..app.settings import CompensationSettings, input_kwargs, values_from_args
from ..calibration.calibfile import load_calibration
from ..core.fsutil import atomic_write_json
from ..quality.verify import ArtifactSpec, parse_artifact, verify_points

__all__ = ["cmd_verify", "verify_bag"]

M = 1000.0  # metres -> mm


def verify_bag(bag: Path, calibration: Any, spec: ArtifactSpec, *, input_kwargs: dict,
               methods: Sequence[str] = ("traditional", "iabc"), box_mm: Any = None,
               progress: Any = None, exact_model: bool = False, threads: int = 1) -> dict:
    """Fit ``spec`` to the bag compensated by each method; {method: ArtifactResult}."""
    points, _ = load_cell_points([bag], progress=getattr(progress, "bag", None), **input_kwargs)
    out = {}
    for m in methods:
        P = compensate_cell_points(points, calibration, traditional=(m == "traditional"),
                                   exact_model=exact_model, threads=threads)
        P = P[np.all(np.isfinite(P), axis=1)]
        kw = {}
        if box_mm is not None:
            kw = {"box_min": box_mm[:3], "box_max": box_mm[3:]}
        out[m] = verify_points(P, spec, **kw)
        if progress:
            progress("verify", 1.0, f"{bag.name} {m}: {spec.kind} deviation {out[m].deviation_mm * 1000:+.2f} um")
    return out

def _ratio(a: float, b: float) -> float | None:
    return None if b == 0 else abs(a) / abs(b)

def cmd_verify(args: argparse.Namespace, progress: Any = None) -> int:
    spec = parse_artifact(args.artifact)
    comp = CompensationSettings.from_values(values_from_args(args, "verify"))
    cal = load_calibration(comp.calibration, load_model="lazy" if not comp.traditional else False)
    methods = ("traditional",) if comp.traditional else ("traditional", "iabc")
    box = [v * M for v in args.box] if args.box else None
    res = verify_bag(args.bag, cal, spec, input_kwargs=input_kwargs(args, cal), methods=methods,
                     box_mm=box, progress=progress, exact_model=comp.exact_model,
                     threads=comp.threads)
    size_name = {"sphere": "radius", "cylinder": "diameter", "step": "height"}[spec.kind]
    print(f"{args.bag}: {spec.kind}, nominal {size_name} {spec.nominal_mm:.4f} mm")
    print(f"  {'method':<12} {size_name + ' mm':>12} {'deviation um':>13} {'form RMSE um':>13} {'points':>8}")
    for m, r in res.items():
        print(f"  {m:<12} {r.size_mm:12.5f} {r.deviation_mm * 1000:+13.2f} {r.rmse_mm * 1000:13.2f} {r.n_used:8d}")
    if len(res) == 2:
        t, i = res["traditional"], res["iabc"]
        rd = _ratio(i.deviation_mm, t.deviation_mm)
        print(f"  IABC / traditional: |deviation| {rd:.3f}, RMSE {i.rmse_mm / t.rmse_mm:.3f}" if rd is not None
              else "  traditional deviation is zero")
    if args.json:
        doc = {"bag": str(args.bag), "artifact": {"kind": spec.kind, "nominal_m": spec.nominal_mm / M},
               "results": {m: _result_si(r) for m, r in res.items()}}
        atomic_write_json(args.json, doc)
    return 0

def _result_si(r) -> dict:
    return {"size_m": r.size_mm / M, "deviation_m": r.deviation_mm / M, "rmse_m": r.rmse_mm / M,
            "n_points": r.n_points, "n_used": r.n_used,
            "trimmed_fraction": r.details.get("trimmed_fraction")}
