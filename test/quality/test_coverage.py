"""Coverage check (paper §3.3): the bundled calibration bag passes, thin scans are flagged
with a reason that says what to add."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from iabc_ros.cli import quality as cli_quality
from iabc_ros.cli.parser import add_coverage_arguments
from iabc_ros.quality.coverage import check_coverage, coverage_report, CoverageConfig
from iabc_ros.app.inputs import load_cell_points
from iabc_ros.core.sync import synchronise
from iabc_ros.sim import CALIBRATION_SPHERE_RADIUS, calibration_scenario, default_hand_eye

R = CALIBRATION_SPHERE_RADIUS
BAG = Path(__file__).resolve().parents[2] / "bags" / "calibration"


@pytest.fixture(scope="module")
def bundled():
    pts, _ = load_cell_points(BAG)
    return pts


def _uniform(n=20000, seed=0, a=(-1.0, 1.0), b=(-1.0, 1.0)):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-7.5, 7.5, n), rng.uniform(72, 88, n),
                            rng.uniform(*a, n), rng.uniform(*b, n)])


def test_bundled_calibration_bag_passes(bundled):
    rep = check_coverage(bundled.x_s, bundled.z_s, bundled.tool_position, sphere_radius=R)
    assert rep.verdict == "ok", rep.format()
    assert rep.reasons == [] and rep.ok
    assert rep.occupied_xd == 1.0 and rep.occupied_ab == 1.0
    # the 10 × 5 path puts the sphere's crown under the line every 2.9 mm: x_s × α on its
    # finer grid (20 × 20) above the 80 % bar, the other pairs (10 × 10) above 90 %
    assert set(rep.pairs) == {"x_s×alpha", "d_sz×alpha", "x_s×beta"}
    assert rep.pairs["x_s×alpha"].counts.shape == (20, 20)
    assert rep.pairs["x_s×alpha"].occupied >= 0.85, rep.format()
    assert all(rep.pairs[k].occupied >= 0.9 for k in ("d_sz×alpha", "x_s×beta")), rep.format()
    assert rep.n_valid == bundled.n_points
    # the cold-start hand-eye is close to the truth (the default error field biases it by µm)
    assert np.max(np.abs(rep.hand_eye.translation - default_hand_eye().translation)) < 0.05
    d = rep.to_dict()
    json.dumps(d)
    assert d["verdict"] == "ok" and len(d["counts_x_s_d_sz"]) == 10
    assert d["thresholds"]["min_count"] == 20
    assert "coverage ok" in rep.summary()


def test_single_sweep_is_flagged(bundled):
    # one arc (one offset, one depth): Kernel 1 cannot even solve the hand-eye
    sc = calibration_scenario(seed=3, n_layers=(1, 1))
    scan, enc, _ = sc.run()
    pts = synchronise(scan, enc)
    rep = check_coverage(pts.x_s, pts.z_s, pts.tool_position, sphere_radius=R)
    assert rep.verdict == "fail"
    assert any("hand-eye cannot be solved" in r and "offsets" in r for r in rep.reasons)
    # the first sweep of the bundled bag with the hand-eye given: features, but thin
    pidx = np.arange(bundled.scan.n_profiles)
    stamps = bundled.scan.stamp_ns
    gap = np.nonzero(np.diff(stamps) > 0.05e9)[0]  # sweeps are separated by untriggered moves
    first = pidx <= gap[0]
    sub = bundled.scan.select_profiles(first)
    tool = np.repeat(bundled.profile_position[first], np.diff(sub.offsets), axis=0)
    rep1 = check_coverage(sub.x_s, sub.z_s, tool, sphere_radius=R, hand_eye=default_hand_eye())
    assert rep1.verdict == "warn", rep1.format()
    assert rep1.occupied_xd < 0.8
    assert any("x_s × d_SZ" in r for r in rep1.reasons)


def _x_alpha(layers, **kw):
    sc = calibration_scenario(seed=20230, n_layers=layers, speed=60.0)
    scan, enc, _ = sc.run()
    pts = synchronise(scan, enc)
    return check_coverage(pts.x_s, pts.z_s, pts.tool_position, sphere_radius=R,
                          hand_eye=default_hand_eye(), **kw)


def test_crowns_too_far_apart_along_the_line_warn():
    """7 offsets along the line put the crown under it every 4.3 mm: the 10 × 10 grid of
    the pair sees no gap (≥ 90 %), the x_s × α grid of 0.75 mm × 0.07 rad does (< 80 %:
    a plate seen head-on between two crowns is at a state the sphere never showed). 10
    offsets pass it. The remedy names more offsets along the line."""
    coarse = _x_alpha((7, 5), bins_x_alpha=10)
    assert coarse.pairs["x_s×alpha"].occupied >= 0.9
    assert not any(r.startswith("x_s × α") for r in coarse.reasons), coarse.format()
    rep = _x_alpha((7, 5))
    assert rep.verdict == "warn" and rep.pairs["x_s×alpha"].occupied < 0.8, rep.format()
    (why,) = [r for r in rep.reasons if r.startswith("x_s × α")]
    assert "more offsets along the line" in why and "400 bins" in why, why
    assert "--lengthwise" in why, why
    dense = _x_alpha((10, 5))
    assert dense.pairs["x_s×alpha"].occupied >= 0.8, dense.format()
    assert not any(r.startswith("x_s × α") for r in dense.reasons), dense.format()


def test_one_depth_layer_warns_about_d_sz():
    sc = calibration_scenario(seed=4, n_layers=(5, 1))
    scan, enc, _ = sc.run()
    pts = synchronise(scan, enc)
    rep = check_coverage(pts.x_s, pts.z_s, pts.tool_position, sphere_radius=R)
    assert rep.verdict == "warn"
    assert any(r.startswith("d_SZ only spans") and "depth layers" in r for r in rep.reasons)


def test_coverage_report_on_features():
    assert coverage_report(_uniform()).verdict == "ok"
    rep = coverage_report(_uniform(a=(-0.2, 0.3)))
    assert rep.verdict == "warn"
    assert any(r.startswith("α only spans -0.20…0.30 rad") and "X offsets" in r for r in rep.reasons)
    assert any(r.startswith("α × β") and "thin at α" in r for r in rep.reasons)
    rep = coverage_report(_uniform(b=(0.0, 1.0)))
    assert any(r.startswith("β only spans") for r in rep.reasons)
    rep = coverage_report(_uniform(n=500))
    assert rep.verdict == "fail" and "only 500 points" in rep.reasons[0]
    assert coverage_report(np.full((10, 4), np.nan)).verdict == "fail"
    # thresholds are parameters
    cfg = CoverageConfig(min_count=400)
    assert coverage_report(_uniform(), cfg).verdict == "warn"
    assert coverage_report(_uniform(), min_count=400).verdict == "warn"
    with pytest.raises(ValueError):
        coverage_report(np.zeros((5, 3)))


def test_cli_coverage(tmp_path, capsys):
    ap = argparse.ArgumentParser()
    add_coverage_arguments(ap)
    args = ap.parse_args([str(BAG), "--sphere-radius", "0.0099969", "--json", str(tmp_path / "c.json"),
                          "--png", str(tmp_path / "c.png")])
    assert cli_quality.cmd_coverage(args, lambda *a: None) == 0
    assert "verdict: OK" in capsys.readouterr().out
    d = json.loads((tmp_path / "c.json").read_text())
    assert d["verdict"] == "ok" and d["n_valid"] > 100_000
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a thin scan (one depth layer) in a small bag: exit status 1 and the reason printed
    from iabc_ros.io.bag import write_cell_bag

    scan, enc, _ = calibration_scenario(seed=5, n_layers=(5, 1)).run()
    bag = write_cell_bag(tmp_path / "thin", scan, enc, storage="mcap")
    assert cli_quality.cmd_coverage(ap.parse_args([str(bag), "--sphere-radius", "0.0099969"])) == 1
    out = capsys.readouterr().out
    assert "verdict: WARN" in out and "d_SZ only spans" in out
