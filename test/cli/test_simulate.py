"""``iabc simulate``: the arguments and the handler."""

import argparse

import numpy as np
import pytest

from iabc_ros.cli.parser import add_simulate_arguments
from iabc_ros.cli.simulate import cmd_simulate as run_simulate
from iabc_ros.sim import SimulationError, load_truth


def test_cli_hook(tmp_path, capsys):
    pytest.importorskip("iabc_ros.io.bag")
    p = add_simulate_arguments(argparse.ArgumentParser(prog="iabc simulate"))
    args = p.parse_args([str(tmp_path / "out"), "--seed", "3", "--scenarios", "step_gauge_pos1",
                         "--error-field", "none", "--noise", "2e-6", "--profile-rate", "250",
                         "--encoder-rate", "800", "--storage", "sqlite3", "--latency", "0.001"])
    assert run_simulate(args) == 0
    out = capsys.readouterr().out
    assert "step_gauge_pos1" in out and "truth" in out
    t = load_truth(tmp_path / "out")
    s = t["scenarios"][0]
    assert s["storage"] == "sqlite3" and s["error_field"]["kind"] == "none"
    assert s["sensor"]["noise_z_m"] == pytest.approx(2e-6)
    assert s["sensor"]["profile_rate_hz"] == 250 and s["sensor"]["encoder_rate_hz"] == 800
    assert s["sensor"]["stamp_latency_s"] == pytest.approx(0.001)
    from iabc_ros.cli.simulate import _scenarios_from_args

    sc = _scenarios_from_args(p.parse_args([str(tmp_path / "z"), "--scenarios", "calibration",
                                            "--paper-path", "--unidirectional"]))
    assert sc[0].path.n_sweeps == 100 and sc[0].path.meta["x_span_m"] == pytest.approx(0.030)
    assert sc[0].path.meta["unidirectional"] is True
    sc = _scenarios_from_args(p.parse_args([str(tmp_path / "z"), "--layers", "3", "4",
                                            "--hand-eye", "0.001", "0", "-0.13", "0", "0", "1.5708"]))
    assert sc[0].path.n_sweeps == 12 and len(sc) == 7
    np.testing.assert_allclose(sc[0].config.hand_eye.translation, [1.0, 0.0, -130.0])
    sc = _scenarios_from_args(p.parse_args([str(tmp_path / "z"), "--scenarios", "calibration",
                                            "--layers", "3", "4", "--lengthwise", "2", "3"]))
    assert sc[0].path.n_sweeps == 12 + 6 and sc[0].path.meta["lengthwise"] == [2, 3]
    with pytest.raises(SimulationError, match="lengthwise"):
        _scenarios_from_args(p.parse_args([str(tmp_path / "z"), "--lengthwise", "2", "0"]))
    bad = p.parse_args([str(tmp_path / "x"), "--noise", "0.002"])  # millimetres by mistake
    with pytest.raises(SimulationError):
        run_simulate(bad)
    bad = p.parse_args([str(tmp_path / "y"), "--scenarios", "calibrashun"])
    with pytest.raises(SimulationError):
        run_simulate(bad)
