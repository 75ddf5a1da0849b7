"""Calibration time of the presets on a large sphere scan (the issue's time bars).

The bars: ``paper`` <= 600 s on a 1 M-point calibration scan, ``fast`` (the default)
<= 60 s on 250 k points. This simulates a calibration sphere scan of at least ``--points``
valid points (the realistic error field; more pixels per profile than the bundled bag, the
same 5 x 5 path unless ``--layers`` says otherwise), synchronises it, and times
``run_calibration`` whole (wall clock) per preset with the calibration's defaults as a user
gets them (``max_points``, CV folds, region holdout, trimming, held-out blocks, tabulation).
It prints the progress while it runs, then per preset: the wall time, the points (scan,
``max_points``, what Kernel 2 trained on), the winner, the sphere RMSE traditional -> final,
the held-out RMSE, where the time went (per IABC iteration and Kernel-2 round) and PASS/FAIL
against the bar. ``--fast-points N`` also times ``fast`` on a scan of about N points (250 k
for the issue's bar). ``--plates`` compensates the three bundled plates after each
calibration and prints their form RMSE / offset, hand-eye alone vs IABC.

    .venv/bin/python bench/bench_paper_time.py [--presets paper,fast] [--points 1000000]
        [--layers 5x5] [--fast-points 250000] [--plates] [--json out.json]

The machine, its load (before / after) and the commit are printed: the times depend on them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from collections import defaultdict

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from iabc_ros.app.calibrate import run_calibration  # noqa: E402
from iabc_ros.app.compensate import compensate_cell_points  # noqa: E402
from iabc_ros.app.settings import CalibrationSettings  # noqa: E402
from iabc_ros.calibration.support import SupportStats  # noqa: E402
from iabc_ros.core.sync import synchronise  # noqa: E402
from iabc_ros.sim import calibration_scenario  # noqa: E402
from iabc_ros.sim.errorfield import RealisticField  # noqa: E402
from iabc_ros.sim.freeform import bundled_plate_scenarios, evaluate_freeform  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_accuracy import machine  # noqa: E402

#: preset -> (wall-time bar s, points the bar is stated for)
BARS = {"paper": (600.0, 1_000_000), "fast": (60.0, 250_000)}
BASE_PIXELS = 128  # the bundled bag's pixels per profile


def load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def git_commit() -> str:
    here = os.path.dirname(os.path.abspath(__file__))
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                          cwd=here).stdout.strip()


def simulate(seed: int, layers: tuple[int, int], n_pixels: int):
    scen = calibration_scenario(seed, layers, error_field=RealisticField(), n_pixels=n_pixels)
    scan, enc, _ = scen.run()
    return synchronise(scan, enc), float(scen.scene[0].radius)


def build_scan(target: int, layers: tuple[int, int], seed: int, n_pixels: int | None = None) -> dict:
    """A calibration sphere scan of at least ``target`` valid points (pixels per profile
    scaled from a bundled-bag-sized probe; ``n_pixels`` fixes them)."""
    t0 = time.perf_counter()
    if n_pixels is None:
        probe, _ = simulate(seed, layers, BASE_PIXELS)
        n_pixels = max(BASE_PIXELS, math.ceil(BASE_PIXELS * target / max(probe.n_points, 1) * 1.01))
        while True:
            pts, radius = simulate(seed, layers, n_pixels)
            if pts.n_points >= target:
                break
            n_pixels = math.ceil(n_pixels * 1.03)
    else:
        pts, radius = simulate(seed, layers, n_pixels)
    dt = time.perf_counter() - t0
    print(f"scan: {layers[0]}x{layers[1]} path, {n_pixels} px, {pts.scan.n_profiles} profiles, "
          f"{pts.n_points} valid points (target {target}), sphere r = {radius} mm, "
          f"simulated and synchronised in {dt:.1f} s", flush=True)
    return {"points": pts, "radius": radius, "n_pixels": n_pixels, "layers": list(layers),
            "n_profiles": int(pts.scan.n_profiles), "n_points": int(pts.n_points), "sim_s": dt}


class Progress:
    """Prints the calibration's progress with the elapsed time (every fold when ``verbose``,
    else the stage changes, the non-fold messages and one fold line per ``every`` seconds)
    and adds up the wall time per stage (an interval belongs to the stage reported at its
    start)."""

    def __init__(self, verbose: bool = False, every: float = 20.0):
        self.t0 = time.perf_counter()
        self.last_t, self.last_stage, self.last_print = self.t0, None, -math.inf
        self.verbose, self.every = verbose, every
        self.stage_s: dict[str, float] = defaultdict(float)
        self.lines: list[str] = []

    def __call__(self, stage: str, fraction: float, message: str) -> None:
        now = time.perf_counter()
        if self.last_stage is not None:
            self.stage_s[self.last_stage] += now - self.last_t
        fold = " fold " in message
        show = (self.verbose or stage != self.last_stage or not fold
                or now - self.last_print >= self.every)
        self.last_t, self.last_stage = now, stage
        if show:
            line = f"  [{now - self.t0:7.1f} s] {100 * fraction:5.1f} % {stage:<10} {message}"
            self.lines.append(line)
            self.last_print = now
            print(line, flush=True)

    def close(self) -> dict[str, float]:
        if self.last_stage is not None:
            self.stage_s[self.last_stage] += time.perf_counter() - self.last_t
            self.last_stage = None
        return dict(self.stage_s)


def plate_rows(cal, seed: int) -> list[dict]:
    """The three bundled plates: form RMSE and offset (µm), hand-eye alone vs IABC."""
    rows = []
    for scen, truth in bundled_plate_scenarios(seed=seed, error_field=RealisticField()):
        scan, enc, tr = scen.run()
        pts = synchronise(scan, enc)
        p_true = tr["per_point"]["p_w_true"]
        st = SupportStats()
        ev = {"hand_eye": evaluate_freeform(compensate_cell_points(pts, cal, traditional=True),
                                            p_true, truth)["faces"],
              "iabc": evaluate_freeform(compensate_cell_points(pts, cal, stats=st),
                                        p_true, truth)["faces"]}
        for face, t in ev["hand_eye"].items():
            i = ev["iabc"].get(face)
            if i is None:
                continue
            rows.append({"name": scen.name if face == "plate" else f"{scen.name}:{face}",
                         "hand_eye_form_um": t["form_um"], "iabc_form_um": i["form_um"],
                         "hand_eye_offset_um": t["offset_um"], "iabc_offset_um": i["offset_um"],
                         "outside_fraction": st.outside_fraction,
                         "uncorrected_fraction": st.uncorrected_fraction})
    return rows


def time_breakdown(res) -> list[str]:
    """Where the time of ``run_iabc`` went: per iteration and Kernel-2 round."""
    lines = []
    k2 = iter(getattr(res, "automl_results", []) or [])
    for r in res.iterations:
        t = r.times or {}
        parts = ", ".join(f"{k[:-2]} {v:.1f}" for k, v in t.items() if k != "total_s")
        lines.append(f"    iteration {r.iteration}: {t.get('total_s', 0.0):7.1f} s ({parts})"
                     + (f"; Kernel 2: {r.kernel2}, {r.n_train} points" if r.iteration else ""))
        if r.iteration and "automl_s" in t:
            a = next(k2, None)
            if a is None:
                continue
            rounds = "; ".join(
                f"{'refit' if rd['round'] == 'refit' else 'round ' + str(rd['round'])}: "
                f"{rd['n_candidates']} cand. on {rd['n_points']} pts {rd['time_s']:.1f} s"
                for rd in (getattr(a, "rounds", []) or []))
            reg = getattr(a, "region_time_s", 0.0) or 0.0
            lines.append(f"      Kernel 2 ({getattr(a, 'search', '?')}): {rounds}; region holdout {reg:.1f} s")
            if all(rd["round"] == "refit" for rd in (getattr(a, "rounds", []) or [])):
                continue  # a carried finalist refit without CV
            fam: dict[str, float] = defaultdict(float)
            for row in a.leaderboard:
                n_f = len(row.get("fold_rmse") or []) or 1
                fam[row.get("family", "?")] += float(row.get("fit_time_s") or 0.0) * n_f
            top = sorted(fam.items(), key=lambda kv: -kv[1])[:6]
            lines.append("      CV fit time by family (each candidate's last round): "
                         + ", ".join(f"{f} {s:.0f} s" for f, s in top))
    return lines


def run_preset(scan: dict, preset: str, seed: int, plates: bool, verbose: bool) -> dict:
    settings = CalibrationSettings(sphere_radius_mm=scan["radius"], preset=preset)
    la0 = load()
    print(f"\n{preset}: calibrating {scan['n_points']} points (max_points {settings.max_points}, "
          f"load {la0})", flush=True)
    prog = Progress(verbose=verbose)
    t0 = time.perf_counter()
    out = run_calibration(scan["points"], settings, progress=prog)
    wall = time.perf_counter() - t0
    stage_s = prog.close()
    la1 = load()
    s, res = out.summary, out.result
    best = res.iterations[res.best_iteration]
    bar_s, bar_n = BARS.get(preset, (math.inf, 0))
    ok = wall <= bar_s and scan["n_points"] >= bar_n
    r = {"preset": preset, "wall_s": wall, "iabc_s": float(s["time_s"]),
         "after_iabc_s": wall - float(s["time_s"]), "stage_s": stage_s,
         "n_points": s["n_points"], "max_points": int(settings.max_points),
         "n_points_used": s["n_points_used"],
         "kernel2_points": [int(it.n_train) for it in res.iterations[1:]],
         "kernel2_points_best": int(best.n_train), "n_trimmed": s["n_trimmed"],
         "best_model": s["best_model"], "best_iteration": s["best_iteration"],
         "stop_reason": s["stop_reason"],
         "sphere_um": [s["rmse_traditional_m"] * 1e6, s["rmse_final_m"] * 1e6],
         "heldout_um": [None if s.get(k) is None else s[k] * 1e6
                        for k in ("rmse_heldout_traditional_m", "rmse_heldout_final_m")],
         "bar_s": bar_s, "bar_points": bar_n, "pass": bool(ok), "load_before": la0, "load_after": la1,
         "scan": {k: scan[k] for k in ("n_pixels", "layers", "n_profiles", "n_points")},
         "breakdown": time_breakdown(res), "progress": prog.lines, "plates": []}
    if plates:
        t1 = time.perf_counter()
        r["plates"] = plate_rows(out.calibration, seed)
        r["plates_s"] = time.perf_counter() - t1
    report(r)
    return r


def report(r: dict) -> None:
    h = r["heldout_um"]
    held = ("n/a" if h[1] is None else
            f"{h[0]:.2f} -> {h[1]:.2f} um" if h[0] is not None else f"{h[1]:.2f} um")
    verdict = "PASS" if r["pass"] else "FAIL"
    print(f"\n== {r['preset']} on {r['n_points']} points ({r['scan']['layers'][0]}x"
          f"{r['scan']['layers'][1]}, {r['scan']['n_pixels']} px) ==")
    print(f"  wall               {r['wall_s']:.1f} s (run_iabc {r['iabc_s']:.1f} s, after it "
          f"{r['after_iabc_s']:.1f} s)   bar {r['bar_s']:.0f} s at >= {r['bar_points']} points: {verdict}")
    print(f"  points             scan {r['n_points']}, max_points {r['max_points']}, used "
          f"{r['n_points_used']}, Kernel 2 trained on {r['kernel2_points']} "
          f"(best iteration {r['best_iteration']}: {r['kernel2_points_best']}, {r['n_trimmed']} trimmed)")
    print(f"  winner             {r['best_model']} ({r['stop_reason']})")
    print(f"  sphere RMSE        {r['sphere_um'][0]:.2f} -> {r['sphere_um'][1]:.2f} um")
    print(f"  held-out RMSE      {held}")
    print(f"  load               before {r['load_before']}, after {r['load_after']}")
    print("  time per stage     " + ", ".join(f"{k} {v:.1f} s" for k, v in
                                              sorted(r["stage_s"].items(), key=lambda kv: -kv[1])))
    for line in r["breakdown"]:
        print(line)
    if r["plates"]:
        print(f"  {'plate':<22}{'hand-eye form/offset':>24}{'IABC form/offset':>22}"
              f"{'outside':>9}{'uncorr.':>9}  (um)")
        for p in r["plates"]:
            print(f"  {p['name']:<22}{p['hand_eye_form_um']:12.2f} {p['hand_eye_offset_um']:+10.2f}"
                  f"{p['iabc_form_um']:12.2f} {p['iabc_offset_um']:+10.2f}"
                  f"{100 * p['outside_fraction']:8.0f} %{100 * p['uncorrected_fraction']:7.0f} %")
    sys.stdout.flush()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="paper", help="comma-separated: paper and/or fast")
    ap.add_argument("--points", type=int, default=1_000_000, help="valid points of the scan (at least)")
    ap.add_argument("--layers", default="5x5", help="calibration path NXxNZ")
    ap.add_argument("--n-pixels", type=int, help="pixels per profile (default: scaled to --points)")
    ap.add_argument("--fast-points", type=int,
                    help="also time 'fast' on a scan of at least this many points (250000: the bar)")
    ap.add_argument("--seed", type=int, default=0, help="simulator seed")
    ap.add_argument("--plates", action="store_true", help="compensate the three bundled plates")
    ap.add_argument("--verbose", action="store_true", help="print every progress message")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args()
    presets = [p.strip() for p in a.presets.split(",") if p.strip()]
    layers = tuple(int(v) for v in a.layers.split("x"))
    commit = git_commit()
    head = {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "commit": commit, "machine": machine(),
            "load_before": load()}
    print(f"{head['date']}, commit {commit}\n{head['machine']}\nload before {head['load_before']}",
          flush=True)
    results, scans = [], []
    if presets:
        big = build_scan(a.points, layers, a.seed, a.n_pixels)
        scans.append({k: v for k, v in big.items() if k != "points"})
        for p in presets:
            results.append(run_preset(big, p, a.seed, a.plates, a.verbose))
        del big
    if a.fast_points:
        small = build_scan(a.fast_points, layers, a.seed)
        scans.append({k: v for k, v in small.items() if k != "points"})
        results.append(run_preset(small, "fast", a.seed, a.plates, a.verbose))
    head["load_after"] = load()
    head["finished"] = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    print(f"\n{head['date']} (finished {head['finished']}), commit {commit}, {head['machine']}")
    print(f"load before {head['load_before']}, after {head['load_after']}")
    print(f"{'preset':<8}{'points':>10}{'K2 pts':>9}{'wall s':>9}{'bar s':>7}  {'winner':<34}"
          f"{'sphere um':>16}{'held-out um':>16}  verdict")
    for r in results:
        h = r["heldout_um"]
        hs = "n/a" if h[1] is None else (f"{h[0]:.2f}->{h[1]:.2f}" if h[0] is not None else f"{h[1]:.2f}")
        print(f"{r['preset']:<8}{r['n_points']:>10}{r['kernel2_points_best']:>9}{r['wall_s']:>9.1f}"
              f"{r['bar_s']:>7.0f}  {str(r['best_model']):<34}"
              f"{r['sphere_um'][0]:>7.2f}->{r['sphere_um'][1]:<7.2f}{hs:>16}  "
              f"{'PASS' if r['pass'] else 'FAIL'}")
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump({**head, "scans": scans, "results": results}, fh, indent=1, default=float)
    return 0 if all(r["pass"] for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
