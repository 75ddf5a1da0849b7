"""``iabc calibrate-axis`` end to end on a simulated bag of the turning table: the new
calibration directory and its rotary_axis section, the input calibration untouched, the
one-line refusals with exit status 2, and the flags from the settings schema."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import yaml
from fixtures_rotary import R, kernel1_calibration

from iabc_ros.app import settings as S
from iabc_ros.calibration.calibfile import load_calibration, save_calibration
from iabc_ros.cli.parser import build_parser, main
from iabc_ros.sim.errorfield import NoError
from iabc_ros.sim.turntable import rotary_scenario, write_rotary_bag


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    d = tmp_path_factory.mktemp("rotary")
    s = rotary_scenario(seed=11, error_field=NoError(), turn=False, n_pixels=64)
    scan, enc, theta, truth = s.run()
    write_rotary_bag(d / "bag", scan, enc, theta, joint="c")
    write_rotary_bag(d / "still", scan, enc, np.full(len(enc), 0.7), joint="c")
    save_calibration(d / "cal", kernel1_calibration())
    return s, d


def _digest(path):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(path.iterdir())}


def test_calibrate_axis_writes_a_new_directory(cell, capsys):
    s, d = cell
    before = _digest(d / "cal")
    rc = main(["-q", "calibrate-axis", str(d / "bag"), "--calibration", str(d / "cal"),
               "--rotary-axis", "c", "--sphere-radius", str(R / 1000), "--out", str(d / "out")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "rotary axis 'c' written to" in text and "3 stations" in text
    assert _digest(d / "cal") == before
    sec = yaml.safe_load((d / "out" / "calibration.yaml").read_text())["rotary_axis"]
    assert sec["joint"] == "c"
    assert np.linalg.norm(np.array(sec["direction"]) - s.table.direction) < 20e-6
    assert np.linalg.norm(np.array(sec["origin_m"]) - s.table.origin / 1000) < 5e-6
    assert sec["source"]["bags"] == [str(d / "bag")]
    assert load_calibration(d / "out").hand_eye.params.tolist() == \
        load_calibration(d / "cal").hand_eye.params.tolist()
    # the output exists now: refused without --overwrite, replaced with it
    args = ["calibrate-axis", str(d / "bag"), "--calibration", str(d / "cal"), "--rotary-axis", "c",
            "--sphere-radius", str(R / 1000), "--out", str(d / "out")]
    assert main(["-q", *args]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["-q", *args, "--overwrite"]) == 0


@pytest.mark.parametrize("extra, bag, message", [
    (["--rotary-axis", "a"], "bag", "rotary joint 'a' is not among the JointState names"),
    (["--rotary-axis", "c"], "still", "is constant"),
    ([], "bag", "--rotary-axis: name the rotary joint"),
])
def test_one_line_refusals(cell, capsys, tmp_path, extra, bag, message):
    s, d = cell
    rc = main(["-q", "calibrate-axis", str(d / bag), "--calibration", str(d / "cal"),
               "--sphere-radius", str(R / 1000), "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("iabc: error: ") and message in err
    assert err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_radius_in_millimetres_is_refused(cell, capsys, tmp_path):
    s, d = cell
    rc = main(["-q", "calibrate-axis", str(d / "bag"), "--calibration", str(d / "cal"),
               "--rotary-axis", "c", "--sphere-radius", "9.9969", "--out", str(tmp_path / "o")])
    assert rc == 2 and "metres" in capsys.readouterr().err


def test_flags_are_the_schemas_options():
    args = build_parser().parse_args(["calibrate-axis", "b", "--calibration", "c",
                                      "--sphere-radius", "0.01", "--out", "o"])
    dests = set(vars(args)) - {"bags", "out", "overwrite", "command", "quiet", "func"}
    assert dests == {o.name for o in S.cli_options("calibrate-axis")}
    for name in dests - {"calibration", "sphere_radius"}:
        d = S.option(name).default
        v = getattr(args, name)
        assert (list(v) == list(d)) if isinstance(d, list) else (v == d or (v != v and d != d))
    assert S.option("rotary_axis").flag == "--rotary-axis"
    assert {o.name for o in S.node_options("calibration")} >= {"rotary_axis"}
    assert {o.name for o in S.node_options("compensation")} >= {"rotary_axis"}
