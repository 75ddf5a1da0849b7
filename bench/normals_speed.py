"""Organised normals / compensation speed and accuracy on the 800-px verification scans.

    .venv/bin/python bench/normals_speed.py [--cal DIR] [--refine separable|all|steep|none]
        [--passes N] [--open3d] [--save ref.npz] [--ref ref.npz]

Times ``normals_organised`` (``--refine``, default ``separable`` = the compensation's default;
``all`` = the 2-D height-field refit) and ``compensate_points`` (organised normals + tabulated
model) on big_sphere_pos1 / pin_gauge_pos1 (seed 5, 800 px), single thread, best of
``--repeat``, CPU time alongside the wall time; prints the verification deviation of organised vs the Open3D
KD-tree path, the load average with every figure, and (``--ref``) the angle between these
normals and a saved reference set (e.g. from an older commit, ``--save``).
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def load_str():
    return "load %.2f %.2f %.2f" % os.getloadavg()


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--cal", default=os.path.join(os.path.dirname(__file__), "..", "iabc_demo_output", "calibration"))
    ap.add_argument("--scans", nargs="+", default=["big_sphere_pos1", "pin_gauge_pos1"])
    ap.add_argument("--n-pixels", type=int, default=800)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cache", default="/tmp/iabc_normals_speed")
    ap.add_argument("--save")
    ap.add_argument("--ref")
    ap.add_argument("--open3d", action="store_true", help="also the KD-tree + exact model path")
    ap.add_argument("--refine", default="separable",
                    help="normals_organised refine mode: separable (the compensation default), all (2-D), steep, none")
    ap.add_argument("--passes", type=int, default=1, help="compensation passes (compensate_points(passes=))")
    a = ap.parse_args(argv)
    from threadpoolctl import threadpool_limits

    from iabc_ros.calibration.features import FEATURE_NAMES
    from iabc_ros.calibration.calibfile import load_calibration
    from iabc_ros.compensation.compensate import compensate_points
    from iabc_ros.compensation.normals import laser_emitter_positions, normals_organised
    from iabc_ros.core.geometry import lds_to_workpiece
    from iabc_ros.core.sync import synchronise
    from iabc_ros.sim.scenarios import verification_scenarios
    from iabc_ros.quality.verify import ArtifactSpec, verify_points

    specs = {"big_sphere_pos1": ArtifactSpec("sphere", 12.7075), "big_sphere_pos2": ArtifactSpec("sphere", 12.7075),
             "pin_gauge_pos1": ArtifactSpec("cylinder", 9.0), "pin_gauge_pos2": ArtifactSpec("cylinder", 9.0)}
    cal = load_calibration(a.cal)
    info = cal.error_model
    ranges = np.array([info.trained_ranges[n] for n in FEATURE_NAMES], dtype=float)
    os.makedirs(a.cache, exist_ok=True)
    saved, ref = {}, (dict(np.load(a.ref)) if a.ref else None)
    for name in a.scans:
        f = os.path.join(a.cache, f"{name}_{a.n_pixels}.npz")
        if not os.path.exists(f):
            scen = verification_scenarios(seed=5, names=[name], n_pixels=a.n_pixels)[0]
            scan, enc, _ = scen.run()
            pts = synchronise(scan, enc)
            np.savez(f, x_s=pts.x_s, z_s=pts.z_s, p=pts.tool_position, prof=pts.scan.profile_index(),
                     pix=pts.scan.pixel)
        d = np.load(f)
        x_s, z_s, p, prof, pix = d["x_s"], d["z_s"], d["p"], d["prof"], d["pix"]
        n = x_s.size
        P = lds_to_workpiece(x_s, z_s, p, cal.hand_eye)
        V = laser_emitter_positions(p, cal.hand_eye, cal.emitter_z)
        R = cal.hand_eye.rotation
        with threadpool_limits(1):
            tn, cn = [], []
            for _ in range(a.repeat):
                t0, c0 = time.perf_counter(), time.process_time()
                nrm, ninfo = normals_organised(P, prof, pix, V, laser_plane_normal=R[:, 1], return_info=True,
                                               refine=a.refine)
                tn.append(time.perf_counter() - t0)
                cn.append(time.process_time() - c0)
            tc, cc = [], []
            for _ in range(a.repeat):
                t0, c0 = time.perf_counter(), time.process_time()
                res = compensate_points(x_s, z_s, p, prof, pix, cal.hand_eye, cal.model_table, z_l=cal.emitter_z,
                                        feature_ranges=ranges, policy=info.policy or "clip", max_angle=info.max_angle,
                                        normal_options={"refine": a.refine}, passes=a.passes)
                tc.append(time.perf_counter() - t0)
                cc.append(time.process_time() - c0)
        Pc = res.P_W[np.all(np.isfinite(res.P_W), axis=1)]
        dev = verify_points(Pc, specs[name]).deviation_mm
        ld = load_str()
        print(f"{name}: N={n:,}  normals {min(tn) / n * 1e6:.2f} us/pt wall ({min(cn) / n * 1e6:.2f} cpu)  "
              f"compensate {min(tc) / n * 1e6:.2f} us/pt wall ({min(cc) / n * 1e6:.2f} cpu) "
              f"= {n / min(tc) / 1e6:.3f} M pts/s wall ({n / min(cc) / 1e6:.3f} cpu)  dev {dev * 1e3:+.3f} um  info {ninfo}  [{ld}]", flush=True)
        saved[name] = nrm
        saved[name + "_P"] = res.P_W
        if ref is not None and name in ref:
            c = np.abs(np.einsum("ij,ij->i", nrm, ref[name]))
            ang = np.degrees(np.arccos(np.clip(c, -1, 1)))
            ok = np.isfinite(ang)
            dP = np.linalg.norm(res.P_W - ref[name + "_P"], axis=1)
            print(f"   vs ref: > 1 deg: {np.sum(ang[ok] > 1)} points; normal angle median {np.median(ang[ok]):.4f} p99 {np.percentile(ang[ok], 99):.4f} "
                  f"max {ang[ok].max():.3f} deg; nan {np.sum(~ok)} (ref nan {np.sum(~np.isfinite(ref[name][:, 0]))}); "
                  f"|dP| p99 {np.nanpercentile(dP, 99) * 1e3:.3f} max {np.nanmax(dP) * 1e3:.3f} um")
        if a.open3d:
            with threadpool_limits(1):
                t0 = time.perf_counter()
                r3 = compensate_points(x_s, z_s, p, prof, pix, cal.hand_eye, cal.model, z_l=cal.emitter_z,
                                       normals="open3d", feature_ranges=ranges, policy=info.policy or "clip",
                                       max_angle=info.max_angle)
                t3 = time.perf_counter() - t0
            P3 = r3.P_W[np.all(np.isfinite(r3.P_W), axis=1)]
            d3 = verify_points(P3, specs[name]).deviation_mm
            print(f"   KD-tree + exact model: {n / t3 / 1e6:.3f} M pts/s  dev {d3 * 1e3:+.3f} um  [{load_str()}]")
    if a.save:
        np.savez(a.save, **saved)


if __name__ == "__main__":
    main()
