"""The rotary axis fit (calibration.rotary): stations from the joint's still runs, the station
sphere, the axis from the centres (cold start, standard errors) and its refusals."""

from __future__ import annotations

import numpy as np
import pytest

from iabc_ros.calibration.rotary import (
    AxisFitConfig,
    RotaryAxisError,
    StationFit,
    find_stations,
    fit_axis,
    fit_station,
)
from iabc_ros.core.rotary import axis_rotation, unit_vector


def _stations(u, a, c_w, thetas, sigma=0.0, seed=0):
    rng = np.random.default_rng(seed)
    return [StationFit(float(t), a + axis_rotation(u, t) @ c_w + rng.normal(0, sigma, 3) if sigma
                       else a + axis_rotation(u, t) @ c_w, 0.001, 10.0, 1000, 1000)
            for t in thetas]


@pytest.mark.parametrize("seed", range(6))
def test_cold_start_recovers_any_axis(seed):
    """Random axes (also far from vertical, and pointing down), random sphere places: u and
    a from a cold start, the sphere's centre in W ⟂ u."""
    rng = np.random.default_rng(seed)
    u = unit_vector(rng.normal(size=3))
    a = rng.uniform(-200, 200, 3)
    c_w = np.cross(u, rng.normal(size=3))
    c_w *= rng.uniform(20, 80) / np.linalg.norm(c_w)
    k = 3 + seed % 3
    th = np.linspace(0.0, rng.uniform(2.5, 2 * np.pi * (k - 1) / k), k) + rng.uniform(-10, 10)
    fit = fit_axis(_stations(u, a, c_w, th, sigma=1e-4, seed=seed))
    assert np.linalg.norm(fit.direction - u) < 2e-5   # 0.1 um noise over >= 20 mm circles
    assert np.linalg.norm(fit.origin - a) < 2e-3
    assert np.allclose(fit.center_w, c_w, atol=2e-3)
    assert abs(fit.center_w @ fit.direction) < 1e-9
    assert fit.rms < 3e-4 and fit.dof == 3 * len(th) - 7


def test_standard_errors_match_the_scatter():
    """The Jacobian's standard errors agree with the scatter of repeated fits."""
    u = unit_vector([0.002, -0.0015, 1.0])
    a = np.array([20.0, 35.0, -3.0])
    c_w = np.array([38.0, 12.0, 0.0])
    c_w -= (c_w @ u) * u
    th = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    fits = [fit_axis(_stations(u, a, c_w, th, sigma=0.001, seed=s)) for s in range(60)]
    tilt = np.array([np.linalg.norm(f.direction - u) for f in fits])
    org = np.array([f.origin - a for f in fits])
    std_tilt = np.median([f.std_tilt for f in fits])
    std_org = np.median([f.std_origin for f in fits], axis=0)
    assert 0.6 < np.sqrt(np.mean(tilt ** 2)) / std_tilt < 1.6
    assert np.all((0.6 < org.std(axis=0) / std_org) & (org.std(axis=0) / std_org < 1.6))
    # the prior (1 um per centre) is what the geometry allows at that precision
    assert 0.6 < fits[0].prior_std_tilt / std_tilt < 1.6


def test_refusals():
    u = np.array([0.0, 0.0, 1.0])
    a = np.array([10.0, 0.0, 0.0])
    c_w = np.array([40.0, 0.0, 0.0])
    with pytest.raises(RotaryAxisError, match="2 usable station.*at least 3"):
        fit_axis(_stations(u, a, c_w, [0.0, 2.0]))
    with pytest.raises(RotaryAxisError, match=r"span only 5\.7.*deg"):
        fit_axis(_stations(u, a, c_w, [0.0, 0.05, 0.1]))
    # 60 deg over 3 stations on a sphere 10 mm from the axis: too little for 100 urad
    with pytest.raises(RotaryAxisError, match="barely turn"):
        fit_axis(_stations(u, a, c_w / 4, [0.0, 0.5, 1.05]))
    assert fit_axis(_stations(u, a, c_w / 4, [0.0, 0.5, 1.05]),
                    AxisFitConfig(max_direction_std=1e-2, max_origin_std=1.0)).dof == 2
    # angles read in degrees (fed as radians): the centres fit no circle for them
    deg = [0.0, 30.0, 75.0, 140.0]
    st = _stations(u, a, c_w, np.deg2rad(deg))
    for s, d in zip(st, deg):
        s.theta = d
    with pytest.raises(RotaryAxisError, match="do not lie on one circle.*radians"):
        fit_axis(st)


def test_find_stations():
    t = np.arange(0, 3000, dtype=np.int64) * 1_000_000  # 1 kHz, 3 s
    th = np.zeros(3000)
    th[500:1000] = np.linspace(0, 1, 500)   # a move
    th[1000:2000] = 1.0                      # still (1 s)
    th[2000:2050] = np.linspace(1, 2, 50)    # a quick move
    th[2050:2100] = 2.0                      # still, 50 ms: too short
    th[2100:] = 2.0 + 1e-3 * np.arange(900)  # a slow turn
    th[1500] += 5e-6                         # encoder noise inside tolerance
    st = find_stations(t, th, still_tol=2e-5, min_duration_s=0.1)
    assert [round(s.theta, 6) for s in st] == [0.0, 1.0]
    assert st[0].t_end_ns == t[500] and st[1].t_start_ns == t[999]
    assert abs(st[1].duration_s - 1.0) < 2e-3


def test_fit_station_trims_and_checks_the_radius():
    rng = np.random.default_rng(3)
    c = np.array([5.0, -3.0, 2.0])
    d = rng.normal(size=(5000, 3))
    d[:, 2] = np.abs(d[:, 2])  # the upper half, as the sensor sees it
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = c + 10.0 * d + rng.normal(0, 0.0015, (5000, 1)) * d
    P[:5] += 0.4 * d[:5]       # spikes
    P[5] = np.nan
    f = fit_station(P, 10.0, 0.5)
    assert f.n_points == 4999 and f.n_used <= 4994
    assert np.linalg.norm(f.center - c) < 5e-4 and f.rmse < 0.002
    assert abs(f.radius_free - 10.0) < 1e-3
    # the wrong radius: the free fit still says 10 mm
    assert abs(fit_station(P, 12.7, 0.5).radius_free - 10.0) < 0.01
