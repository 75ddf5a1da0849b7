"""Residuals of a verification scan against x_s and α (quality.verifyplot): the residuals to
the fitted artifact, their binning, the structure a known field leaves on a head-on plate,
the report file and ``iabc verify --report``."""

from __future__ import annotations

import numpy as np
import pytest

from iabc_ros.calibration.calibfile import Calibration, save_calibration
from iabc_ros.core.sync import synchronise
from iabc_ros.quality.verify import ArtifactSpec, verify_points
from iabc_ros.quality.verifyplot import (
    artifact_residuals,
    binned_residuals,
    fig_verification_residuals,
    verification_residuals_of_points,
    write_verification_report,
)
from iabc_ros.sim.errorfield import RealisticField
from iabc_ros.sim.freeform import plate_scenario
from iabc_ros.sim.scenarios import default_hand_eye


class FieldModel:
    """The simulator's own field as the error model: what a perfect Kernel 2 would learn."""

    def __init__(self, field):
        self.field = field

    def predict(self, X):
        X = np.asarray(X, dtype=float)
        return np.column_stack(self.field.delta(X[:, 0], X[:, 1], X[:, 2], X[:, 3]))


@pytest.fixture(scope="module")
def head_on_plate():
    field = RealisticField()
    scen, truth = plate_scenario(0.0, 0.0, error_field=field, name="plate")
    scan, enc, _ = scen.run()
    he = default_hand_eye()
    cal = Calibration(hand_eye=he, traditional=he, sphere_radius=10.0, emitter_z=80.0,
                      model=FieldModel(field))
    p0, n0, _ = truth.faces["plate"]
    spec = ArtifactSpec("plane", 0.0, tuple(p0), tuple(n0))
    return scen, synchronise(scan, enc), cal, spec


def test_residuals_are_the_signed_distances_of_the_verify_fit():
    rng = np.random.default_rng(0)
    # a sphere of radius 12.7 with a known radial offset per point
    u = rng.normal(size=(4000, 3))
    u[:, 2] = np.abs(u[:, 2])
    u /= np.linalg.norm(u, axis=1)[:, None]
    off = rng.normal(0.0, 0.002, len(u))
    P = np.array([1.0, -2.0, 3.0]) + (12.7 + off)[:, None] * u
    P[:5] = np.nan
    spec = ArtifactSpec("sphere", 12.7)
    r, kept = artifact_residuals(P, spec)
    assert np.all(np.isnan(r[:5])) and not kept[:5].any()
    ok = np.isfinite(r)
    assert np.corrcoef(r[ok], off[ok])[0, 1] > 0.999
    res = verify_points(P[5:], spec)
    assert kept.sum() == res.n_used
    assert np.sqrt(np.mean(r[kept] ** 2)) == pytest.approx(res.rmse_mm, rel=1e-9)
    # a plane: positive on the side of the true normal whatever the fit's sign
    xy = rng.uniform(-10, 10, size=(3000, 2))
    Q = np.c_[xy, 0.001 * xy[:, 0]]
    for n in ((0, 0, 1.0), (0, 0, -1.0)):
        r, _ = artifact_residuals(Q, ArtifactSpec("plane", 0.0, (0, 0, 0), n))
        assert np.sign(np.corrcoef(r, Q[:, 2] - Q[:, 2].mean())[0, 1]) == np.sign(n[2])


def test_binning_median_band_and_thin_bins():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 10, 20000)
    r = 0.01 * x + rng.normal(0, 0.001, x.size)
    b = binned_residuals(np.r_[x, 10.5], np.r_[r, 0.0], np.linspace(0, 11, 12), min_count=30)
    assert b.count[:10].sum() == x.size and b.count[10] == 1
    assert np.isnan(b.median[10]) and np.isnan(b.p05[10])
    np.testing.assert_allclose(b.median[:10], 0.01 * b.centre[:10], atol=2e-4)
    assert np.all(b.p05[:10] < b.median[:10]) and np.all(b.median[:10] < b.p95[:10])
    assert b.peak_to_peak == pytest.approx(0.09, abs=1e-3)


def test_head_on_plate_shows_the_field_along_the_line_for_the_hand_eye_alone(head_on_plate, tmp_path):
    _, pts, cal, spec = head_on_plate
    vr = verification_residuals_of_points(pts, cal, spec)
    trad, iabc = vr.methods["traditional"], vr.methods["iabc"]
    # the same points on the same abscissae
    np.testing.assert_array_equal(trad.binned["x_s"].edges, iabc.binned["x_s"].edges)
    assert trad.binned["x_s"].count.sum() > 20000
    ptp_t = {k: b.peak_to_peak * 1e3 for k, b in trad.binned.items()}  # µm
    ptp_i = {k: b.peak_to_peak * 1e3 for k, b in iabc.binned.items()}
    # the realistic field bends the plate along the laser line: tens of µm for the hand-eye
    # alone, a few tenths with the field compensated
    assert ptp_t["x_s"] > 10.0 and ptp_t["alpha"] > 10.0
    assert ptp_i["x_s"] < 0.2 * ptp_t["x_s"] and ptp_i["alpha"] < 0.2 * ptp_t["alpha"]
    assert iabc.rmse_mm < 0.3 * trad.rmse_mm
    # the band holds the median and the noise, the residuals are the verify fit's
    bt = trad.binned["x_s"]
    ok = np.isfinite(bt.median)
    assert ok.sum() >= 20 and np.all(bt.p05[ok] <= bt.median[ok]) and np.all(bt.median[ok] <= bt.p95[ok])
    assert np.nanmax(np.abs(iabc.binned["x_s"].median)) * 1e3 < 2.0
    png = fig_verification_residuals(vr)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    html = write_verification_report(vr, tmp_path / "out" / "verify.html")
    text = html.read_text(encoding="utf-8")
    assert "data:image/png;base64," in text and "Binned residuals over x_s" in text
    assert "traditional" in text and "IABC" in text
    p = write_verification_report(vr, tmp_path / "verify.png")
    assert p.read_bytes()[:4] == b"\x89PNG"
    doc = vr.as_dict()
    assert doc["methods"]["traditional"]["binned"]["x_s"]["peak_to_peak_m"] == pytest.approx(ptp_t["x_s"] * 1e-6)


def test_iabc_verify_writes_the_report(head_on_plate, tmp_path, capsys):
    from iabc_ros.cli.parser import main
    from iabc_ros.sim.scenarios import write_simulation

    scen, _, cal, spec = head_on_plate
    cal_dir = save_calibration(tmp_path / "cal", Calibration(hand_eye=cal.hand_eye, traditional=cal.traditional,
                                                             sphere_radius=10.0, emitter_z=80.0))
    write_simulation(tmp_path / "bags", [scen])
    plane = [str(v) for v in (*(np.asarray(spec.plane_point) / 1000.0), *spec.plane_normal)]
    out = tmp_path / "verify.html"
    assert main(["--quiet", "verify", str(tmp_path / "bags" / "plate"), "--calibration", str(cal_dir),
                 "--artifact", "plane", "--plane", *plane, "--report", str(out)]) == 0
    assert "residuals against x_s and alpha" in capsys.readouterr().out
    text = out.read_text(encoding="utf-8")
    assert "data:image/png;base64," in text and "plate" in text
