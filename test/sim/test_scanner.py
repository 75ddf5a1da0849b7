"""The simulated sensor: the fan of rays, the incidence features, refused or blind inputs."""

import numpy as np
import pytest

from iabc_ros.core.geometry import rot_x, rot_y
from iabc_ros.plan import calibration_path
from iabc_ros.sim import SimConfig, SimulationError, Sphere, incidence_features, pixel_directions, simulate_scan


def test_hand_made_feature_configurations():
    # normal equal to the reverse incident vector -> alpha = beta = 0
    x, z = np.array([3.0, -5.0, 0.0]), np.array([1.0, -2.0, 0.0])
    I = np.stack([-x, np.zeros(3), 80.0 - z], axis=1)
    dsz, a, b, inc = incidence_features(x, z, I / np.linalg.norm(I, axis=1, keepdims=True))
    np.testing.assert_allclose(a, 0.0, atol=1e-15)
    np.testing.assert_allclose(b, 0.0, atol=1e-15)
    np.testing.assert_allclose(inc, 0.0, atol=1e-7)
    np.testing.assert_allclose(dsz, 80.0 - z)
    # normal = Ry(+θ) I (tilted in XZ by +θ, right hand about +Y) -> alpha = +θ
    for th in (0.3, -0.6, 1.1):
        n = (rot_y(th) @ I.T).T
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        _, a, b, inc = incidence_features(x, z, n)
        np.testing.assert_allclose(a, th, atol=1e-12)
        np.testing.assert_allclose(b, 0.0, atol=1e-12)
        np.testing.assert_allclose(inc, abs(th), atol=1e-7)
    # at x_s = 0: normal tilted towards -Y by φ (Rx(+φ) about +X) -> beta = +φ
    n = rot_x(0.4) @ np.array([0.0, 0.0, 1.0])
    _, a, b, _ = incidence_features(np.zeros(1), np.zeros(1), n[None, :])
    assert n[1] < 0
    np.testing.assert_allclose(b, 0.4, atol=1e-12)
    np.testing.assert_allclose(a, 0.0, atol=1e-12)
    # a normal pointing away from the sensor is flipped, not reported at 180°
    _, a, b, inc = incidence_features(np.zeros(1), np.zeros(1), -n[None, :])
    np.testing.assert_allclose([a[0], b[0], inc[0]], [0.0, 0.4, 0.4], atol=1e-12)


def test_fan_spans_the_field_of_view():
    d = pixel_directions(800)
    assert d.shape == (800, 3)
    np.testing.assert_allclose(d[:, 1], 0.0)
    x0 = 80.0 * d[:, 0] / -d[:, 2]  # x at z_s = 0
    np.testing.assert_allclose(x0[[0, -1]], [-7.5, 7.5])
    x_far = 88.0 * d[:, 0] / -d[:, 2]
    assert 7.8 < x_far.max() < 8.5


def test_empty_or_blind_inputs():
    with pytest.raises(SimulationError):
        simulate_scan([], calibration_path(), SimConfig())
    for bad in (SimConfig(n_pixels=0), SimConfig(profile_rate_hz=0.0), SimConfig(noise_mm=-1.0)):
        with pytest.raises(SimulationError):
            simulate_scan(Sphere((0, 0, 0), 10.0), calibration_path(n_x=1, n_z=1), bad)
    far = Sphere((500.0, 0, 0), 5.0)
    scan, enc, truth = simulate_scan(far, calibration_path(n_x=1, n_z=1), SimConfig(n_pixels=50))
    assert scan.n_points == 0 and scan.n_profiles > 0 and len(enc) > 0


def test_scene_pose_moves_the_scene():
    """A scene at a fixed pose (rotated about its centre and shifted) scans as the scene
    placed there: the same pixels, the same points to rounding."""
    path = calibration_path(n_x=1, n_z=2)
    cfg = SimConfig(n_pixels=64, profile_rate_hz=200.0, encoder_rate_hz=500.0, seed=2)
    shift = np.array([0.2, -0.3, 0.1])
    Rz = rot_x(0.7) @ rot_y(-0.4)

    def pose(t):
        return np.repeat(Rz[None], len(t), axis=0), shift

    scan_a, _, truth_a = simulate_scan(Sphere((0, 0, 0), 12.7), path, cfg)
    scan_b, _, truth_b = simulate_scan(Sphere(shift, 12.7), path, cfg)
    scan_c, _, truth_c = simulate_scan(Sphere((0, 0, 0), 12.7), path, cfg, scene_pose=pose)
    assert not np.array_equal(scan_a.pixel, scan_b.pixel)
    assert np.array_equal(scan_b.pixel, scan_c.pixel) and np.array_equal(scan_b.offsets, scan_c.offsets)
    np.testing.assert_allclose(scan_c.z_s, scan_b.z_s, atol=1e-9)
    np.testing.assert_allclose(truth_c["per_point"]["p_w_true"], truth_b["per_point"]["p_w_true"], atol=1e-9)
