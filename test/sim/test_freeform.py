"""Free-form verification scenes (plates, tilted step gauge, large cylinder) and their metrics."""

import pickle

import numpy as np
import pytest

from iabc_ros.core.geometry import lds_to_workpiece
from iabc_ros.core.sync import synchronise
from iabc_ros.sim.errorfield import NoError, RealisticField
from iabc_ros.sim.freeform import (cylinder_surface_offset, evaluate_freeform, freeform_scenarios, large_cylinder_scenario,
                                   plane_residuals_by_pixel, plate_scenario, tilted_step_scenario)
from iabc_ros.sim.scene import Plate, _artifact_from_description


def test_plate_intersection_is_finite_and_oriented():
    R = np.eye(3)
    p = Plate(np.array([0.0, 0.0, 0.0]), R, (5.0, 3.0))
    O = np.array([[0.0, 0.0, 10.0], [4.9, 2.9, 10.0], [5.1, 0.0, 10.0], [0.0, 0.0, -10.0]])
    D = np.array([[0.0, 0.0, -1.0]] * 3 + [[0.0, 0.0, 1.0]])
    t, n = p.intersect(O, D)
    np.testing.assert_allclose(t[[0, 1, 3]], 10.0)
    assert np.isinf(t[2])
    np.testing.assert_allclose(n[0], [0, 0, 1])
    q = _artifact_from_description(p.describe())
    assert isinstance(q, Plate) and q.half_size == p.half_size


@pytest.mark.parametrize("tx, ty", [(0.0, 0.0), (0.0, 0.6), (-0.3, 0.0)])
def test_plate_scene_features_follow_the_tilt(tx, ty):
    scen, truth = plate_scenario(tx, ty, error_field=NoError(), n_pixels=64, speed=40.0)
    scan, enc, tr = scen.run()
    pp = tr["per_point"]
    assert scan.n_points > 2000
    # tilt about Y shifts alpha along the whole line, tilt about X sets beta
    assert np.median(pp["alpha"]) == pytest.approx(ty, abs=0.02)
    assert np.median(pp["beta"]) == pytest.approx(tx, abs=0.02)
    assert np.ptp(pp["x_s_true"]) > 13.0
    pts = synchronise(scan, enc)
    # without error field the hand-eye-only points lie on the true plane
    P = lds_to_workpiece(pts.x_s, pts.z_s, pts.tool_position, scen.config.hand_eye)
    r = evaluate_freeform(P, pp["p_w_true"], truth)
    assert r["faces"]["plate"]["form_um"] < 2.5          # noise only (1.5 µm)
    assert abs(r["faces"]["plate"]["offset_um"]) < 0.5


def test_plate_with_a_field_and_the_per_pixel_profile():
    f = RealisticField()
    scen, truth = plate_scenario(0.0, 0.0, error_field=f, n_pixels=64, speed=40.0)
    scan, enc, tr = scen.run()
    pts = synchronise(scan, enc)
    P = lds_to_workpiece(pts.x_s, pts.z_s, pts.tool_position, scen.config.hand_eye)
    p0, n0, _ = truth.faces["plate"]
    prof = plane_residuals_by_pixel(P, pts.scan.pixel, p0, n0, n_bins=8, n_pixels=64)
    # measured = true - Δ along the ray: the profile is -Δz (+ the x part), i.e. not flat
    assert np.ptp(prof) > 20.0
    assert np.all(np.isfinite(prof))


def test_step_and_cylinder_scenes_evaluate():
    scen, truth = tilted_step_scenario(0.0, 0.3, error_field=NoError(), n_pixels=64, speed=40.0)
    scan, enc, tr = scen.run()
    pts = synchronise(scan, enc)
    P = lds_to_workpiece(pts.x_s, pts.z_s, pts.tool_position, scen.config.hand_eye)
    r = evaluate_freeform(P, tr["per_point"]["p_w_true"], truth)
    assert set(r["faces"]) == {"upper", "lower"}
    assert abs(r["size_dev_um"]) < 2.0
    for face in r["faces"].values():
        assert face["form_um"] < 2.5 and abs(face["offset_um"]) < 1.0
    scen, truth = large_cylinder_scenario(0.35, error_field=NoError(), n_pixels=64, speed=40.0)
    scan, enc, tr = scen.run()
    pp = tr["per_point"]
    assert np.median(pp["alpha"]) == pytest.approx(0.35, abs=0.03)
    assert np.ptp(pp["beta"]) > 0.5
    pts = synchronise(scan, enc)
    P = lds_to_workpiece(pts.x_s, pts.z_s, pts.tool_position, scen.config.hand_eye)
    r = evaluate_freeform(P, pp["p_w_true"], truth)
    assert r["form_um"] < 2.5 and abs(r["size_dev_um"]) < 20.0
    # the offset from the true surface is well conditioned where the diameter is not
    assert abs(r["surface_offset_um"]) < 1.0


def test_cylinder_surface_offset_of_constructed_points():
    rng = np.random.default_rng(3)
    c, a, R = np.array([1.0, -2.0, 3.0]), np.array([0.2, 0.1, 1.0]), 40.0
    a = a / np.linalg.norm(a)
    u = np.cross(a, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    phi = rng.uniform(-0.35, 0.35, 5000)           # a short arc, as a sweep sees it
    t = rng.uniform(-8.0, 8.0, 5000)
    r = R + 0.004 + rng.normal(0.0, 0.002, 5000)   # 4 µm outside, 2 µm noise
    r[:20] += 0.5                                  # spikes: trimmed
    P = c + np.outer(t, a) + (np.cos(phi) * r)[:, None] * u + (np.sin(phi) * r)[:, None] * v
    assert cylinder_surface_offset(P, c, a, R) == pytest.approx(0.004, abs=2e-4)


def test_scene_list_names_and_pickling():
    sc = freeform_scenarios(0, error_field=NoError())
    names = [s.name for s, _ in sc]
    assert "plate_0" in names and "plate_y+0.6" in names and "plate_x-0.6" in names
    assert "plate_0_z+5" in names and "cylinder_r40_y+0.35" in names
    assert len(names) == len(set(names))
    pickle.loads(pickle.dumps(sc[0][1]))                 # truths (face selectors) pickle
