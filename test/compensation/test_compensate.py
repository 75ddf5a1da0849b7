"""Algorithm 2 on arbitrary surfaces with the true error field as an oracle model."""
import numpy as np
import pytest

from iabc_ros.compensation.compensate import compensate_points
from iabc_ros.sim.errorfield import DefaultField
from iabc_ros.core.geometry import lds_to_workpiece

from synth_lds import HE_B, Cylinder, Plane, Sphere, scan

HE = HE_B
FIELD = DefaultField(seed=3)


class Oracle:
    """The simulator's field itself as an error 'model' (predict(X) -> Δ)."""

    def __init__(self, field=FIELD):
        self.field = field
        self.calls = 0

    def predict(self, X):
        self.calls += 1
        assert np.all(np.isfinite(X))
        dx, dz = self.field.delta(X[:, 0], X[:, 1], X[:, 2], X[:, 3])
        return np.column_stack([dx, dz])


def _sweeps(center, n_prof=50, length=12.0, offsets=(-3.0, 0.0, 3.0), direction=(0, 1, 0)):
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    out = []
    for off in offsets:
        s = np.linspace(-length / 2, length / 2, n_prof)
        out.append(np.asarray(center) + np.array([off, 0.0, 0.0]) + s[:, None] * d)
    return np.concatenate(out) - HE.translation


CASES = {
    "sphere": (Sphere((0, 0, 0), 12.7), dict(center=(0, 0, 10.7))),
    "cylinder": (Cylinder((0, 0, 0), (1, 0.2, 0), 4.5), dict(center=(0, 0, 3.5), direction=(0.2, -1, 0))),
    "plane": (Plane((0, 0, 0), (np.sin(0.35), 0.1, np.cos(0.35))), dict(center=(0, 0, 0))),
}


@pytest.fixture(scope="module", params=list(CASES))
def case(request):
    surf, kw = CASES[request.param]
    s = scan(surf, _sweeps(**kw), HE, n_pixels=300, noise=0.0015, noise_x=0.0005, seed=2,
             half_width=7.5, field=FIELD)
    return request.param, surf, s


@pytest.mark.parametrize("normals", ["organised", "organised-2d", "open3d"])
def test_oracle_compensation_removes_most_of_the_error(case, normals):
    name, surf, s = case
    raw = compensate_points(s.x_s, s.z_s, s.tool_position, s.profile_index, s.pixel, HE, None)
    comp = compensate_points(s.x_s, s.z_s, s.tool_position, s.profile_index, s.pixel, HE, Oracle(),
                             normals=normals)
    e0 = np.sqrt(np.mean(surf.distance(raw.P_W) ** 2))
    e1 = np.sqrt(np.mean(surf.distance(comp.P_W) ** 2))
    print(f"\n{name} / {normals}: form error {e0 * 1e3:.2f} um -> {e1 * 1e3:.2f} um "
          f"({100 * (1 - e1 / e0):.0f} % less)")
    assert e0 > 0.005
    assert e1 <= 0.3 * e0
    assert comp.n_out_of_range == 0 and comp.n_no_normal == 0
    # the Δ applied is the field at the estimated features
    np.testing.assert_allclose(comp.delta, Oracle().predict(comp.features), atol=1e-15)
    assert np.median(np.abs(comp.features[:, 2] - s.features_true[:, 2])) < 8e-3


def test_traditional_path_is_the_ideal_model(case):
    _, _, s = case
    model = Oracle()
    r = compensate_points(s.x_s, s.z_s, s.tool_position, None, None, HE, None)
    np.testing.assert_array_equal(r.P_W, lds_to_workpiece(s.x_s, s.z_s, s.tool_position, HE))
    assert r.features is None and np.all(r.delta == 0) and model.calls == 0


def test_out_of_range_policies():
    surf, kw = CASES["sphere"]
    s = scan(surf, _sweeps(**kw, n_prof=20), HE, n_pixels=150, noise=0.0015, seed=3, half_width=7.5,
             field=FIELD)
    args = (s.x_s, s.z_s, s.tool_position, s.profile_index, s.pixel, HE, Oracle())
    full = compensate_points(*args)
    X = full.features
    # trained range: the central half of alpha only
    fr = np.array([[-20, 20], [0, 200], [-0.4, 0.4], [-3, 3]], float)
    inside = np.abs(X[:, 2]) <= 0.4
    assert 0 < inside.sum() < s.n
    clip = compensate_points(*args, feature_ranges=fr, policy="clip")
    zero = compensate_points(*args, feature_ranges=fr, policy="zero")
    nan = compensate_points(*args, feature_ranges=fr, policy="nan")
    for r in (clip, zero, nan):
        assert r.n_out_of_range == int((~inside).sum())
        np.testing.assert_array_equal(r.out_of_range, ~inside)
    # clip: α clipped to ±0.4 before predicting
    np.testing.assert_allclose(np.abs(clip.features[~inside, 2]), 0.4)
    np.testing.assert_allclose(clip.delta[inside], full.delta[inside])
    assert np.all(clip.delta[~inside] != full.delta[~inside])
    # zero: no Δ outside, the hand-eye-only point
    assert np.all(zero.delta[~inside] == 0) and np.all(zero.delta[inside] == full.delta[inside])
    np.testing.assert_allclose(zero.P_W[~inside], full.P_W_ideal[~inside])
    # nan: dropped
    assert np.all(np.isnan(nan.P_W[~inside])) and np.all(np.isfinite(nan.P_W[inside]))
    assert nan.n_dropped == int((~inside).sum())
    # max_angle behaves like a range on |alpha|, |beta|
    ma = compensate_points(*args, max_angle=0.4, policy="zero")
    steep = (np.abs(X[:, 2]) > 0.4) | (np.abs(X[:, 3]) > 0.4)
    np.testing.assert_array_equal(ma.out_of_range, steep)
    with pytest.raises(ValueError):
        compensate_points(*args, policy="extrapolate")


def test_second_pass_normals_on_the_compensated_points(case):
    """passes=2 re-estimates the normals on the points the first pass compensated (on the
    true surface to ~µm): with the oracle model the features move closer to the true ones."""
    name, surf, s = case
    args = (s.x_s, s.z_s, s.tool_position, s.profile_index, s.pixel, HE, Oracle())
    one = compensate_points(*args)
    two = compensate_points(*args, passes=2)
    e1 = np.median(np.abs(one.features[:, 2] - s.features_true[:, 2]))
    e2 = np.median(np.abs(two.features[:, 2] - s.features_true[:, 2]))
    print(f"\n{name}: median |α error| 1 pass {e1 * 1e3:.3f} mrad, 2 passes {e2 * 1e3:.3f} mrad")
    assert e2 < e1
    assert two.timings["normals_s"] > one.timings["normals_s"] * 0.5
