"""``iabc verify``: compensate a verification scan with IABC and with the traditional
hand-eye, fit the reference artifact (:mod:`iabc_ros.quality.verify`), print both.

The compensation runs in windows of profiles (:func:`iabc_ros.app.replay.replay_points`),
one method after the other, keeping only the points the fit takes (finite, inside
``--box``): the fits see the arrays of the whole scan compensated at once. With a
calibration that has a ``rotary_axis`` section both methods put the points into the turning
workpiece frame W (the same axis for both; ``--box`` is then in W)."""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path
from typing import Any, Sequence

from ..app.inputs import load_cell_points
from ..app.replay import ReplayOptions, replay_points
from ..app.rotary import load_rotary_axis
from ..app.settings import CompensationSettings, input_kwargs, values_from_args
from ..calibration.calibfile import load_calibration
from ..core.errors import IabcError
from ..core.fsutil import atomic_write_json
from ..quality.verify import ArtifactSpec, crop_box, parse_artifact, verify_points
from .compensate import replay_options, sigterm_interrupts

__all__ = ["cmd_verify", "verify_bag"]

M = 1000.0  # metres -> mm


def verify_bag(bag: Path, calibration: Any, spec: ArtifactSpec, *, input_kwargs: dict,
               methods: Sequence[str] = ("traditional", "iabc"), box_mm: Any = None,
               progress: Any = None, exact_model: bool = False, threads: int = 1,
               options: ReplayOptions | None = None, support: dict | None = None) -> dict:
    """Fit ``spec`` to the bag compensated by each method; {method: ArtifactResult}.
    ``options``: the replay (windows, workers); None = the default windows, ``exact_model``
    and ``threads`` as given. ``support``: gets {method: SupportStats} (points outside the
    model's feature support, what the policy did)."""
    opts = options or ReplayOptions(exact_model=exact_model, threads=threads)
    kw = {}
    if box_mm is not None:
        kw = {"box_min": box_mm[:3], "box_max": box_mm[3:]}
    out = {}
    for m, P in replay_points(bag, calibration, methods, select=partial(crop_box, **kw),
                              input_kwargs=input_kwargs, options=opts, progress=progress,
                              support=support):
        out[m] = verify_points(P, spec, **kw)
        if progress:
            progress("verify", 1.0, f"{bag.name} {m}: {spec.kind} deviation {out[m].deviation_mm * 1000:+.2f} um")
    return out

def _verify_options(args: argparse.Namespace) -> ReplayOptions:
    opts = replay_options(args, "verify")
    opts.use_error_model = True   # as before: "iabc" is the calibration with its error model
    return opts


def _ratio(a: float, b: float) -> float | None:
    return None if b == 0 else abs(a) / abs(b)

def cmd_verify(args: argparse.Namespace, progress: Any = None) -> int:
    spec = parse_artifact(args.artifact, getattr(args, "plane", None))
    comp = CompensationSettings.from_values(values_from_args(args, "verify"))
    cal = load_calibration(comp.calibration, load_model="lazy" if not comp.traditional else False)
    opts = _verify_options(args)
    opts.rotary_axis = load_rotary_axis(comp.calibration)
    if opts.rotary_axis is not None and getattr(args, "report", None):
        raise IabcError("--report takes no calibration with a rotary axis: its residuals are "
                        "computed in the base frame, not in the turning frame W")
    methods = ("traditional",) if comp.traditional else ("traditional", "iabc")
    box = [v * M for v in args.box] if args.box else None
    support: dict = {}
    with sigterm_interrupts():
        res = verify_bag(args.bag, cal, spec, input_kwargs=input_kwargs(args, cal),
                         methods=methods, box_mm=box, progress=progress,
                         options=opts, support=support)
    size_name = {"sphere": "radius", "cylinder": "diameter", "step": "height",
                 "plane": "offset"}[spec.kind]
    print(f"{args.bag}: {spec.kind}, " + (f"nominal {size_name} {spec.nominal_mm:.4f} mm"
                                          if spec.kind != "plane" else
                                          "offset along the true plane's normal" if spec.plane_point
                                          else "form only (no true plane given: --plane)")
          + ("" if opts.rotary_axis is None else
             f"; in the turning workpiece frame W of rotary joint '{opts.rotary_axis.joint}'"))
    print(f"  {'method':<12} {size_name + ' mm':>12} {'deviation um':>13} {'form RMSE um':>13} {'points':>8}")
    for m, r in res.items():
        print(f"  {m:<12} {r.size_mm:12.5f} {r.deviation_mm * 1000:+13.2f} {r.rmse_mm * 1000:13.2f} {r.n_used:8d}")
    if len(res) == 2:
        t, i = res["traditional"], res["iabc"]
        rd = _ratio(i.deviation_mm, t.deviation_mm)
        print(f"  IABC / traditional: |deviation| {rd:.3f}, RMSE {i.rmse_mm / t.rmse_mm:.3f}" if rd is not None
              else "  traditional deviation is zero")
    for m, st in support.items():
        print(f"  {m}: {st.summary()}")
    if getattr(args, "report", None):
        _write_report(args, cal, spec, box, res, progress)
    if args.json:
        doc = {"bag": str(args.bag), "artifact": {"kind": spec.kind, "nominal_m": spec.nominal_mm / M},
               "results": {m: {**_result_si(r),
                               **({"support": support[m].as_dict()} if m in support else {})}
                           for m, r in res.items()}}
        atomic_write_json(args.json, doc)
    return 0

def _write_report(args: argparse.Namespace, cal: Any, spec: ArtifactSpec, box: Any, res: dict,
                  progress: Any) -> None:
    """``--report``: the residuals against x_s and alpha (:mod:`iabc_ros.quality.verifyplot`),
    the scan compensated once more, whole, in memory (the features need the whole scan)."""
    from ..quality.verifyplot import verification_residuals_of_points, write_verification_report

    opts = _verify_options(args)
    points, _ = load_cell_points([args.bag], progress=getattr(progress, "bag", None),
                                 **input_kwargs(args, cal))
    info = {"bag": str(args.bag), "calibration": str(getattr(cal, "path", None) or "")}
    vr = verification_residuals_of_points(points, cal, spec, methods=tuple(res), box_mm=box,
                                          compensate_kwargs=opts.compensate_kwargs(),
                                          threads=opts.threads, info=info)
    out = write_verification_report(vr, args.report, results=res)
    print(f"  residuals against x_s and alpha: {out} (peak-to-peak of the binned medians over x_s: "
          + ", ".join(f"{m} {r.binned['x_s'].peak_to_peak * 1000:.2f} um" for m, r in vr.methods.items())
          + ")")


def _result_si(r) -> dict:
    return {"size_m": r.size_mm / M, "deviation_m": r.deviation_mm / M, "rmse_m": r.rmse_mm / M,
            "n_points": r.n_points, "n_used": r.n_used,
            "trimmed_fraction": r.details.get("trimmed_fraction"),
            **({"flatness_m": r.details["flatness_mm"] / M} if "flatness_mm" in r.details else {})}
