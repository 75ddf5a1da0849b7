"""Error fields of the simulator: convention, magnitudes, seeds, serialisation."""

import numpy as np
import pytest
import yaml

from iabc_ros.sim.errorfield import (
    DEFAULT_COEFFICIENTS_UM,
    FEATURE_BOX,
    DefaultField,
    LinearField,
    NoError,
    field_from_dict,
    make_field,
)


def _box_samples(n=200_000, seed=3):
    rng = np.random.default_rng(seed)
    return tuple(rng.uniform(*FEATURE_BOX[k], n) for k in ("x_s", "dsz", "alpha", "beta"))


@pytest.fixture(scope="module")
def box():
    return _box_samples()


def test_no_error_is_zero_and_broadcasts():
    dx, dz = NoError().delta(np.zeros((4, 1)), 80.0, np.zeros(3), 0.0)
    assert dx.shape == dz.shape == (4, 3)
    assert not dx.any() and not dz.any()


@pytest.mark.parametrize("field", [DefaultField(), DefaultField(seed=5), LinearField(0.01, 0.003, -0.001)])
def test_fields_are_range_errors_along_the_ray(field, box):
    x, d, a, b = box
    dx, dz = field.delta(x, d, a, b)
    # Δ parallel to the ray direction (x_s, 0, -d_SZ): cross product vanishes
    np.testing.assert_allclose(dx * d + x * dz, 0.0, atol=1e-15)
    assert np.abs(dz).max() > 1e-3  # and not trivially zero


def test_off_ray_component_is_perpendicular_and_optional(box):
    x, d, a, b = box
    base = DefaultField()
    off = DefaultField(off_ray_scale=1.0)
    dx0, dz0 = base.delta(x, d, a, b)
    dx1, dz1 = off.delta(x, d, a, b)
    ex, ez = dx1 - dx0, dz1 - dz0
    # the extra part is perpendicular to the ray (x, -d)
    np.testing.assert_allclose(ex * x - ez * d, 0.0, atol=1e-12)
    rms = np.sqrt(np.mean(ex ** 2 + ez ** 2))
    assert 1e-4 < rms < 1e-2  # a few µm


def test_default_field_magnitudes_match_the_stated_statistics(box):
    x, d, a, b = box
    f = DefaultField()
    dx, dz = f.delta(x, d, a, b)
    std_all = dz.std()
    assert 0.045 / 1.5 < std_all < 0.045 * 1.5
    small = (np.abs(a) < 0.7) & (np.abs(b) < 0.7)
    std_small = dz[small].std()
    assert 0.015 / 1.5 < std_small < 0.015 * 1.5
    # U-shape in alpha: ≈ +8 µm at alpha = 0, ≈ -150 µm at |alpha| = 1.35
    z0 = f.delta(x, d, np.zeros_like(a), b)[1].mean()
    assert 0.0 < z0 < 0.016
    for edge in (-1.35, 1.35):
        ze = f.delta(x, d, np.full_like(a, edge), b)[1].mean()
        assert -0.2 < ze < -0.1
    # dominated by alpha: the alpha-only marginal explains most of the variance
    grid = np.linspace(-1.35, 1.35, 55)
    marg = np.array([f.delta(x[:4000], d[:4000], np.full(4000, g), b[:4000])[1].mean() for g in grid])
    assert marg.std() > 0.6 * std_all
    # dx a few µm
    rms_dx = np.sqrt(np.mean(dx ** 2))
    assert 0.001 < rms_dx < 0.006


def test_default_field_has_interactions_at_small_angles():
    f = DefaultField()
    # Δz(x_s) at alpha = beta = 0 differs between near and far depth (x_s × d_SZ term)
    xs = np.linspace(-7.5, 7.5, 31)
    near = f.delta(xs, 73.0, 0.0, 0.0)[1]
    far = f.delta(xs, 87.0, 0.0, 0.0)[1]
    assert np.abs((near - near.mean()) - (far - far.mean())).max() > 0.005
    # the alpha slope at small angles depends on x_s
    s_left = f.delta(-7.0, 80.0, 0.3, 0.0)[1] - f.delta(-7.0, 80.0, -0.3, 0.0)[1]
    s_right = f.delta(7.0, 80.0, 0.3, 0.0)[1] - f.delta(7.0, 80.0, -0.3, 0.0)[1]
    assert abs(s_left - s_right) > 0.005


def test_seeds_vary_coefficients_but_keep_the_shape(box):
    x, d, a, b = box
    k0 = np.asarray(DEFAULT_COEFFICIENTS_UM)
    f1, f1b, f2 = DefaultField(seed=1), DefaultField(seed=1), DefaultField(seed=2)
    np.testing.assert_array_equal(f1.coefficients_um, f1b.coefficients_um)
    assert not np.array_equal(f1.coefficients_um, f2.coefficients_um)
    assert not np.array_equal(f1.coefficients_um, k0)
    for f in (f1, f2, DefaultField(seed=7)):
        ratio = f.coefficients_um / k0
        assert np.all((ratio >= 0.7) & (ratio <= 1.3))
        dz = f.delta(x, d, a, b)[1]
        assert 0.045 / 1.5 < dz.std() < 0.045 * 1.5
    np.testing.assert_array_equal(DefaultField(seed=0).coefficients_um, k0)


def test_scale_multiplies_the_field(box):
    x, d, a, b = box
    dz1 = DefaultField().delta(x[:100], d[:100], a[:100], b[:100])[1]
    dz2 = DefaultField(scale=2.5).delta(x[:100], d[:100], a[:100], b[:100])[1]
    np.testing.assert_allclose(dz2, 2.5 * dz1)


def test_linear_field_is_linear_in_x():
    f = LinearField(dz0=0.001, dz_dx=0.002)
    xs = np.array([-5.0, 0.0, 5.0])
    dz = f.delta(xs, 80.0, 0.4, -0.2)[1]
    np.testing.assert_allclose(dz, 0.001 + 0.002 * xs)


@pytest.mark.parametrize("field", [NoError(), DefaultField(seed=4, scale=0.5, off_ray_scale=0.3),
                                   LinearField(0.002, -0.001, 0.0005)])
def test_dict_round_trip_through_yaml(field, box):
    x, d, a, b = (v[:500] for v in box)
    text = yaml.safe_dump(field.to_dict())
    g = field_from_dict(yaml.safe_load(text))
    assert type(g) is type(field)
    for u, v in zip(field.delta(x, d, a, b), g.delta(x, d, a, b)):
        np.testing.assert_allclose(u, v, rtol=0, atol=1e-15)


def test_bad_dicts_and_names_are_refused():
    with pytest.raises(ValueError):
        field_from_dict({"kind": "spline"})
    with pytest.raises(ValueError):
        field_from_dict({"seed": 1})
    with pytest.raises(ValueError):
        make_field("wavy")
    with pytest.raises(ValueError):
        DefaultField(coefficients_um=[1.0, 2.0])
    assert isinstance(make_field("none"), NoError)
    assert isinstance(make_field("linear"), LinearField)
    assert isinstance(make_field("default", seed=3), DefaultField)


# ------------------------------------------------------------------ RealisticField
from iabc_ros.sim.errorfield import REALISTIC_COEFFICIENTS_UM, RealisticField  # noqa: E402


def test_realistic_field_statistics(box):
    x, d, a, b = box
    f = RealisticField()
    dx, dz = f.delta(x, d, a, b)
    assert 0.030 < dz.std() < 0.060
    small = (np.abs(a) < 0.7) & (np.abs(b) < 0.7)
    assert 0.010 < dz[small].std() < 0.022
    z0 = f.delta(x, d, np.zeros_like(a), b)[1].mean()
    assert 0.002 < z0 < 0.015
    for edge in (-1.35, 1.35):
        ze = f.delta(x, d, np.full_like(a, edge), b)[1].mean()
        assert -0.18 < ze < -0.13
    assert 0.001 < np.sqrt(np.mean(dx ** 2)) < 0.006


def test_realistic_field_has_an_off_ray_x_error(box):
    x, d, a, b = (v[:20000] for v in box)
    f = RealisticField()
    dx, dz = f.delta(x, d, a, b)
    off = dx * d + x * dz                  # zero for a pure range error
    assert np.sqrt(np.mean(off ** 2)) / 80.0 > 5e-4
    g = RealisticField(off_ray_scale=0.0)
    dxg, dzg = g.delta(x, d, a, b)
    np.testing.assert_allclose(dxg * d + x * dzg, 0.0, atol=1e-14)


def test_realistic_field_is_not_a_low_degree_polynomial(box):
    # a degree-4 polynomial in the four features leaves several µm of the field
    from sklearn.linear_model import LinearRegression
    from sklearn.preprocessing import PolynomialFeatures, StandardScaler

    x, d, a, b = (v[:40000] for v in box)
    dz = RealisticField().delta(x, d, a, b)[1]
    X = StandardScaler().fit_transform(np.column_stack([x, d, a, b]))
    P = PolynomialFeatures(4).fit_transform(X)
    r = dz - LinearRegression().fit(P, dz).predict(P)
    assert r.std() > 0.002


def test_realistic_field_round_trip_and_seed(box):
    x, d, a, b = (v[:500] for v in box)
    f = RealisticField(seed=3, scale=0.8)
    ratio = f.coefficients_um / np.asarray(REALISTIC_COEFFICIENTS_UM)
    assert np.all((ratio >= 0.7) & (ratio <= 1.3)) and not np.allclose(ratio, 1.0)
    g = field_from_dict(yaml.safe_load(yaml.safe_dump(f.to_dict())))
    assert isinstance(g, RealisticField)
    for u, v in zip(f.delta(x, d, a, b), g.delta(x, d, a, b)):
        np.testing.assert_allclose(u, v, rtol=0, atol=1e-15)
    assert isinstance(make_field("realistic", seed=2), RealisticField)
