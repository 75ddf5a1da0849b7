"""Every performance figure of iabc_ros in one run (issue #5).

    .venv/bin/python bench/run_all.py            # default sizes (~5-10 min on 2 busy cores)
    .venv/bin/python bench/run_all.py --full     # + Kernel 1 at 25 M points, IABC 'paper' preset
    .venv/bin/python bench/run_all.py --quick    # tiny sizes: checks that the script runs (~30 s)

Sections (each prints a header line "== <name> ==" and a few lines of figures):

1. kernel1      Kernel 1 (closed form + analytic-Jacobian TRF) at 250 k / 2.5 M (/ 25 M) points:
                wall time and peak RSS, one subprocess per size (``resource`` maxrss); above
                500 k points the two-stage path (TRF on 250 k, then chunked Gauss-Newton on
                all points; ``kernel1`` docstring), the number of full passes is printed.
                Against it, the paper's approach at 250 k: scipy ``least_squares`` with a
                finite-difference ('2-point') Jacobian, method 'trf', from random initial
                guesses (one per seed); a run whose TLS RMSE is > 0.05 mm is NOK (paper's
                criterion).
2. iabc         the whole IABC (``pipeline.run_calibration``) at 250 k points, preset
                'fast' ('paper' with --full): seconds per stage from the iteration records
                and the resulting sphere RMSE; per Kernel-2 run the search rounds
                (candidates x points, duplicates dropped, seconds) and the winner; the paper
                reports ~1700 s for its 108 candidates. ``bench/automl_winner.py`` checks the
                halving winner against an exhaustive run on the same iteration-1 data.
3. compensate   Algorithm 2 end to end (pose interpolation, normals, features, prediction,
                output clouds) on a verification scan with the model trained in section 2,
                organised-grid normals vs the Open3D KD-tree normals (the paper's path),
                each with the model itself ('exact') and, for the organised path, with the
                tabulated model (``modeltable``, the default of iabc compensate / verify and
                the node): points/s per stage, the verification deviation of the big sphere
                and the pin gauge, ratios, and the table's error vs the model.
4. memory       bytes per buffered point: the ``Scan`` (CSR) a capture turns into, the
                synchronised ``CellPoints``, and the live capture ``ProfileStore``.
5. process      ``iabc compensate`` as a user runs it, whole process (issue #18), with the
                calibration of section 2 saved to disk: the start-up (import + calibration)
                of ``iabc compensate``, ``iabc verify`` and both nodes in fresh processes;
                on a 0.8 M-point bag (the 800-px simulated big sphere, repeated) the whole
                process's wall and CPU time and peak RSS, its stages in process (read,
                plan = checks + synchronisation + normal statistics, compensate + write,
                write), and the paper's path in one process on the same bag (read +
                synchronise + Open3D KD-tree normals + two HGBM predictions), with the
                ratio; on the same scan repeated to 12.6 M and 50 M points
                (``bench/make_big_bag.py``), the whole process at both lengths (peak RSS
                must not grow) and with ``--workers 2`` (process-tree RSS / PSS).
                CPU time (user + sys, children included) is given next to every wall time.

Points for Kernel 1: the calibration scenario is simulated once (sensor model, real
geometry, noise and error field) at ~250 k points; larger sizes replicate it with an
independent N(0, 1 um) perturbation of z_s per copy (the geometry, hence the conditioning,
is that of the real scan; only N grows). Everything is timed with one BLAS/OpenMP thread
(``threadpoolctl.threadpool_limits(1)``) unless stated. The machine line carries the load
average: with load > 1.5 on 2 cores, the figures are pessimistic.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)

NOK_RMSE_MM = 0.05  # the paper: a calibration with RMSE > 0.05 mm is unsuccessful


# ----------------------------------------------------------------------------- machine
def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown cpu"


def load_str() -> str:
    la = os.getloadavg()
    s = f"load {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}"
    if la[0] > 1.5:
        s += " (> 1.5: figures pessimistic)"
    return s


def machine_lines() -> list[str]:
    import scipy
    import sklearn

    return [f"machine: {cpu_model()}, {os.cpu_count()} cores, {load_str()}",
            f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
            f"scikit-learn {sklearn.__version__}"]


def header(name: str) -> None:
    print(f"\n== {name} ==  [{load_str()}]", flush=True)


def maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


# ----------------------------------------------------------------------------- data
def calibration_points(n_layers, seed: int = 0):
    """Synchronised points of a simulated calibration sphere scan."""
    from iabc_ros.core.sync import synchronise
    from iabc_ros.sim.scenarios import calibration_scenario

    scan, enc, _ = calibration_scenario(seed=seed, n_layers=n_layers).run()
    return synchronise(scan, enc)


def replicate(x_s, z_s, p, n: int, seed: int = 0):
    """n points from a base scan: copies with an independent N(0, 1 um) z_s perturbation."""
    rng = np.random.default_rng(seed)
    m = x_s.shape[0]
    if n <= m:
        idx = np.sort(rng.choice(m, size=n, replace=False))
        return x_s[idx].copy(), z_s[idx].copy(), p[idx].copy()
    reps = -(-n // m)
    xs = np.tile(x_s, reps)[:n]
    zs = np.tile(z_s, reps)[:n]
    zs[m:] += rng.normal(0.0, 1e-3, size=n - m)
    pp = np.tile(p, (reps, 1))[:n]
    return xs, zs, pp


# ----------------------------------------------------------------------------- kernel 1
def _k1_child(npz: str, n: int, mode: str, seed: int) -> dict:
    """Runs in a subprocess: one Kernel-1 solve, returns wall time and peak RSS."""
    from threadpoolctl import threadpool_limits

    from iabc_ros.sim import CALIBRATION_SPHERE_RADIUS as R

    d = np.load(npz)
    if mode == "ours":  # warm-up: lazy imports and first-call costs are not part of the figure
        from iabc_ros.calibration.kernel1 import solve_hand_eye

        solve_hand_eye(d["x_s"][:5000], d["z_s"][:5000], d["p"][:5000], radius=R)
    else:
        _paper_solve(d["x_s"][:5000], d["z_s"][:5000], d["p"][:5000], R, seed)
    xs, zs, p = replicate(d["x_s"], d["z_s"], d["p"], n, seed=seed)
    del d
    rss_data = maxrss_mb()
    with threadpool_limits(1):
        t0 = time.perf_counter()
        if mode == "ours":
            from iabc_ros.calibration.kernel1 import solve_hand_eye

            res = solve_hand_eye(xs, zs, p, radius=R)
            out = {"rmse_mm": float(res.rmse), "nfev": int(res.nfev), "passes": int(res.stage2_passes),
                   "std_errors": [float(v) for v in res.std_errors],
                   "params": [float(v) for v in res.hand_eye.params]}
        else:
            out = _paper_solve(xs, zs, p, R, seed)
        wall = time.perf_counter() - t0
    out.update(n=n, mode=mode, seed=seed, wall_s=wall, rss_data_mb=rss_data, rss_peak_mb=maxrss_mb())
    return out


def _paper_solve(xs, zs, p, R, seed) -> dict:
    """The paper's Kernel 1: TLS sphere residual, least_squares(trf, '2-point' Jacobian), random x0."""
    from scipy.optimize import least_squares

    from iabc_ros.core.geometry import euler_xyz_to_matrix
    from iabc_ros.sim import default_hand_eye, nominal_hand_eye

    nom = nominal_hand_eye(default_hand_eye())
    rng = np.random.default_rng(1000 + seed)
    # random initial guess around the operator's nominal mounting (the paper draws random
    # initial values): translation +-5 mm, angles +-0.1 rad (~6 deg)
    x0 = np.concatenate([nom.translation + rng.uniform(-5, 5, 3), nom.angles + rng.uniform(-0.1, 0.1, 3)])

    def fun(x):
        Rm = euler_xyz_to_matrix(x[3:6])
        P = p + x[:3] + np.outer(xs, Rm[:, 0]) + np.outer(zs, Rm[:, 2])
        return np.sqrt(np.einsum("ij,ij->i", P, P)) - R  # centre at the origin (known)

    res = least_squares(fun, x0, jac="2-point", method="trf")
    rmse = float(np.sqrt(np.mean(res.fun ** 2)))
    return {"rmse_mm": rmse, "nfev": int(res.nfev), "ok": bool(rmse <= NOK_RMSE_MM)}


def run_child(args: list[str], timeout: float) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--_child", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise RuntimeError(f"child {args} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def section_kernel1(a, tmp: str, results: dict) -> None:
    header("kernel1")
    layers = (2, 2) if a.quick else None  # None = calibration_scenario's 5x5 scan (~245 k points)
    t0 = time.perf_counter()
    pts = calibration_points(layers, seed=0)
    t_sim = time.perf_counter() - t0
    npz = os.path.join(tmp, "k1.npz")
    np.savez(npz, x_s=pts.x_s, z_s=pts.z_s, p=pts.tool_position)
    print(f"base scan: {pts.n_points} points simulated in {t_sim:.1f} s (replicated + 1 um noise above)")
    sizes = [20_000, 100_000] if a.quick else [250_000, 2_500_000] + ([25_000_000] if a.full else [])
    rows = []
    for n in sizes:
        r = run_child([npz, str(n), "ours", "0"], timeout=3600)
        rows.append(r)
        path = f"two-stage, {r['passes']} passes" if r["passes"] else "direct"
        print(f"  ours   N={n:>10,}  {r['wall_s']:7.2f} s  {n / r['wall_s'] / 1e6:6.2f} M pts/s  "
              f"nfev {r['nfev']:3d} ({path})  rmse {r['rmse_mm'] * 1e3:6.2f} um  peak RSS {r['rss_peak_mb']:7.0f} MB "
              f"(data {r['rss_data_mb']:.0f} MB, solver +{r['rss_peak_mb'] - r['rss_data_mb']:.0f} MB, "
              f"{(r['rss_peak_mb'] - r['rss_data_mb']) * 2**20 / n:.0f} B/pt)")
    n_paper = sizes[0]
    seeds = range(2 if a.quick else a.paper_seeds)
    prow = [run_child([npz, str(n_paper), "paper", str(s)], timeout=3600) for s in seeds]
    nok = sum(not r["ok"] for r in prow)
    tw = [r["wall_s"] for r in prow]
    print(f"  paper  N={n_paper:>10,}  least_squares trf + 2-point FD Jacobian, random x0, {len(prow)} seeds: "
          f"median {np.median(tw):.2f} s (min {min(tw):.2f}, max {max(tw):.2f}), "
          f"nfev {[r['nfev'] for r in prow]}, NOK (rmse > {NOK_RMSE_MM} mm) {nok}/{len(prow)}")
    print(f"  ratio paper/ours at N={n_paper:,}: {np.median(tw) / rows[0]['wall_s']:.1f}x wall time")
    results["kernel1"] = {"ours": rows, "paper": prow}


# ----------------------------------------------------------------------------- IABC
def section_iabc(a, results: dict):
    from threadpoolctl import threadpool_limits

    from iabc_ros.app.settings import CalibrationSettings
    from iabc_ros.app.calibrate import run_calibration
    from iabc_ros.sim import CALIBRATION_SPHERE_RADIUS as R

    header("iabc")
    pts = calibration_points((2, 2) if a.quick else None, seed=1)
    presets = ["fast"] + (["paper"] if a.full else [])
    cal_fast = None
    rmse_by_preset: dict = {}
    for preset in presets:
        max_points = 20_000 if a.quick else 250_000
        s = CalibrationSettings(sphere_radius_mm=R, preset=preset, seed=1, max_points=max_points,
                                max_iterations=1 if a.quick else 5)
        t0 = time.perf_counter()
        with threadpool_limits(1):
            out = run_calibration(pts, s)
        wall = time.perf_counter() - t0
        res = out.result
        print(f"  preset {preset}: {pts.n_points:,} points ({res.n_points_used:,} used), wall {wall:.1f} s "
              f"(1 thread), {len(res.iterations)} iterations, stop: {res.stop_reason}")
        for r in res.iterations:
            tt = ", ".join(f"{k[:-2]} {v:.1f}" for k, v in r.times.items() if k != "total_s")
            print(f"    it {r.iteration}: rmse {r.rmse * 1e3:6.2f} um  model {r.best_model or '-'}  "
                  f"[{tt}] s  total {r.times.get('total_s', float('nan')):.1f} s")
        for i, am in enumerate(res.automl_results, start=1):
            rr = "  ".join(f"{'r' + str(d['round']) if d['round'] != 'refit' else 'refit'}: "
                           f"{d['n_candidates']} x {d['n_points']:,} pts"
                           + (f" (-{d['n_duplicates']} dup)" if d.get("n_duplicates") else "")
                           + f" {d['time_s']:.0f} s" for d in getattr(am, "rounds", []))
            what = res.iterations[i].kernel2 if i < len(res.iterations) else ""
            print(f"    Kernel 2 it {i} ({getattr(am, 'search', '?')}; {what}): {rr}; winner {am.best_name} "
                  f"(cv {am.leaderboard[0]['mean_rmse'] * 1e3:.3f} um)")
        print(f"    RMSE traditional {res.rmse_traditional * 1e3:.2f} um -> IABC {res.rmse_final * 1e3:.2f} um "
              f"(ratio {res.rmse_final / res.rmse_traditional:.3f}); paper: ~1700 s for 108 candidates")
        results.setdefault("iabc", []).append({
            "preset": preset, "wall_s": wall, "rmse_trad_mm": res.rmse_traditional,
            "rmse_final_mm": res.rmse_final, "iterations": [r.as_dict() for r in res.iterations],
            "kernel2": [{"search": getattr(am, "search", None), "rounds": getattr(am, "rounds", None),
                         "winner": am.best_name, "leaderboard": am.leaderboard}
                        for am in res.automl_results]})
        rmse_by_preset[preset] = res.rmse_final
        if preset == "fast":
            cal_fast = out.calibration
    if "paper" in rmse_by_preset and "fast" in rmse_by_preset:
        q = rmse_by_preset["fast"] / rmse_by_preset["paper"]
        print(f"  fast / paper final RMSE: {q:.3f} (target: fast within 10 % of paper)")
    print("  exhaustive-vs-halving winner of the paper grid: bench/automl_winner.py (30-60+ min)")
    return cal_fast


# ----------------------------------------------------------------------------- compensation
def section_compensate(a, cal, results: dict) -> None:
    from threadpoolctl import threadpool_limits

    from iabc_ros.calibration.features import FEATURE_NAMES
    from iabc_ros.compensation.compensate import compensate_points
    from iabc_ros.io.cloud import output_clouds
    from iabc_ros.core.sync import synchronise
    from iabc_ros.sim.scenarios import verification_scenarios
    from iabc_ros.quality.verify import ArtifactSpec, verify_points

    header("compensate")
    import open3d  # noqa: F401  (import time is not part of the figure)
    from iabc_ros.compensation.compensate import warm_up_kernels

    print(f"  compiled kernels ready in {warm_up_kernels():.1f} s (Numba; not part of the figures)")
    specs = {"big_sphere_pos1": ArtifactSpec("sphere", 12.7075), "pin_gauge_pos1": ArtifactSpec("cylinder", 9.0)}
    n_pixels = 128 if a.quick else 800
    info = cal.error_model
    ranges = np.array([info.trained_ranges[n] for n in FEATURE_NAMES], dtype=float)
    rows = []
    table = getattr(cal, "model_table", None)
    if table is not None:
        e = table.info.get("error") or {}
        print(f"  model table {'x'.join(map(str, table.shape))} ({table.nbytes / 1e6:.0f} MB), built in "
              f"{e.get('build_s', float('nan')):.1f} s; vs the model on {e.get('n', 0):,} training features: "
              f"RMS {e.get('rms_mm', float('nan')) * 1e6:.0f} nm, p99 {e.get('p99_mm', float('nan')) * 1e6:.0f} nm, "
              f"max {e.get('max_mm', float('nan')) * 1e6:.0f} nm")
    # (normals, prediction, threads of the normals): the KD-tree + model row is the paper's path
    variants = [("organised", "exact", 1), ("open3d", "exact", 1)]
    if table is not None:
        variants += [("organised-2d", "table", 1), ("organised", "table", 1), ("organised", "table", 2)]
    for scen in verification_scenarios(seed=5, names=list(specs), n_pixels=n_pixels):
        scan, enc, _ = scen.run()
        for method, pred, nthr in variants:
            model = table if pred == "table" else cal.model
            with threadpool_limits(1):
                t0 = time.perf_counter()
                pts = synchronise(scan, enc)
                t_pose = time.perf_counter() - t0
                t1 = time.perf_counter()
                res = compensate_points(pts.x_s, pts.z_s, pts.tool_position, pts.scan.profile_index(),
                                        pts.scan.pixel, cal.hand_eye, model, z_l=cal.emitter_z,
                                        normals=method, feature_ranges=ranges, policy=info.policy or "clip",
                                        max_angle=info.max_angle, threads=nthr)
                t_comp = time.perf_counter() - t1
                t2 = time.perf_counter()
                n_out = sum(1 for _ in output_clouds(pts.scan, res.P_W))
                t_out = time.perf_counter() - t2
            total = t_pose + t_comp + t_out
            n = pts.n_points
            P = res.P_W[np.all(np.isfinite(res.P_W), axis=1)]
            dev = verify_points(P, specs[scen.name]).deviation_mm
            tm = res.timings
            t_feat = t_comp - sum(tm.values())  # rest of compensate_points (emitters, features, output P)
            stages = {"pose": t_pose, "forward": tm.get("forward_s", 0), "normals": tm.get("normals_s", 0),
                      "features+predict": tm.get("predict_s", 0), "other": t_feat, "output": t_out}
            rows.append({"scan": scen.name, "normals": method, "model": pred, "threads": nthr, "n": n,
                         "profiles": n_out,
                         "total_s": total, "pts_per_s": n / total, "stages_s": stages, "deviation_mm": dev})
            st = "  ".join(f"{k} {v / total * 100:.0f}%" for k, v in stages.items())
            print(f"  {scen.name:<15} {method:<12} {pred:<5} {nthr} thr N={n:>9,}  {n / total / 1e6:5.3f} M pts/s end to end "
                  f"({total:.2f} s)  dev {dev * 1e3:+7.2f} um   [{st}]  [{load_str()}]", flush=True)
    for scen in specs:
        def row(meth, pred, nthr):
            return next((r for r in rows if r["scan"] == scen and r["normals"] == meth and r["model"] == pred
                         and r["threads"] == nthr), None)

        k = row("open3d", "exact", 1)
        for meth, pred, nthr in variants:
            o = row(meth, pred, nthr)
            if o is k:
                continue
            verdict = "no worse" if abs(o["deviation_mm"]) <= abs(k["deviation_mm"]) + 0.5e-3 else "WORSE"
            print(f"  {scen}: {meth}+{pred} ({nthr} thr) |dev| {abs(o['deviation_mm']) * 1e3:.2f} um vs KD-tree+exact "
                  f"{abs(k['deviation_mm']) * 1e3:.2f} um -> {verdict} (0.5 um tolerance); "
                  f"speed ratio {o['pts_per_s'] / k['pts_per_s']:.1f}x")
    print(f"  {machine_lines()[0]}")
    print("  paper: ~200 k points/s of added cost on one thread; target >= 1 M points/s per process")
    results["compensate"] = rows


# ----------------------------------------------------------------------------- memory
def section_memory(a, results: dict) -> None:
    import tracemalloc

    from iabc_ros.live.capture import ProfileStore
    from iabc_ros.core.sync import synchronise
    from iabc_ros.io.cloud import ParsedProfile
    from iabc_ros.sim.scenarios import calibration_scenario

    header("memory")
    scan, enc, _ = calibration_scenario(seed=2, n_layers=(2, 2) if a.quick else (3, 3),
                                        n_pixels=128 if a.quick else 800).run()
    n = scan.n_points
    arrays = ("stamp_ns", "offsets", "x_s", "z_s", "pixel", "height", "width")
    b_scan = sum(getattr(scan, k).nbytes for k in arrays)
    pts = synchronise(scan, enc)
    b_cell = sum(getattr(pts.scan, k).nbytes for k in arrays) + pts.tool_position.nbytes + pts.profile_position.nbytes
    # the live capture buffer: one ParsedProfile per message (copies, as the node's parser makes)
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    store = ProfileStore()
    for i in range(scan.n_profiles):
        s0, s1 = scan.offsets[i], scan.offsets[i + 1]
        store.append(ParsedProfile(scan.x_s[s0:s1] * 1e-3, scan.z_s[s0:s1] * 1e-3, scan.pixel[s0:s1].copy(),
                                   int(scan.height[i]), int(scan.width[i]), int(scan.stamp_ns[i]), "lds"))
    b_store = tracemalloc.get_traced_memory()[0] - base  # the store holds the only references
    tracemalloc.stop()
    per_prof = n / scan.n_profiles
    print(f"  {n:,} points in {scan.n_profiles:,} profiles ({per_prof:.0f} points/profile)")
    print(f"  Scan (CSR: x_s, z_s f64, pixel i32 + 24 B/profile): {b_scan / n:5.1f} B/point (target <= 40)")
    print(f"  CellPoints (Scan + tool_position (N,3) f64):        {b_cell / n:5.1f} B/point")
    print(f"  live ProfileStore (per-message arrays, tracemalloc): {b_store / n:5.1f} B/point "
          f"(~{(b_store - 20 * n) / scan.n_profiles:.0f} B/profile overhead)")
    results["memory"] = {"n": n, "profiles": scan.n_profiles, "scan_B_per_pt": b_scan / n,
                         "cellpoints_B_per_pt": b_cell / n, "store_B_per_pt": b_store / n}


# ----------------------------------------------------------------------------- process
def _proc_line(label: str, r: dict, n: int | None = None) -> str:
    rate = f"  {n / r['wall_s'] / 1e6:5.2f} M pts/s wall, {n / r['cpu_s'] / 1e6:5.2f} M pts/CPU-s" \
        if n else ""
    tree = (f"  tree RSS {r['tree_rss_mb']:.0f} MB / PSS {r['tree_pss_mb']:.0f} MB"
            if "tree_rss_mb" in r else "")
    return (f"  {label:<44} wall {r['wall_s']:6.2f} s  CPU {r['cpu_s']:6.2f} s "
            f"(user {r['user_s']:.2f} + sys {r['sys_s']:.2f})  peak RSS {r['maxrss_mb']:5.0f} MB"
            f"{tree}{rate}  [load {r['load1']:.1f}]")


def section_process(a, cal, tmp: str, results: dict) -> None:
    import shutil
    from pathlib import Path

    import whole_process as wp
    from make_big_bag import make_big_bag, simulated_source

    from iabc_ros.calibration.calibfile import save_calibration

    header("process")
    root = Path(HERE).parent
    env = wp.env_for(root)
    work = Path(tmp) / "process"
    work.mkdir()
    cal_dir = save_calibration(work / "cal", cal)
    src = simulated_source(work, n_pixels=128 if a.quick else 800)
    small_n = 0.1e6 if a.quick else 0.8e6
    big_ns = [0.3e6] if a.quick else [12.6e6, 50e6]
    small = work / "small"
    info = make_big_bag(src, small, small_n, quiet=True)
    out: dict = {"small": info}
    print(f"  bags: {info['points']:,} points ({info['profiles']:,} profiles, {info['messages']:,} "
          f"messages, sqlite3); calibration {cal_dir.name} with its table")
    from iabc_ros.app.kernels import library_status

    ks = library_status()
    out["kernels"] = ks
    aot = ks["built"] and not ks["disabled"]
    print("  kernels: " + (f"built ahead of time, {ks['path']}" if aot else
                           "Numba's JIT (iabc build-kernels: not built, or IABC_NO_AOT set)"))
    # start-up of every entry point
    rows = []
    for name, code in list(wp.IMPORT_SNIPPETS.items())[:1 if a.quick else None]:
        code_ = ("import time, sys; t = time.perf_counter(); " + code.replace("CAL", repr(str(cal_dir)))
                 + "; print('sklearn' in sys.modules, 'skops.io' in sys.modules)")
        r = wp.run_child([sys.executable, "-c", code_], env, cwd=tmp)
        r["what"] = name
        rows.append(r)
        skl = r["stdout"].split()
        print(f"  start-up {name:<42} wall {r['wall_s']:5.2f} s  CPU {r['cpu_s']:5.2f} s  "
              f"scikit-learn imported: {skl[0] if skl else '?'}  [load {r['load1']:.1f}]")
    out["imports"] = rows

    def compensate(bag, extra=(), sample_tree=False):
        o = work / "out"
        shutil.rmtree(o, ignore_errors=True)
        cmd = [sys.executable, "-m", "iabc_ros.cli", "-q", "compensate", str(bag), "--calibration",
               str(cal_dir), "--out", str(o), "--storage", "sqlite3", *extra]
        r = wp.run_child(cmd, env, sample_tree=sample_tree, cwd=tmp)
        shutil.rmtree(o, ignore_errors=True)
        if r["rc"]:
            raise RuntimeError(f"iabc compensate failed: {r.get('stderr')}")
        return r

    runs = [compensate(small) for _ in range(1 if a.quick else 2)]
    for r in runs:
        print(_proc_line(f"iabc compensate {info['points'] / 1e6:.2f} M points", r, info["points"]))
    st = wp.run_child([sys.executable, os.path.join(HERE, "whole_process.py"), "stages", str(small),
                       str(cal_dir), "--work", str(work)], env, cwd=tmp)
    stages = json.loads(st["stdout"].strip().splitlines()[-1])
    print(f"  in process: imports {stages['imports_cpu_s']:.2f} s CPU, read {stages['read_s']:.2f} s "
          f"({stages['read_cpu_s']:.2f} CPU), plan {stages['plan_s']:.2f} s ({stages['plan_cpu_s']:.2f}), "
          f"compensate + write {stages['compensate_write_s']:.2f} s ({stages['compensate_write_cpu_s']:.2f}; "
          f"write {stages['write_s']:.2f} s), {stages['windows']} windows  [load {stages['load1']:.1f}]")
    pp = wp.run_child([sys.executable, os.path.join(HERE, "whole_process.py"), "paper", str(small),
                       str(cal_dir), "--repeat", "1", "--max-iter", "20" if a.quick else "300"],
                      env, cwd=tmp)
    paper = json.loads(pp["stdout"].strip().splitlines()[-1])
    best = min(runs, key=lambda r: r["wall_s"])
    print(f"  paper's path in one process (rosbags read + sync + Open3D normals + 2 HGBM): "
          f"{paper['paper_s']:.2f} s wall, {paper['paper_cpu_s']:.2f} s CPU; this package in "
          f"process: {paper['ours_s']:.2f} s ({paper['ours_cpu_s']:.2f} CPU)  [load {paper['load1']:.1f}]")
    print(f"  paper's path / whole-process iabc compensate: {paper['paper_s'] / best['wall_s']:.2f}x wall, "
          f"{paper['paper_cpu_s'] / best['cpu_s']:.2f}x CPU (target >= 3x)")
    out.update(whole=runs, stages=stages, paper=paper)
    # long bags: peak RSS at two lengths, throughput, two workers
    big = []
    for n in big_ns:
        bag = work / f"big{n:g}"
        bi = make_big_bag(small, bag, n, quiet=True)
        r = compensate(bag)
        r.update(points=bi["points"], bag=bi)
        big.append(r)
        print(_proc_line(f"iabc compensate {bi['points'] / 1e6:.1f} M points", r, bi["points"]))
        if n == big_ns[-1] and not a.quick:
            r2 = compensate(bag, ["--workers", "2"], sample_tree=True)
            r2.update(points=bi["points"], workers=2)
            big.append(r2)
            print(_proc_line(f"iabc compensate {bi['points'] / 1e6:.1f} M points, --workers 2", r2,
                             bi["points"]))
        shutil.rmtree(bag, ignore_errors=True)
    out["big"] = big
    print(f"  {machine_lines()[0]}")
    print("  targets: 0.8 M points >= 3x faster than the paper's path; >= 50 M points at >= 1 M "
          "points/s whole process on 2 cores, peak RSS <= 1.5 GB, not growing with the length")
    results["process"] = out


# ----------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    ap.add_argument("--full", action="store_true", help="+ 25 M points Kernel 1, IABC 'paper' preset")
    ap.add_argument("--paper-seeds", type=int, default=5, help="random starts of the paper's Kernel 1")
    ap.add_argument("--sections", nargs="+",
                    default=["kernel1", "iabc", "compensate", "memory", "process"],
                    choices=["kernel1", "iabc", "compensate", "memory", "process"])
    ap.add_argument("--json", help="also write every figure to this JSON file")
    ap.add_argument("--_child", nargs=4, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._child:
        npz, n, mode, seed = a._child
        print(json.dumps(_k1_child(npz, int(n), mode, int(seed))))
        return 0
    t_start = time.perf_counter()
    for line in machine_lines():
        print(line)
    print(f"mode: {'quick' if a.quick else 'full' if a.full else 'default'}", flush=True)
    results: dict = {"machine": machine_lines()}
    with tempfile.TemporaryDirectory(prefix="iabc_bench_") as tmp:
        if "kernel1" in a.sections:
            section_kernel1(a, tmp, results)
        cal = None
        if {"iabc", "compensate", "process"} & set(a.sections):
            cal = section_iabc(a, results)
        if "compensate" in a.sections:
            section_compensate(a, cal, results)
        if "memory" in a.sections:
            section_memory(a, results)
        if "process" in a.sections:
            section_process(a, cal, tmp, results)
    print(f"\ndone in {time.perf_counter() - t_start:.0f} s  [{load_str()}]")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=2, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
