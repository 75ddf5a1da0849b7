"""``iabc export CAL --format urdf|static-tf|yaml``: the transforms of a calibration written
by save_calibration, read back the way URDF, static_transform_publisher and YAML readers
read them."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import yaml

from iabc_ros.calibration.calibfile import (
    Calibration,
    load_calibration,
    save_calibration,
)
from iabc_ros.cli.parser import main
from iabc_ros.core.geometry import (
    euler_xyz_to_matrix,
    quaternion_xyzw_to_matrix,
    rpy_to_matrix,
)
from iabc_ros.core.types import HandEye

FINAL = HandEye(np.array([2.3456, -1.2345, -130.0012]), np.array([0.1, 0.2, 0.3]))
TRAD = HandEye(np.array([2.3401, -1.2299, -129.9987]), np.array([0.1012, 0.1991, 0.3007]))
FRAMES = {"base": "cell_base", "tool": "tool0", "sensor": "lj", "workpiece": "part"}


@pytest.fixture(scope="module")
def cal(tmp_path_factory):
    c = Calibration(hand_eye=FINAL, traditional=TRAD, sphere_radius=9.9969,
                    sphere_center=np.array([1.0, 2.0, 3.0]), frames=dict(FRAMES))
    return save_calibration(tmp_path_factory.mktemp("export") / "cal", c)


def _export(cal, capsys, *args):
    assert main(["export", str(cal), *args]) == 0
    return capsys.readouterr().out


def test_calibration_yaml_records_frames_and_the_tf_hand_eye(cal):
    doc = yaml.safe_load((cal / "calibration.yaml").read_text())
    assert doc["frames"] == {**FRAMES, "tf_hand_eye": "traditional"}
    assert load_calibration(cal, load_model=False).frames["tool"] == "tool0"


@pytest.mark.parametrize("which, he", [(None, TRAD), ("final", FINAL)])
def test_urdf_joint_has_the_rotation_as_urdf_rpy(cal, capsys, which, he):
    out = _export(cal, capsys, "--format", "urdf", *(["--hand-eye", which] if which else []))
    robot = ET.fromstring(f"<robot>{out}</robot>")  # comments + links + joints
    joints = {j.get("name"): j for j in robot.findall("joint")}
    assert set(joints) == {"tool0_to_lj", "cell_base_to_part"}
    assert {link.get("name") for link in robot.findall("link")} == {"lj", "part"}
    j = joints["tool0_to_lj"]
    assert j.get("type") == "fixed"
    assert (j.find("parent").get("link"), j.find("child").get("link")) == ("tool0", "lj")
    o = j.find("origin")
    xyz = [float(v) for v in o.get("xyz").split()]
    rpy = [float(v) for v in o.get("rpy").split()]
    assert xyz == [float(v) for v in he.translation * 1e-3]  # shortest round-trip floats
    R = euler_xyz_to_matrix(he.angles)
    assert np.abs(rpy_to_matrix(rpy) - R).max() < 1e-12  # what a URDF parser builds
    assert not np.allclose(rpy, he.angles, atol=1e-3)  # not the XYZ Euler angles copied
    b = joints["cell_base_to_part"].find("origin")
    assert b.get("xyz") == "0.0 0.0 0.0" and b.get("rpy") == "0.0 0.0 0.0"
    assert "not rpy" in out and ("uncompensated" if which is None else "error model") in out


def test_static_transform_publisher_command_lines(cal, capsys):
    out = _export(cal, capsys, "--format", "static-tf")
    cmds = [ln for ln in out.splitlines() if not ln.startswith("#")]
    assert len(cmds) == 2
    for cmd in cmds:
        assert cmd.startswith("ros2 run tf2_ros static_transform_publisher --x ")
    words = cmds[0].split()[4:]
    flags = dict(zip(words[::2], words[1::2]))
    assert set(flags) == {"--x", "--y", "--z", "--qx", "--qy", "--qz", "--qw", "--frame-id",
                          "--child-frame-id"}  # the Jazzy named flags, no positional form
    assert (flags["--frame-id"], flags["--child-frame-id"]) == ("tool0", "lj")
    q = np.array([float(flags[k]) for k in ("--qx", "--qy", "--qz", "--qw")])
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and q[3] > 0
    assert np.abs(quaternion_xyzw_to_matrix(q) - euler_xyz_to_matrix(TRAD.angles)).max() < 1e-12
    assert [float(flags[k]) for k in ("--x", "--y", "--z")] == list(TRAD.translation * 1e-3)
    assert "--frame-id cell_base --child-frame-id part" in cmds[1]


def test_plain_yaml_and_frame_overrides(cal, capsys, tmp_path):
    out = tmp_path / "tf.yaml"
    assert main(["export", str(cal), "--format", "yaml", "--tool-frame", "flange",
                 "--out", str(out)]) == 0
    assert capsys.readouterr().out == ""
    doc = yaml.safe_load(out.read_text())
    assert doc["hand_eye"] == "traditional"
    t0, t1 = doc["transforms"]
    assert (t0["parent_frame"], t0["child_frame"]) == ("flange", "lj")
    m = np.array(t0["matrix_m"])
    R = euler_xyz_to_matrix(TRAD.angles)
    assert np.abs(m[:3, :3] - R).max() < 1e-12 and np.allclose(m[:3, 3], TRAD.translation * 1e-3)
    assert np.allclose(t0["euler_xyz_rad"], TRAD.angles, atol=1e-12)
    assert np.abs(rpy_to_matrix(t0["urdf_rpy_rad"]) - R).max() < 1e-12
    assert np.abs(quaternion_xyzw_to_matrix(t0["quaternion_xyzw"]) - R).max() < 1e-12
    assert (t1["parent_frame"], t1["child_frame"]) == ("cell_base", "part")
    assert t1["translation_m"] == [0.0, 0.0, 0.0] and t1["quaternion_xyzw"] == [0, 0, 0, 1]
    assert math.isclose(np.linalg.norm(t0["quaternion_xyzw"]), 1.0, rel_tol=0, abs_tol=1e-12)


def test_bad_input_is_one_line_exit_2(tmp_path, capsys):
    assert main(["export", str(tmp_path / "nope"), "--format", "urdf"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("iabc: error: ") and "\n" not in err
    with pytest.raises(SystemExit):
        main(["export", str(tmp_path), "--format", "sdf"])
