"""The calibration report: numbers on the page come from the calibration files, the page is
self-contained, missing pieces are said instead of failing; residuals.npz format; PDP / ICE."""

from __future__ import annotations

import argparse
import base64
import math
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import yaml
from sklearn.ensemble import HistGradientBoostingRegressor
from threadpoolctl import threadpool_limits

from iabc_ros.quality import report
from iabc_ros.calibration.automl import RayConstrainedRegressor
from iabc_ros.calibration.calibfile import (Calibration, ErrorModelInfo, IterationRecord, SourceInfo,
                                feature_ranges, load_calibration, save_calibration)
from iabc_ros.core.errors import CalibrationFileError
from iabc_ros.calibration.features import apply_delta, sphere_features_targets
from iabc_ros.calibration.kernel1 import solve_hand_eye
from iabc_ros.app.pipeline import synchronise
from iabc_ros.quality.report import (Residuals, load_residuals, partial_dependence_ice, write_report,
                             write_residuals)
from iabc_ros.sim import CALIBRATION_SPHERE_RADIUS, calibration_scenario
from iabc_ros.core.types import HandEye

R = CALIBRATION_SPHERE_RADIUS
PNG = b"\x89PNG\r\n\x1a\n"


def _resid(he, x, z, p):
    Rm = he.rotation
    P = p + he.translation + np.outer(x, Rm[:, 0]) + np.outer(z, Rm[:, 2])
    return np.linalg.norm(P, axis=1) - R


def _rms(a):
    return float(np.sqrt(np.mean(a * a)))


def _leaderboard(trad):
    rows = []
    spec = [("hgbm_ray_a", "hgbm_ray", 0.0042), ("hgbm_b", "hgbm", 0.0045), ("hgbm_c", "hgbm", 0.0051),
            ("mlp_10", "mlp", 0.0080), ("mlp_50", "mlp", 0.0070), ("linear_d3", "linear", 0.0110),
            ("enet_0.5", "elasticnet", trad * 1.05), ("svr_bad", "svr", math.inf)]
    for name, fam, v in spec:
        rows.append({"rank": 0, "name": name, "family": fam, "mean_rmse": v,
                     "std_rmse": 0.0002 if math.isfinite(v) else math.inf,
                     "fold_rmse": [v, v, v], "mean_regression_rmse": v * 1.5, "fit_time_s": 0.5,
                     "score_time_s": 0.01, "n_warnings": 0, "note": "", "params": {"x": 1}})
    rows.sort(key=lambda r: r["mean_rmse"])
    for i, r in enumerate(rows):
        r["rank"] = i + 1
    return rows


@pytest.fixture(scope="module")
def calib_points():
    """A small simulated calibration (3 × 3 arcs, default error field) and its points."""
    scan, enc, _ = calibration_scenario(seed=2, n_layers=(3, 3)).run()
    pts = synchronise(scan, enc)
    x, z, p = pts.x_s, pts.z_s, pts.tool_position
    k0 = solve_hand_eye(x, z, p, radius=R)
    fs = sphere_features_targets(x, z, p, k0.hand_eye, radius=R, center=np.zeros(3))
    idx = np.random.default_rng(0).choice(len(x), 12000, replace=False)
    model = RayConstrainedRegressor(HistGradientBoostingRegressor(max_iter=40, random_state=1))
    with threadpool_limits(1):  # OpenMP threads only contend on a shared 2-core machine
        model.fit(fs.X[idx], fs.Y[idx])
        pred = model.predict(fs.X)
    xc, zc = apply_delta(x, z, pred)
    k1 = solve_hand_eye(xc, zc, p, radius=R, init=k0.hand_eye)
    rt, rf = _resid(k0.hand_eye, x, z, p), _resid(k1.hand_eye, xc, zc, p)
    std = HandEye(k1.std_errors[:3], k1.std_errors[3:6])
    iters = [IterationRecord(0, _rms(rt), k0.hand_eye, n_points=len(x), time_s=0.3),
             IterationRecord(1, _rms(rf), k1.hand_eye, model_name="hgbm_ray_a", cv_rmse=0.0042,
                             n_points=len(x), time_s=4.5, note="best"),
             IterationRecord(2, _rms(rf) * 1.02, k1.hand_eye, model_name="hgbm_ray_a",
                             cv_rmse=0.0043, n_points=len(x), time_s=4.4, note="RMSE rose: stop")]
    cal = Calibration(hand_eye=k1.hand_eye, traditional=k0.hand_eye, sphere_radius=R, emitter_z=80.0,
                      hand_eye_std=std, traditional_std=std, rmse_traditional=_rms(rt),
                      rmse_final=_rms(rf), iterations=iters,
                      source=SourceInfo(bags=["sim/calibration"], n_profiles=scan.n_profiles,
                                        n_points=len(x)),
                      error_model=ErrorModelInfo(kind="hgbm_ray", name="hgbm_ray_a",
                                                 trained_ranges=feature_ranges(fs.X[idx])))
    return {"cal": cal, "model": model, "pts": pts, "rt": rt, "rf": rf, "X": fs.X,
            "lb": _leaderboard(_rms(rt))}


@pytest.fixture(scope="module")
def cal_dir(tmp_path_factory, calib_points):
    c = calib_points
    d = tmp_path_factory.mktemp("rep") / "cal"
    save_calibration(d, c["cal"], model=c["model"], leaderboard=c["lb"])
    pts = c["pts"]
    write_residuals(d, pts.x_s, pts.z_s, pts.tool_position, c["rt"], c["rf"], c["X"], max_points=20000)
    return d


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.nums, self.imgs, self.links, self.text = {}, [], [], []
        self._key = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "span" and a.get("class") == "num":
            self._key = a["data-key"]
            self.nums[a["data-key"]] = [a["data-value"], ""]
        if tag == "img":
            self.imgs.append(a)
        for k in ("href", "src"):
            if k in a and tag != "img":
                self.links.append(a[k])

    def handle_endtag(self, tag):
        if tag == "span":
            self._key = None

    def handle_data(self, data):
        self.text.append(data)
        if self._key is not None:
            self.nums[self._key][1] += data


def _parse(path: Path) -> _Page:
    p = _Page()
    p.feed(path.read_text(encoding="utf-8"))
    p.body = "".join(p.text)
    return p


# ---------------------------------------------------------------------------------------
def test_report_numbers_come_from_the_calibration_files(cal_dir):
    stages = []
    html_path = write_report(cal_dir, progress=lambda s, f, m: stages.append(f))
    assert html_path == cal_dir / "report.html" and stages[-1] == 1.0
    page = _parse(html_path)
    doc = yaml.safe_load((cal_dir / "calibration.yaml").read_text())
    # RMSE values: the file's value in data-value, shown in µm
    for key, v in (("rmse.traditional_m", doc["rmse"]["traditional_m"]),
                   ("rmse.final_m", doc["rmse"]["final_m"])):
        shown_value, shown_text = page.nums[key]
        assert float(shown_value) == v
        assert shown_text == f"{v * 1e6:.3f} µm"
    for k, it in enumerate(doc["iterations"]):
        val, text = page.nums[f"iterations[{k}].rmse_m"]
        assert float(val) == it["rmse_m"] and text == f"{it['rmse_m'] * 1e6:.3f} µm"
    assert float(page.nums["rmse.ratio"][0]) == doc["rmse"]["ratio"]
    for i in range(3):
        v = doc["hand_eye"]["final"]["translation_m"][i]
        assert float(page.nums[f"hand_eye.final.translation_m[{i}]"][0]) == v
        assert page.nums[f"hand_eye.final.translation_m[{i}]"][1] == f"{v * 1e3:.4f}"
    # leaderboard: per-family best / median from leaderboard.csv, the failed candidate counted
    assert "hgbm_ray" in page.body and "8 candidates in 6 families" in page.body
    assert "4.200" in page.body and "4.800" in page.body  # hgbm_ray best; hgbm median (4.5, 5.1)
    # self-contained: every image embedded as a PNG, nothing fetched from elsewhere
    names = {"rmse_iterations.png", "leaderboard.png", "residual_histogram.png", "sphere_residuals.png",
             "coverage.png", "pdp_ice.png", "pdp2d_dx_s.png", "pdp2d_dz_s.png"}
    assert {i["title"] for i in page.imgs} == names
    for img in page.imgs:
        assert img["src"].startswith("data:image/png;base64,")
        assert base64.b64decode(img["src"].split(",", 1)[1])[:8] == PNG
    assert page.links == []
    assert {f.name for f in (cal_dir / "report").iterdir()} == names
    res = load_residuals(cal_dir)
    from iabc_ros.quality.coverage import coverage_report

    verdict = coverage_report(res.features, min_points=1).verdict
    assert f"{verdict.upper()}: x_s × d_SZ" in page.body and "20000 points shown" in page.body
    assert not any(p.name.startswith(".") for p in cal_dir.iterdir())  # no temp files left


def test_missing_pieces_are_said_not_fatal(tmp_path, cal_dir, calib_points):
    d = tmp_path / "partial"
    shutil.copytree(cal_dir, d)
    (d / "residuals.npz").unlink()
    (d / "leaderboard.csv").unlink()
    page = _parse(write_report(d, pdp=False))
    assert "No residuals.npz" in page.body and "No leaderboard" in page.body
    assert {i["title"] for i in page.imgs} == {"rmse_iterations.png"}
    # a broken residuals file and a tampered model: said on the page
    (d / "residuals.npz").write_bytes(b"not a zip")
    (d / "error_model.skops").write_bytes((d / "error_model.skops").read_bytes() + b"x")
    page = _parse(write_report(d))
    assert "residuals.npz cannot be used" in page.body
    assert "error model could not be loaded" in page.body and "sha256" in page.body
    # a hand-eye-only calibration, with the points given in memory (residuals recomputed)
    c = calib_points["cal"]
    ho = Calibration(hand_eye=c.hand_eye, traditional=c.traditional, sphere_radius=R,
                     rmse_traditional=c.rmse_traditional, rmse_final=c.rmse_traditional,
                     iterations=c.iterations[:1])
    save_calibration(tmp_path / "ho", ho)
    page = _parse(write_report(tmp_path / "ho", calib_points["pts"]))
    assert "No error model" in page.body and "recomputed" in page.body
    assert "residual_histogram.png" in {i["title"] for i in page.imgs}
    with pytest.raises(CalibrationFileError):
        write_report(tmp_path / "nothing_here")


def test_residuals_file_format(tmp_path):
    n = 60_000
    rng = np.random.default_rng(1)
    x, z = rng.uniform(-7, 7, n), rng.uniform(-8, 8, n)
    p = rng.normal(size=(n, 3)) * 10
    rt, rf = rng.normal(0, 0.01, n), rng.normal(0, 0.003, n)
    X = np.column_stack([x, 80 - z, rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)])
    path = write_residuals(tmp_path, x, z, p, rt, rf, X, seed=3)
    with np.load(path, allow_pickle=False) as f:
        assert str(f["schema"]) == "iabc_ros/residuals/1"
        assert f["x_s_m"].shape == (50_000,) and f["tool_position_m"].shape == (50_000, 3)
        assert f["features"].shape == (50_000, 4) and list(f["feature_units"]) == ["m", "m", "rad", "rad"]
        assert int(f["n_total"]) == n and int(f["seed"]) == 3
        idx = f["index"]
        np.testing.assert_allclose(f["x_s_m"], x[idx] * 1e-3)
    res = load_residuals(tmp_path)
    assert isinstance(res, Residuals) and res.n == 50_000 and res.n_total == n
    assert np.all(np.diff(res.index) > 0)
    np.testing.assert_allclose(res.x_s, x[res.index])
    np.testing.assert_allclose(res.residual_final, rf[res.index])
    np.testing.assert_allclose(res.features, X[res.index])
    np.testing.assert_array_equal(load_residuals(write_residuals(tmp_path / "b", x, z, p, rt, rf, seed=3)).index,
                                  res.index)  # seeded
    assert load_residuals(tmp_path / "b").features is None
    assert load_residuals(tmp_path / "none") is None
    # refusals: object arrays (pickle), wrong schema
    np.savez(tmp_path / "obj.npz", schema=np.array(report.RESIDUALS_SCHEMA),
             x_s_m=np.array([{"a": 1}], dtype=object))
    with pytest.raises(CalibrationFileError):
        load_residuals(tmp_path / "obj.npz")
    np.savez(tmp_path / "old.npz", schema=np.array("something/else"))
    with pytest.raises(CalibrationFileError, match="schema"):
        load_residuals(tmp_path / "old.npz")
    with pytest.raises(ValueError):
        write_residuals(tmp_path, x, z, p, rt[:-1], rf)


class _Analytic:
    """Not a scikit-learn estimator: only predict (the PDP must not need more)."""

    def predict(self, X):
        return np.column_stack([0.001 * X[:, 0] + 0.0005 * X[:, 3], 0.002 * X[:, 2] ** 2])


def test_partial_dependence_and_ice_of_any_estimator():
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-7, 7, 3000), rng.uniform(72, 88, 3000),
                         rng.uniform(-1, 1, 3000), rng.uniform(-1, 1, 3000)])
    pd = partial_dependence_ice(_Analytic(), X, n_samples=400, n_grid=11, n_ice=20, seed=1)
    assert [d["feature"] for d in pd] == ["x_s", "d_sz", "alpha", "beta"]
    d0, d2 = pd[0], pd[2]
    assert d0["ice"].shape == (11, 20, 2) and d0["pdp"].shape == (11, 2)
    # PDP of x_s for dx_s: 0.001 x_s + mean(0.0005 beta) (additive model: exact)
    Xs = report._sample_rows(X, 400, 1)
    np.testing.assert_allclose(d0["pdp"][:, 0], 0.001 * d0["grid"] + 0.0005 * Xs[:, 3].mean(), atol=1e-12)
    np.testing.assert_allclose(d2["pdp"][:, 1], 0.002 * d2["grid"] ** 2, atol=1e-12)
    np.testing.assert_allclose(pd[1]["pdp"][:, 1], pd[1]["pdp"][0, 1])  # flat in d_SZ
    assert d0["grid"][0] >= X[:, 0].min() and d0["grid"][-1] <= X[:, 0].max()
    pd2 = report.partial_dependence_2d(_Analytic(), X, n_samples=50, n_grid=5)
    assert len(pd2) == 6 and pd2[0]["pdp"].shape == (5, 5, 2)


def test_cli_report(cal_dir, tmp_path, capsys):
    d = tmp_path / "cal"
    shutil.copytree(cal_dir, d, ignore=shutil.ignore_patterns("residuals.npz", "report*"))
    ap = argparse.ArgumentParser()
    report.add_arguments(ap)
    out = tmp_path / "elsewhere" / "r.html"
    args = ap.parse_args([str(d), "--out", str(out), "--no-pdp", "--top", "3"])
    assert report.run(args, lambda *a: None) == 0
    assert capsys.readouterr().out.strip() == str(out)
    page = _parse(out)
    assert {i["title"] for i in page.imgs} == {"rmse_iterations.png", "leaderboard.png"}
    assert page.body.count("hgbm_ray_a") >= 2
    assert sorted(f.name for f in (tmp_path / "elsewhere" / "report").iterdir()) == \
        ["leaderboard.png", "rmse_iterations.png"]
    assert not (d / "report.html").exists()
    assert load_calibration(d).model is not None  # the directory is untouched (sha256 fine)


def test_residuals_of_a_calibration_run_reproduce_its_rmse(tmp_path, monkeypatch, calib_points):
    """write_residuals_from_points (the ``iabc calibrate`` hook) defines the residuals as the
    IABC run defines its RMSE: over all points they reproduce calibration.yaml's values."""
    from iabc_ros.calibration import automl
    from iabc_ros.calibration.automl import AutoMLResult
    from iabc_ros.app.pipeline import CalibrationSettings, run_calibration, save_outcome

    def one_candidate(X, Y, scorer, **kw):  # Kernel 2 stand-in: one small HGBM, no CV
        m = RayConstrainedRegressor(HistGradientBoostingRegressor(max_iter=30, random_state=1))
        with threadpool_limits(1):
            m.fit(X, Y)
        row = {"rank": 1, "name": "hgbm_stub", "family": "hgbm", "params": {}, "mean_rmse": 0.004,
               "std_rmse": 0.0, "fold_rmse": [0.004], "mean_regression_rmse": 0.004,
               "fit_time_s": 0.1, "score_time_s": 0.0, "n_warnings": 0, "note": ""}
        return AutoMLResult(m, "hgbm_stub", [row], 0.1)

    monkeypatch.setattr(automl, "run_automl", one_candidate)
    pts = calib_points["pts"]
    outcome = run_calibration(pts, CalibrationSettings(sphere_radius_mm=R, max_iterations=1))
    assert outcome.calibration.model is not None
    path = save_outcome(outcome, tmp_path / "cal")
    for oc in (outcome, None):  # from the run, and from the directory alone
        report.write_residuals_from_points(path, pts, oc, max_points=10**7)
        res = load_residuals(path)
        assert res.n == pts.n_points and res.features is not None
        assert _rms(res.residual_traditional) == pytest.approx(outcome.calibration.rmse_traditional, rel=1e-6)
        assert _rms(res.residual_final) == pytest.approx(outcome.calibration.rmse_final, rel=1e-6)
    report.write_residuals_from_points(path, pts, outcome)  # default: the 50 k subsample
    assert load_residuals(path).n == 50_000
