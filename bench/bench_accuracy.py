"""Accuracy of IABC vs the traditional method over several simulator seeds (issue #3).

For each seed: a new noise/clock seed, a new error-field seed (coefficients varied ±30 %),
and for odd seeds a different hand-eye mounting (laser line along machine Y, c ≈ π/2).
Calibrate on the sphere scan, then compensate the six held-out verification scans
(big sphere, pin gauge, step gauge at two turntable poses) both ways and print the ratios.

    .venv/bin/python bench/bench_accuracy.py --seeds 1 2 3 [--preset fast] [--json out.json]

Pass criteria (printed): sphere RMSE IABC <= 0.4 x traditional; every |deviation| IABC <=
0.3 x traditional. Figures in the README come from this script; the machine is printed.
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

from iabc_ros.sim.errorfield import DefaultField  # noqa: E402
from iabc_ros.app.settings import CalibrationSettings
from iabc_ros.app.compensate import compensate_cell_points
from iabc_ros.app.calibrate import run_calibration
from iabc_ros.core.sync import synchronise
from iabc_ros.sim import calibration_scenario, default_hand_eye, verification_scenarios  # noqa: E402
from iabc_ros.core.types import HandEye  # noqa: E402
from iabc_ros.quality.verify import ArtifactSpec, verify_points  # noqa: E402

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


def run_seed(seed: int, preset: str) -> dict:
    he = hand_eye_for(seed)
    field = DefaultField(seed=seed)
    t0 = time.perf_counter()
    scan, enc, _ = calibration_scenario(seed=seed, hand_eye=he, error_field=field).run()
    pts = synchronise(scan, enc)
    settings = CalibrationSettings(sphere_radius_mm=9.9969, preset=preset, seed=seed)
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
            P = compensate_cell_points(vpts, cal, traditional=(m == "traditional"))
            res[m] = verify_points(P[np.all(np.isfinite(P), axis=1)], spec)
        rows.append({"name": scen.name, "trad_dev_um": res["traditional"].deviation_mm * 1e3,
                     "iabc_dev_um": res["iabc"].deviation_mm * 1e3,
                     "trad_rmse_um": res["traditional"].rmse_mm * 1e3, "iabc_rmse_um": res["iabc"].rmse_mm * 1e3})
    return {"seed": seed, "hand_eye_c": float(he.angles[2]),
            "rmse_trad_um": cal.rmse_traditional * 1e3, "rmse_iabc_um": cal.rmse_final * 1e3,
            "model": outcome.summary["best_model"], "calibration_s": t_cal, "rows": rows}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--json")
    a = ap.parse_args()
    print(f"machine: {machine()}")
    results, ok = [], True
    for s in a.seeds:
        r = run_seed(s, a.preset)
        results.append(r)
        ratio = r["rmse_iabc_um"] / r["rmse_trad_um"]
        ok &= ratio <= 0.4
        print(f"\nseed {s} (hand-eye c = {r['hand_eye_c']:.3f} rad, model {r['model']}, "
              f"calibration {r['calibration_s']:.0f} s)")
        print(f"  calibration sphere RMSE  trad {r['rmse_trad_um']:7.2f} um  IABC {r['rmse_iabc_um']:6.2f} um"
              f"  ratio {ratio:.3f}")
        for row in r["rows"]:
            rd = abs(row["iabc_dev_um"]) / abs(row["trad_dev_um"])
            ok &= rd <= 0.3
            print(f"  {row['name']:<16} deviation trad {row['trad_dev_um']:+8.2f} um  IABC {row['iabc_dev_um']:+7.2f} um"
                  f"  |ratio| {rd:.3f}   RMSE {row['trad_rmse_um']:6.2f} -> {row['iabc_rmse_um']:5.2f} um")
    print(f"\nall criteria met: {ok}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"machine": machine(), "results": results}, f, indent=2)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
