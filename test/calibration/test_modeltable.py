"""The tabulated error model (iabc_ros/modeltable.py): interpolation error bounds, the
out-of-range policy through compensate_points, and its place in the calibration directory
(round trip, sha256 refusal, directories written without a table)."""

from __future__ import annotations

import hashlib
import shutil

import numpy as np
import pytest
import yaml
from sklearn.linear_model import LinearRegression

from iabc_ros.calibration.estimators import RayConstrainedRegressor
from iabc_ros.calibration.calibfile import (Calibration, ErrorModelInfo, feature_ranges,
    load_calibration, save_calibration, TABLE_FILE)
from iabc_ros.compensation.compensate import compensate_points
from iabc_ros.core.errors import CalibrationFileError
from iabc_ros.calibration.modeltable import ModelTable, TableError, tabulate_model, tabulation_error
from iabc_ros.core.types import HandEye
from fixtures_models import Multilinear, RANGES, Smooth, _scan


def _features(n=20000, seed=0, ranges=RANGES):
    rng = np.random.default_rng(seed)
    return rng.uniform(ranges[:, 0], ranges[:, 1], size=(n, 4))


def test_multilinear_function_is_reproduced_to_float32_rounding():
    tab = tabulate_model(Multilinear(), RANGES, (5, 3, 4, 6))
    X = _features(5000)
    np.testing.assert_allclose(tab.predict(X), Multilinear().predict(X), atol=2e-7)
    # at the grid nodes the table is the model
    nodes = np.array([[RANGES[d, 0] + (RANGES[d, 1] - RANGES[d, 0]) * f for d, f in
                       enumerate(fr)] for fr in ([0, 0, 0, 0], [1, 1, 1, 1], [0.5, 0.5, 1 / 3, 0.2])])
    np.testing.assert_allclose(tab.predict(nodes), Multilinear().predict(nodes), atol=2e-7)


def test_smooth_model_error_well_below_0p1_um_and_falls_with_resolution():
    X = _features()
    coarse = tabulation_error(tabulate_model(Smooth(), RANGES, (8, 4, 8, 8)), Smooth(), X)
    fine = tabulation_error(tabulate_model(Smooth(), RANGES, (32, 16, 32, 32)), Smooth(), X)
    assert fine["rms_mm"] < 1e-5          # 10 nm
    assert fine["rms_mm"] < 0.2 * coarse["rms_mm"]
    assert fine["max_mm"] < 5e-5


def test_ray_model_table_stores_dz_and_keeps_the_ray_constraint():
    X = _features(4000, seed=1)
    Y = Smooth().predict(X)
    model = RayConstrainedRegressor(LinearRegression()).fit(X, Y)
    tab = tabulate_model(model, RANGES, (16, 8, 16, 16))
    assert tab.ray and tab.n_targets == 1 and tab.values.shape == (16, 8, 16, 16, 1)
    P = tab.predict(X)
    np.testing.assert_allclose(P[:, 0], -X[:, 0] / X[:, 1] * P[:, 1], rtol=1e-12, atol=1e-15)
    err = tabulation_error(tab, model, X)
    assert err["rms_mm"] < 1e-6          # linear in X: exact up to float32


def test_out_of_grid_features_are_clamped():
    tab = tabulate_model(Smooth(), RANGES, (8, 4, 8, 8))
    X = _features(100)
    Xo = X.copy()
    Xo[:, 2] = 5.0                     # beyond the α range
    np.testing.assert_allclose(tab.predict(Xo), tab.predict(np.clip(Xo, RANGES[:, 0], RANGES[:, 1])))
    assert np.all(np.isfinite(tab.predict(np.full((3, 4), 1e9))))


def test_bad_tables_are_refused(tmp_path):
    with pytest.raises(TableError):
        ModelTable(RANGES[:, 0], RANGES[:, 0], np.zeros((2, 2, 2, 2, 2), np.float32))
    with pytest.raises(TableError):
        ModelTable(RANGES[:, 0], RANGES[:, 1], np.full((2, 2, 2, 2, 2), np.nan, np.float32))
    with pytest.raises(TableError):
        ModelTable(RANGES[:, 0], RANGES[:, 1], np.zeros((2, 2, 2, 2, 2), np.float32), ray=True)
    p = tmp_path / "obj.npz"
    np.savez(p, schema=np.int64(1), lo=RANGES[:, 0], hi=RANGES[:, 1], ray=np.bool_(False),
             values=np.array([object()], dtype=object))
    with pytest.raises(TableError):
        ModelTable.load(p)                 # object arrays need pickle: refused


# ----------------------------------------------------------------------- policy identity


@pytest.mark.parametrize("policy", ["clip", "zero", "nan"])
def test_same_out_of_range_policy_as_the_model(policy):
    he, s = _scan()
    fr = np.array([[-20, 20], [60, 100], [-0.4, 0.4], [-3, 3]], float)
    model = Smooth()
    tab = tabulate_model(model, fr, (32, 8, 64, 32))
    args = (s.x_s, s.z_s, s.tool_position, s.profile_index, s.pixel, he)
    kw = dict(feature_ranges=fr, policy=policy, max_angle=0.35)
    rm = compensate_points(*args, model, **kw)
    rt = compensate_points(*args, tab, **kw)
    assert 0 < rm.n_out_of_range < s.n
    np.testing.assert_array_equal(rt.out_of_range, rm.out_of_range)
    assert (rt.n_out_of_range, rt.n_dropped, rt.n_no_normal) == \
        (rm.n_out_of_range, rm.n_dropped, rm.n_no_normal)
    np.testing.assert_array_equal(np.isnan(rt.P_W), np.isnan(rm.P_W))
    np.testing.assert_array_equal(rt.delta == 0, rm.delta == 0)
    np.testing.assert_allclose(rt.delta, rm.delta, atol=2e-6)   # interpolation error only
    if policy == "clip":   # clipped points are predicted at the clipped features by both
        o = rm.out_of_range
        np.testing.assert_allclose(rt.delta[o], model.predict(rm.features[o]), atol=2e-6)


# ----------------------------------------------------------------------- calibration dir
def _calib(X, model, table=None):
    he = HandEye([-80.3, -15.5, -61.6], [1.53, 0.0866, 1.536])
    return Calibration(hand_eye=he, traditional=he, sphere_radius=9.9969,
                       error_model=ErrorModelInfo(kind="hgbm_ray", name="m",
                                                  trained_ranges=feature_ranges(X)),
                       model=model, model_table=table)


@pytest.fixture(scope="module")
def ray_model():
    X = _features(3000, seed=2)
    return X, RayConstrainedRegressor(LinearRegression()).fit(X, Smooth().predict(X))


@pytest.fixture()
def saved_with_table(tmp_path, ray_model):
    X, model = ray_model
    fr = np.array([feature_ranges(X)[n] for n in ("x_s", "d_sz", "alpha", "beta")])
    tab = tabulate_model(model, fr, (8, 4, 8, 8))
    tab.info["error"] = tabulation_error(tab, model, X)
    out = tmp_path / "cal"
    save_calibration(out, _calib(X, model, tab))
    return out, X, tab


def test_calibration_round_trip_with_table(saved_with_table):
    out, X, tab = saved_with_table
    assert (out / TABLE_FILE).is_file()
    doc = yaml.safe_load((out / "calibration.yaml").read_text())
    t = doc["error_model"]["table"]
    assert t["file"] == TABLE_FILE and t["shape"] == [8, 4, 8, 8] and len(t["sha256"]) == 64
    assert t["error_vs_model"]["rms_m"] == pytest.approx(tab.info["error"]["rms_mm"] / 1000)
    cal = load_calibration(out)
    assert cal.model_table is not None and cal.model_table.ray
    np.testing.assert_array_equal(cal.model_table.values, tab.values)
    np.testing.assert_array_equal(cal.model_table.predict(X), tab.predict(X))
    assert cal.model_table.info["error"]["rms_mm"] == pytest.approx(tab.info["error"]["rms_mm"])
    assert load_calibration(out, load_model=False).model_table is None


def test_edited_table_is_refused(saved_with_table):
    out, X, tab = saved_with_table
    d = dict(np.load(out / TABLE_FILE))
    d["values"] = d["values"] + np.float32(1e-3)          # a plausible-looking edit
    with open(out / TABLE_FILE, "wb") as f:
        np.savez(f, **d)
    with pytest.raises(CalibrationFileError, match="table was modified"):
        load_calibration(out)


def test_table_with_matching_hash_but_other_ranges_is_refused(saved_with_table):
    out, X, tab = saved_with_table
    bad = ModelTable(tab.lo - 1.0, tab.hi, tab.values, ray=True)
    bad.save(out / TABLE_FILE)
    sha = hashlib.sha256((out / TABLE_FILE).read_bytes()).hexdigest()
    p = out / "calibration.yaml"
    doc = yaml.safe_load(p.read_text())
    doc["error_model"]["table"]["sha256"] = sha
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(CalibrationFileError, match="trained ranges"):
        load_calibration(out)


def test_missing_table_file_is_refused(saved_with_table):
    out, _, _ = saved_with_table
    (out / TABLE_FILE).unlink()
    with pytest.raises(CalibrationFileError, match="table missing"):
        load_calibration(out)


def test_directory_without_table_still_loads_and_compensates(tmp_path, saved_with_table):
    out, X, tab = saved_with_table
    old = tmp_path / "old"
    shutil.copytree(out, old)
    # what a directory written before the table existed looks like
    (old / TABLE_FILE).unlink()
    p = old / "calibration.yaml"
    doc = yaml.safe_load(p.read_text())
    del doc["error_model"]["table"]
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    cal = load_calibration(old)
    assert cal.model is not None and cal.model_table is None
    # compensation falls back to the model itself; with the table it is within its error
    from iabc_ros.app.compensate import compensate_cell_points
    from fixtures_models import _scan as scan_fn

    he, s = scan_fn()

    class _Pts:
        x_s, z_s, tool_position = s.x_s, s.z_s, s.tool_position

        class scan:
            pixel = s.pixel

            @staticmethod
            def profile_index():
                return s.profile_index

    cal.hand_eye = cal.traditional = he
    P_old = compensate_cell_points(_Pts, cal)
    P_exact = compensate_cell_points(_Pts, cal, exact_model=True)
    np.testing.assert_array_equal(P_old, P_exact)
    cal_t = load_calibration(out)
    cal_t.hand_eye = cal_t.traditional = he
    P_tab = compensate_cell_points(_Pts, cal_t)
    assert not np.array_equal(P_tab, P_exact)             # the table is really used ...
    fin = np.all(np.isfinite(P_exact), axis=1)
    assert np.max(np.abs(P_tab[fin] - P_exact[fin])) < 5e-3   # ... and close to the model
