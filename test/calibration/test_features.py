"""Algorithm 1: features (x_s, d_SZ, alpha, beta) and targets (dx_s, dz_s)."""
import numpy as np
import pytest

from iabc_ros import sim
from iabc_ros.sim.errorfield import DefaultField
from iabc_ros.core.errors import CalibrationError
from iabc_ros.calibration.features import apply_delta, feature_ranges, features_from_normals, sphere_features_targets
from iabc_ros.core.types import HandEye

from synth_lds import HE_A, HE_B, alpha_beta, calibration_scan


def _feat(x, z, n, zl=80.0):
    return features_from_normals(np.atleast_1d(x), np.atleast_1d(z), np.atleast_2d(n), zl)[0]


def test_alpha_beta_sign_conventions_hand_made():
    # normal along +Z_S straight below the emitter: both angles 0, d_SZ = z_L - z_s
    f = _feat(0.0, 2.0, [0, 0, 1])
    np.testing.assert_allclose(f, [0.0, 78.0, 0.0, 0.0], atol=1e-15)
    # surface tilted so that its normal leans towards +X_S: alpha = +tilt
    th = 0.3
    assert _feat(0.0, 0.0, [np.sin(th), 0, np.cos(th)])[2] == pytest.approx(th)
    assert _feat(0.0, 0.0, [-np.sin(th), 0, np.cos(th)])[2] == pytest.approx(-th)
    # flat surface seen off-axis at x_s = +5: the reverse ray leans to -X, so alpha > 0
    assert _feat(5.0, 0.0, [0, 0, 1])[2] == pytest.approx(np.arctan2(5.0, 80.0))
    assert _feat(-5.0, 0.0, [0, 0, 1])[2] == pytest.approx(-np.arctan2(5.0, 80.0))
    # normal towards the ray itself: alpha = 0 anywhere on the line
    I = np.array([-6.0, 0.0, 80.0 - 3.0])
    assert _feat(6.0, 3.0, I / np.linalg.norm(I))[2] == pytest.approx(0.0, abs=1e-15)
    # beta = atan2(-n_y, n_z): a normal leaning towards -Y_S gives beta > 0
    ph = 0.4
    assert _feat(1.0, 0.0, [0, -np.sin(ph), np.cos(ph)])[3] == pytest.approx(ph)
    assert _feat(1.0, 0.0, [0, np.sin(ph), np.cos(ph)])[3] == pytest.approx(-ph)
    # a normal given facing away from the sensor is flipped first
    n = np.array([0.2, -0.3, 0.9])
    n /= np.linalg.norm(n)
    np.testing.assert_allclose(_feat(2.0, 1.0, -n), _feat(2.0, 1.0, n), atol=1e-15)


def test_features_agree_with_simulator_and_independent_formula():
    rng = np.random.default_rng(0)
    x = rng.uniform(-8, 8, 1000)
    z = rng.uniform(-8, 8, 1000)
    n = rng.normal(size=(1000, 3))
    n[:, 2] = np.abs(n[:, 2]) + 0.5
    n /= np.linalg.norm(n, axis=1)[:, None]
    X = features_from_normals(x, z, n, 80.0)
    dsz, a, b, _ = sim.incidence_features(x, z, n, 80.0)
    np.testing.assert_allclose(X[:, 1], dsz)
    np.testing.assert_allclose(X[:, 2], a, atol=1e-14)
    np.testing.assert_allclose(X[:, 3], b, atol=1e-14)
    face = (-x) * n[:, 0] + (80 - z) * n[:, 2] > 0
    a2, b2 = alpha_beta(x[face], z[face], n[face], 80.0)
    np.testing.assert_allclose(X[face, 2], a2, atol=1e-14)
    np.testing.assert_allclose(X[face, 3], b2, atol=1e-14)


def test_range_error_targets_are_exact_with_true_hand_eye():
    e = lambda x, d, a, b: 0.012 - 0.03 * a ** 2 + 0.002 * x + 0.004 * np.sin(3 * b)  # noqa: E731
    s = calibration_scan(HE_B, seed=2, noise=0.0, range_error=e, n_profiles=20)
    fs = sphere_features_targets(s.x_s, s.z_s, s.tool_position, HE_B, radius=10.0,
                                 center=np.zeros(3))
    assert fs.n_valid == s.n
    np.testing.assert_allclose(fs.Y, s.delta_true, atol=1e-10)
    # the features of the measured point approach those of the true point
    assert np.max(np.abs(fs.X[:, 2] - s.features_true[:, 2])) < 0.02
    assert np.max(np.abs(fs.X[:, 3] - s.features_true[:, 3])) < 0.02
    # applying the targets lands the points on the sphere
    xc, zc = apply_delta(s.x_s, s.z_s, fs.Y)
    from iabc_ros.core.geometry import lds_to_workpiece
    P = lds_to_workpiece(xc, zc, s.tool_position, HE_B)
    assert np.max(np.abs(np.linalg.norm(P, axis=1) - 10.0)) < 1e-9


def test_targets_reproduce_simulator_field_up_to_noise():
    sc = sim.calibration_scenario(seed=4, n_layers=(3, 3), error_field=DefaultField(seed=2),
                                  spike_fraction=0.0)
    scan_, _, truth = sc.run()
    p = truth["per_profile"]["tool_position"][scan_.profile_index()]
    he = truth["hand_eye"]
    fs = sphere_features_targets(scan_.x_s, scan_.z_s, p, he, radius=sc.scene[0].radius,
                                 center=sc.scene[0].center)
    pp = truth["per_point"]
    v = fs.valid
    assert v.mean() > 0.99
    err_z = fs.Y[v, 1] - pp["dz"][v]
    err_x = fs.Y[v, 0] - pp["dx"][v]
    assert np.std(pp["dz"]) > 0.005                 # the field is tens of µm ...
    assert np.sqrt(np.mean(err_z ** 2)) < 0.0025     # ... the targets match to noise (1.5 µm)
    assert np.sqrt(np.mean(err_x ** 2)) < 0.001
    assert np.median(np.abs(fs.X[v, 2] - pp["alpha"][v])) < 2e-3
    # with the fitted centre (the paper's step) the part of the field that looks like a shift
    # of the sphere is absorbed by the centre; the rest is still reproduced
    fs2 = sphere_features_targets(scan_.x_s, scan_.z_s, p, he, radius=sc.scene[0].radius)
    v2 = fs2.valid
    assert np.corrcoef(fs2.Y[v2, 1], pp["dz"][v2])[0, 1] > 0.8
    assert np.linalg.norm(fs2.center_W - sc.scene[0].center) < 0.05
    assert fs2.fit_rmse < np.std(pp["dz"])


def test_rays_missing_the_sphere_are_invalid():
    s = calibration_scan(HE_A, seed=1, noise=0.0, n_profiles=10)
    x = s.x_s.copy()
    z = s.z_s.copy()
    z[:25] -= 4.0          # pushed 4 mm beyond the sphere along -Z_S: many of those rays miss it
    fs = sphere_features_targets(x, z, s.tool_position, HE_A, radius=10.0, center=np.zeros(3))
    assert not np.all(fs.valid[:25])
    assert np.all(np.isnan(fs.Y[~fs.valid]))
    assert np.all(np.isfinite(fs.X))
    assert fs.valid[25:].all()


def test_feature_ranges_and_errors():
    X = np.array([[0, 1, 2, 3], [4, -5, 6, np.nan], [1, 1, 1, 1.0]])
    fr = feature_ranges(X)
    np.testing.assert_allclose(fr, [[0, 1], [1, 1], [1, 2], [1, 3]])
    with pytest.raises(CalibrationError):
        sphere_features_targets(np.zeros(3), np.zeros(2), np.zeros((3, 3)), HandEye(), radius=10.0)
