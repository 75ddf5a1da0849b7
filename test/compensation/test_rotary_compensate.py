"""Algorithm 2 in the turning workpiece frame (compensation.rotary): with a still table it is
compensate_points (mapped into W); while the table turns, the normals estimated in W put a
sphere scanned during the turn back on the sphere, where normals in B do not."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures_models import Smooth, _scan

from iabc_ros.calibration.fitting import fit_sphere
from iabc_ros.calibration.modeltable import tabulate_model
from iabc_ros.compensation.compensate import compensate_points
from iabc_ros.compensation.rotary import compensate_points_turning, turn_blocks
from iabc_ros.core.rotary import RotaryAxis
from iabc_ros.core.sync import synchronise
from iabc_ros.sim.turntable import rotary_scenario

FR = np.array([[-8, 8], [60, 100], [-1.4, 1.4], [-1.5, 1.5]], float)


@pytest.mark.parametrize("kind", ["model", "table"])
@pytest.mark.parametrize("policy, max_angle", [("clip", None), ("nan", 0.5), ("zero", 0.5)])
def test_still_table_is_compensate_points(kind, policy, max_angle):
    he, s = _scan()
    model = Smooth() if kind == "model" else tabulate_model(Smooth(), FR, (16, 8, 32, 16))
    args = (s.x_s, s.z_s, s.tool_position)
    kw = dict(feature_ranges=FR, policy=policy, max_angle=max_angle)
    ref = compensate_points(*args, s.profile_index, s.pixel, he, model, **kw)
    # W = B: a = 0, θ ≡ 0
    ax0 = RotaryAxis("c", [0, 0, 1], [0, 0, 0])
    got = compensate_points_turning(*args, np.zeros(s.n), s.profile_index, s.pixel, he, ax0,
                                    model, **kw)
    np.testing.assert_array_equal(got.out_of_range, ref.out_of_range)
    np.testing.assert_array_equal(np.isnan(got.P_W), np.isnan(ref.P_W))
    np.testing.assert_allclose(got.P_W, ref.P_W, rtol=0, atol=1e-8)
    # a tilted axis away from the origin, the table still at 1.3 rad: the same points in W
    ax = RotaryAxis("c", [0.01, -0.02, 1.0], [15.0, -7.0, 2.0])
    got = compensate_points_turning(*args, np.full(s.n, 1.3), s.profile_index, s.pixel, he, ax,
                                    model, **kw)
    ok = np.isfinite(ref.P_W[:, 0])
    np.testing.assert_array_equal(np.isfinite(got.P_W[:, 0]), ok)
    np.testing.assert_allclose(got.P_W[ok], ax.to_workpiece(ref.P_W[ok], 1.3), rtol=0, atol=1e-7)
    assert 0 < ref.n_out_of_range < s.n


def test_turn_blocks():
    th = np.concatenate([np.zeros(10), np.linspace(0, 0.01, 11), np.full(5, 0.01)])
    blocks = turn_blocks(th, 2e-3)
    assert blocks[0] == (0, 13) and blocks[-1][1] == th.size
    assert all(np.ptp(th[a:b]) <= 2e-3 for a, b in blocks)
    assert [b for _, b in blocks[:-1]] == [a for a, _ in blocks[1:]]
    assert turn_blocks(np.zeros(7)) == [(0, 7)]


@pytest.fixture(scope="module")
def turning():
    s = rotary_scenario(seed=2)
    scan, enc, theta, truth = s.run()
    pts = synchronise(scan, enc)
    stamps = truth["per_profile"]["exposure_ns"]
    th_prof = np.interp(pts.scan.stamp_ns - stamps[0], stamps - stamps[0],
                        truth["per_profile"]["theta"])
    return s, truth, pts, np.repeat(th_prof, np.diff(pts.scan.offsets))


class _TrueField:
    def __init__(self, field):
        self.field = field

    def predict(self, X):
        return np.column_stack(self.field.delta(X[:, 0], X[:, 1], X[:, 2], X[:, 3]))


def test_a_sphere_scanned_while_turning_lands_on_the_sphere(turning):
    """With the simulator's own field as the error model and the true hand-eye and axis, the
    points of the scan while turning fit the sphere fixed in W; normals estimated in B (the
    surface sheared by the turn between neighbouring profiles) put its centre tens of µm off."""
    s, truth, pts, th = turning
    he, model, ax = truth["hand_eye"], _TrueField(truth["error_field"]), s.table
    prof = pts.scan.profile_index()
    t_rel = (pts.scan.stamp_ns - truth["start_ns"]) * 1e-9
    for name in ("turn_0", "turn_1"):
        a, b = s.windows[name]
        sel = ((t_rel >= a) & (t_rel <= b))[prof]
        args = (pts.x_s[sel], pts.z_s[sel], pts.tool_position[sel])
        idx = (prof[sel], pts.scan.pixel[sel])
        res = compensate_points_turning(*args, th[sel], *idx, he, ax, model, feature_ranges=FR)
        P = res.P_W[np.all(np.isfinite(res.P_W), axis=1)]
        fixed = fit_sphere(P, radius=s.sphere_radius)
        free = fit_sphere(P)
        assert np.linalg.norm(fixed.center - s.sphere_center_w) < 0.002
        assert abs(free.radius - s.sphere_radius) < 0.002
        assert np.median(np.abs(fixed.residuals)) < 0.002
        naive = compensate_points(*args, *idx, he, model, feature_ranges=FR)
        Pn = ax.to_workpiece(naive.P_W, th[sel])
        off = fit_sphere(Pn[np.all(np.isfinite(Pn), axis=1)], radius=s.sphere_radius)
        assert np.linalg.norm(off.center - s.sphere_center_w) > 0.02
