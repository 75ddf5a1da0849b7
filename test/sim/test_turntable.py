"""The simulator's turning table (sim.turntable): the scanner with a still table is
simulate_scan, the true points stay on the sphere fixed in W while the table turns, the
motion holds at the stations and turns at constant speed in the recorded turn, and the
written bag carries the rotary joint."""

from __future__ import annotations

import numpy as np
import pytest

from iabc_ros.core.rotary import RotaryAxis
from iabc_ros.io.bag import read_cell_bag
from iabc_ros.io.rotary import read_rotary_track
from iabc_ros.sim import calibration_scenario
from iabc_ros.sim.errorfield import NoError
from iabc_ros.sim.scanner import simulate_scan
from iabc_ros.sim.turntable import (
    TableMotion,
    rotary_scenario,
    simulate_turntable,
    write_rotary_bag,
)


@pytest.fixture(scope="module")
def scenario():
    s = rotary_scenario(seed=4, error_field=NoError())
    return s, s.run()


def test_still_table_at_origin_is_simulate_scan():
    sc = calibration_scenario(seed=3, n_layers=(2, 2))
    scan_a, enc_a, truth_a = simulate_scan(sc.scene, sc.path, sc.config)
    motion = TableMotion(0.0).hold(sc.path.duration)
    scan_b, enc_b, theta, truth_b = simulate_turntable(sc.scene, sc.path, motion,
                                                       RotaryAxis("c", [0, 0, 1], [0, 0, 0]),
                                                       sc.config)
    for f in ("stamp_ns", "offsets", "x_s", "z_s", "pixel", "height", "width"):
        assert np.array_equal(getattr(scan_a, f), getattr(scan_b, f)), f
    assert np.array_equal(enc_a.stamp_ns, enc_b.stamp_ns)
    assert np.array_equal(enc_a.position, enc_b.position)
    assert np.array_equal(theta, np.zeros(len(enc_b)))
    assert np.array_equal(truth_a["per_point"]["p_w_true"], truth_b["per_point"]["p_w_true"])


def test_true_points_lie_on_the_sphere_fixed_in_w(scenario):
    s, (scan, enc, theta, truth) = scenario
    assert s.table.origin.tolist() != [0, 0, 0] and abs(s.table.direction[2]) < 1.0 - 1e-6
    pw = truth["per_point"]["p_workpiece_true"]
    d = np.linalg.norm(pw - s.sphere_center_w, axis=1) - s.sphere_radius
    assert np.abs(d).max() < 1e-9
    assert abs(s.sphere_center_w @ s.table.direction) < 1e-12   # a is the foot of the centre
    # in B the sphere is where the table has carried it at each profile's angle
    prof = scan.profile_index()
    pb = truth["per_point"]["p_w_true"]
    centre_b = s.table.to_base(np.tile(s.sphere_center_w, (len(prof), 1)),
                               truth["per_profile"]["theta"][prof])
    assert np.abs(np.linalg.norm(pb - centre_b, axis=1) - s.sphere_radius).max() < 1e-9
    # and the measured points (no error field) agree with the truth to the noise
    he = truth["hand_eye"]
    R = he.rotation
    pm = (truth["per_profile"]["tool_position"][prof] + he.translation
          + np.outer(scan.x_s, R[:, 0]) + np.outer(scan.z_s, R[:, 2]))
    err = np.linalg.norm(pm - pb, axis=1)
    assert np.median(err) < 0.005


def test_stations_hold_and_the_turn_cruises(scenario):
    s, (scan, enc, theta, truth) = scenario
    th = truth["per_profile"]["theta"]
    for k, ang in enumerate(s.station_angles):
        m = s.window_mask(truth, f"station_{k}")
        assert m.sum() > 300 and np.all(th[m] == ang)
    for j in (0, 1):
        m = s.window_mask(truth, f"turn_{j}")
        assert m.sum() > 150
        t = (truth["per_profile"]["exposure_ns"][m] - truth["start_ns"]) * 1e-9
        w = np.diff(th[m]) / np.diff(t)
        assert np.allclose(w, w[0], rtol=1e-6) and abs(w[0]) == pytest.approx(0.5, rel=1e-6)
        assert np.sign(w[0]) == (1 if j == 0 else -1)
        n = np.diff(scan.offsets)[m]
        assert n.sum() > 5000   # the turn carries the sphere through the laser plane
    # the motion is C1: no jump of angle or speed anywhere
    tt = np.linspace(0, s.motion.duration, 200001)
    a = s.motion.angle(tt)
    v = np.diff(a) / np.diff(tt)
    assert np.abs(np.diff(v)).max() < 1e-3


def test_the_bag_carries_the_rotary_joint(scenario, tmp_path):
    s, (scan, enc, theta, truth) = scenario
    bag = write_rotary_bag(tmp_path / "rot", scan, enc, theta, joint="c", storage="mcap")
    scan2, enc2, report = read_cell_bag(bag)
    assert np.array_equal(scan2.stamp_ns, scan.stamp_ns)
    assert np.allclose(scan2.x_s, scan.x_s, atol=1e-4)   # float32 metres
    assert np.allclose(enc2.position, enc.position, atol=1e-12)
    tr = read_rotary_track(bag, "c")
    assert np.array_equal(tr.stamp_ns, enc.stamp_ns)
    assert np.array_equal(tr.theta, theta)
    with pytest.raises(Exception, match="exists"):
        write_rotary_bag(tmp_path / "rot", scan, enc, theta)
