"""No harm off the sphere: after a short calibration path (the sphere's crown under only three
parts of the line, two depths) with a field of a real sensor's character, flat plates seen in
combinations the sphere never showed are not made worse by the error model."""

from __future__ import annotations

import numpy as np
import pytest

from iabc_ros.app.calibrate import run_calibration
from iabc_ros.app.compensate import compensate_cell_points
from iabc_ros.app.settings import CalibrationSettings
from iabc_ros.calibration.support import SupportStats
from iabc_ros.core.sync import synchronise
from iabc_ros.sim.errorfield import RealisticField
from iabc_ros.sim.freeform import evaluate_freeform, plate_scenario
from iabc_ros.sim.scenarios import calibration_scenario


@pytest.fixture(scope="module")
def short_calibration():
    field = RealisticField()
    scen = calibration_scenario(0, (3, 2), error_field=field)
    scan, enc, _ = scen.run()
    pts = synchronise(scan, enc)
    out = run_calibration(pts, CalibrationSettings(sphere_radius_mm=float(scen.scene[0].radius)))
    return out, field, pts


def test_the_calibration_says_its_path_is_short(short_calibration, tmp_path, capsys):
    """The calibration runs the coverage check on its own points: after 3 × 2 arcs the
    verdict is WARN and the x_s × α reason names the remedy; both are in the summary, in
    calibration.yaml and in what ``iabc calibrate`` prints."""
    from iabc_ros.app.calibrate import save_outcome
    from iabc_ros.calibration.calibfile import load_calibration
    from iabc_ros.cli.calibrate import _print_calibration_summary
    from iabc_ros.quality.coverage import attach_coverage

    out, _, pts = short_calibration
    cov = attach_coverage(out, pts)
    assert out.summary["coverage"] == cov
    assert cov["verdict"] == "warn" and cov["occupied_fraction"]["x_s_alpha"] < 0.5, cov
    (why,) = [r for r in cov["reasons"] if r.startswith("x_s × α")]
    assert "more offsets along the line" in why
    d = save_outcome(out, tmp_path / "cal")
    assert load_calibration(d).source.extra["coverage"] == cov
    _print_calibration_summary(out, d)
    text = capsys.readouterr().out
    assert "coverage of the sphere scan: WARN" in text and why in text, text
    # arcs show α ≈ 0 only where the crown passed: the table interpolates the cells between
    # along the line, and says how many (summary, calibration.yaml, the printed summary)
    uf = out.summary["unseen_fill"]
    assert uf["fill"] == "layers" and 0 < uf["cells"] < uf["of"], uf
    # and the nodes between the depth layers along d_SZ (this path has two, 4+ mm apart)
    bl = uf["between_layers"]
    assert 0 <= bl["nodes"] < bl["of"] and bl["alpha_max"] == pytest.approx(0.2), bl
    import yaml
    doc = yaml.safe_load((d / "calibration.yaml").read_text())
    assert doc["error_model"]["table"]["unseen_fill"] == uf
    assert f"{uf['cells']} of {uf['of']} (x_s, alpha) cells" in text, text
    assert f"table between the scan's depth layers: {bl['nodes']} of {bl['of']} nodes" in text, text


@pytest.mark.parametrize("tilt", [(0.0, 0.0), (0.0, 0.6), (0.6, 0.0)])
def test_plates_are_not_made_worse_after_a_short_path(short_calibration, tilt):
    out, field, _ = short_calibration
    cal = out.calibration
    assert cal.support is not None and out.summary["support"]["occupied_fraction"] < 0.6
    scen, truth = plate_scenario(*tilt, error_field=field)
    scan, enc, tr = scen.run()
    pts = synchronise(scan, enc)
    p_true = tr["per_point"]["p_w_true"]

    def plate(**kw):
        st = SupportStats()
        P = compensate_cell_points(pts, cal, stats=st, **kw)
        return evaluate_freeform(P, p_true, truth)["faces"]["plate"], st

    trad, _ = plate(traditional=True)
    iabc, st = plate()
    # the truth is the simulator's plane; the bar is the hand-eye alone
    assert iabc["form_um"] <= 1.02 * trad["form_um"] + 0.2
    assert abs(iabc["offset_um"]) <= abs(trad["offset_um"]) + 1.0
    # the plate is (mostly) outside what the sphere showed, and that is reported
    assert st.points > 1000 and st.outside_fraction > 0.5
    assert st.profiles_uncorrected > 0


def test_the_profile_policy_is_what_keeps_the_untilted_plate(short_calibration):
    """Without the support check the same model moves the head-on plate (its ends are
    corrected with what the sphere showed at grazing angles); with it the plate stays."""
    out, field, _ = short_calibration
    scen, truth = plate_scenario(0.0, 0.0, error_field=field)
    scan, enc, tr = scen.run()
    pts = synchronise(scan, enc)
    p_true = tr["per_point"]["p_w_true"]
    off = {}
    for pol in ("none", "profile"):
        P = compensate_cell_points(pts, out.calibration, support_policy=pol)
        off[pol] = abs(evaluate_freeform(P, p_true, truth)["faces"]["plate"]["offset_um"])
    assert off["none"] > off["profile"] + 2.0


def test_verify_json_and_compensate_report_the_points_outside(short_calibration, tmp_path):
    """``iabc verify --json`` and ``iabc compensate``'s summary say how much of a scan the
    calibration has not seen, and what the policy did about it."""
    import json

    from iabc_ros.calibration.calibfile import save_calibration
    from iabc_ros.cli.parser import main
    from iabc_ros.sim.scenarios import write_simulation

    out, field, _ = short_calibration
    cal_dir = save_calibration(tmp_path / "cal", out.calibration, leaderboard=out.result.leaderboard)
    scen, truth = plate_scenario(0.0, 0.0, error_field=field, name="plate")
    write_simulation(tmp_path / "bags", [scen])
    p0, n0, _ = truth.faces["plate"]
    plane = [str(v) for v in (*(np.asarray(p0) / 1000.0), *n0)]
    assert main(["--quiet", "verify", str(tmp_path / "bags" / "plate"), "--calibration", str(cal_dir),
                 "--artifact", "plane", "--plane", *plane, "--json", str(tmp_path / "v.json")]) == 0
    sup = json.loads((tmp_path / "v.json").read_text())["results"]["iabc"]["support"]
    assert sup["policy"] == "profile" and sup["outside_fraction"] > 0.5
    assert sup["profiles_uncorrected"] > 0 and sup["uncorrected"] <= sup["points"]
    assert main(["verify", str(tmp_path / "bags" / "plate"), "--calibration", str(cal_dir),
                 "--artifact", "plane", "--support-policy", "none",
                 "--json", str(tmp_path / "w.json")]) == 0
    sup = json.loads((tmp_path / "w.json").read_text())["results"]["iabc"]["support"]
    assert sup["policy"] == "none" and sup["uncorrected"] == 0


def test_a_second_pass_reaches_the_compensation(short_calibration):
    """``passes=2`` (``bench_accuracy.py --passes``) predicts again with the normals of the
    points the first pass compensated: the points move, by a few µm at most (a plate's
    normals change by the field's slope, ~mrad). The support check is off: after this short
    path it would give most of the plate the hand-eye-only points either way."""
    out, field, _ = short_calibration
    scen, _ = plate_scenario(0.0, 0.3, error_field=field)
    scan, enc, _ = scen.run()
    pts = synchronise(scan, enc)
    one = compensate_cell_points(pts, out.calibration, support_policy="none")
    two = compensate_cell_points(pts, out.calibration, support_policy="none", passes=2)
    ok = np.all(np.isfinite(one), axis=1) & np.all(np.isfinite(two), axis=1)
    assert ok.sum() > 1000
    moved = np.linalg.norm(two[ok] - one[ok], axis=1) * 1e3  # µm
    assert np.count_nonzero(moved > 1e-3) > 0.1 * ok.sum(), np.percentile(moved, [50, 90])
    assert np.percentile(moved, 99) < 5.0, np.percentile(moved, [50, 99])
