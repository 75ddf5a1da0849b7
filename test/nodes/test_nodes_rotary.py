"""The compensation node with a rotary calibration over DDS (separate processes): the table
angle comes with the axes in the JointState, and the clouds the node publishes for a played
rotary bag equal the offline compensation into the turning workpiece frame W."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from test_nodes_compensation import assert_same_clouds, collect
from test_nodes_tf import tf2_msgs_available
from test_nodes_support import (  # noqa: F401 - procs is a fixture
    Watch,
    echo_once,
    iabc_cmd,
    load_collected,
    node_exe,
    procs,
    ros_params,
    run,
    shared_calibration,
)

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def rotary_case(tmp_path_factory):
    """(rotary bag, calibration directory with a rotary_axis section, the scenario)."""
    from iabc_ros.sim.errorfield import DefaultField
    from iabc_ros.sim.turntable import rotary_scenario, write_rotary_bag

    base = tmp_path_factory.mktemp("rotary_node")
    s = rotary_scenario(seed=4, error_field=DefaultField(), station_angles=(0.0, 2.5))
    scan, enc, theta, _ = s.run()
    bag = write_rotary_bag(base / "bag", scan, enc, theta, joint="table_c")
    cal = base / "calibration"
    shutil.copytree(shared_calibration(tmp_path_factory), cal)
    doc = yaml.safe_load((cal / "calibration.yaml").read_text())
    doc["rotary_axis"] = {"joint": "table_c", "direction": [float(v) for v in s.table.direction],
                          "origin_m": [float(v) * 1e-3 for v in s.table.origin]}
    (cal / "calibration.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return bag, cal, s


def offline_turning(bag: Path, cal: Path):
    from threadpoolctl import threadpool_limits

    from iabc_ros.app.inputs import load_cell_points
    from iabc_ros.app.rotary import compensate_cell_points_turning, load_rotary_axis, rotary_for_points
    from iabc_ros.calibration.calibfile import load_calibration
    from iabc_ros.io.cloud import output_clouds
    from iabc_ros.io.rotary import read_rotary_track

    c = load_calibration(cal)
    axis = load_rotary_axis(cal)
    pts, _ = load_cell_points([bag], time_offset_s=c.time_offset_s)
    pts, th, dropped = rotary_for_points(pts, read_rotary_track(bag, axis.joint),
                                         time_offset_s=c.time_offset_s)
    assert dropped == 0
    with threadpool_limits(limits=1):
        P = compensate_cell_points_turning(pts, th, c, axis)
    return list(output_clouds(pts.scan, P)), P


def test_live_clouds_in_the_turning_frame(rotary_case, procs, tmp_path):
    bag, cal, s = rotary_case
    ref, P = offline_turning(bag, cal)
    node = procs(node_exe("compensation_node") + ros_params(calibration=str(cal), max_latency=0.0),
                 "compensation_node", env={"OMP_NUM_THREADS": "1"})
    node.wait_for("ready:")
    assert any("rotary joint 'table_c'" in ln for ln in node.lines), node.output
    status = Watch(procs, "/iabc_compensation/status")
    coll = collect(procs, tmp_path / "live.npz", "collector", expect=len(ref))
    has_tf = tf2_msgs_available()
    if has_tf:  # base -> workpiece turns: on /tf with the clouds, not on /tf_static
        tf_echo = procs(iabc_cmd("echo", "/tf", "--once", "--timeout", "120"), "tf echo")
        time.sleep(5.0)  # the echo starts, finds the node's /tf publisher, subscribes
    run(iabc_cmd("play", str(bag), "--fast"), timeout=120)
    assert coll.wait(240) == 0, coll.output
    live = load_collected(tmp_path / "live.npz")
    assert len(live) == len(ref)
    # within a micrometre everywhere, to 2 float32 ulps nearly everywhere (the angle blocks
    # of the normals start elsewhere in a stream block: test/live/test_stream_rotary.py)
    assert_same_clouds(live, ref, strict_fraction=0.95, max_m=1e-6)
    # ... and equal to what `iabc compensate` writes for the bag
    from iabc_ros.io.bag import read_points_bag

    off_bag = tmp_path / "offline"
    run(iabc_cmd("--quiet", "compensate", str(bag), "--calibration", str(cal), "--out",
                 str(off_bag)), timeout=300, env={"OMP_NUM_THREADS": "1"})
    cli = [(st, h, w, xyz.astype(np.float32)) for st, h, w, xyz in read_points_bag(off_bag)]
    assert_same_clouds(live, cli, strict_fraction=0.95, max_m=1e-6)
    st = status.wait(lambda x: x["published"] == len(ref), timeout=30, what="published all")
    assert st["errors"] == 0 and st["rejected"]["messages"] == 0, st
    if has_tf:
        from iabc_ros.core.geometry import quaternion_xyzw_to_matrix
        from iabc_ros.core.rotary import axis_rotation
        from iabc_ros.io.rotary import read_rotary_track, rotary_at_profiles

        assert tf_echo.wait(150) == 0, tf_echo.output
        tfs = json.loads(tf_echo.lines[-1])["transforms"]
        track = read_rotary_track(bag, "table_c")
        for t in tfs:
            assert (t["header"]["frame_id"], t["child_frame_id"]) == ("base", "workpiece")
            stamp = t["header"]["stamp"]["sec"] * 10**9 + t["header"]["stamp"]["nanosec"]
            theta = rotary_at_profiles(np.array([stamp]), track)[0][0]
            tr, q = t["transform"]["translation"], t["transform"]["rotation"]
            assert np.allclose([tr["x"], tr["y"], tr["z"]], s.table.origin * 1e-3, atol=1e-12)
            R = quaternion_xyzw_to_matrix(np.array([q["x"], q["y"], q["z"], q["w"]]))
            assert np.abs(R - axis_rotation(s.table.direction, theta)).max() < 1e-9
        static = echo_once("/tf_static", timeout=30)["transforms"]
        assert [t["child_frame_id"] for t in static] == ["lds"]
    # the points are in W: the sphere lies still there while the table turns under it
    pw = P[np.all(np.isfinite(P), axis=1)]
    assert np.linalg.norm(np.median(pw, axis=0) - s.sphere_center_w) < 10.0  # mm, on the sphere
    assert node.sigint() == 0, node.output
    assert "Traceback" not in node.output, node.output


def test_a_joint_state_without_the_rotary_joint_is_refused(rotary_case, procs, tmp_path):
    """A 3-axis bag under a rotary calibration: every encoder sample is refused with the
    joint named, nothing is published, the node keeps running."""
    _bag, cal, _s = rotary_case
    from test_nodes_support import make_bags

    plain = make_bags(tmp_path / "bags", calibration=False)["verify"]
    node = procs(node_exe("compensation_node") + ros_params(calibration=str(cal)),
                 "compensation_node")
    node.wait_for("ready:")
    status = Watch(procs, "/iabc_compensation/status")
    run(iabc_cmd("play", str(plain), "--fast"), timeout=120)
    st = status.wait(lambda x: x["rejected"]["encoder_samples"] > 0, timeout=60,
                     what="refusing the encoder samples")
    assert "table_c" in (st.get("last_error") or ""), st
    assert st["published"] == 0
    assert node.sigint() == 0, node.output


def test_calibrate_axis_service(procs, tmp_path):
    """The calibration node's ~/calibrate_axis on sphere stations captured live: the axis of
    the simulator's table (no error field) within 20 µrad and 5 µm, from the hand-eye in
    <output_dir>/latest; the new directory becomes latest and names the joint; the
    refusals say what to do."""
    import os

    from fixtures_rotary import R, kernel1_calibration

    from iabc_ros.app.rotary import load_rotary_axis
    from iabc_ros.calibration.calibfile import save_calibration
    from iabc_ros.sim.errorfield import NoError
    from iabc_ros.sim.turntable import rotary_scenario, write_rotary_bag
    from test_nodes_support import call, echo_once, set_param

    s = rotary_scenario(seed=7, error_field=NoError(), turn=False,
                        station_angles=(0.4, 1.9, 3.5, 5.0))
    scan, enc, theta, _ = s.run()
    bag = write_rotary_bag(tmp_path / "stations", scan, enc, theta, joint="c")
    out = tmp_path / "cals"
    out.mkdir()
    save_calibration(out / "calibration_hand_eye", kernel1_calibration())
    os.symlink("calibration_hand_eye", out / "latest")

    node = procs(node_exe("calibration_node") + ros_params(sphere_radius=R * 1e-3,
                                                           output_dir=str(out)),
                 "calibration_node", env={"OMP_NUM_THREADS": "1"})
    node.wait_for("ready:")
    status = Watch(procs, "/iabc_calibration/status")
    assert call("/iabc_calibration/start_capture")["success"]
    run(iabc_cmd("play", str(bag), "--fast"), timeout=120)
    status.wait(lambda x: x["profiles"] == scan.n_profiles, timeout=60, what="every profile")
    assert call("/iabc_calibration/stop_capture")["success"]
    r = call("/iabc_calibration/calibrate_axis", check=False)
    assert r["success"] is False and "rotary_axis is not set" in r["message"], r
    # the joint named after the capture: its samples were not kept, so capture again
    assert set_param("/iabc_calibration", "rotary_axis", "c")["successful"]
    r = call("/iabc_calibration/calibrate_axis", check=False)
    assert r["success"] is False and "no sample of the rotary joint 'c'" in r["message"], r
    assert call("/iabc_calibration/clear")["success"]
    mark = status.count()
    assert call("/iabc_calibration/start_capture")["success"]
    run(iabc_cmd("play", str(bag), "--fast"), timeout=120)
    st = status.wait(lambda x: x["profiles"] == scan.n_profiles and x["rotary"] is not None,
                     timeout=60, what="every profile", since=mark)
    assert st["rotary"]["joint"] == "c" and st["rotary"]["samples"] > 0.9 * len(enc), st
    assert call("/iabc_calibration/stop_capture")["success"]
    r = call("/iabc_calibration/calibrate_axis")
    assert "axis calibration started" in r["message"], r
    res = echo_once("/iabc_calibration/result", timeout=300)
    assert res["success"] is True and res["job"] == "calibrate_axis", res
    assert res["summary"]["n_stations"] == 4
    new = Path(res["output_dir"])
    assert (out / "latest").resolve() == new.resolve()
    axis = load_rotary_axis(new)
    assert axis.joint == "c"
    assert np.linalg.norm(axis.direction - s.table.direction) < 20e-6
    assert np.linalg.norm(axis.origin - s.table.origin) < 0.005
    # the hand-eye directory it was measured with is untouched
    assert load_rotary_axis(out / "calibration_hand_eye") is None
    assert node.sigint() == 0, node.output
    assert "Traceback" not in node.output, node.output


def test_rotary_transform_maps_workpiece_points_into_base():
    """The TF base -> workpiece of a table angle: p_base = R p_workpiece + t, the inverse of
    core.rotary's P_W = Rot(u, θ)ᵀ (P_B − a) (checked on points, with scipy's quaternion)."""
    from scipy.spatial.transform import Rotation

    from iabc_ros.core.rotary import RotaryAxis
    from iabc_ros.nodes.frames import rotary_transform

    u, a = np.array([0.01, -0.02, 1.0]), np.array([120.0, -35.0, -60.0])
    axis = RotaryAxis("c", u, a)
    P_B = np.random.default_rng(0).normal(0.0, 50.0, (20, 3))
    for theta in (0.0, 0.7, -2.5, 4.0):
        t = rotary_transform(u, a, theta, "base", "workpiece")
        assert (t.parent, t.child) == ("base", "workpiece")
        P_W = axis.to_workpiece(P_B, np.full(20, theta))
        R = Rotation.from_quat(t.quaternion_xyzw).as_matrix()
        back = P_W * 1e-3 @ R.T + np.asarray(t.translation_m)
        assert np.abs(back - P_B * 1e-3).max() < 1e-12
