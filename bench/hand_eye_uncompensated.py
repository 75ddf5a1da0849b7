"""Which hand-eye belongs under the TF names: the traditional (iteration-0) or the final one?

TF users (RViz, MoveIt, a controller chaining base -> tool -> lds) transform the sensor's
*uncompensated* points with the hand-eye alone. IABC's final hand-eye is solved together
with the error model (the model carries part of the mounting error, README "Hand-eye and
error model trade off"), so it is not obviously the right one without the model. This
script compensates every verification scan three ways and fits the artifact:

    traditional   iteration-0 hand-eye, no error model
    final         IABC's final hand-eye, no error model   (iabc compensate --no-error-model)
    iabc          final hand-eye + error model

and prints the size deviation and form RMSE of each, plus both hand-eyes' distance from the
simulator's true mounting.

    .venv/bin/python bench/hand_eye_uncompensated.py [--seeds 1 2] [--bundled] [--json out.json]

``--bundled`` calibrates on ``bags/calibration`` and verifies the six bundled scans (truth
from ``bags/truth.yaml``); ``--seeds`` simulates new cells (bench_accuracy.py's mountings).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import yaml

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from bench_accuracy import NOMINAL, hand_eye_for, machine  # noqa: E402

from iabc_ros.app.calibrate import run_calibration  # noqa: E402
from iabc_ros.app.compensate import compensate_cell_points  # noqa: E402
from iabc_ros.app.inputs import load_cell_points  # noqa: E402
from iabc_ros.app.settings import CalibrationSettings  # noqa: E402
from iabc_ros.calibration.fitting import fit_sphere  # noqa: E402
from iabc_ros.core.geometry import lds_to_workpiece  # noqa: E402
from iabc_ros.core.sync import synchronise  # noqa: E402
from iabc_ros.core.types import HandEye  # noqa: E402
from iabc_ros.quality.verify import parse_artifact, verify_points  # noqa: E402
from iabc_ros.sim import calibration_scenario, verification_scenarios  # noqa: E402
from iabc_ros.sim.errorfield import DefaultField  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
METHODS = {"traditional": dict(traditional=True), "final": dict(use_error_model=False),
           "iabc": {}}


def _he_error(he: HandEye, truth: HandEye) -> dict:
    dR = he.rotation.T @ truth.rotation
    ang = float(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0)))
    return {"translation_um": float(np.linalg.norm(he.translation - truth.translation) * 1e3),
            "rotation_mrad": ang * 1e3}


def _verify(cal, scans) -> list[dict]:
    rows = []
    for name, pts, spec in scans:
        row = {"name": name}
        for m, kw in METHODS.items():
            P = compensate_cell_points(pts, cal, **kw)
            r = verify_points(P[np.all(np.isfinite(P), axis=1)], spec)
            row[m] = {"deviation_um": r.deviation_mm * 1e3, "rmse_um": r.rmse_mm * 1e3}
        rows.append(row)
    return rows


def run_bundled(preset: str) -> dict:
    bags = os.path.join(ROOT, "bags")
    man = yaml.safe_load(open(os.path.join(bags, "demo.yaml")))
    truth = yaml.safe_load(open(os.path.join(bags, "truth.yaml")))["hand_eye"]
    he_true = HandEye(np.array(truth["translation_m"]) * 1e3, np.array(truth["euler_xyz_rad"]))
    pts, _ = load_cell_points([os.path.join(bags, b) for b in man["calibration"]["bags"]])
    settings = CalibrationSettings(sphere_radius_mm=man["calibration"]["sphere_radius_m"] * 1e3,
                                   preset=preset)
    cal = run_calibration(pts, settings).calibration
    scans = []
    for v in man["verification"]:
        vp, _ = load_cell_points([os.path.join(bags, v["bag"])])
        scans.append((v["name"], vp, parse_artifact(v["artifact"])))
    return _result("bundled bags (seed 20230)", cal, he_true, scans, pts)


def run_seed(seed: int, preset: str) -> dict:
    he = hand_eye_for(seed)
    field = DefaultField(seed=seed)
    scan, enc, _ = calibration_scenario(seed=seed, hand_eye=he, error_field=field).run()
    settings = CalibrationSettings(sphere_radius_mm=9.9969, preset=preset, seed=seed)
    pts = synchronise(scan, enc)
    cal = run_calibration(pts, settings).calibration
    scans = []
    for scen in verification_scenarios(seed=seed, hand_eye=he, error_field=field):
        vscan, venc, _ = scen.run()
        scans.append((scen.name, synchronise(vscan, venc),
                      NOMINAL[scen.name.rsplit("_pos", 1)[0]]))
    return _result(f"seed {seed}", cal, he, scans, pts)


def _sphere_rmse(pts, he: HandEye, radius_mm: float) -> float:
    """RMS distance of the uncompensated calibration points to a sphere of the known radius
    (free centre) with this hand-eye: what Kernel 1 minimises for the traditional one."""
    P = lds_to_workpiece(pts.x_s, pts.z_s, pts.tool_position, he)
    return float(fit_sphere(P, radius=radius_mm).rmse)


def _result(label: str, cal, he_true: HandEye, scans, pts) -> dict:
    he0, he1 = cal.hand_eye_for(True), cal.hand_eye_for(False)
    return {"label": label,
            "hand_eye_error": {"traditional": _he_error(he0, he_true),
                               "final": _he_error(he1, he_true)},
            "final_minus_traditional": _he_error(he1, he0),
            "calibration_rmse_without_model_um": {
                m: _sphere_rmse(pts, h, cal.sphere_radius) * 1e3
                for m, h in (("traditional", he0), ("final", he1))},
            "rows": _verify(cal, scans)}


def _print(r: dict) -> None:
    e = r["hand_eye_error"]
    print(f"\n{r['label']}: hand-eye vs truth  traditional {e['traditional']['translation_um']:.1f} um"
          f" / {e['traditional']['rotation_mrad']:.3f} mrad   final "
          f"{e['final']['translation_um']:.1f} um / {e['final']['rotation_mrad']:.3f} mrad")
    d, c = r["final_minus_traditional"], r["calibration_rmse_without_model_um"]
    print(f"  final - traditional: {d['translation_um']:.3f} um, {d['rotation_mrad']:.4f} mrad; "
          f"calibration sphere RMSE without the model: traditional {c['traditional']:.4f} um, "
          f"final {c['final']:.4f} um")
    print(f"  {'scan':<16} {'deviation um: trad':>19} {'final':>8} {'iabc':>7}   "
          f"{'form RMSE um: trad':>18} {'final':>7} {'iabc':>6}")
    for row in r["rows"]:
        t, f, i = row["traditional"], row["final"], row["iabc"]
        print(f"  {row['name']:<16} {t['deviation_um']:+19.3f} {f['deviation_um']:+8.3f} "
              f"{i['deviation_um']:+7.2f}   {t['rmse_um']:18.3f} {f['rmse_um']:7.3f} "
              f"{i['rmse_um']:6.2f}")
    tr = [abs(x["traditional"]["deviation_um"]) for x in r["rows"]]
    fi = [abs(x["final"]["deviation_um"]) for x in r["rows"]]
    trf = [x["traditional"]["rmse_um"] for x in r["rows"]]
    fif = [x["final"]["rmse_um"] for x in r["rows"]]
    print(f"  without the model: mean |deviation| traditional {np.mean(tr):.3f} um, final "
          f"{np.mean(fi):.3f} um (traditional smaller in {sum(a < b for a, b in zip(tr, fi))} "
          f"of {len(tr)}); mean form RMSE traditional {np.mean(trf):.4f} um, final "
          f"{np.mean(fif):.4f} um")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="*", default=[])
    ap.add_argument("--bundled", action="store_true")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--json")
    a = ap.parse_args()
    print(f"machine: {machine()}")
    t0 = time.perf_counter()
    results = ([run_bundled(a.preset)] if a.bundled else []) + [run_seed(s, a.preset)
                                                               for s in a.seeds]
    for r in results:
        _print(r)
    print(f"\n{time.perf_counter() - t0:.0f} s")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"machine": machine(), "results": results}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
