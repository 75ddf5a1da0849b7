"""`iabc demo` on the bundled bags: the numbers the README shows are the ones checked here.

Issue #3 acceptance on the project's simulator (realistic nonlinear error field):
calibration sphere RMSE IABC <= 0.4 x traditional; every verification size deviation
(big sphere, pin gauge, step gauge, two poses each) <= 0.3 x the traditional one.

Free-form plates ("no harm": the error model must not make a surface the sphere never
showed worse): the rows are checked against the simulator's truth (bags/truth.yaml), not
the manifest alone — the plates' true planes, their tilts, and the offsets recomputed from
the fitted planes; IABC's form RMSE and offset are not worse than traditional's.
"""

from __future__ import annotations

import numpy as np
import pytest

from iabc_ros.cli.parser import main
from iabc_ros.cli.demo import bundled_bags_dir, format_demo_table, load_manifest, run_demo
from iabc_ros.sim.scenarios import hand_eye_from_truth, load_truth

SIZED = {"sphere", "cylinder", "step"}
#: how much worse than traditional a plate may come out under IABC (µm): noise of the fit
FORM_TOL_UM = 0.5
OFFSET_TOL_UM = 1.0


@pytest.fixture(scope="module")
def demo_table(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    return run_demo(bundled_bags_dir(), out, preset="fast", seed=0)


@pytest.mark.slow
def test_calibration_sphere_rmse_at_most_040_of_traditional(demo_table):
    c = demo_table["calibration"]
    assert c["rmse_iabc_mm"] <= 0.4 * c["rmse_traditional_mm"], c
    # the bundled path (5 x 5 arcs + 5 x 5 sweeps along the line) passes the coverage check the calibration runs on its points
    assert c["coverage"]["verdict"] == "ok" and c["coverage"]["reasons"] == [], c["coverage"]


@pytest.mark.slow
def test_every_verification_deviation_at_most_030_of_traditional(demo_table):
    rows = [r for r in demo_table["verification"] if r["kind"] in SIZED]
    assert {r["kind"] for r in rows} == SIZED
    assert len(rows) >= 6  # >= 2 poses per artifact
    for r in rows:
        t, i = r["traditional"], r["iabc"]
        assert abs(i["deviation_mm"]) <= 0.3 * abs(t["deviation_mm"]), (r["name"], t, i)
        assert i["rmse_mm"] <= t["rmse_mm"], (r["name"], "form RMSE got worse")


def _true_plates() -> dict:
    """{bag name: (point mm, unit normal, tilts about the sensor's X, Y rad)} of every plate
    in bags/truth.yaml (the simulator's scene, independent of the manifest)."""
    truth = load_truth(bundled_bags_dir())
    out = {}
    for e in truth["scenarios"]:
        plates = [a for a in e["artifacts"] if a["kind"] == "plate"]
        if not plates:
            continue
        (a,) = plates
        n = np.asarray(a["plane_normal"], dtype=float)
        n_s = hand_eye_from_truth(e).rotation.T @ n  # the normal in the true sensor frame
        tilt_y = float(np.arctan2(n_s[0], n_s[2]))
        tilt_x = float(np.arctan2(-n_s[1], np.hypot(n_s[0], n_s[2])))
        out[e["bag"]] = (np.asarray(a["center_m"], dtype=float) * 1e3, n, (tilt_x, tilt_y))
    return out


def test_manifest_plates_are_the_true_planes():
    """The demo's plates: an untilted one and ones tilted 0.6 rad about the sensor's Y and X
    axes; the manifest gives each the plane the simulator put it at."""
    plates = _true_plates()
    tilts = sorted((round(tx, 2), round(ty, 2)) for _, _, (tx, ty) in plates.values())
    assert tilts == [(0.0, 0.0), (0.0, 0.6), (0.6, 0.0)], tilts
    man = load_manifest(bundled_bags_dir())
    listed = {v["bag"]: v for v in man["verification"] if v["artifact"] == "plane"}
    assert set(listed) == set(plates)
    for bag, (p0, n0, _) in plates.items():
        v = np.asarray(listed[bag]["plane_m"], dtype=float)
        np.testing.assert_allclose(v[:3] * 1e3, p0, atol=1e-9)
        np.testing.assert_allclose(v[3:] / np.linalg.norm(v[3:]), n0, atol=1e-12)


@pytest.mark.slow
def test_plates_no_worse_with_iabc_against_the_truth(demo_table):
    plates = _true_plates()
    rows = {r["name"]: r for r in demo_table["verification"] if r["kind"] == "plane"}
    man = {v["name"]: v["bag"] for v in load_manifest(bundled_bags_dir())["verification"]}
    assert {man[n] for n in rows} == set(plates)
    for name, r in rows.items():
        p0, n0, _ = plates[man[name]]
        for method in ("traditional", "iabc"):
            res = r[method]
            # the offset the row shows is the fitted plane's along the TRUE normal
            c = np.asarray(res["details"]["point_mm"])
            assert res["deviation_mm"] == pytest.approx(float(n0 @ (c - p0)), abs=1e-9), (name, method)
            assert res["n_used"] > 10_000, (name, method, res["n_used"])
        t, i = r["traditional"], r["iabc"]
        assert i["rmse_mm"] * 1e3 <= t["rmse_mm"] * 1e3 + FORM_TOL_UM, (name, "form RMSE got worse", t, i)
        assert abs(i["deviation_mm"]) * 1e3 <= abs(t["deviation_mm"]) * 1e3 + OFFSET_TOL_UM, \
            (name, "offset along the normal got worse", t, i)


@pytest.mark.slow
def test_table_prints_every_row(demo_table):
    text = format_demo_table(demo_table)
    for r in demo_table["verification"]:
        assert r["name"] in text
    assert "calibration sphere RMSE" in text
    for r in demo_table["verification"]:
        if r["kind"] == "plane":
            assert f"{r['name']} normal offset" in text and f"{r['name']} form RMSE" in text


def test_demo_cli_with_missing_manifest(tmp_path, capsys):
    code = main(["-q", "demo", "--bags", str(tmp_path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "demo.yaml" in err
