"""The calibration report: numbers on the page come from the calibration files, the page is
self-contained, missing pieces are said instead of failing."""

from __future__ import annotations

import argparse
import base64
import shutil
from html.parser import HTMLParser
from pathlib import Path

import pytest
import yaml

from iabc_ros.calibration.calibfile import Calibration, load_calibration, save_calibration
from iabc_ros.cli import quality as cli_quality
from iabc_ros.cli.parser import add_report_arguments
from iabc_ros.core.errors import CalibrationFileError
from iabc_ros.quality.report import write_report
from iabc_ros.quality.residuals import load_residuals, write_residuals
from iabc_ros.sim import CALIBRATION_SPHERE_RADIUS

R = CALIBRATION_SPHERE_RADIUS
PNG = b"\x89PNG\r\n\x1a\n"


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


def test_cli_report(cal_dir, tmp_path, capsys):
    d = tmp_path / "cal"
    shutil.copytree(cal_dir, d, ignore=shutil.ignore_patterns("residuals.npz", "report*"))
    ap = argparse.ArgumentParser()
    add_report_arguments(ap)
    out = tmp_path / "elsewhere" / "r.html"
    args = ap.parse_args([str(d), "--out", str(out), "--no-pdp", "--top", "3"])
    assert cli_quality.cmd_report(args, lambda *a: None) == 0
    assert capsys.readouterr().out.strip() == str(out)
    page = _parse(out)
    assert {i["title"] for i in page.imgs} == {"rmse_iterations.png", "leaderboard.png"}
    assert page.body.count("hgbm_ray_a") >= 2
    assert sorted(f.name for f in (tmp_path / "elsewhere" / "report").iterdir()) == \
        ["leaderboard.png", "rmse_iterations.png"]
    assert not (d / "report.html").exists()
    assert load_calibration(d).model is not None  # the directory is untouched (sha256 fine)
