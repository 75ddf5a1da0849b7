"""The rotary workpiece axis on the simulator (issue "The workpiece on a rotary axis"): IABC vs
the traditional hand-eye, each with the same axis fit.

For each seed: an error field (``--field``: ``DefaultField(seed)``, coefficients varied ±30 %,
by default; the project's ``RealisticField``; a real LJ-V7060 table where it is present),
for odd seeds the other mounting (laser line along machine Y); ``iabc calibrate``'s job
(``run_calibration``, preset fast) on the sphere scan at the workpiece origin; then the
calibration sphere fixed on the turning table (axis 2.5 mrad off vertical, not through B's
origin), scanned at the stations (table still; the sweeps planned from a rough guess of the
axis) and once while the table turns (two passes, the turn carrying the sphere across the
laser line), written to a rosbag2 whose JointState carries the rotary joint. The axis is
calibrated from the stations through the bag (``calibrate_axis_bags``, the work of
``iabc calibrate-axis``); every station and the turning scan are compensated into the
turning frame W and the sphere fitted there (``quality.verify.verify_points``: free radius,
trimmed).

    .venv/bin/python bench/bench_rotary.py --seeds 1 2 3 [--stations 0 2.0944 4.1888] [--json out.json]

"Done when" bars (printed, per method): the centre in W within 10 µm of the truth at every
angle and during the turn; the station centres (incl. the turn) agree within 12 µm (largest
pairwise distance); the radius within 5 µm; the turning scan's form RMSE within 1.5 x the
stations' mean.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from iabc_ros.app.calibrate import run_calibration  # noqa: E402
from iabc_ros.app.rotary import (calibrate_axis_bags, compensate_cell_points_turning,  # noqa: E402
                                 rotary_for_points, select_profiles)
from iabc_ros.app.settings import CalibrationSettings  # noqa: E402
from iabc_ros.core.sync import synchronise  # noqa: E402
from iabc_ros.io.rotary import read_rotary_track  # noqa: E402
from iabc_ros.quality.verify import ArtifactSpec, verify_points  # noqa: E402
from iabc_ros.sim import CALIBRATION_SPHERE_RADIUS as R  # noqa: E402
from iabc_ros.sim import calibration_scenario  # noqa: E402
from iabc_ros.sim.errorfield import DefaultField  # noqa: E402
from iabc_ros.sim.turntable import rotary_scenario, write_rotary_bag  # noqa: E402

from bench_accuracy import field_for, hand_eye_for  # noqa: E402

BARS = {"centre_um": 10.0, "spread_um": 12.0, "radius_um": 5.0, "turn_rmse_ratio": 1.5}
INPUT = dict(profile_topic="/lds/profile", encoder_topic="/axes/joint_states",
             axis_names=("x", "y", "z"), time_offset_s=0.0, max_encoder_gap_s=0.02)


def measure(scenario, truth, pts, th, cal, axis, traditional: bool) -> list[dict]:
    """Each station and the turning scan compensated into W and fitted."""
    t_rel = (pts.scan.stamp_ns - truth["start_ns"]) * 1e-9
    spec = ArtifactSpec("sphere", R)
    parts = [(f"station {np.rad2deg(a):6.1f} deg", [f"station_{k}"])
             for k, a in enumerate(scenario.station_angles)]
    parts.append(("turning scan", [n for n in scenario.windows if n.startswith("turn_")]))
    rows = []
    for label, names in parts:
        m = np.zeros(pts.scan.n_profiles, dtype=bool)
        for n in names:
            a, b = scenario.windows[n]
            m |= (t_rel >= a) & (t_rel <= b)
        sub = select_profiles(pts, m)
        P = compensate_cell_points_turning(sub, th[m], cal, axis, traditional=traditional)
        res = verify_points(P[np.all(np.isfinite(P), axis=1)], spec)
        c = np.array(res.details["center_mm"])
        rows.append({"part": label, "centre_err_um": float(np.linalg.norm(c - scenario.sphere_center_w) * 1e3),
                     "centre_mm": c.tolist(), "radius_dev_um": res.deviation_mm * 1e3,
                     "form_rmse_um": res.rmse_mm * 1e3, "n_points": res.n_used,
                     "turning": label == "turning scan"})
    return rows


def judge(rows: list[dict]) -> dict:
    c = np.array([r["centre_mm"] for r in rows])
    spread = max(float(np.linalg.norm(a - b)) for a in c for b in c) * 1e3
    st = [r["form_rmse_um"] for r in rows if not r["turning"]]
    turn = [r["form_rmse_um"] for r in rows if r["turning"]]
    out = {"max_centre_err_um": max(r["centre_err_um"] for r in rows), "spread_um": spread,
           "max_radius_dev_um": max(abs(r["radius_dev_um"]) for r in rows),
           "turn_rmse_ratio": (turn[0] / float(np.mean(st))) if turn else None}
    out["pass"] = {"centre": out["max_centre_err_um"] <= BARS["centre_um"],
                   "spread": spread <= BARS["spread_um"],
                   "radius": out["max_radius_dev_um"] <= BARS["radius_um"],
                   "turn_rmse": out["turn_rmse_ratio"] is None
                   or out["turn_rmse_ratio"] <= BARS["turn_rmse_ratio"]}
    return out


def run_seed(seed: int, stations, preset: str, workdir: Path, field_name: str = "default") -> dict:
    he = hand_eye_for(seed)
    field = DefaultField(seed=seed) if field_name == "default" else field_for(field_name, seed)
    t0 = time.perf_counter()
    scan, enc, _ = calibration_scenario(seed=seed, hand_eye=he, error_field=field).run()
    outcome = run_calibration(synchronise(scan, enc),
                              CalibrationSettings(sphere_radius_mm=R, preset=preset, seed=seed))
    cal = outcome.calibration
    t_cal = time.perf_counter() - t0
    scenario = rotary_scenario(seed=seed, hand_eye=he, error_field=field, station_angles=stations)
    rscan, renc, theta, truth = scenario.run()
    bag = write_rotary_bag(workdir / f"rotary_{seed}", rscan, renc, theta, joint="c")
    track = read_rotary_track(bag, "c")
    pts, th, _ = rotary_for_points(synchronise(rscan, renc), track)
    out = {"seed": seed, "hand_eye_c": float(he.angles[2]), "calibration_s": t_cal,
           "sphere_rmse_trad_um": cal.rmse_traditional * 1e3,
           "sphere_rmse_iabc_um": cal.rmse_final * 1e3, "model": outcome.summary["best_model"],
           "axis_true": {"direction": scenario.table.direction.tolist(),
                         "origin_mm": scenario.table.origin.tolist()}, "methods": {}}
    for name, trad in (("traditional", True), ("iabc", False)):
        t1 = time.perf_counter()
        ax = calibrate_axis_bags([bag], cal, "c", R, input_kwargs=INPUT, traditional=trad)
        t_axis = time.perf_counter() - t1
        f = ax.fit
        rows = measure(scenario, truth, pts, th, cal, ax.axis, trad)
        out["methods"][name] = {
            "u_err_urad": float(np.linalg.norm(f.direction - scenario.table.direction) * 1e6),
            "a_err_um": float(np.linalg.norm(f.origin - scenario.table.origin) * 1e3),
            "std_tilt_urad": f.std_tilt * 1e6, "std_origin_um": (f.std_origin * 1e3).tolist(),
            "fit_rms_um": f.rms * 1e3, "axis_s": t_axis, "rows": rows, **judge(rows)}
    return out


def _sh(cmd: list[str]) -> str:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        return ""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--stations", type=float, nargs="+", default=[0.0, 2.0944, 4.1888],
                    metavar="RAD", help="table angles of the stations")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--field", choices=("default", "realistic", "real"), default="default",
                    help="the error field: DefaultField(seed), the project's RealisticField, or "
                         "a real LJ-V7060 table (bench/realfield.py, never committed)")
    ap.add_argument("--json")
    a = ap.parse_args()
    here = Path(__file__).resolve().parent
    head = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "commit": _sh(["git", "-C", str(here), "rev-parse", "--short", "HEAD"]),
            "uptime": _sh(["uptime"]), "cpus": os.cpu_count()}
    print(f"{head['date']}  commit {head['commit']}  {head['cpus']} cpus  {head['uptime']}")
    results, ok = [], {"traditional": True, "iabc": True}
    with tempfile.TemporaryDirectory(prefix="bench_rotary.") as tmp:
        for s in a.seeds:
            r = run_seed(s, a.stations, a.preset, Path(tmp), a.field)
            results.append(r)
            print(f"\nseed {s} (hand-eye c = {r['hand_eye_c']:.3f} rad, model {r['model']}, "
                  f"calibration {r['calibration_s']:.0f} s; sphere RMSE trad "
                  f"{r['sphere_rmse_trad_um']:.2f} um, IABC {r['sphere_rmse_iabc_um']:.2f} um)")
            for name, m in r["methods"].items():
                ok[name] &= all(m["pass"].values())
                print(f"  {name:<11} axis: u {m['u_err_urad']:6.1f} urad (+-{m['std_tilt_urad']:.1f}), "
                      f"a {m['a_err_um']:6.2f} um, fit residual {m['fit_rms_um']:.2f} um rms "
                      f"({m['axis_s']:.1f} s)")
                for row in m["rows"]:
                    print(f"    {row['part']:<20} centre {row['centre_err_um']:6.2f} um  radius "
                          f"{row['radius_dev_um']:+7.2f} um  form RMSE {row['form_rmse_um']:6.2f} um"
                          f"  ({row['n_points']} points)")
                p = m["pass"]
                flag = {True: "ok", False: "MISS"}
                print(f"    bars: centre <= 10 um {m['max_centre_err_um']:6.2f} {flag[p['centre']]}; "
                      f"spread <= 12 um {m['spread_um']:6.2f} {flag[p['spread']]}; radius <= 5 um "
                      f"{m['max_radius_dev_um']:6.2f} {flag[p['radius']]}; turn RMSE <= 1.5x "
                      f"{m['turn_rmse_ratio']:.2f}x {flag[p['turn_rmse']]}")
    print(f"\nall bars met: IABC {ok['iabc']}, traditional {ok['traditional']}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({**head, "bars": BARS, "results": results}, f, indent=2)
    return 0 if ok["iabc"] else 1


if __name__ == "__main__":
    sys.exit(main())
