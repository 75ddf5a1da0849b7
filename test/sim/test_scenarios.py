"""The synthetic cell: ray casting, error convention, features, coverage, clocks, files."""

import math

import numpy as np
import pytest

from iabc_ros.sim.errorfield import DefaultField, LinearField, NoError
from iabc_ros.sim import (
    CALIBRATION_SPHERE_RADIUS,
    SimulationError,
    artifacts_from_truth,
    calibration_scenario,
    error_field_from_truth,
    hand_eye_from_truth,
    load_truth,
    nominal_hand_eye,
    pixel_directions,
    verification_scenarios,
    write_simulation,
)
from iabc_ros.plan import laser_axes_in_workpiece
from iabc_ros.core.types import HandEye

CLEAN = dict(noise_mm=0.0, noise_x_mm=0.0, spike_fraction=0.0)


def _true_points(scan, truth):
    """Forward model with the TRUE hand-eye and TRUE tool position of the true (x_s, z_s)."""
    he = truth["hand_eye"]
    R = he.rotation
    tool = truth["per_profile"]["tool_position"][scan.profile_index()]
    pp = truth["per_point"]
    return tool + he.translation + np.outer(pp["x_s_true"], R[:, 0]) + np.outer(pp["z_s_true"], R[:, 2])


def _measured_points(scan, truth):
    he = truth["hand_eye"]
    R = he.rotation
    tool = truth["per_profile"]["tool_position"][scan.profile_index()]
    return tool + he.translation + np.outer(scan.x_s, R[:, 0]) + np.outer(scan.z_s, R[:, 2])


@pytest.fixture(scope="module")
def calib():
    sc = calibration_scenario(seed=0)
    return sc, *sc.run()


@pytest.fixture(scope="module")
def calib_clean():
    sc = calibration_scenario(seed=1, n_layers=(3, 3), error_field=NoError(), **CLEAN)
    return sc, *sc.run()


@pytest.fixture(scope="module")
def verif_clean():
    out = {}
    for s in verification_scenarios(seed=2, error_field=NoError(), **CLEAN):
        out[s.name] = (s, *s.run())
    return out


# ----------------------------------------------------------------------------- geometry


def test_sphere_points_lie_on_the_true_sphere(calib_clean):
    sc, scan, enc, truth = calib_clean
    assert scan.n_points > 10_000
    P = _measured_points(scan, truth)  # NoError, no noise: measured == true
    np.testing.assert_array_equal(scan.x_s, truth["per_point"]["x_s_true"])
    s = sc.scene[0]
    r = np.linalg.norm(P - s.center, axis=1) - s.radius
    assert np.abs(r).max() < 1e-9


def test_cylinder_points_lie_on_the_pin_gauge(verif_clean):
    for name in ("pin_gauge_pos1", "pin_gauge_pos2"):
        sc, scan, enc, truth = verif_clean[name]
        assert scan.n_points > 10_000, name
        cyl = sc.scene[0]
        w = _measured_points(scan, truth) - cyl.axis_point
        radial = np.linalg.norm(w - np.outer(w @ cyl.axis_dir, cyl.axis_dir), axis=1)
        assert np.abs(radial - cyl.radius).max() < 1e-9, name
        assert np.isclose(2 * cyl.radius, 9.0)


def test_step_gauge_points_lie_on_the_planes_and_faces(verif_clean):
    for name in ("step_gauge_pos1", "step_gauge_pos2"):
        sc, scan, enc, truth = verif_clean[name]
        g = sc.scene[0]
        P = _measured_points(scan, truth)
        n = g.normal
        h = P @ n
        up, lo = n @ g.upper_plane_point, n @ g.lower_plane_point
        assert np.isclose(up - lo, 10.0, atol=1e-12)
        on_up = np.abs(h - up) < 1e-9
        on_lo = np.abs(h - lo) < 1e-9
        # both planes are seen, in comparable amounts
        assert on_up.sum() > 5000 and on_lo.sum() > 5000, name
        # every other point is on a box face (step face / block sides)
        rest = P[~(on_up | on_lo)]
        dist = np.full(len(rest), np.inf)
        for b in g._boxes():
            q = (rest - b.center) @ b.rotation
            dist = np.minimum(dist, np.abs(np.max(np.abs(q) - b.half_size, axis=1)))
        assert dist.size == 0 or dist.max() < 1e-9


# ----------------------------------------------------------------------------- error convention


def test_measured_plus_delta_is_the_true_point(calib):
    sc, scan, enc, truth = calib
    clean = calibration_scenario(seed=0, n_layers=(3, 2), **CLEAN)
    scan, enc, truth = clean.run()
    pp = truth["per_point"]
    field = truth["error_field"]
    assert isinstance(field, DefaultField)
    dx, dz = field.delta(pp["x_s_true"], pp["dsz"], pp["alpha"], pp["beta"])
    np.testing.assert_allclose(scan.x_s + dx, pp["x_s_true"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(scan.z_s + dz, pp["z_s_true"], rtol=0, atol=1e-12)
    # the measured point stays on its pixel's ray (range error only)
    d = pixel_directions(sc.config.n_pixels)[scan.pixel]
    np.testing.assert_allclose(scan.x_s * d[:, 2] - (scan.z_s - 80.0) * d[:, 0], 0.0, atol=1e-12)
    # realistic magnitudes on the calibration data: tens of µm, not zero
    assert 0.005 < np.std(dz) < 0.08
    # the true points lie on the sphere, the measured ones do not
    s = clean.scene[0]
    r_true = np.linalg.norm(_true_points(scan, truth) - s.center, axis=1) - s.radius
    r_meas = np.linalg.norm(_measured_points(scan, truth) - s.center, axis=1) - s.radius
    assert np.abs(r_true).max() < 1e-9
    assert 0.005 < np.sqrt(np.mean(r_meas ** 2)) < 0.05


def test_simulator_features_match_the_geometry(calib):
    sc, scan, enc, truth = calib
    he = truth["hand_eye"]
    s = sc.scene[0]
    pp = truth["per_point"]
    n_w = (_true_points(scan, truth) - s.center) / s.radius
    n_s = n_w @ he.rotation
    I = np.stack([-pp["x_s_true"], np.zeros(scan.n_points), 80.0 - pp["z_s_true"]], axis=1)
    alpha = np.arctan2(I[:, 2] * n_s[:, 0] - I[:, 0] * n_s[:, 2], I[:, 0] * n_s[:, 0] + I[:, 2] * n_s[:, 2])
    beta = np.arctan2(-n_s[:, 1], n_s[:, 2])
    np.testing.assert_allclose(pp["alpha"], alpha, atol=1e-9)
    np.testing.assert_allclose(pp["beta"], beta, atol=1e-9)
    np.testing.assert_allclose(pp["dsz"], 80.0 - pp["z_s_true"], atol=1e-12)


# ----------------------------------------------------------------------------- coverage


def test_calibration_scenario_size_and_coverage(calib):
    sc, scan, enc, truth = calib
    pp = truth["per_point"]
    assert 200_000 <= scan.n_points <= 300_000
    xs, dsz, a, b = pp["x_s_true"], pp["dsz"], pp["alpha"], pp["beta"]
    assert xs.min() < -7.5 and xs.max() > 7.5
    assert dsz.min() < 74.0 and dsz.max() > 86.5
    assert np.quantile(a, 0.01) < -0.8 and np.quantile(a, 0.99) > 0.8
    assert np.quantile(b, 0.01) < -0.6 and np.quantile(b, 0.99) > 0.6
    edges = np.quantile(xs, np.linspace(0, 1, 11))
    dbins = np.linspace(72.0, 88.0, 9)
    for i in range(10):
        m = (xs >= edges[i]) & (xs <= edges[i + 1])
        filled = np.histogram(dsz[m], dbins)[0] >= 50
        assert filled.sum() >= 5, f"x_s decile {i}: {filled.sum()} depth bins"
        # and within each decile, both signs of alpha are seen
        assert (a[m] < -0.3).sum() > 100 and (a[m] > 0.3).sum() > 100
    # measured points within the measuring range, no point beyond the incidence cut-off
    assert scan.z_s.min() >= -8.0 and scan.z_s.max() <= 8.0
    assert pp["incidence"].max() < math.radians(75.0)
    # steep incidence is thinned out
    steep = pp["incidence"] > math.radians(65.0)
    assert 0 < steep.mean() < 0.1


def test_rotated_sensor_sweeps_along_machine_x():
    he = HandEye(np.array([1.5, 3.0, -130.0]), np.array([0.01, -0.02, np.pi / 2]))
    u, v = laser_axes_in_workpiece(nominal_hand_eye(he))
    np.testing.assert_allclose(u, [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(np.abs(v), [1, 0, 0], atol=1e-12)
    sc = calibration_scenario(seed=0, n_layers=(3, 3), hand_eye=he)
    scan, enc, truth = sc.run()
    tool = truth["per_profile"]["tool_position"]
    assert np.ptp(tool[:, 0]) > 15.0  # sweeps along X ...
    assert 15.0 < np.ptp(tool[:, 1]) < 30.0  # ... offsets along Y
    assert scan.n_points > 50_000
    assert np.quantile(truth["per_point"]["alpha"], 0.01) < -0.8


# ----------------------------------------------------------------------------- determinism


def test_same_seed_same_data_different_seed_different_data():
    a = calibration_scenario(seed=3, n_layers=(2, 2)).run()
    b = calibration_scenario(seed=3, n_layers=(2, 2)).run()
    c = calibration_scenario(seed=4, n_layers=(2, 2)).run()
    for name in ("stamp_ns", "offsets", "x_s", "z_s", "pixel"):
        np.testing.assert_array_equal(getattr(a[0], name), getattr(b[0], name))
    np.testing.assert_array_equal(a[1].stamp_ns, b[1].stamp_ns)
    np.testing.assert_array_equal(a[1].position, b[1].position)
    assert not np.array_equal(a[0].stamp_ns, c[0].stamp_ns)
    n = min(a[0].n_points, c[0].n_points)
    assert not np.array_equal(a[0].z_s[:n], c[0].z_s[:n])


# ----------------------------------------------------------------------------- clocks and motion


def test_clocks_are_independent_and_rates_as_configured():
    sc = calibration_scenario(seed=5, n_layers=(2, 2), profile_rate_hz=400.0, encoder_rate_hz=1000.0)
    scan, enc, truth = sc.run()
    ts, te = scan.stamp_ns, enc.stamp_ns
    assert ts.dtype == np.int64 and te.dtype == np.int64
    assert ts[0] > 1_600_000_000 * 10**9  # a realistic ROS time
    assert np.all(np.diff(te) > 0) and np.all(np.diff(ts) > 0)
    assert np.isin(ts, te).mean() < 0.05  # not a subset of the encoder stamps
    np.testing.assert_allclose(np.median(np.diff(te)), 1e6, atol=1)
    np.testing.assert_allclose(np.median(np.diff(ts)), 2.5e6, atol=1)
    assert te[0] < ts[0] and te[-1] > ts[-1]  # encoders bracket every profile
    # encoders sample the trajectory; the true pose at exposure interpolates them closely
    pos = np.stack([np.interp(ts, te, enc.position[:, k]) for k in range(3)], axis=1)
    assert np.abs(pos - truth["per_profile"]["tool_position"]).max() < 1e-4
    # constant sweep speed while recording (20 mm/s by default)
    tool = truth["per_profile"]["tool_position"]
    step = np.linalg.norm(np.diff(tool, axis=0), axis=1)
    np.testing.assert_allclose(np.median(step), 20.0 / 400.0, rtol=1e-3)


def test_latency_shifts_the_stamps_not_the_exposure():
    a = calibration_scenario(seed=6, n_layers=(2, 1)).run()
    b = calibration_scenario(seed=6, n_layers=(2, 1), stamp_latency_s=0.0123).run()
    np.testing.assert_array_equal(b[0].stamp_ns - a[0].stamp_ns, 12_300_000)
    np.testing.assert_array_equal(a[0].z_s, b[0].z_s)
    np.testing.assert_array_equal(b[2]["per_profile"]["exposure_ns"], a[0].stamp_ns)


def test_encoder_jitter_and_noise_options():
    sc = calibration_scenario(seed=7, n_layers=(1, 1), encoder_jitter_s=2e-5, encoder_noise_mm=0.001)
    scan, enc, truth = sc.run()
    d = np.diff(enc.stamp_ns)
    assert d.min() > 0 and d.std() > 1000  # jittered but increasing
    start = truth["start_ns"]
    exact = sc.path.position((enc.stamp_ns - start) * 1e-9)
    err = enc.position - exact
    assert 0.0005 < err.std() < 0.002


def test_noise_spikes_and_dropouts_are_realistic():
    sc = calibration_scenario(seed=8, n_layers=(3, 2), error_field=NoError(), spike_fraction=2e-3)
    scan, enc, truth = sc.run()
    pp = truth["per_point"]
    spike = pp["spike"]
    assert 0.001 < spike.mean() < 0.003
    ez = scan.z_s - pp["z_s_true"]
    ex = scan.x_s - pp["x_s_true"]
    assert 0.0012 < ez[~spike].std() < 0.0018  # 1.5 µm default
    assert 0.0003 < ex[~spike].std() < 0.0007
    assert np.abs(ez[spike]).min() > 0.04 and np.abs(ez[spike]).max() < 0.51
    c = truth["counts"]
    assert c["dropped_incidence"] > 0 and c["in_range"] < c["hits"]


def test_verification_scenarios_are_named_and_see_their_artifact(verif_clean):
    names = sorted(verif_clean)
    assert names == sorted(["big_sphere_pos1", "big_sphere_pos2", "pin_gauge_pos1", "pin_gauge_pos2",
                            "step_gauge_pos1", "step_gauge_pos2"])
    centres = {1: [], 2: []}
    for name, (sc, scan, enc, truth) in verif_clean.items():
        assert len(sc.scene) == 1
        assert 25_000 <= scan.n_points <= 70_000, (name, scan.n_points)
        a = sc.scene[0]
        c = getattr(a, "center", getattr(a, "axis_point", getattr(a, "origin", None)))
        assert np.linalg.norm(c[:2]) > 30.0  # away from the calibration sphere
        centres[int(name[-1])].append(c)
    for pos, cs in centres.items():  # the artifacts of one turntable position are apart
        d = [np.linalg.norm(p - q) for i, p in enumerate(cs) for q in cs[i + 1:]]
        assert min(d) > 30.0
    # position 2 differs from position 1 by a rotation / tilt
    p1 = verif_clean["pin_gauge_pos1"][0].scene[0].axis_dir
    p2 = verif_clean["pin_gauge_pos2"][0].scene[0].axis_dir
    assert math.degrees(math.acos(abs(p1 @ p2))) > 20.0
    with pytest.raises(SimulationError):
        verification_scenarios(names=["pin_gauge_pos9"])


def test_bundled_scenarios_layering_and_plates():
    """What scripts/make_bags.py writes: the calibration scan on 5 × 5 arcs and 5 × 5 sweeps
    along the laser line (``iabc plan-path``'s default path), six verification scans, three flat plates (untilted, 0.6 rad
    about the sensor's Y and X axes), all with distinct seeds."""
    from iabc_ros.sim.freeform import BUNDLED_PLATES, bundled_plate_scenarios
    from iabc_ros.sim.scenarios import bundled_scenarios

    plates = bundled_plate_scenarios(20230)
    scen = bundled_scenarios(20230) + [s for s, _ in plates]
    names = [s.name for s in scen]
    assert names[0] == "calibration" and len(set(names)) == len(names) == 10
    cal = scen[0]
    assert (cal.path.meta["n_x"], cal.path.meta["n_z"]) == (5, 5)
    assert tuple(cal.path.meta["lengthwise"]) == (5, 5) and cal.path.n_sweeps == 25 + 25
    assert cal.storage == "sqlite3"
    assert {s.storage for s in scen[1:]} == {"mcap"}
    assert len({s.config.seed for s in scen}) == len(scen)
    assert [s.name for s, _ in plates] == [n for n, _, _ in BUNDLED_PLATES] == names[7:]
    R = cal.config.hand_eye.rotation
    for (s, truth), (_, tx, ty) in zip(plates, BUNDLED_PLATES):
        (plate,) = s.scene
        n_s = R.T @ plate.normal  # the plate's normal in the true sensor frame
        assert math.atan2(n_s[0], n_s[2]) == pytest.approx(ty, abs=1e-12)
        assert math.atan2(-n_s[1], math.hypot(n_s[0], n_s[2])) == pytest.approx(tx, abs=1e-12)
        np.testing.assert_allclose(truth.faces["plate"][1], plate.normal)
    assert sorted((tx, ty) for _, tx, ty in BUNDLED_PLATES) == [(0.0, 0.0), (0.0, 0.6), (0.6, 0.0)]


# ----------------------------------------------------------------------------- files


def test_write_simulation_truth_and_bags_round_trip(tmp_path):
    bagio = pytest.importorskip("iabc_ros.io.bag")
    he = HandEye(np.array([1.0, -2.0, -131.0]), np.array([0.02, 0.01, -0.03]))
    scen = [calibration_scenario(seed=9, n_layers=(1, 1), hand_eye=he, error_field=LinearField()),
            *verification_scenarios(seed=9, hand_eye=he, names=["step_gauge_pos2"])]
    lines = []
    doc = write_simulation(tmp_path / "sim", scen, seed=9, progress=lines.append)
    assert len(lines) == 2 and "calibration" in lines[0]
    truth = load_truth(tmp_path / "sim")
    assert truth["bags"] == ["calibration", "step_gauge_pos2"]
    assert truth == load_truth(tmp_path / "sim" / "truth.yaml")
    assert doc["seed"] == 9
    he2 = hand_eye_from_truth(truth)
    np.testing.assert_allclose(he2.translation, he.translation, atol=1e-12)
    np.testing.assert_allclose(he2.angles, he.angles)
    np.testing.assert_allclose(np.asarray(truth["hand_eye"]["matrix_m"])[:3, 3], he.translation * 1e-3)
    assert isinstance(error_field_from_truth(truth), LinearField)
    arts = artifacts_from_truth(truth)
    assert set(arts) == {"calibration_sphere", "step_gauge_pos2"}
    np.testing.assert_allclose(arts["calibration_sphere"].radius, CALIBRATION_SPHERE_RADIUS)
    g = arts["step_gauge_pos2"]
    np.testing.assert_allclose(g.rotation, scen[1].scene[0].rotation)
    assert truth["scenarios"][1]["storage"] == "mcap" and truth["scenarios"][0]["storage"] == "sqlite3"
    # the bags hold what the simulator produced (float32 metres)
    scan0, enc0, _ = scen[0].run()
    scan, enc, rep = bagio.read_cell_bag(tmp_path / "sim" / "calibration")
    np.testing.assert_array_equal(scan.stamp_ns, scan0.stamp_ns)
    np.testing.assert_array_equal(scan.pixel, scan0.pixel)
    np.testing.assert_allclose(scan.z_s, scan0.z_s, atol=1e-5)
    np.testing.assert_allclose(enc.position, enc0.position, atol=1e-9)
    # refuses to overwrite unless asked
    with pytest.raises(SimulationError):
        write_simulation(tmp_path / "sim", scen[:1])
    write_simulation(tmp_path / "sim", scen[:1], overwrite=True)
    with pytest.raises(SimulationError):
        load_truth(tmp_path / "nothing")
