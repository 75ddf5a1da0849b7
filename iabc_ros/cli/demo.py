"""``iabc demo``: the whole chain on the bundled bags (``bags/``, manifest ``bags/demo.yaml``):
calibrate, compensate every verification scan both ways, verify, print one table.

Verification entries name a bag and an artifact (``sphere:R``, ``cylinder:D``, ``step:H``,
sizes in metres, or ``plane`` with ``plane_m``: the plate's true plane as a point (m) and a
normal, workpiece frame). Sized artifacts print their size deviation and form RMSE; plates
their offset along the true plane's normal and their form RMSE (``iabc verify --artifact
plane --plane X Y Z NX NY NZ``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ..app.settings import CalibrationSettings
from ..calibration.calibfile import load_calibration
from ..core import yamlio
from ..core.errors import IabcError
from ..core.fsutil import atomic_write_json
from ..quality.verify import parse_artifact
from .calibrate import M, calibrate_bags
from .verify import verify_bag

__all__ = ["cmd_demo", "run_demo", "format_demo_table", "bundled_bags_dir", "load_manifest"]


def bundled_bags_dir() -> Path:
    """bags/ of the source tree (editable install) or share/iabc_ros/bags (colcon install)."""
    here = Path(__file__).resolve().parent.parent  # the iabc_ros package
    for cand in (here.parent / "bags", here.parent.parent.parent.parent / "share" / "iabc_ros" / "bags"):
        if (cand / "demo.yaml").exists():
            return cand
    raise IabcError("bundled bags not found (expected bags/demo.yaml beside the package); pass --bags DIR")


def load_manifest(bags_dir: Path) -> dict:
    p = Path(bags_dir) / "demo.yaml"
    try:
        doc = yamlio.safe_load(p.read_text())
    except FileNotFoundError:
        raise IabcError(f"{p} not found: the demo needs a manifest (see bags/demo.yaml)") from None
    except yamlio.YAMLError as exc:
        raise IabcError(f"{p} is not valid YAML: {str(exc).splitlines()[0]}") from None
    if not isinstance(doc, dict) or "calibration" not in doc or "verification" not in doc:
        raise IabcError(f"{p} lacks 'calibration' or 'verification'")
    return doc


def run_demo(bags_dir: Path, out: Path, *, preset: str = "fast", seed: int = 0, workers: int = 1,
             progress=None) -> dict:
    """The README's main job; returns the table as a dict (also used by the tests)."""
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
    cal = load_calibration(cal_path)
    rows = []
    for v in man["verification"]:
        spec = parse_artifact(v["artifact"], v.get("plane_m"))
        res = verify_bag(Path(bags_dir) / v["bag"], cal, spec, input_kwargs=input_kwargs, progress=progress)
        row = {"name": v["name"], "kind": spec.kind, "nominal_mm": spec.nominal_mm,
               "traditional": res["traditional"].to_dict(), "iabc": res["iabc"].to_dict()}
        if spec.kind == "plane":
            row["plane_point_mm"] = None if spec.plane_point is None else list(spec.plane_point)
            row["plane_normal"] = None if spec.plane_normal is None else list(spec.plane_normal)
        rows.append(row)
    s = outcome.summary
    return {"calibration_dir": str(cal_path),
            "calibration": {"rmse_traditional_mm": s["rmse_traditional_m"] * M, "rmse_iabc_mm": s["rmse_final_m"] * M,
                            "best_model": s["best_model"], "time_s": s["time_s"], "n_points": s["n_points"],
                            "coverage": s.get("coverage")},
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
    # a plate's "size" is the offset of its fitted plane along the true plane's normal
    size_name = {"sphere": "radius dev", "cylinder": "diameter dev", "step": "height dev",
                 "plane": "normal offset"}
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


def cmd_demo(args: argparse.Namespace, progress: Any = None) -> int:
    bags_dir = args.bags or bundled_bags_dir()
    table = run_demo(bags_dir, args.out, preset=args.preset, seed=args.seed, workers=args.workers,
                     progress=progress)
    print(format_demo_table(table))
    if args.json:
        atomic_write_json(args.json, table)
    return 0
