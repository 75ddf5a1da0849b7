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


def test_lengthwise_sweeps_show_every_pixel_the_sphere_head_on():
    """Straight sweeps along the laser line after the arcs: by the simulator's own truth of
    each point, each sweep sees the sphere at one out-of-plane angle β (the planned ones),
    and the sphere seen head-on (|α|, |β| < 0.05 rad) reaches every millimetre of the line,
    which the arcs alone leave to the few pixels where a crown passes."""
    from iabc_ros.sim import calibration_scenario

    he = default_hand_eye()
    path = calibration_path(hand_eye_guess=nominal_hand_eye(he), n_x=5, n_z=2, lengthwise=(3, 2))
    assert len(path.record_windows()) == 5 * 2 + 3 * 2

    def head_on_bins(lengthwise):
        scan, _, truth = calibration_scenario(seed=4, n_layers=(5, 2), lengthwise=lengthwise).run()
        pp = truth["per_point"]
        a, b, x = pp["alpha"], pp["beta"], pp["x_s_true"]
        head_on = (np.abs(a) < 0.05) & (np.abs(b) < 0.05)
        counts = np.histogram(x[head_on], bins=np.arange(-7.0, 7.01, 1.0))[0]
        return counts, scan, truth

    arcs, _, _ = head_on_bins((0, 0))
    both, scan, truth = head_on_bins((3, 2))
    assert (both >= 20).all(), both
    assert (arcs < 20).sum() >= 4, arcs  # 5 crowns 6.5 mm apart: most of the line has none
    # the lengthwise sweeps (after the 10 arcs): where the ray meets the cut's crown
    # (|α| < 0.1 rad) β is the sweep's, at every pixel
    sweep_of_point = truth["per_profile"]["sweep"][scan.profile_index()]
    beta = truth["per_point"]["beta"]
    crown = np.abs(truth["per_point"]["alpha"]) < 0.1
    seen = []
    for k in range(10, 16):
        sel = (sweep_of_point == k) & crown
        assert sel.sum() > 500
        assert np.ptp(truth["per_point"]["x_s_true"][sel]) > 13.0  # the whole line
        seen.append(np.median(beta[sel]))
        assert np.percentile(np.abs(beta[sel] - seen[-1]), 95) < 0.06
    # the planned β (the guess's mounting; the true one is tilted by ~0.02 rad), at 2 depths
    np.testing.assert_allclose(sorted(seen), [-0.6, -0.6, 0.0, 0.0, 0.6, 0.6], atol=0.05)
