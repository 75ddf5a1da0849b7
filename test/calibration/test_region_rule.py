"""Kernel 2's region holdout: its two rules, and IABC choosing between them from the
scan's joint x_s × α coverage (docs/NO_HARM.md, "The region holdout's rule")."""

from __future__ import annotations

import numpy as np
import pytest

from iabc_ros.calibration.automl import region_winner, run_automl
from iabc_ros.calibration.iabc import IabcConfig, run_iabc
from iabc_ros.calibration.support import x_alpha_occupancy
from iabc_ros.core.errors import CalibrationError
from iabc_ros.core.sync import synchronise
from iabc_ros.quality.coverage import check_coverage
from iabc_ros.sim import CALIBRATION_SPHERE_RADIUS, calibration_scenario, default_hand_eye


def _row(name, cv, region):
    return {"name": name, "mean_rmse": cv, "region_rmse": region}


def test_decide_takes_the_lowest_region_score_veto_the_best_cv_it_does_not_veto():
    # the shape of a real table's leaderboard after a path that covers the line: the large
    # model best on the CV, a stand-in trend far off on the regions, the small model 0.5 %
    # better there than the large one but 30 % worse on the CV
    rows = [_row("large", 2.85, 7.99), _row("trend4", 2.98, 20.8), _row("small", 3.73, 7.95)]
    assert region_winner(rows, "decide")["name"] == "small"
    assert region_winner(rows, "veto")["name"] == "large"
    # the stand-in is vetoed even when it is the CV's best
    rows = [_row("trend4", 2.70, 20.8), _row("large", 2.85, 7.99), _row("small", 3.60, 7.95)]
    assert region_winner(rows, "veto")["name"] == "large"
    assert region_winner(rows, "decide")["name"] == "small"
    # within the veto margin (20 %) the CV decides; beyond it the region score does
    rows = [_row("a", 1.00, 1.19), _row("b", 1.10, 1.00)]
    assert region_winner(rows, "veto")["name"] == "a"
    rows = [_row("a", 1.00, 1.21), _row("b", 1.10, 1.00)]
    assert region_winner(rows, "veto")["name"] == "b"
    # a row outside the CV tolerance (35 %) never wins, under either rule
    rows = [_row("a", 1.00, 9.0), _row("far", 1.40, 1.0)]
    assert region_winner(rows, "decide")["name"] == "a" == region_winner(rows, "veto")["name"]
    assert region_winner([_row("a", 1.0, float("inf"))], "veto") is None


def test_an_unknown_rule_is_refused():
    with pytest.raises(ValueError, match="region rule"):
        region_winner([_row("a", 1.0, 1.0)], "majority")
    X = np.zeros((100, 4))
    with pytest.raises(ValueError, match="region_rule"):
        run_automl(X, np.zeros((100, 2)), lambda i, p: 0.0, region_top=2, region_rule="vote")
    with pytest.raises(CalibrationError, match="region_rule"):
        run_iabc(X[:, 0], X[:, 1], X[:, :3], IabcConfig(radius=10.0, region_rule="vote"))


class _Recorder:
    """run_automl, recording the region rule of every call."""

    def __init__(self):
        self.rules = []

    def __call__(self, X, Y, scorer, **kw):
        self.rules.append(kw.get("region_rule"))
        return run_automl(X, Y, scorer, **kw)


def _scan(lengthwise):
    sc = calibration_scenario(seed=20230, n_layers=(5, 5), speed=60.0, lengthwise=lengthwise)
    scan, enc, _ = sc.run()
    return synchronise(scan, enc)


@pytest.mark.parametrize("lengthwise, rule", [((0, 0), "decide"), ((5, 5), "veto")])
def test_auto_lets_the_region_holdout_decide_only_after_a_path_that_leaves_gaps(lengthwise, rule):
    """5 × 5 arcs show α ≈ 0 only where the sphere's crown passes under the line: the x_s × α
    occupancy is under the coverage check's 80 % and 'auto' lets the region holdout decide.
    With sweeps along the line it is over, and the region holdout only vetoes. The occupancy
    IABC reads from the points Kernel 2 draws is the coverage check's on the whole scan."""
    from test_automl import _nine_candidates

    pts = _scan(lengthwise)
    cov = check_coverage(pts.x_s, pts.z_s, pts.tool_position, sphere_radius=CALIBRATION_SPHERE_RADIUS,
                         hand_eye=default_hand_eye())
    rec = _Recorder()
    cfg = IabcConfig(radius=CALIBRATION_SPHERE_RADIUS, max_iterations=1, max_points=40_000,
                     preset=_nine_candidates(), search="exhaustive", region_top=2, region_rule="auto")
    res = run_iabc(pts.x_s, pts.z_s, pts.tool_position, cfg, automl=rec,
                   profile_index=pts.scan.profile_index())
    assert rec.rules == [rule] and res.region_rule == rule
    assert res.x_alpha_occupancy == pytest.approx(cov.pairs["x_s×alpha"].occupied, abs=0.05)
    assert (res.x_alpha_occupancy >= 0.8) == (rule == "veto")
    # the default and a rule set by hand are passed as they are; the occupancy is still reported
    for given, expect in ((None, "veto"), ("decide", "decide")):
        rec = _Recorder()
        kw = {**cfg.__dict__}
        if given is None:
            kw.pop("region_rule")
        else:
            kw["region_rule"] = given
        res2 = run_iabc(pts.x_s, pts.z_s, pts.tool_position, IabcConfig(**kw), automl=rec,
                        profile_index=pts.scan.profile_index())
        assert rec.rules == [expect] and res2.region_rule == expect
        assert res2.x_alpha_occupancy == pytest.approx(res.x_alpha_occupancy)


def test_x_alpha_occupancy_counts_bins_of_the_line_and_the_in_plane_angle():
    rng = np.random.default_rng(0)
    n = 40_000
    X = np.column_stack([rng.uniform(-7.5, 7.5, n), rng.uniform(73, 87, n),
                         rng.uniform(-0.7, 0.7, n), np.zeros(n)])
    assert x_alpha_occupancy(X) == 1.0
    # no |α| < 0.35 rad (10 of the 20 bins of 0.07 rad) but within 0.3 mm of five crowns
    # 3 mm apart, on the edges of bins of 0.75 mm: 10 of the 20 x_s bins keep it
    head_on = np.abs(X[:, 2]) < 0.35
    near = np.min(np.abs(X[:, :1] - np.linspace(-6, 6, 5)), axis=1) < 0.3
    assert x_alpha_occupancy(X[~head_on | near]) == pytest.approx(1 - 10 * 10 / 400)
    assert x_alpha_occupancy(X[~head_on]) == pytest.approx(0.5)
    # a bin's bar: the same points with a bar above their count occupy nothing
    assert x_alpha_occupancy(X, min_count=n) == 0.0
