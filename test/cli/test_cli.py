"""The `iabc` command: bad input ends with a one-line reason, exit 2, nothing half-written."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from rosbags.rosbag2 import Writer
from rosbags.typesys import Stores, get_typestore

from iabc_ros.io.bag import write_cell_bag
from iabc_ros.cli.parser import build_parser, main
from iabc_ros.sim.errorfield import NoError
from iabc_ros.sim.scenarios import calibration_scenario, verification_scenarios

R_CAL = "0.0099969"


@pytest.fixture(scope="module")
def small_cal(tmp_path_factory):
    """A small clean calibration scan (2 x 2 arcs) written as a bag."""
    d = tmp_path_factory.mktemp("cal")
    scan, enc, truth = calibration_scenario(seed=5, n_layers=(2, 2), error_field=NoError()).run()
    bag = write_cell_bag(d / "cal", scan, enc, storage="mcap")
    return bag, scan, enc, truth


def _run(capsys, argv):
    code = main(["-q", *map(str, argv)])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _assert_one_line_error(code, err, pattern):
    assert code == 2
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1, err
    assert lines[0].startswith("iabc: error: ")
    import re

    assert re.search(pattern, lines[0]), lines[0]


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("calibrate", "compensate", "verify", "simulate", "report", "demo"):
        assert cmd in out
    assert "metres" in out


def test_calibrate_missing_bag(tmp_path, capsys):
    out = tmp_path / "calib"
    code, _, err = _run(capsys, ["calibrate", tmp_path / "nope", "--sphere-radius", R_CAL, "--out", out])
    _assert_one_line_error(code, err, "does not exist")
    assert not out.exists()


def test_calibrate_empty_bag(tmp_path, capsys):
    ts = get_typestore(Stores.ROS2_JAZZY)
    bag = tmp_path / "empty"
    with Writer(bag, version=9) as w:
        w.add_connection("/lds/profile", "sensor_msgs/msg/PointCloud2", typestore=ts)
        w.add_connection("/axes/joint_states", "sensor_msgs/msg/JointState", typestore=ts)
    out = tmp_path / "calib"
    code, _, err = _run(capsys, ["calibrate", bag, "--sphere-radius", R_CAL, "--out", out])
    _assert_one_line_error(code, err, "(?i)no messages|empty|no valid")
    assert not out.exists()


def test_calibrate_missing_topic(small_cal, tmp_path, capsys):
    bag = small_cal[0]
    out = tmp_path / "calib"
    code, _, err = _run(capsys, ["calibrate", bag, "--sphere-radius", R_CAL, "--out", out,
                                 "--profile-topic", "/camera/points"])
    _assert_one_line_error(code, err, "/camera/points")
    assert not out.exists()


def test_calibrate_millimetres_on_metre_topic(small_cal, tmp_path, capsys):
    _, scan, enc, _ = small_cal
    mm_scan = dataclasses.replace(scan, x_s=scan.x_s * 1000, z_s=scan.z_s * 1000)
    bag = write_cell_bag(tmp_path / "mm", mm_scan, enc, storage="sqlite3")
    out = tmp_path / "calib"
    code, _, err = _run(capsys, ["calibrate", bag, "--sphere-radius", R_CAL, "--out", out])
    _assert_one_line_error(code, err, "millimetres")
    assert not out.exists()


def test_calibrate_radius_in_millimetres_is_refused(small_cal, tmp_path, capsys):
    out = tmp_path / "calib"
    code, _, err = _run(capsys, ["calibrate", small_cal[0], "--sphere-radius", "9.9969", "--out", out])
    _assert_one_line_error(code, err, "metres")
    assert not out.exists()


def test_calibrate_wrong_radius(small_cal, tmp_path, capsys):
    out = tmp_path / "calib"
    code, _, err = _run(capsys, ["calibrate", small_cal[0], "--sphere-radius", "0.0127075", "--out", out])
    _assert_one_line_error(code, err, "(?i)radius")
    assert not out.exists()


def test_calibrate_too_few_points(small_cal, tmp_path, capsys):
    _, scan, enc, _ = small_cal
    tiny = scan.select_profiles(np.arange(scan.n_profiles) < 3)
    bag = write_cell_bag(tmp_path / "tiny", tiny, enc, storage="mcap")
    out = tmp_path / "calib"
    code, _, err = _run(capsys, ["calibrate", bag, "--sphere-radius", R_CAL, "--out", out])
    _assert_one_line_error(code, err, "(?i)points|excite")
    assert not out.exists()


def test_calibrate_without_sphere_in_view(tmp_path, capsys):
    scen = [s for s in verification_scenarios(seed=1) if s.name == "step_gauge_pos1"][0]
    scan, enc, _ = scen.run()
    bag = write_cell_bag(tmp_path / "step", scan, enc, storage="mcap")
    out = tmp_path / "calib"
    code, _, err = _run(capsys, ["calibrate", bag, "--sphere-radius", R_CAL, "--out", out])
    _assert_one_line_error(code, err, "(?i)sphere|excite|radius")
    assert not out.exists()


def test_calibrate_existing_output_is_not_overwritten(small_cal, tmp_path, capsys):
    out = tmp_path / "calib"
    out.mkdir()
    (out / "keep.txt").write_text("previous calibration")
    code, _, err = _run(capsys, ["calibrate", small_cal[0], "--sphere-radius", R_CAL, "--out", out])
    _assert_one_line_error(code, err, "exists")
    assert (out / "keep.txt").read_text() == "previous calibration"


def test_verify_bad_artifact_and_missing_calibration(small_cal, tmp_path, capsys):
    code, _, err = _run(capsys, ["verify", small_cal[0], "--calibration", tmp_path / "none",
                                 "--artifact", "sphere:12.7"])
    _assert_one_line_error(code, err, "millimetres")
    code, _, err = _run(capsys, ["verify", small_cal[0], "--calibration", tmp_path / "none",
                                 "--artifact", "sphere:0.0127075"])
    _assert_one_line_error(code, err, "(?i)calibration|not found|missing|no such")
