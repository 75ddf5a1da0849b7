"""No harm off the sphere (the error model on surfaces the calibration sphere never showed).

For each error field (the project's realistic field; a real LJ-V7060 table when
``bench/realfield.py`` finds it — never committed, bench only) and each calibration path
(offsets along the line × depth layers), this calibrates with the defaults (``fast``
preset, grouped CV, region holdout, robust trimming, the feature support) and compensates
flat plates tilted 0 / ±0.3 / ±0.6 rad about the sensor's X and Y axes. It prints, per plate,
the form RMSE and the offset along the true normal for the hand-eye alone and for IABC
under the support policies ``profile`` (the default), ``point`` and ``none``, the fraction
of the plate outside the support, and the worst ratio IABC / hand-eye.

    .venv/bin/python bench/bench_noharm.py [--paths 3x2,7x5] [--fields realistic,real] [--json F]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from realfield import load_real_field  # noqa: E402

from iabc_ros.app.calibrate import run_calibration  # noqa: E402
from iabc_ros.app.compensate import compensate_cell_points  # noqa: E402
from iabc_ros.app.settings import CalibrationSettings  # noqa: E402
from iabc_ros.calibration.support import SupportStats  # noqa: E402
from iabc_ros.core.sync import synchronise  # noqa: E402
from iabc_ros.sim.errorfield import RealisticField  # noqa: E402
from iabc_ros.sim.freeform import evaluate_freeform, plate_scenario  # noqa: E402
from iabc_ros.sim.scenarios import calibration_scenario  # noqa: E402

TILTS = [(0.0, 0.0), (0.0, 0.3), (0.0, -0.3), (0.0, 0.6), (0.0, -0.6),
         (0.3, 0.0), (-0.3, 0.0), (0.6, 0.0), (-0.6, 0.0)]
POLICIES = ("profile", "point", "none")


def run(field_name: str, field, layers: tuple[int, int]) -> dict:
    t0 = time.perf_counter()
    scen = calibration_scenario(0, layers, error_field=field)
    scan, enc, _ = scen.run()
    out = run_calibration(synchronise(scan, enc),
                          CalibrationSettings(sphere_radius_mm=float(scen.scene[0].radius)))
    s = out.summary
    res = {"field": field_name, "path": f"{layers[0]}x{layers[1]}", "model": s["best_model"],
           "sphere_um": [s["rmse_traditional_m"] * 1e6, s["rmse_final_m"] * 1e6],
           "support": s["support"]["occupied_fraction"], "trimmed": s["n_trimmed"],
           "calibration_s": time.perf_counter() - t0, "plates": []}
    print(f"{field_name} {layers[0]}x{layers[1]}: {s['best_model']}, sphere "
          f"{res['sphere_um'][0]:.2f} -> {res['sphere_um'][1]:.2f} um, support "
          f"{100 * res['support']:.0f} %, {res['trimmed']} trimmed, {res['calibration_s']:.0f} s",
          flush=True)
    print(f"  {'plate':<14}{'hand-eye form/off':>20}" + "".join(f"{p + ' form/off':>22}" for p in POLICIES)
          + f"{'outside':>9}")
    for tx, ty in TILTS:
        sc, truth = plate_scenario(tx, ty, error_field=field)
        s2, e2, t2 = sc.run()
        pts = synchronise(s2, e2)
        p_true = t2["per_point"]["p_w_true"]
        row = {"tilt": [tx, ty]}
        P = compensate_cell_points(pts, out.calibration, traditional=True)
        f = evaluate_freeform(P, p_true, truth)["faces"]["plate"]
        row["hand_eye"] = [f["form_um"], f["offset_um"]]
        for pol in POLICIES:
            st = SupportStats()
            P = compensate_cell_points(pts, out.calibration, support_policy=pol, stats=st)
            f = evaluate_freeform(P, p_true, truth)["faces"]["plate"]
            row[pol] = [f["form_um"], f["offset_um"]]
            row["outside"] = st.outside_fraction
        res["plates"].append(row)
        print(f"  x{tx:+.1f} y{ty:+.1f}    {row['hand_eye'][0]:9.2f} {row['hand_eye'][1]:+8.2f}  "
              + "".join(f"{row[p][0]:11.2f} {row[p][1]:+8.2f}  " for p in POLICIES)
              + f"{100 * row['outside']:6.0f} %", flush=True)
    for pol in POLICIES:
        fr = max(r[pol][0] / r["hand_eye"][0] for r in res["plates"])
        dof = max(abs(r[pol][1]) - abs(r["hand_eye"][1]) for r in res["plates"])
        res[f"{pol}_worst_form_ratio"] = fr
        res[f"{pol}_worst_offset_increase_um"] = dof
        print(f"  {pol:<8} worst form ratio {fr:.2f}, worst |offset| increase {dof:+.2f} um")
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paths", default="3x2,7x5", help="calibration paths NXxNZ, comma-separated")
    ap.add_argument("--fields", default="realistic,real", help="realistic and/or real")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    print(f"{time.strftime('%Y-%m-%d')}, commit {commit}, {platform.machine()} "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}")
    fields = {}
    for name in a.fields.split(","):
        if name == "realistic":
            fields[name] = RealisticField()
        elif name == "real":
            f = load_real_field()
            if f is None:
                print("real table not found: skipped")
            else:
                fields[name] = f
    results = []
    for name, field in fields.items():
        for p in a.paths.split(","):
            results.append(run(name, field, tuple(int(v) for v in p.split("x"))))
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump({"commit": commit, "results": results}, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
