"""The rotary axis job (app.rotary) on the simulator's turning table: the axis from a cold
start without error field, one sphere centre in W with the IABC calibration and an error
field (stations and the scan while turning), the traditional calibration's radius error,
the calibration directory it writes, and the refusals."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from fixtures_rotary import R, kernel1_calibration, quick_iabc_calibration

from iabc_ros.app.rotary import (
    calibrate_axis,
    calibrate_axis_bags,
    compensate_cell_points_turning,
    load_rotary_axis,
    rotary_for_points,
    save_axis_calibration,
    select_profiles,
)
from iabc_ros.calibration import calibfile
from iabc_ros.calibration.fitting import fit_sphere
from iabc_ros.calibration.rotary import RotaryAxisError
from iabc_ros.core.errors import CalibrationFileError
from iabc_ros.core.sync import synchronise
from iabc_ros.io.rotary import RotaryJointError, RotaryTrack
from iabc_ros.sim.errorfield import DefaultField, NoError
from iabc_ros.sim.turntable import rotary_scenario, write_rotary_bag

INPUT = dict(profile_topic="/lds/profile", encoder_topic="/axes/joint_states",
             axis_names=("x", "y", "z"), time_offset_s=0.0, max_encoder_gap_s=0.02)


def _run(scenario):
    scan, enc, theta, truth = scenario.run()
    pts = synchronise(scan, enc)
    track = RotaryTrack(enc.stamp_ns, theta, "c", "/axes/joint_states")
    pts, th, _ = rotary_for_points(pts, track)
    return pts, th, track, truth


def test_axis_from_a_cold_start_without_error_field(tmp_path):
    """Through the bag: u within 20 µrad, a within 5 µm, the sphere's centre in W."""
    s = rotary_scenario(seed=7, error_field=NoError(), turn=False,
                       station_angles=(0.4, 1.9, 3.5, 5.0))
    scan, enc, theta, truth = s.run()
    bag = write_rotary_bag(tmp_path / "bag", scan, enc, theta)
    out = calibrate_axis_bags([bag], kernel1_calibration(), "c", R, input_kwargs=INPUT)
    f = out.fit
    assert np.linalg.norm(f.direction - s.table.direction) < 20e-6
    assert np.linalg.norm(f.origin - s.table.origin) < 0.005
    assert np.linalg.norm(f.center_w - s.sphere_center_w) < 0.005
    assert len(out.stations) == 4 and f.rms < 0.002
    # the cold start alone is already close; the standard errors are honest
    assert np.linalg.norm(f.cold_start["direction"] - s.table.direction) < 50e-6
    assert f.std_tilt < 20e-6 and np.all(f.std_origin < 0.005)
    assert sorted(round(st.theta, 4) for st in out.stations) == [0.4, 1.9, 3.5, 5.0]


@pytest.fixture(scope="module")
def field_scenario():
    s = rotary_scenario(seed=1, error_field=DefaultField())
    return (s, *_run(s))


def _centres_in_w(s, truth, pts, th, cal, out, traditional):
    """(K + 2, 3) the sphere centre in W at every station and both turns, their free radii
    and the known-radius form RMSE of each."""
    centres = [out.axis.to_workpiece(st.center, st.theta) for st in out.stations]
    radii = [st.radius_free for st in out.stations]
    rmse = [st.rmse for st in out.stations]
    t_rel = (pts.scan.stamp_ns - truth["start_ns"]) * 1e-9
    turn_rmse = []
    for name in ("turn_0", "turn_1"):
        a, b = s.windows[name]
        m = (t_rel >= a) & (t_rel <= b)
        sub = select_profiles(pts, m)
        P = compensate_cell_points_turning(sub, th[m], cal, out.axis, traditional=traditional)
        P = P[np.all(np.isfinite(P), axis=1)]
        fixed = fit_sphere(P, radius=R)
        keep = np.abs(fixed.residuals) < 5 * 1.4826 * np.median(np.abs(fixed.residuals)) + 1e-3
        fixed = fit_sphere(P[keep], radius=R)
        centres.append(fixed.center)
        radii.append(fit_sphere(P[keep]).radius)
        turn_rmse.append(fixed.rmse)
    return np.array(centres), np.array(radii), np.array(rmse), np.array(turn_rmse)


def test_one_centre_in_w_with_iabc_and_the_traditional_radius(field_scenario):
    """IABC: the sphere's centre in W at every station and during both turns lies within
    10 µm of the truth and within 12 µm of each other, its radius within 8 µm, the turning
    scans' form no worse than 1.5 x the stations'. The traditional hand-eye with the same
    axis fit leaves the radius tens of µm off everywhere."""
    s, pts, th, track, truth = field_scenario
    cal = quick_iabc_calibration()
    res = {}
    for trad in (False, True):
        out = calibrate_axis(pts, th, track, cal, R, traditional=trad)
        assert len(out.stations) == 3
        res[trad] = _centres_in_w(s, truth, pts, th, cal, out, trad)
    c, r, rmse, turn_rmse = res[False]
    err = np.linalg.norm(c - s.sphere_center_w, axis=1)
    spread = max(np.linalg.norm(ci - cj) for ci in c for cj in c)
    assert np.all(err < 0.010), err
    assert spread < 0.012, spread
    assert np.all(np.abs(r - R) < 0.008), r - R
    assert np.all(turn_rmse <= 1.5 * rmse.mean()), (turn_rmse, rmse)
    c_t, r_t, rmse_t, _ = res[True]
    assert np.all(np.abs(r_t - R) > 0.020), r_t - R
    assert np.all(np.abs(r_t - R) > 3 * np.abs(r - R))
    assert rmse_t.mean() > 2.5 * rmse.mean()


def test_the_calibration_directory(field_scenario, tmp_path):
    s, pts, th, track, truth = field_scenario
    cal = kernel1_calibration()
    src = calibfile.save_calibration(tmp_path / "cal", cal)
    (src / "notes.txt").write_text("kept as it is")

    def digest(d: Path) -> dict:
        return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.iterdir())}

    before = digest(src)
    out = calibrate_axis(pts, th, track, cal, R)
    dst = save_axis_calibration(src, tmp_path / "cal_axis", out)
    assert digest(src) == before
    after = digest(dst)
    assert set(after) == set(before)
    assert all(after[k] == before[k] for k in before if k != "calibration.yaml")
    # still a calibration; the section in SI; the axis read back in mm
    loaded = calibfile.load_calibration(dst)
    np.testing.assert_allclose(loaded.hand_eye.params, cal.hand_eye.params, atol=1e-12)
    ax = load_rotary_axis(dst)
    assert ax.joint == "c"
    np.testing.assert_allclose(ax.direction, out.fit.direction, atol=1e-15)
    np.testing.assert_allclose(ax.origin, out.fit.origin, atol=1e-12)
    assert load_rotary_axis(src) is None
    import yaml
    sec = yaml.safe_load((dst / "calibration.yaml").read_text())["rotary_axis"]
    assert np.allclose(np.array(sec["origin_m"]) * 1e3, s.table.origin, atol=0.02)
    assert len(sec["stations"]) == 3 and sec["std_errors"]["dof"] == 2
    assert (dst / "calibration.yaml").read_text().startswith("# iabc_ros calibration.")
    with pytest.raises(CalibrationFileError, match="already exists"):
        save_axis_calibration(src, dst, out)
    with pytest.raises(CalibrationFileError, match="new directory"):
        save_axis_calibration(src, src, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal", "cal_axis"]  # nothing left over


def test_refusals():
    cal = kernel1_calibration()
    quiet = dict(error_field=NoError(), noise_mm=0.0015, n_pixels=64)
    # two stations only
    pts, th, track, _ = _run(rotary_scenario(seed=3, station_angles=(0.0, 2.5), turn=False, **quiet))
    with pytest.raises(RotaryAxisError, match="2 usable station"):
        calibrate_axis(pts, th, track, cal, R)
    # stations that barely turn
    pts, th, track, _ = _run(rotary_scenario(seed=3, station_angles=(0.0, 0.4, 0.8), turn=False,
                                            **quiet))
    with pytest.raises(RotaryAxisError, match="barely turn"):
        calibrate_axis(pts, th, track, cal, R)
    # the wrong radius (the verification sphere's)
    with pytest.raises(RotaryAxisError, match="not the given 0.0127"):
        calibrate_axis(pts, th, track, cal, 12.7)
    # the table never turned
    pts, th, track, _ = _run(rotary_scenario(seed=3, station_angles=(1.0,), turn=False, **quiet))
    with pytest.raises(RotaryJointError, match="constant"):
        calibrate_axis(pts, th, track, cal, R)
