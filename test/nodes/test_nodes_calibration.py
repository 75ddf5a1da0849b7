"""The calibration node over DDS: separate processes (node, ``iabc play``, ``iabc call``,
``iabc echo``) on localhost; the live result equals ``iabc calibrate`` on the same data.

Small simulated bags are written in the test (a 3 × 3-sweep sphere scan, ≈ 70 k points);
IABC runs with the fast preset, 3000 points, one iteration and 2 folds. Every child gets
OMP_NUM_THREADS=1 so that the node and the CLI fit the same models (OpenMP reductions in
HistGradientBoosting depend on the thread count) and the shared machine is not
oversubscribed.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from test_nodes_support import (  # noqa: F401 - procs is a fixture
    ONE_THREAD,
    RADIUS,
    SOLVE,
    ROOT,
    Watch,
    call,
    echo_once,
    iabc_cmd,
    make_bags,
    node_exe,
    offline_calibrate,
    procs,
    ros_params,
    run,
    set_param,
)

pytestmark = pytest.mark.ros

CLI_SOLVE = ["--preset", "fast", "--max-points", "3000", "--max-iterations", "1",
             "--cv-folds", "2", "--seed", "0"]


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    return make_bags(tmp_path_factory.mktemp("bags_cal"), verification=False)


def _bag_counts(path):
    from iabc_ros.io.bag import read_cell_bag

    scan, enc, _ = read_cell_bag(path)
    return scan, enc


def test_capture_calibrate_save_equals_cli(bags, procs, tmp_path, tmp_path_factory):
    """start → play → stop → calibrate (in the background) → ~/hand_eye and ~/result;
    refusals with reasons; capture keeps working during the job; save_capture (mcap)
    re-solves offline to the same hand-eye; SIGINT → exit 0."""
    from iabc_ros.io.bag import read_cell_bag
    from iabc_ros.calibration.calibfile import load_calibration

    scan_ref, enc_ref = _bag_counts(bags["calibration"])
    out = tmp_path_factory.getbasetemp() / "node_calibrations"
    node = procs(node_exe("calibration_node") + ros_params(
        sphere_radius=RADIUS, output_dir=str(out), tool_frame="tool0", sensor_frame="lj",
        **SOLVE), "calibration_node", env=ONE_THREAD)
    node.wait_for("ready:")
    status = Watch(procs, "/iabc_calibration/status")

    r = call("/iabc_calibration/calibrate", check=False)
    assert r["success"] is False and r["returncode"] == 1 and "empty" in r["message"]
    assert call("/iabc_calibration/start_capture")["success"]
    run(iabc_cmd("play", str(bags["calibration"]), "--fast"), timeout=120)
    st = status.wait(lambda s: s["profiles"] == scan_ref.n_profiles
                     and s["encoder_samples"] == len(enc_ref),
                     timeout=60, what="holding every profile and encoder sample")
    assert st["state"] == "capturing" and st["points"] == scan_ref.n_points, st

    r = call("/iabc_calibration/calibrate", check=False)
    assert r["success"] is False and "stop_capture" in r["message"]
    mark = status.count()
    r = call("/iabc_calibration/stop_capture")
    assert "frame_id is 'lds', not sensor_frame 'lj'" in r["message"]  # the bag's frame
    # (while capturing, the synchronisation counts are refreshed every 2 s only)
    st = status.wait(lambda s: not s["capturing"], timeout=30, since=mark)
    assert st["points_synchronised"] == scan_ref.n_points and st["drops"]["outside"] == 0
    t0 = time.monotonic()
    r = call("/iabc_calibration/calibrate")
    assert "started" in r["message"]
    r2 = call("/iabc_calibration/calibrate", check=False)
    assert r2["success"] is False and "already running" in r2["message"]
    # the node keeps serving while the job runs: status, a new capture segment
    status.wait(lambda s: s["state"] == "calibrating", timeout=30, what="calibrating")
    assert call("/iabc_calibration/start_capture")["success"]
    assert call("/iabc_calibration/stop_capture")["success"]

    res = echo_once("/iabc_calibration/result", timeout=600)  # transient local
    t_job = time.monotonic() - t0
    assert res["success"] is True, res
    assert res["state"] == "done" and res["points_synchronised"] == scan_ref.n_points
    assert (out / "latest").resolve().name == res["output_dir"].split("/")[-1]
    summ = res["summary"]
    assert summ["rmse_final_m"] <= summ["rmse_traditional_m"]
    # the joint coverage check on the calibrated points, as `iabc calibrate` runs it: in the
    # result, the calibration.yaml and the node's log (this test's short scan puts the
    # sphere's crown at a fifth of the line's x_s × alpha cells: it warns, with the remedy)
    cov = summ["coverage"]
    assert cov["verdict"] == "warn" and cov["occupied_fraction"]["x_s_alpha"] < 0.8, cov
    assert any(r.startswith("x_s × α") for r in cov["reasons"]), cov
    st = status.wait(lambda s: s["sphere_fit"] is not None and s["state"] == "done",
                     timeout=60, what="showing the sphere fit")
    assert st["state"] == "done" and st["output_dir"] == res["output_dir"]
    assert abs(st["sphere_fit"]["radius_m"] - RADIUS) < 5e-5
    # ~/hand_eye: the new calibration's TF hand-eye (the traditional one) under the frames
    cal_live = load_calibration(res["output_dir"], load_model=False)
    assert {k: cal_live.frames[k] for k in ("tool", "sensor", "tf_hand_eye")} == \
        {"tool": "tool0", "sensor": "lj", "tf_hand_eye": "traditional"}
    assert cal_live.source.extra["coverage"] == cov
    he = echo_once("/iabc_calibration/hand_eye", timeout=30)
    assert (he["header"]["frame_id"], he["child_frame_id"]) == ("tool0", "lj")
    tr, q = he["transform"]["translation"], he["transform"]["rotation"]
    assert np.abs(np.array([tr["x"], tr["y"], tr["z"]])
                  - cal_live.traditional.translation * 1e-3).max() < 1e-15
    assert abs(np.linalg.norm([q["x"], q["y"], q["z"], q["w"]]) - 1) < 1e-12

    saved = call("/iabc_calibration/save_capture", timeout=60)["message"]
    meta = (Path(saved) / "metadata.yaml").read_text()
    assert "storage_identifier: mcap" in meta  # capture_storage's default
    # the saved bag holds the capture: the same data as the played bag
    scan_s, enc_s, _ = read_cell_bag(saved)
    for f in ("stamp_ns", "offsets", "x_s", "z_s", "pixel", "height", "width"):
        assert np.array_equal(getattr(scan_s, f), getattr(scan_ref, f)), f
    assert np.array_equal(enc_s.stamp_ns, enc_ref.stamp_ns)
    np.testing.assert_allclose(enc_s.position, enc_ref.position, rtol=0, atol=1e-9)

    assert node.sigint() == 0, node.output
    assert "coverage of the sphere scan: WARN (joint x_s × α" in node.output, node.output

    # `iabc calibrate` on the saved capture (its implementation, in this process, without
    # the HTML report that the command adds): the same numbers
    t1 = time.monotonic()
    cli_out = tmp_path / "cli"
    offline_calibrate(saved, cli_out, RADIUS, CLI_SOLVE)
    t_cli = time.monotonic() - t1
    live = load_calibration(res["output_dir"])
    off = load_calibration(cli_out)
    for a, b in ((live.hand_eye, off.hand_eye), (live.traditional, off.traditional)):
        assert np.max(np.abs(a.translation - b.translation)) < 1e-3  # 1 µm
        assert np.max(np.abs(a.angles - b.angles)) < 1e-5  # 10 µrad
    assert abs(live.rmse_final - off.rmse_final) < 1e-4
    assert off.source.extra["coverage"]["verdict"] == cov["verdict"]  # the CLI's own check
    print(f"\nnode calibration {t_job:.1f} s, CLI {t_cli:.1f} s; hand-eye difference "
          f"{np.max(np.abs(live.hand_eye.translation - off.hand_eye.translation)) * 1e3:.3g} µm, "
          f"{np.max(np.abs(live.hand_eye.angles - off.hand_eye.angles)) * 1e6:.3g} µrad")


def test_parameters_cancel_best_effort_and_sigint(bags, procs, tmp_path):
    """Bad parameters are refused at set time; the radius must be set before calibrating;
    a best-effort publisher is heard (qos auto); ~/cancel stops a job; SIGINT during a
    job exits 0."""
    t0 = time.monotonic()
    node = procs(node_exe("calibration_node") + ros_params(
        output_dir=str(tmp_path / "out"), preset="fast", max_points=20000, max_iterations=5,
        cv_folds=3), "calibration_node", env=ONE_THREAD)
    node.wait_for("ready:")
    status = Watch(procs, "/iabc_calibration/status")
    result = Watch(procs, "/iabc_calibration/result")
    r = set_param("/iabc_calibration", "sphere_radius", -0.01)
    assert r["successful"] is False and "sphere_radius" in r["reason"]
    r = set_param("/iabc_calibration", "preset", "slow")
    assert r["successful"] is False and "fast, paper" in r["reason"]
    r = set_param("/iabc_calibration", "axis_names", ["x", "x", "z"])
    assert r["successful"] is False

    assert call("/iabc_calibration/start_capture")["success"]
    # best effort has no retransmission: play at twice the recorded rate, not --fast
    run(iabc_cmd("play", str(bags["calibration"]), "--rate", "2", "--best-effort"),
        timeout=120)
    scan_ref, enc_ref = _bag_counts(bags["calibration"])
    st = status.wait(lambda s: s["profiles"] > 0.5 * scan_ref.n_profiles,
                     timeout=60, what="receiving from a best-effort publisher")
    assert st["qos"][0]["switches"] >= 1  # to BEST_EFFORT (and back once idle)
    assert call("/iabc_calibration/stop_capture")["success"]
    r = call("/iabc_calibration/calibrate", check=False)
    assert r["success"] is False and "sphere_radius" in r["message"]
    assert set_param("/iabc_calibration", "sphere_radius", RADIUS)["successful"]

    assert call("/iabc_calibration/cancel", check=False)["success"] is False  # nothing runs
    assert call("/iabc_calibration/calibrate")["success"]
    status.wait(lambda s: s["state"] == "calibrating" and s["progress"]["stage"] not in
                ("", "starting", "synchronise"), timeout=120, what="past synchronisation")
    t1 = time.monotonic()
    assert call("/iabc_calibration/cancel")["success"]
    res = result.wait(lambda m: True, timeout=120, what="a result")
    t_cancel = time.monotonic() - t1
    assert res["success"] is False and res["state"] == "cancelled", res
    st = status.wait(lambda s: s["state"] == "cancelled", timeout=30)
    assert st["job_running"] is False

    # SIGINT while a job runs: the job is cancelled, the node exits 0
    assert call("/iabc_calibration/calibrate")["success"]
    time.sleep(1.0)
    t2 = time.monotonic()
    assert node.sigint(timeout=60) == 0, node.output
    assert "Traceback" not in node.output, node.output
    print(f"\ncancel -> result {t_cancel:.1f} s, SIGINT during a job -> exit "
          f"{time.monotonic() - t2:.1f} s, test {time.monotonic() - t0:.1f} s")


BUNDLED = ROOT / "bags" / "calibration"


@pytest.mark.skipif(not (BUNDLED / "metadata.yaml").exists(), reason="bags/ not generated")
def test_bundled_calibration_bag_capture(procs, tmp_path):
    """The bundled sphere scan (2976 profiles, 207 k points, 10 k encoder samples) played
    as fast as the node takes it: the capture holds exactly the bag's data (saved and
    read back), and synchronises like the offline path."""
    from iabc_ros.io.bag import read_cell_bag
    from iabc_ros.app.inputs import load_cell_points

    scan_ref, enc_ref, _ = read_cell_bag(BUNDLED)
    pts_ref, _ = load_cell_points(BUNDLED)
    node = procs(node_exe("calibration_node") + ros_params(
        sphere_radius=RADIUS, output_dir=str(tmp_path / "out")), "calibration_node")
    node.wait_for("ready:")
    status = Watch(procs, "/iabc_calibration/status")
    assert call("/iabc_calibration/start_capture")["success"]
    t0 = time.monotonic()
    run(iabc_cmd("play", str(BUNDLED), "--fast"), timeout=300)
    st = status.wait(lambda s: s["profiles"] == scan_ref.n_profiles
                     and s["encoder_samples"] == len(enc_ref), timeout=120,
                     what="holding the whole bag")
    t_play = time.monotonic() - t0
    mark = status.count()
    assert call("/iabc_calibration/stop_capture")["success"]
    st = status.wait(lambda s: not s["capturing"], timeout=30, since=mark)
    assert st["points"] == scan_ref.n_points
    assert st["points_synchronised"] == pts_ref.n_points
    assert st["drops"]["outside"] == pts_ref.n_outside and st["drops"]["gap"] == pts_ref.n_gap
    saved = call("/iabc_calibration/save_capture", timeout=120)["message"]
    scan_s, enc_s, _ = read_cell_bag(saved)
    for f in ("stamp_ns", "offsets", "x_s", "z_s", "pixel", "height", "width"):
        assert np.array_equal(getattr(scan_s, f), getattr(scan_ref, f)), f
    assert np.array_equal(enc_s.stamp_ns, enc_ref.stamp_ns)
    np.testing.assert_allclose(enc_s.position, enc_ref.position, rtol=0, atol=1e-9)
    assert node.sigint() == 0, node.output
    print(f"\nbundled bag: {scan_ref.n_profiles + len(enc_ref)} messages captured in "
          f"{t_play:.1f} s (--fast)")
