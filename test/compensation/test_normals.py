"""Normals for Algorithm 2: organised-grid path vs the Open3D KD-tree path (simulator truth)."""
import time

import numpy as np
import pytest

import iabc_ros.compensation.normals as NM
from iabc_ros.core.geometry import lds_to_workpiece
from iabc_ros.compensation.normals import laser_emitter_positions, normals_open3d, normals_organised

from synth_lds import HE_B, Cylinder, Plane, Sphere, scan

HE = HE_B
R = HE.rotation


def _sweeps(center, n_prof=60, length=12.0, offsets=(-3.0, 0.0, 3.0), direction=(0, 1, 0)):
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    out = []
    for off in offsets:
        s = np.linspace(-length / 2, length / 2, n_prof)
        out.append(np.asarray(center) + np.array([off, 0.0, 0.0]) + s[:, None] * d)
    return np.concatenate(out) - HE.translation


SURFACES = {
    "sphere": (Sphere((0, 0, 0), 12.7), dict(center=(0, 0, 10.7))),
    "cylinder": (Cylinder((0, 0, 0), (1, 0.2, 0), 4.5), dict(center=(0, 0, 3.5), direction=(0.2, -1, 0))),
    "plane": (Plane((0, 0, 0), (np.sin(0.35), 0.1, np.cos(0.35))), dict(center=(0, 0, 0))),
}


def _scan(name, n_pixels=400, seed=1, **kw):
    surf, pk = SURFACES[name]
    s = scan(surf, _sweeps(**pk, **kw), HE, n_pixels=n_pixels, noise=0.0015, noise_x=0.0005,
             seed=seed, half_width=7.5)
    P = lds_to_workpiece(s.x_s, s.z_s, s.tool_position, HE)
    V = laser_emitter_positions(s.tool_position, HE)
    return s, P, V


def _err_deg(n, s):
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n, s.n_true_W), -1, 1)))


@pytest.mark.parametrize("name", ["sphere", "cylinder", "plane"])
def test_organised_at_least_as_accurate_as_open3d(name):
    s, P, V = _scan(name)
    t = time.perf_counter()
    n_org, info = normals_organised(P, s.profile_index, s.pixel, V, laser_plane_normal=R[:, 1],
                                    return_info=True)
    t_org = time.perf_counter() - t
    t = time.perf_counter()
    n_o3d = normals_open3d(P, V, knn=30)
    t_o3d = time.perf_counter() - t
    e_org, e_o3d = _err_deg(n_org, s), _err_deg(n_o3d, s)
    print(f"\n{name}: N={s.n} organised med {np.median(e_org):.3f} p95 {np.percentile(e_org, 95):.3f} "
          f"deg ({t_org:.2f} s); open3d knn30 med {np.median(e_o3d):.3f} p95 "
          f"{np.percentile(e_o3d, 95):.3f} deg ({t_o3d:.2f} s); info {info}")
    assert info["n_nan"] == 0
    assert np.median(e_org) < 0.3 and np.percentile(e_org, 95) < 1.0
    assert np.median(e_org) <= 1.05 * np.median(e_o3d)
    assert np.percentile(e_org, 95) <= 1.05 * np.percentile(e_o3d, 95)
    # both oriented towards the sensor
    for n in (n_org, n_o3d):
        assert np.all(np.einsum("ij,ij->i", n, V - P) > 0)


def test_refinement_removes_grazing_incidence_bias():
    s, P, V = _scan("cylinder", n_pixels=800, seed=2)
    s0 = scan(SURFACES["cylinder"][0], _sweeps(**SURFACES["cylinder"][1]), HE, n_pixels=800, seed=2,
              half_width=7.5)          # noise-free: only the estimator's bias is left
    P0 = lds_to_workpiece(s0.x_s, s0.z_s, s0.tool_position, HE)
    V0 = laser_emitter_positions(s0.tool_position, HE)
    steep = np.abs(s0.features_true[:, 2]) > 0.9
    raw = _err_deg(normals_organised(P0, s0.profile_index, s0.pixel, V0, refine="none"), s0)
    ref = _err_deg(normals_organised(P0, s0.profile_index, s0.pixel, V0), s0)
    stp = _err_deg(normals_organised(P0, s0.profile_index, s0.pixel, V0, refine="steep"), s0)
    assert np.median(raw[steep]) > 0.3          # the grid slopes are biased there ...
    assert np.median(ref[steep]) < 0.05         # ... the height-field refit is not
    assert np.median(stp[steep]) < 0.05
    assert np.median(ref) <= np.median(stp) + 1e-3


def test_gaps_scan_ends_and_sparse_grid(monkeypatch):
    s, P, V = _scan("sphere", seed=3)
    rng = np.random.default_rng(0)
    keep = rng.random(s.n) > 0.15                          # 15 % random dropouts
    keep &= ~((s.pixel >= 150) & (s.pixel < 160))          # a band of dead pixels
    s, P, V = s.subset(keep), P[keep], V[keep]
    n_d, info = normals_organised(P, s.profile_index, s.pixel, V, return_info=True)
    e = _err_deg(n_d, s)
    assert info["n_nan"] == 0 and info["n_one_sided"] > 0
    assert np.median(e) < 0.35 and np.percentile(e, 99) < 3.0
    # first / last profile of every sweep (one-sided windows) stay accurate
    ends = np.isin(s.profile_index % 60, [0, 59])
    assert np.median(e[ends]) < 1.0
    assert info["path"] == "dense"
    # the gather path (float64 sums) is the same estimator as the dense float32 one ...
    n_g, info_g = normals_organised(P, s.profile_index, s.pixel, V, dense=False, return_info=True)
    assert info_g["path"] == "gather" and info_g["n_one_sided"] == info["n_one_sided"]
    np.testing.assert_allclose(n_d, n_g, atol=2e-5)
    # ... and the sparse (sorted-key) grid gives the same normals as the dense lookup
    monkeypatch.setattr(NM, "_DENSE_GRID_LIMIT", 0)
    n_s, info_s = normals_organised(P, s.profile_index, s.pixel, V, return_info=True)
    assert info_s["path"] == "gather"
    np.testing.assert_allclose(n_s, n_g, atol=1e-12)


def test_sweep_jumps_are_not_neighbours():
    # two sweeps far apart but with consecutive profile numbers
    s, P, V = _scan("sphere", offsets=(-4.0, 4.0), seed=4)
    e = _err_deg(normals_organised(P, s.profile_index, s.pixel, V), s)
    boundary = np.isin(s.profile_index, [59, 60])
    assert np.percentile(e[boundary], 95) < 1.5
    # with the distance gate disabled the boundary would mix the two sweeps
    e_bad = _err_deg(normals_organised(P, s.profile_index, s.pixel, V, max_distance=np.inf,
                                       refine="none"), s)
    assert np.percentile(e_bad[boundary], 95) > 10.0


def test_single_profile_uses_the_laser_plane():
    # a cylinder whose axis is normal to the laser plane: the true normal lies in the plane
    axis = R[:, 1]
    cyl = Cylinder((0, 0, 0), axis, 5.0)
    p = np.array([[0.0, 0.0, 4.0]]) - HE.translation
    s = scan(cyl, p, HE, n_pixels=400, noise=0.0005, seed=5)
    P = lds_to_workpiece(s.x_s, s.z_s, s.tool_position, HE)
    V = laser_emitter_positions(s.tool_position, HE)
    n, info = normals_organised(P, s.profile_index, s.pixel, V, laser_plane_normal=axis, return_info=True)
    assert info["n_fallback"] == s.n
    assert np.median(_err_deg(n, s)) < 0.5
    assert np.all(np.isnan(normals_organised(P, s.profile_index, s.pixel, V)))


def test_input_checks():
    with pytest.raises(ValueError):
        normals_organised(np.zeros((3, 3)), np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError):
        normals_organised(np.zeros((3, 3)), np.zeros(3), np.zeros(3), refine="sometimes")
    assert normals_organised(np.zeros((0, 3)), np.zeros(0), np.zeros(0)).shape == (0, 3)


def test_threads_work_in_a_forked_child():
    """The span pool persists between calls; a forked child (multiprocessing's 'fork') has
    none of its threads and must make its own pool instead of waiting forever on the copy."""
    import subprocess
    import sys

    code = """if True:
        import os, numpy as np
        from iabc_ros.compensation.normals import normals_organised
        prof, pix = np.repeat(np.arange(40), 60), np.tile(np.arange(60), 40)
        P = np.c_[pix * 0.02, prof * 0.1, 0.01 * np.sin(pix * 0.3)]
        V = np.array([0.0, 0.0, 50.0])
        n1 = normals_organised(P, prof, pix, V, refine='separable', threads=2)
        pid = os.fork()
        if pid == 0:
            n2 = normals_organised(P, prof, pix, V, refine='separable', threads=2)
            os._exit(0 if np.array_equal(n1, n2) else 3)
        _, st = os.waitpid(pid, 0)
        raise SystemExit(os.waitstatus_to_exitcode(st))
    """
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
