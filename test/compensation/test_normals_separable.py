"""Normals for Algorithm 2: the separable refit (``refine='separable'``, the compensation's
default) against the 2-D height-field refit and simulator truth."""
import numpy as np
import pytest

from iabc_ros.core.geometry import lds_to_workpiece
from iabc_ros.compensation.normals import laser_emitter_positions, normals_organised

from synth_lds import scan
from test_normals import HE, R, SURFACES, _err_deg, _scan, _sweeps


@pytest.mark.parametrize("name", ["sphere", "cylinder", "plane"])
def test_separable_refit_at_least_as_accurate_as_the_2d_refit(name):
    """refine='separable' (the compensation's default): 1-D geometric fits along the profiles
    and across them (through the points at the same along-profile coordinate), regressed to
    the centre — at least the accuracy of the 2-D height field with noise, every point
    determined, oriented towards the sensor."""
    s, P, V = _scan(name, n_pixels=800, n_prof=120)
    n_all = normals_organised(P, s.profile_index, s.pixel, V, laser_plane_normal=R[:, 1])
    n_sep, info = normals_organised(P, s.profile_index, s.pixel, V, laser_plane_normal=R[:, 1],
                                    refine="separable", return_info=True)
    e_all, e_sep = _err_deg(n_all, s), _err_deg(n_sep, s)
    print(f"\n{name}: 2-D refit med {np.median(e_all):.4f} p95 {np.percentile(e_all, 95):.4f}; "
          f"separable med {np.median(e_sep):.4f} p95 {np.percentile(e_sep, 95):.4f} deg; {info}")
    assert info["n_nan"] == 0 and info["n_separable"] > 0.8 * s.n
    assert np.all(np.einsum("ij,ij->i", n_sep, V - P) > 0)
    assert np.median(e_sep) <= 1.02 * np.median(e_all)
    assert np.percentile(e_sep, 95) <= 1.03 * np.percentile(e_all, 95)


@pytest.mark.parametrize("name, med, p95", [("sphere", 0.002, 0.005), ("plane", 1e-4, 1e-3),
                                            ("cylinder", 0.02, 0.06)])
def test_separable_refit_noise_free_bias(name, med, p95):
    """Noise-free: what is left is the estimator's bias — largest at grazing incidence on the
    4.5 mm cylinder (measured median 0.005°, p95 0.027°; the 2-D refit 0.0000° / 0.003°)."""
    surf, pk = SURFACES[name]
    s = scan(surf, _sweeps(**pk, n_prof=120), HE, n_pixels=800, seed=2, half_width=7.5)
    P = lds_to_workpiece(s.x_s, s.z_s, s.tool_position, HE)
    V = laser_emitter_positions(s.tool_position, HE)
    e = _err_deg(normals_organised(P, s.profile_index, s.pixel, V, refine="separable"), s)
    print(f"{name}: noise-free separable med {np.median(e):.5f} p95 {np.percentile(e, 95):.5f} deg")
    assert np.median(e) < med and np.percentile(e, 95) < p95


def test_separable_across_neighbours_follow_the_surface_at_grazing_incidence():
    """Same-pixel neighbours of the next profiles slide far along the profile at grazing
    incidence; matched at the centre's along-profile coordinate they do not: the |α| > 0.9
    points of the noise-free cylinder stay within 0.05° (same-pixel curves gave 0.28°)."""
    surf, pk = SURFACES["cylinder"]
    s = scan(surf, _sweeps(**pk, n_prof=120), HE, n_pixels=800, seed=2, half_width=7.5)
    P = lds_to_workpiece(s.x_s, s.z_s, s.tool_position, HE)
    V = laser_emitter_positions(s.tool_position, HE)
    e = _err_deg(normals_organised(P, s.profile_index, s.pixel, V, refine="separable"), s)
    steep = np.abs(s.features_true[:, 2]) > 0.9
    assert steep.sum() > 1000 and np.median(e[steep]) < 0.05


def test_separable_handles_gaps_and_ends():
    """Missing pixels and the scan's ends: the separable fits leave the gaps out (weighted by
    their precision); windows without enough support take the 2-D path."""
    s, P, V = _scan("sphere", n_pixels=400)
    rng = np.random.default_rng(3)
    keep = rng.random(s.n) > 0.03                     # 3 % dropouts: ~85 % of windows incomplete
    s = s.subset(keep)
    P, V = P[keep], V[keep]
    n_sep, info = normals_organised(P, s.profile_index, s.pixel, V, laser_plane_normal=R[:, 1],
                                    refine="separable", return_info=True)
    n_all = normals_organised(P, s.profile_index, s.pixel, V, laser_plane_normal=R[:, 1])
    e_sep, e_all = _err_deg(n_sep, s), _err_deg(n_all, s)
    print(f"gaps: separable med {np.median(e_sep):.4f} p99 {np.percentile(e_sep, 99):.4f}, "
          f"2-D med {np.median(e_all):.4f} p99 {np.percentile(e_all, 99):.4f}; {info}")
    assert info["n_nan"] == 0 and 0 < info["n_separable"] < s.n
    assert np.median(e_sep) < 1.05 * np.median(e_all)
    assert np.percentile(e_sep, 99) < 1.15 * np.percentile(e_all, 99)   # measured 1.05x, 1.12x


def test_separable_threads_give_the_same_normals():
    """Row chunks in 2 threads (compensate_points(threads=2), the node's ``threads``): the
    chunks are independent, so the normals are bit-identical to one thread."""
    s, P, V = _scan("sphere", n_pixels=800, n_prof=120)
    n1 = normals_organised(P, s.profile_index, s.pixel, V, laser_plane_normal=R[:, 1],
                           refine="separable")
    n2 = normals_organised(P, s.profile_index, s.pixel, V, laser_plane_normal=R[:, 1],
                           refine="separable", threads=2)
    np.testing.assert_array_equal(n1, n2)
