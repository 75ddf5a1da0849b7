"""Implementations of the offline `iabc` subcommands (argument parsing is in cli.py)."""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from ..core.errors import CalibrationError, IabcError

__all__ = [
    "cmd_calibrate",
    "cmd_compensate",
    "cmd_verify",
    "cmd_simulate",
    "cmd_demo",
    "calibrate_bags",
    "verify_bag",
    "run_demo",
    "format_demo_table",
]

M = 1000.0  # metres → mm


def _input_kwargs(args, calibration=None) -> dict:
    offset = args.time_offset
    if offset is None:
        offset = float(calibration.time_offset_s) if calibration is not None else 0.0
    return dict(profile_topic=args.profile_topic, encoder_topic=args.encoder_topic,
                axis_names=tuple(args.axis_names), time_offset_s=float(offset),
                max_encoder_gap_s=float(args.max_encoder_gap))


def _check_out_dir(out: Path, overwrite: bool) -> None:
    if out.exists() and not overwrite:
        raise IabcError(f"{out} exists; choose another --out or pass --overwrite")


# ----------------------------------------------------------------------------- calibrate
def calibrate_bags(bags, settings, *, input_kwargs: dict, out: Path, overwrite: bool = False,
                   progress=None, write_report: bool = True):
    """Read bags → IABC → calibration directory. Returns (outcome, path)."""
    from ..app.inputs import load_cell_points
    from ..app.calibrate import run_calibration, save_outcome

    settings.validate()
    _check_out_dir(out, overwrite)
    for b in bags:
        if not Path(b).exists():
            raise IabcError(f"bag {b} does not exist")
    bag_progress = getattr(progress, "bag", None)
    points, report = load_cell_points(bags, progress=bag_progress, **input_kwargs)
    if progress:
        progress("synchronise", 1.0, points.summary())
    settings.time_offset_s = input_kwargs.get("time_offset_s", 0.0)
    source = {"bags": [str(b) for b in bags], "profile_topic": input_kwargs["profile_topic"],
              "encoder_topic": input_kwargs["encoder_topic"], "axis_names": list(input_kwargs["axis_names"])}
    outcome = run_calibration(points, settings, progress=progress, source=source)
    path = save_outcome(outcome, out, overwrite=overwrite)
    if write_report:
        _write_report_files(path, points, outcome, progress)
    return outcome, path


def _write_report_files(path: Path, points, outcome, progress) -> None:
    """Residual sample + HTML report beside the calibration; failures only warn."""
    from ..quality.report import write_report
    from ..quality.residuals import write_residuals_from_points

    try:
        write_residuals_from_points(path, points, outcome)
        write_report(path)
    except Exception as exc:  # the calibration itself is complete and saved
        print(f"iabc: warning: report not written: {exc}", file=sys.stderr)


def _settings_from_args(args):
    from ..app.settings import CalibrationSettings

    return CalibrationSettings(
        sphere_radius_mm=args.sphere_radius * M, sphere_center_mm=tuple(v * M for v in args.sphere_center),
        emitter_z_mm=args.emitter_z * M, preset=args.preset, search=getattr(args, "search", "auto"),
        max_points=args.max_points,
        cv_folds=args.cv_folds, max_iterations=args.max_iterations, seed=args.seed, workers=args.workers,
        residual=args.residual, loss=args.loss, method=args.method,
        dask_scheduler=getattr(args, "dask_scheduler", None),
        estimate_time_offset=bool(getattr(args, "estimate_time_offset", False)),
    )


def _print_calibration_summary(outcome, path: Path) -> None:
    s = outcome.summary
    f, t = s["final"], s["traditional"]
    print(f"calibration written to {path}")
    print(f"  points: {s['n_points']} ({s['n_points_used']} used), best iteration {s['best_iteration']}, "
          f"model {s['best_model'] or 'none'}, {s['stop_reason']}, {s['time_s']:.1f} s")
    print(f"  sphere RMSE: traditional {s['rmse_traditional_m'] * 1e6:.2f} um, "
          f"IABC {s['rmse_final_m'] * 1e6:.2f} um (ratio {s['rmse_ratio']:.3f})")
    for name, d in (("IABC", f), ("traditional", t)):
        tr = ", ".join(f"{v:.7f}" for v in d["translation_m"])
        an = ", ".join(f"{v:.6f}" for v in d["euler_xyz_rad"])
        print(f"  tool_T_lds ({name}): t = [{tr}] m, xyz euler = [{an}] rad")
    if "std_translation_m" in f:
        print("  std errors (IABC): t = [" + ", ".join(f"{v * 1e6:.3f}" for v in f["std_translation_m"])
              + "] um, angles = [" + ", ".join(f"{v * 1e6:.2f}" for v in f["std_euler_xyz_rad"]) + "] urad")
    if s.get("time_offset_estimated"):
        print(f"  time offset: {s['time_offset_s'] * 1e3:+.4f} ms +- {s['time_offset_std_s'] * 1e6:.2f} us "
              "(estimated; tool position at profile stamp + offset, stored in calibration.yaml)")
    elif s.get("time_offset_warning"):
        print(f"  WARNING: {s['time_offset_warning']}; calibrated with the fixed time offset "
              f"{s['time_offset_s'] * 1e3:+.4f} ms", file=sys.stderr)
    if s.get("ill_conditioned"):
        print("  WARNING: the scan is ill-conditioned for Kernel 1; see calibration.yaml", file=sys.stderr)


def cmd_calibrate(args, progress) -> int:
    settings = _settings_from_args(args)
    outcome, path = calibrate_bags(args.bags, settings, input_kwargs=_input_kwargs(args), out=args.out,
                                   overwrite=args.overwrite, progress=progress)
    _print_calibration_summary(outcome, path)
    return 0


# ----------------------------------------------------------------------------- compensate
def compensate_bag(bag: Path, calibration, *, traditional: bool, input_kwargs: dict, normals=None,
                   progress=None, exact_model: bool = False, threads: int = 1):
    """(CellPoints, (N,3) mm points) of a bag compensated with a calibration."""
    from ..app.compensate import compensate_cell_points
    from ..app.inputs import load_cell_points

    points, _ = load_cell_points([bag], progress=getattr(progress, "bag", None), **input_kwargs)
    P = compensate_cell_points(points, calibration, traditional=traditional, normals=normals,
                               exact_model=exact_model, threads=threads)
    return points, P


def cmd_compensate(args, progress) -> int:
    from ..io.bag import write_points_bag
    from ..calibration.calibfile import load_calibration
    from ..io.cloud import output_clouds

    if args.out.exists() and not args.overwrite:
        raise IabcError(f"{args.out} exists; choose another --out or pass --overwrite")
    cal = load_calibration(args.calibration, load_model=not args.traditional)
    points, P = compensate_bag(args.bag, cal, traditional=args.traditional,
                               input_kwargs=_input_kwargs(args, cal), normals=args.normals, progress=progress,
                               exact_model=bool(getattr(args, "exact_model", False)),
                               threads=int(getattr(args, "threads", 1) or 1))
    scan = points.scan
    clouds = ((h, w, xyz) for _, h, w, xyz in output_clouds(scan, P))
    n = write_points_bag(args.out, scan.stamp_ns, clouds, topic=args.output_topic,
                         frame_id=args.workpiece_frame, storage=args.storage, overwrite=args.overwrite)
    print(f"{args.out}: {n} clouds on {args.output_topic} (frame {args.workpiece_frame}); {points.summary()}")
    return 0


# ----------------------------------------------------------------------------- verify
def verify_bag(bag: Path, calibration, spec, *, input_kwargs: dict, methods=("traditional", "iabc"),
               box_mm=None, progress=None, exact_model: bool = False, threads: int = 1) -> dict:
    """Fit ``spec`` to the bag compensated by each method; {method: ArtifactResult}."""
    from ..app.compensate import compensate_cell_points
    from ..app.inputs import load_cell_points
    from ..quality.verify import verify_points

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


def cmd_verify(args, progress) -> int:
    from ..calibration.calibfile import load_calibration
    from ..quality.verify import parse_artifact

    spec = parse_artifact(args.artifact)
    cal = load_calibration(args.calibration, load_model=not args.traditional)
    methods = ("traditional",) if args.traditional else ("traditional", "iabc")
    box = [v * M for v in args.box] if args.box else None
    res = verify_bag(args.bag, cal, spec, input_kwargs=_input_kwargs(args, cal), methods=methods, box_mm=box,
                     progress=progress, exact_model=bool(getattr(args, "exact_model", False)),
                     threads=int(getattr(args, "threads", 1) or 1))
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
        _atomic_json(args.json, doc)
    return 0


def _result_si(r) -> dict:
    return {"size_m": r.size_mm / M, "deviation_m": r.deviation_mm / M, "rmse_m": r.rmse_mm / M,
            "n_points": r.n_points, "n_used": r.n_used,
            "trimmed_fraction": r.details.get("trimmed_fraction")}


def _atomic_json(path: Path, doc) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=str(path.parent if str(path.parent) else "."), prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as f:
        json.dump(doc, f, indent=2)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- simulate / report
def cmd_simulate(args, progress) -> int:
    from .simulate import run_simulate

    return int(run_simulate(args) or 0)


# ----------------------------------------------------------------------------- demo
def bundled_bags_dir() -> Path:
    """bags/ of the source tree (editable install) or share/iabc_ros/bags (colcon install)."""
    here = Path(__file__).resolve().parent.parent  # the iabc_ros package
    for cand in (here.parent / "bags", here.parent.parent.parent.parent / "share" / "iabc_ros" / "bags"):
        if (cand / "demo.yaml").exists():
            return cand
    raise IabcError("bundled bags not found (expected bags/demo.yaml beside the package); pass --bags DIR")


def load_manifest(bags_dir: Path) -> dict:
    import yaml

    p = Path(bags_dir) / "demo.yaml"
    try:
        doc = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise IabcError(f"{p} not found: the demo needs a manifest (see bags/demo.yaml)") from None
    except yaml.YAMLError as exc:
        raise IabcError(f"{p} is not valid YAML: {str(exc).splitlines()[0]}") from None
    if not isinstance(doc, dict) or "calibration" not in doc or "verification" not in doc:
        raise IabcError(f"{p} lacks 'calibration' or 'verification'")
    return doc


def run_demo(bags_dir: Path, out: Path, *, preset: str = "fast", seed: int = 0, workers: int = 1,
             progress=None) -> dict:
    """The README's main job; returns the table as a dict (also used by the tests)."""
    from ..app.settings import CalibrationSettings
    from ..quality.verify import parse_artifact

    man = load_manifest(bags_dir)
    c = man["calibration"]
    settings = CalibrationSettings(
        sphere_radius_mm=float(c["sphere_radius_m"]) * M,
        sphere_center_mm=tuple(float(v) * M for v in c.get("sphere_center_m", [0, 0, 0])),
        emitter_z_mm=float(c.get("emitter_z_m", 0.08)) * M, preset=preset, seed=seed, workers=workers)
    input_kwargs = dict(profile_topic=c.get("profile_topic", "/lds/profile"),
                        encoder_topic=c.get("encoder_topic", "/axes/joint_states"),
                        axis_names=tuple(c.get("axis_names", ["x", "y", "z"])),
                        time_offset_s=float(c.get("time_offset_s", 0.0)), max_encoder_gap_s=0.02)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cal_dir = out / "calibration"
    outcome, cal_path = calibrate_bags([Path(bags_dir) / b for b in c["bags"]], settings,
                                       input_kwargs=input_kwargs, out=cal_dir, overwrite=True,
                                       progress=progress)
    from ..calibration.calibfile import load_calibration

    cal = load_calibration(cal_path)
    rows = []
    for v in man["verification"]:
        spec = parse_artifact(v["artifact"])
        res = verify_bag(Path(bags_dir) / v["bag"], cal, spec, input_kwargs=input_kwargs, progress=progress)
        rows.append({"name": v["name"], "kind": spec.kind, "nominal_mm": spec.nominal_mm,
                     "traditional": res["traditional"].to_dict(), "iabc": res["iabc"].to_dict()})
    s = outcome.summary
    return {"calibration_dir": str(cal_path),
            "calibration": {"rmse_traditional_mm": s["rmse_traditional_m"] * M, "rmse_iabc_mm": s["rmse_final_m"] * M,
                            "best_model": s["best_model"], "time_s": s["time_s"], "n_points": s["n_points"]},
            "verification": rows}


def format_demo_table(table: dict) -> str:
    lines = []
    c = table["calibration"]
    hdr = f"{'':<28} {'traditional':>12} {'IABC':>12} {'IABC/trad':>10}"
    lines.append("IABC demo on the bundled bags (all values in um)")
    lines.append(hdr)
    lines.append("-" * len(hdr))
    lines.append(f"{'calibration sphere RMSE':<28} {c['rmse_traditional_mm'] * 1000:12.2f} "
                 f"{c['rmse_iabc_mm'] * 1000:12.2f} {c['rmse_iabc_mm'] / c['rmse_traditional_mm']:10.3f}")
    size_name = {"sphere": "radius dev", "cylinder": "diameter dev", "step": "height dev"}
    for r in table["verification"]:
        t, i = r["traditional"], r["iabc"]
        rd = abs(i["deviation_mm"]) / abs(t["deviation_mm"]) if t["deviation_mm"] else float("nan")
        lines.append(f"{r['name'] + ' ' + size_name[r['kind']]:<28} {t['deviation_mm'] * 1000:+12.2f} "
                     f"{i['deviation_mm'] * 1000:+12.2f} {rd:10.3f}")
        lines.append(f"{r['name'] + ' form RMSE':<28} {t['rmse_mm'] * 1000:12.2f} {i['rmse_mm'] * 1000:12.2f} "
                     f"{i['rmse_mm'] / t['rmse_mm']:10.3f}")
    lines.append("-" * len(hdr))
    lines.append(f"model: {c['best_model']}, {c['n_points']} calibration points, {c['time_s']:.1f} s; "
                 f"calibration in {table['calibration_dir']}")
    return "\n".join(lines)


def cmd_demo(args, progress) -> int:
    bags_dir = args.bags or bundled_bags_dir()
    table = run_demo(bags_dir, args.out, preset=args.preset, seed=args.seed, workers=args.workers,
                     progress=progress)
    print(format_demo_table(table))
    if args.json:
        _atomic_json(args.json, table)
    return 0
