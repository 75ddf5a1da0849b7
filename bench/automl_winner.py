"""Kernel 2 winner check (issue #5): the 'paper' grid on the bench's IABC iteration-1 data.

    .venv/bin/python bench/automl_winner.py --search exhaustive --json /tmp/exh.json
    .venv/bin/python bench/automl_winner.py --search halving --json /tmp/hal.json
    .venv/bin/python bench/automl_winner.py --compare /tmp/exh.json /tmp/hal.json

Data: exactly what ``bench/run_all.py``'s ``iabc`` section feeds Kernel 2 in its first
iteration (simulated calibration scan seed 1, 250 k points, seed 1, 3-fold CV, one thread):
features/targets from the traditional hand-eye, scored by the compensated sphere RMSE.
Runs the competition once with the given ``search`` mode and writes the leaderboard, the
winner and the wall time as JSON. ``--compare`` prints whether two runs chose the same winner.
The exhaustive run of all 108 candidates took 3304 s (55 min, niced, load 3-10) on the 2-core
bench machine (the halving run: 540 s, same winner): run it
with ``nice`` in the background.
"""
from __future__ import annotations

import argparse
import inspect
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))


def run(search: str, preset: str, out: str) -> dict:
    from threadpoolctl import threadpool_limits

    from iabc_ros.calibration import automl as am
    from iabc_ros.calibration.iabc import IabcConfig, run_iabc
    from iabc_ros.sim import CALIBRATION_SPHERE_RADIUS as R

    sys.path.insert(0, HERE)
    from run_all import calibration_points, machine_lines

    pts = calibration_points(None, seed=1)
    cfg = IabcConfig(radius=R, preset=preset, max_points=250_000, cv_folds=3, max_iterations=1, seed=1,
                     min_improvement=0.01)
    rec: dict = {}

    def capture(X, Y, scorer, **kw):
        kw2 = dict(kw)
        if "search" in inspect.signature(am.run_automl).parameters:
            kw2["search"] = search
        elif search != "exhaustive":
            raise SystemExit("this run_automl has no 'search' option")
        t0 = time.perf_counter()
        res = am.run_automl(X, Y, scorer, **kw2)
        rec.update(wall_s=time.perf_counter() - t0, n=int(X.shape[0]), winner=res.best_name,
                   leaderboard=res.leaderboard, stages=getattr(res, "rounds", None))
        return res

    t_run = time.perf_counter()

    def progress(stage, frac, msg):
        if stage == "automl":
            print(f"[{time.perf_counter() - t_run:7.1f} s] {msg}", flush=True)

    with threadpool_limits(1):
        run_iabc(pts.x_s, pts.z_s, pts.tool_position, cfg, automl=capture, progress=progress)
    rec.update(search=search, preset=preset, machine=machine_lines(), load_end=os.getloadavg())
    with open(out, "w") as f:
        json.dump(rec, f, indent=1, default=float)
    print(f"{search}: {rec['n']:,} points, winner {rec['winner']} "
          f"({rec['leaderboard'][0]['mean_rmse'] * 1e3:.3f} um), {rec['wall_s']:.0f} s")
    return rec


def compare(a: str, b: str) -> None:
    ra, rb = (json.load(open(p)) for p in (a, b))
    for r in (ra, rb):
        print(f"  {r['search']:<10} winner {r['winner']:<40} cv rmse {r['leaderboard'][0]['mean_rmse'] * 1e3:.3f} um"
              f"  wall {r['wall_s']:.0f} s")
    print(f"  same winner: {ra['winner'] == rb['winner']}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--search", default="halving")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--json", default="automl_winner.json")
    ap.add_argument("--compare", nargs=2)
    a = ap.parse_args()
    if a.compare:
        compare(*a.compare)
    else:
        run(a.search, a.preset, a.json)
