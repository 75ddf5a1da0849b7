"""Fault tests of the calibration node over DDS (real processes on localhost, issue #7):
SIGKILL in the middle of a capture, restart, and the capture is there (the spool); a
failing calibration leaves the previous one untouched and the node serving; ~/clear
empties the spool."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from test_nodes_support import (  # noqa: F401 - procs is a fixture
    ONE_THREAD,
    RADIUS,
    SOLVE,
    Watch,
    call,
    echo_once,
    iabc_cmd,
    make_bags,
    node_exe,
    procs,
    ros_params,
    set_param,
)

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    return make_bags(tmp_path_factory.mktemp("bags_spool"), verification=False)


def test_sigkill_mid_capture_restart_recovers_the_capture(bags, procs, tmp_path):
    from iabc_ros.io.bag import read_cell_bag
    from iabc_ros.io.spool import read_spool

    scan_ref, enc_ref, _ = read_cell_bag(bags["calibration"])
    out = tmp_path / "out"
    prev = out / "calibration_prev"
    prev.mkdir(parents=True)
    (prev / "calibration.yaml").write_text("schema: 1  # the previous calibration\n")
    os.symlink("calibration_prev", out / "latest")
    spool = out / "spool" / "iabc_calibration.spool"
    cmd = node_exe("calibration_node") + ros_params(sphere_radius=RADIUS,
                                                    output_dir=str(out), **SOLVE)
    node = procs(cmd, "calibration_node", env=ONE_THREAD)
    node.wait_for("ready:")
    assert str(spool) in node.output
    status = Watch(procs, "/iabc_calibration/status")
    assert call("/iabc_calibration/start_capture")["success"]
    # the recorded rate (12.5 s): the node is killed in the middle of it
    player = procs(iabc_cmd("play", str(bags["calibration"])), "play")
    st = status.wait(lambda s: s["profiles"] > 300, timeout=60, what="capturing")
    assert st["spool"]["active"] and st["spool"]["error"] is None
    seen = st["profiles"]
    t_kill = time.monotonic()
    node.p.kill()  # SIGKILL: no handler, no flush, no cleanup
    assert node.wait(10) == -9
    player.kill()

    c = read_spool(spool)
    n, m = len(c.profiles), len(c.encoders)
    assert c.capturing and c.segments == 1 and c.problem is None
    assert seen <= n < scan_ref.n_profiles and m > 0
    print(f"\nkilled with {n} of {scan_ref.n_profiles} profiles and {m} encoder samples "
          f"spooled ({spool.stat().st_size} bytes)")

    # restart: the capture is there (not capturing), exactly the bag's first profiles
    node = procs(cmd, "calibration_node (restarted)", env=ONE_THREAD)
    node.wait_for("ready:")
    assert "recovered the capture" in node.output and "while capturing" in node.output
    mark = status.count()
    st = status.wait(lambda s: s["spool"]["recovered"] is not None, timeout=30,
                     since=mark, what="reporting the recovered capture")
    assert st["profiles"] == n and st["encoder_samples"] == m and not st["capturing"]
    assert st["spool"]["recovered"]["was_capturing"] is True
    print(f"restart to recovered status {time.monotonic() - t_kill:.1f} s")
    saved = call("/iabc_calibration/save_capture", timeout=60)["message"]
    scan_s, enc_s, _ = read_cell_bag(saved)
    first = scan_ref.select_profiles(np.arange(scan_ref.n_profiles) < n)
    for f in ("stamp_ns", "offsets", "x_s", "z_s", "pixel", "height", "width"):
        assert np.array_equal(getattr(scan_s, f), getattr(first, f)), f
    assert np.array_equal(enc_s.stamp_ns, enc_ref.stamp_ns[:m])

    # a calibration that fails (wrong sphere radius): the previous calibration stays,
    # the capture stays (memory and spool), the node serves
    assert set_param("/iabc_calibration", "sphere_radius", 0.0127075)["successful"]
    result = Watch(procs, "/iabc_calibration/result")
    r = call("/iabc_calibration/calibrate")
    assert "started" in r["message"]
    res = result.wait(lambda msg: True, timeout=300, what="a result")
    assert res["success"] is False and res["state"] == "failed" and res["error"], res
    assert os.readlink(out / "latest") == "calibration_prev"
    assert not [p for p in out.iterdir() if p.name.startswith("calibration_2")]
    st = status.wait(lambda s: s["state"] == "failed", timeout=30)
    assert st["profiles"] == n and st["last_error"] == res["error"]
    assert len(read_spool(spool).profiles) == n
    # the node serves: a new job starts at once (and fails, or is cancelled, again)
    assert call("/iabc_calibration/calibrate")["success"] is True
    assert call("/iabc_calibration/cancel", check=False)["returncode"] in (0, 1)

    # ~/clear empties the spool: a second kill recovers nothing
    status.wait(lambda s: not s["job_running"], timeout=120, what="job ended")
    assert call("/iabc_calibration/clear")["success"]
    c = read_spool(spool)
    assert c.empty and c.problem is None
    node.p.kill()
    node.wait(10)
    node = procs(cmd, "calibration_node (third)", env=ONE_THREAD)
    node.wait_for("ready:")
    assert "recovered" not in node.output
    mark = status.count()
    st = status.wait(lambda s: True, timeout=30, since=mark)
    assert st["profiles"] == 0 and st["spool"]["recovered"] is None
    assert node.sigint() == 0, node.output
    assert "Traceback" not in node.output, node.output
