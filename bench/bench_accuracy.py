"""Accuracy of IABC vs the traditional method over several simulator seeds (issue #3).

For each seed: a new noise/clock seed, a new error-field seed (coefficients varied ±30 %),
and for odd seeds a different hand-eye mounting (laser line along machine Y, c ≈ π/2).
Calibrate on the sphere scan, then compensate the six held-out verification scans
(big sphere, pin gauge, step gauge at two turntable poses) both ways and print the ratios.

    .venv/bin/python bench/bench_accuracy.py --seeds 1 2 3 [--preset fast] [--json out.json]

Pass criteria (printed): sphere RMSE IABC <= 0.4 x traditional; every |deviation| IABC <=
0.3 x traditional or within 1.5 µm (``SIZE_FLOOR_UM``: where the traditional deviation is
itself at the noise of the fits, a ratio says nothing). Figures in the README come from this
script; the machine is printed. Each seed ends with its count of criteria unmet (28 per seed
with the free-form scenes), and the run with the counts per seed (``unmet`` per seed in
``--json``).

Free-form scenes (``--freeform``, on by default): flat plates tilted 0 / ±0.3 / ±0.6 rad about
the sensor's Y and X axes and 5 mm nearer / farther, tilted step gauges, a 40 mm cylinder
(``iabc_ros.sim.freeform``). No harm: every face's form RMSE with the model <= the
hand-eye alone (+0.2 µm, a tenth of the noise), and plate offsets <= 0.3 x traditional where
the traditional offset exceeds 1.5 µm. The cylinder is judged like a plate: its form RMSE
(about the fitted cylinder) and its offset from the true surface; its fitted diameter is
printed but not judged (over a 28 mm arc of R = 40 mm a 1 µm sagitta error moves the radius
by ~16 µm: ``iabc_ros.sim.freeform.cylinder_surface_offset``). ``--rotary`` adds the
workpiece on a rotary table (``bench/bench_rotary.py``: IABC and the traditional hand-eye,
each with the same axis fit). ``--field realistic`` uses the project's realistic field,
``--field real`` a real LJ-V7060 table (bench/realfield.py; never committed).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from iabc_ros.sim.errorfield import DefaultField, RealisticField  # noqa: E402
from iabc_ros.sim.freeform import evaluate_freeform, freeform_scenarios  # noqa: E402
from iabc_ros.app.settings import CalibrationSettings
from iabc_ros.app.compensate import compensate_cell_points
from iabc_ros.app.calibrate import run_calibration
from iabc_ros.calibration.modeltable import DEFAULT_UNSEEN_FILL, UNSEEN_FILLS  # noqa: E402
from iabc_ros.core.sync import synchronise
from iabc_ros.sim import calibration_scenario, default_hand_eye, verification_scenarios  # noqa: E402
from iabc_ros.core.types import HandEye  # noqa: E402
from iabc_ros.quality.verify import ArtifactSpec, verify_points  # noqa: E402

#: size deviations within this are at the noise of the verification fits (µm): judged as met
SIZE_FLOOR_UM = 1.5

NOMINAL = {"big_sphere": ArtifactSpec("sphere", 12.7075), "pin_gauge": ArtifactSpec("cylinder", 9.0),
           "step_gauge": ArtifactSpec("step", 10.0)}


def machine() -> str:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def hand_eye_for(seed: int) -> HandEye:
    he = default_hand_eye()
    if seed % 2 == 1:  # laser line along machine Y
        return HandEye(he.translation + np.array([0.5, -0.3, 0.0]), np.array([-0.015, 0.018, np.pi / 2 + 0.02]))
    return he


def field_for(name: str, seed: int):
    if name == "realistic":
        return RealisticField()
    if name == "real":
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        from realfield import load_real_field

        f = load_real_field()
        if f is None:
            raise SystemExit("the real table is not on this machine (bench/realfield.py)")
        return f
    return DefaultField(seed=seed)


def freeform_rows(cal, seed: int, he: HandEye, field, passes: int = 1) -> list[dict]:
    """Per free-form face: form RMSE and offset (µm), hand-eye alone and IABC; sizes."""
    rows = []
    for scen, truth in freeform_scenarios(seed=seed, hand_eye=he, error_field=field):
        vscan, venc, tr = scen.run()
        vpts = synchronise(vscan, venc)
        p_true = tr["per_point"]["p_w_true"]
        ev = {m: evaluate_freeform(compensate_cell_points(vpts, cal, traditional=(m == "traditional"),
                                                          passes=passes),
                                   p_true, truth) for m in ("traditional", "iabc")}
        for face in ev["traditional"]["faces"]:
            t, i = ev["traditional"]["faces"][face], ev["iabc"]["faces"].get(face)
            if i is None:
                continue
            rows.append({"name": f"{scen.name}:{face}", "kind": truth.kind,
                         "trad_form_um": t["form_um"], "iabc_form_um": i["form_um"],
                         "trad_off_um": t["offset_um"], "iabc_off_um": i["offset_um"]})
        if "surface_offset_um" in ev["traditional"]:
            # the cylinder: form about its fitted cylinder, offset from the true surface
            rows.append({"name": f"{scen.name}:surface", "kind": truth.kind,
                         "trad_form_um": ev["traditional"]["form_um"],
                         "iabc_form_um": ev["iabc"]["form_um"],
                         "trad_off_um": ev["traditional"]["surface_offset_um"],
                         "iabc_off_um": ev["iabc"]["surface_offset_um"]})
        if "size_dev_um" in ev["traditional"] and "size_dev_um" in ev["iabc"]:
            rows.append({"name": f"{scen.name}:size", "kind": truth.kind,
                         "trad_dev_um": ev["traditional"]["size_dev_um"],
                         "iabc_dev_um": ev["iabc"]["size_dev_um"],
                         # a large cylinder's fitted diameter over a short arc: reported, not
                         # judged (ill-conditioned; its surface offset is judged instead)
                         "judged": truth.kind != "cylinder"})
    return rows


def freeform_ok(row: dict) -> bool:
    if "trad_form_um" in row:
        ok = row["iabc_form_um"] <= row["trad_form_um"] + 0.2
        if row["kind"] in ("plate", "cylinder") and abs(row["trad_off_um"]) > 1.5:
            ok &= abs(row["iabc_off_um"]) <= 0.3 * abs(row["trad_off_um"])
        return ok
    if not row.get("judged", True):
        return True
    return size_ok(row["iabc_dev_um"], row["trad_dev_um"])


def size_ok(iabc_um: float, trad_um: float) -> bool:
    """A size deviation at most 0.3 x the traditional one, or within 1.5 µm (where the
    traditional deviation is itself at the noise a ratio says nothing)."""
    return abs(iabc_um) <= max(0.3 * abs(trad_um), SIZE_FLOOR_UM)


def run_seed(seed: int, preset: str, field_name: str = "default", freeform: bool = True,
             layers: tuple[int, int] | None = None, lengthwise: tuple[int, int] = (0, 0),
             unseen_fill: str = DEFAULT_UNSEEN_FILL, passes: int = 1) -> dict:
    he = hand_eye_for(seed)
    field = field_for(field_name, seed)
    t0 = time.perf_counter()
    scan, enc, _ = calibration_scenario(seed=seed, n_layers=layers, hand_eye=he,
                                        error_field=field, lengthwise=lengthwise).run()
    pts = synchronise(scan, enc)
    settings = CalibrationSettings(sphere_radius_mm=9.9969, preset=preset, seed=seed,
                                   unseen_fill=unseen_fill)
    outcome = run_calibration(pts, settings)
    cal = outcome.calibration
    t_cal = time.perf_counter() - t0
    rows = []
    for scen in verification_scenarios(seed=seed, hand_eye=he, error_field=field):
        vscan, venc, _ = scen.run()
        vpts = synchronise(vscan, venc)
        spec = NOMINAL[scen.name.rsplit("_pos", 1)[0]]
        res = {}
        for m in ("traditional", "iabc"):
            P = compensate_cell_points(vpts, cal, traditional=(m == "traditional"), passes=passes)
            res[m] = verify_points(P[np.all(np.isfinite(P), axis=1)], spec)
        rows.append({"name": scen.name, "trad_dev_um": res["traditional"].deviation_mm * 1e3,
                     "iabc_dev_um": res["iabc"].deviation_mm * 1e3,
                     "trad_rmse_um": res["traditional"].rmse_mm * 1e3, "iabc_rmse_um": res["iabc"].rmse_mm * 1e3})
    return {"seed": seed, "hand_eye_c": float(he.angles[2]),
            "rmse_trad_um": cal.rmse_traditional * 1e3, "rmse_iabc_um": cal.rmse_final * 1e3,
            "model": outcome.summary["best_model"], "calibration_s": t_cal, "rows": rows,
            "unseen_fill": outcome.summary.get("unseen_fill"),
            "freeform": freeform_rows(cal, seed, he, field, passes) if freeform else []}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--field", choices=("default", "realistic", "real"), default="default",
                    help="the simulated error field (default: DefaultField(seed))")
    ap.add_argument("--no-freeform", dest="freeform", action="store_false",
                    help="skip the plates, tilted step gauges and the cylinder")
    ap.add_argument("--layers", type=int, nargs=2, metavar=("NX", "NZ"),
                    help="the calibration path: offsets along the line x depth layers "
                         "(default 5 5; iabc plan-path and the bundled calibration bag have 5 5 and then 5 x 5 "
                         "sweeps along the line, --lengthwise 5 5)")
    ap.add_argument("--lengthwise", type=int, nargs=2, default=[0, 0], metavar=("NB", "NZ"),
                    help="add straight sweeps along the laser line after the arcs: NB out-of-plane "
                         "angles x NZ depths (default 0 0 = none; iabc plan-path plans 5 5)")
    ap.add_argument("--unseen-fill", choices=UNSEEN_FILLS, default=DEFAULT_UNSEEN_FILL,
                    help="the table near normal incidence where the scan did not show that "
                         "part of the line (iabc calibrate --unseen-fill; default "
                         f"{DEFAULT_UNSEEN_FILL})")
    ap.add_argument("--rotary", action="store_true",
                    help="also the workpiece on a rotary table per seed (bench/bench_rotary.py: "
                         "the sphere at three table angles and while turning, IABC and the "
                         "traditional hand-eye each with the same axis fit)")
    ap.add_argument("--passes", type=int, default=1, metavar="N",
                    help="compensation passes (1 = Algorithm 2: normals of the ideal-model points; "
                         "2 = the normals estimated again on the compensated points)")
    ap.add_argument("--json")
    a = ap.parse_args()
    print(f"machine: {machine()}")
    results, ok = [], True
    unmet_per_seed: list[tuple[int, int, int]] = []  # (seed, unmet, judged); ok = none unmet
    for s in a.seeds:
        r = run_seed(s, a.preset, a.field, a.freeform, tuple(a.layers) if a.layers else None,
                     tuple(a.lengthwise), a.unseen_fill, a.passes)
        results.append(r)
        ratio = r["rmse_iabc_um"] / r["rmse_trad_um"]
        unmet = [] if ratio <= 0.4 else ["calibration sphere RMSE"]
        judged = 1
        print(f"\nseed {s} (hand-eye c = {r['hand_eye_c']:.3f} rad, model {r['model']}, "
              f"calibration {r['calibration_s']:.0f} s)")
        uf = r.get("unseen_fill") or {}
        if uf.get("of"):  # the line fill ran ('line' and 'layers')
            print(f"  table: {uf['cells']} of {uf['of']} (x_s, alpha) cells near normal incidence "
                  f"interpolated along the line")
        if uf.get("between_layers"):
            bl = uf["between_layers"]
            print(f"  table: {bl['nodes']} of {bl['of']} nodes between the depth layers "
                  f"interpolated along d_SZ")
        print(f"  calibration sphere RMSE  trad {r['rmse_trad_um']:7.2f} um  IABC {r['rmse_iabc_um']:6.2f} um"
              f"  ratio {ratio:.3f}")
        for row in r["rows"]:
            rd = abs(row["iabc_dev_um"]) / abs(row["trad_dev_um"])
            good = size_ok(row["iabc_dev_um"], row["trad_dev_um"])
            judged += 1
            if not good:
                unmet.append(row["name"])
            print(f"  {row['name']:<16} deviation trad {row['trad_dev_um']:+8.2f} um  IABC {row['iabc_dev_um']:+7.2f} um"
                  f"  |ratio| {rd:.3f}   RMSE {row['trad_rmse_um']:6.2f} -> {row['iabc_rmse_um']:5.2f} um"
                  + ("" if good else "   FAIL"))
        for row in r["freeform"]:
            good = freeform_ok(row)  # True for the rows not judged
            judged += bool(row.get("judged", True))
            if not good:
                unmet.append(row["name"])
            if "trad_form_um" in row:
                print(f"  {row['name']:<26} form {row['trad_form_um']:6.2f} -> {row['iabc_form_um']:6.2f} um"
                      f"  offset {row['trad_off_um']:+7.2f} -> {row['iabc_off_um']:+7.2f} um"
                      + ("" if good else "   HARM"))
            else:
                note = "" if row.get("judged", True) else "   (not judged: ill-conditioned)"
                print(f"  {row['name']:<26} size dev {row['trad_dev_um']:+8.2f} -> {row['iabc_dev_um']:+7.2f} um"
                      + ("" if good else "   FAIL") + note)
        r["unmet"] = unmet
        ok &= not unmet
        unmet_per_seed.append((s, len(unmet), judged))
        print(f"  criteria unmet: {len(unmet)} of {judged}")
    if a.rotary:
        import tempfile
        from pathlib import Path

        from bench_rotary import run_seed as rotary_seed

        print("\nrotary table (centre in W vs truth, spread of the centres, radius, turning / "
              "stations form RMSE; bars 10 um, 12 um, 5 um, 1.5 x):")
        with tempfile.TemporaryDirectory(prefix="bench_accuracy_rotary.") as tmp:
            for s in a.seeds:
                r = rotary_seed(s, (0.0, 2.0944, 4.1888), a.preset, Path(tmp), a.field)
                for name, m in r["methods"].items():
                    good = all(m["pass"].values())
                    if name == "iabc":
                        ok &= good
                    print(f"  seed {s} {name:<11} centre {m['max_centre_err_um']:6.2f} um  spread "
                          f"{m['spread_um']:6.2f} um  radius {m['max_radius_dev_um']:6.2f} um  turn "
                          f"{m['turn_rmse_ratio']:.2f} x  {'ok' if good else 'MISS'}")
                results[[x["seed"] for x in results].index(s)]["rotary"] = r["methods"]
    if unmet_per_seed:
        n_unmet = sum(u for _, u, _ in unmet_per_seed)
        n_judged = sum(j for _, _, j in unmet_per_seed)
        print(f"\ncriteria unmet, seeds {' / '.join(str(s) for s, _, _ in unmet_per_seed)}: "
              f"{' / '.join(str(u) for _, u, _ in unmet_per_seed)} ({n_unmet} of {n_judged})")
    print(f"\nall criteria met: {ok}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"machine": machine(), "results": results}, f, indent=2)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
