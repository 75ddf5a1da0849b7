"""`iabc demo` on the bundled bags: the numbers the README shows are the ones checked here.

Issue #3 acceptance on the project's simulator (realistic nonlinear error field):
calibration sphere RMSE IABC <= 0.4 x traditional; every verification size deviation
(big sphere, pin gauge, step gauge, two poses each) <= 0.3 x the traditional one.
"""

from __future__ import annotations


import pytest

from iabc_ros.cli.parser import main
from iabc_ros.cli.demo import bundled_bags_dir, format_demo_table, run_demo


@pytest.fixture(scope="module")
def demo_table(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    return run_demo(bundled_bags_dir(), out, preset="fast", seed=0)


@pytest.mark.slow
def test_calibration_sphere_rmse_at_most_040_of_traditional(demo_table):
    c = demo_table["calibration"]
    assert c["rmse_iabc_mm"] <= 0.4 * c["rmse_traditional_mm"], c


@pytest.mark.slow
def test_every_verification_deviation_at_most_030_of_traditional(demo_table):
    rows = demo_table["verification"]
    assert {r["kind"] for r in rows} == {"sphere", "cylinder", "step"}
    assert len(rows) >= 6  # >= 2 poses per artifact
    for r in rows:
        t, i = r["traditional"], r["iabc"]
        assert abs(i["deviation_mm"]) <= 0.3 * abs(t["deviation_mm"]), (r["name"], t, i)
        assert i["rmse_mm"] <= t["rmse_mm"], (r["name"], "form RMSE got worse")


@pytest.mark.slow
def test_table_prints_every_row(demo_table):
    text = format_demo_table(demo_table)
    for r in demo_table["verification"]:
        assert r["name"] in text
    assert "calibration sphere RMSE" in text


def test_demo_cli_with_missing_manifest(tmp_path, capsys):
    code = main(["-q", "demo", "--bags", str(tmp_path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "demo.yaml" in err
