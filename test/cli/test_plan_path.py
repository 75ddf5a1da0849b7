"""``iabc plan-path``: the arguments and the handler (plan, write, ``--check`` by simulation)."""

from __future__ import annotations

import argparse

import pytest

from iabc_ros.cli import plan as planning
from iabc_ros.cli.parser import add_plan_arguments
from iabc_ros.plan.planning import PlanningError, load_waypoints


def test_cli_plan_path(tmp_path, capsys):
    ap = argparse.ArgumentParser()
    add_plan_arguments(ap)
    out = tmp_path / "plan"
    args = ap.parse_args(["--sphere-radius", "0.0099969", "--translation", "0.002", "-0.001", "-0.130",
                          "--angles", "0", "0", "0", "--layers", "10", "5", "--out", str(out), "--check"])
    stages = []
    assert planning.cmd_plan_path(args, lambda s, f, m: stages.append(s)) == 0
    text = capsys.readouterr().out
    assert "verdict: OK" in text and "planning" in stages
    assert (out / "calibration_path.ngc").is_file()
    wp = load_waypoints(out / "calibration_path.csv")
    assert wp.n_sweeps == 50 + 25  # the arcs, then the default 5 x 5 sweeps along the line
    assert "(then 5 x 5 straight sweeps along the laser line" in (out / "calibration_path.ngc").read_text()
    # 7 offsets and no sweeps along the line: the crowns 4.3 mm apart, the check warns (exit
    # 1) and says why; with the sweeps along the line the same arcs pass
    seven = ["--sphere-radius", "0.0099969", "--translation", "0.002", "-0.001", "-0.130",
             "--angles", "0", "0", "0", "--layers", "7", "5", "--check"]
    args7 = ap.parse_args(seven + ["--lengthwise", "0", "0", "--out", str(tmp_path / "p7")])
    assert planning.cmd_plan_path(args7) == 1
    text = capsys.readouterr().out
    assert "verdict: WARN" in text and "x_s × α: only" in text and "more offsets" in text, text
    assert planning.cmd_plan_path(ap.parse_args(seven + ["--out", str(tmp_path / "p7l")])) == 0
    assert "verdict: OK" in capsys.readouterr().out
    with pytest.raises(PlanningError, match="both counts"):
        planning.cmd_plan_path(ap.parse_args(seven + ["--lengthwise", "3", "0", "--out",
                                                      str(tmp_path / "bad")]))
    with pytest.raises(PlanningError, match="looks wrong"):
        planning.cmd_plan_path(ap.parse_args(["--sphere-radius", "9.9969", "--translation", "0", "0", "-0.13",
                                    "--out", str(tmp_path / "x")]))
