"""Motion paths: the time-parameterised trajectory, calibration arcs, straight sweeps."""

import numpy as np

from iabc_ros.plan import PathBuilder, calibration_path, default_hand_eye, nominal_hand_eye, straight_sweeps


def test_trajectory_is_continuous_and_paced():
    b = PathBuilder((0, 0, 0), speed=10.0, transit_speed=40.0)
    b.dwell(0.5).line_to((10, 0, 0), record=True)
    b.arc((10, 0, -5), (0, 0, 1), (0, 1, 0), 5.0, 0.0, 1.0, record=False)
    path = b.build()
    assert np.isclose(path.duration, 0.5 + 1.0 + 5.0 / 40.0)
    t = np.linspace(0, path.duration, 20001)
    p = path.position(t)
    assert np.linalg.norm(np.diff(p, axis=0), axis=1).max() <= 40.0 * (t[1] - t[0]) * 1.0001
    np.testing.assert_allclose(path.position([path.duration + 5])[0], p[-1])
    assert path.record_windows() == [(0.5, 1.5)]


def test_unidirectional_sweeps_all_go_the_same_way():
    he = default_hand_eye()
    for uni, expect_both in ((True, False), (False, True)):
        path = calibration_path(hand_eye_guess=nominal_hand_eye(he), n_x=3, n_z=2, unidirectional=uni)
        t = np.concatenate([np.linspace(a + 0.01, b - 0.01, 20) for a, b in path.record_windows()])
        vy = (path.position(t + 1e-4) - path.position(t - 1e-4))[:, 1]
        both = (vy > 0).any() and (vy < 0).any()
        assert both == expect_both


def test_straight_sweeps_serpentine():
    he = nominal_hand_eye(default_hand_eye())
    path = straight_sweeps([np.zeros(3), np.array([5.0, 0, 0])], (0, 1, 0), 20.0, he, speed=20.0)
    w = path.record_windows()
    assert len(w) == 2
    y0 = path.position([w[0][0] + 1e-6, w[0][1] - 1e-6])[:, 1]
    y1 = path.position([w[1][0] + 1e-6, w[1][1] - 1e-6])[:, 1]
    assert y0[1] > y0[0] and y1[1] < y1[0]
