"""Calibration directory: round trip, atomic writes, and every refusal of load_calibration."""

from __future__ import annotations

import hashlib
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import yaml
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.ensemble import HistGradientBoostingRegressor
from sklearn.linear_model import LinearRegression

from iabc_ros.calibration import calibfile
from iabc_ros.calibration.estimators import RayConstrainedRegressor
from iabc_ros.calibration.automl import run_automl
from iabc_ros.calibration.candidates import Candidate
from iabc_ros.calibration.calibfile import (Calibration, ErrorModelInfo, feature_ranges,
    IterationRecord, load_calibration, save_calibration, SourceInfo)
from iabc_ros.core.errors import CalibrationFileError
from iabc_ros.core.types import HandEye


@pytest.fixture(autouse=True, scope="module")
def _one_openmp_thread():
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="openmp"):
        yield


def _data(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-8, 8, n), rng.uniform(72, 88, n),
                         rng.uniform(-1.2, 1.2, n), rng.uniform(-1.2, 1.0, n)])
    dz = 0.01 * np.cos(2 * X[:, 2]) + 0.002 * X[:, 0] / 8 * X[:, 3]
    return X, np.column_stack([-X[:, 0] / X[:, 1] * dz, dz])


@pytest.fixture(scope="module")
def fitted():
    X, Y = _data()
    model = RayConstrainedRegressor(HistGradientBoostingRegressor(max_iter=30, random_state=1))
    return X, model.fit(X, Y)


def _calib(X, with_model=True) -> Calibration:
    he = HandEye([-80.342457591234, -15.543661937, -61.606304611], [1.530553021, 0.0866374, 1.5362051])
    trad = HandEye([-80.3425403, -15.57389033, -61.60505205], [1.5301, 0.0865, 1.5363])
    std = HandEye([1.1e-4, 2.2e-4, 3.3e-4], [1e-6, 2e-6, 3e-6])
    iters = [IterationRecord(0, 0.0213456789, trad, n_points=len(X), time_s=1.5),
             IterationRecord(1, 0.0101234567, he, model_name="hgbm_ray_x", cv_rmse=0.0105,
                             n_points=len(X), time_s=12.25, note="best", extra={"warnings": 3})]
    return Calibration(
        hand_eye=he, traditional=trad, sphere_radius=9.9969, sphere_center=[1.25, -2.5, 0.125],
        emitter_z=80.0, hand_eye_std=std, traditional_std=std, rmse_traditional=0.0213456789,
        rmse_final=0.0101234567, iterations=iters, time_offset_s=0.0,
        source=SourceInfo(bags=["bags/cal_a", "bags/cal_b.mcap"],
                          bag_metadata_sha256=["ab" * 32, None], n_profiles=123, n_points=len(X)),
        error_model=ErrorModelInfo(kind="hgbm_ray", name="hgbm_ray_x", trained_ranges=feature_ranges(X),
                                   policy="clip", max_angle=0.7, params={"max_iter": 30})
        if with_model else None)


@pytest.fixture()
def saved(tmp_path, fitted):
    X, model = fitted
    out = tmp_path / "cal"
    save_calibration(out, _calib(X), model=model)
    return out


def _edit_yaml(cal_dir: Path, fn) -> None:
    p = cal_dir / "calibration.yaml"
    doc = yaml.safe_load(p.read_text())
    fn(doc)
    p.write_text(yaml.safe_dump(doc, sort_keys=False))


def _set_model_bytes(cal_dir: Path, data: bytes) -> None:
    """Replace the model file and make the YAML's sha256 match it (an attacker's move)."""
    (cal_dir / "error_model.skops").write_bytes(data)
    sha = hashlib.sha256(data).hexdigest()
    _edit_yaml(cal_dir, lambda d: d["error_model"].__setitem__("sha256", sha))


# ---------------------------------------------------------------------------------------
def test_round_trip_preserves_every_number(tmp_path, fitted):
    X, model = fitted
    c = _calib(X)
    out = save_calibration(tmp_path / "cal", c, model=model)
    assert sorted(p.name for p in out.iterdir()) == ["calibration.yaml", "error_model.skops"]
    doc = yaml.safe_load((out / "calibration.yaml").read_text())
    assert doc["schema_version"] == 1
    # SI in the file
    assert doc["artifact"]["radius_m"] == pytest.approx(9.9969e-3, rel=1e-15)
    assert doc["sensor"]["emitter_z_m"] == pytest.approx(0.08, rel=1e-15)
    assert doc["hand_eye"]["final"]["matrix"][0][3] == pytest.approx(-80.342457591234e-3, rel=1e-15)
    assert doc["error_model"]["trained_ranges"]["d_sz"]["max_m"] == pytest.approx(X[:, 1].max() / 1000)
    assert doc["created"].endswith("Z")

    r = load_calibration(out)
    for a, b in [(r.hand_eye, c.hand_eye), (r.traditional, c.traditional),
                 (r.hand_eye_std, c.hand_eye_std), (r.traditional_std, c.traditional_std)]:
        np.testing.assert_allclose(a.translation, b.translation, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.angles, b.angles, rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.hand_eye.matrix, c.hand_eye.matrix, rtol=0, atol=1e-12)
    assert r.sphere_radius == pytest.approx(c.sphere_radius, abs=1e-12)
    np.testing.assert_allclose(r.sphere_center, c.sphere_center, atol=1e-12)
    assert r.emitter_z == pytest.approx(80.0, abs=1e-12)
    assert r.rmse_traditional == pytest.approx(c.rmse_traditional, abs=1e-15)
    assert r.rmse_final == pytest.approx(c.rmse_final, abs=1e-15)
    assert r.rmse_ratio == pytest.approx(c.rmse_final / c.rmse_traditional, rel=1e-12)
    assert r.time_offset_s == 0.0
    assert len(r.iterations) == 2
    for a, b in zip(r.iterations, c.iterations):
        assert (a.iteration, a.model_name, a.n_points, a.time_s, a.note, a.extra) == \
            (b.iteration, b.model_name, b.n_points, b.time_s, b.note, b.extra)
        assert a.rmse == pytest.approx(b.rmse, abs=1e-15)
        np.testing.assert_allclose(a.hand_eye.params, b.hand_eye.params, atol=1e-12)
    assert r.iterations[1].cv_rmse == pytest.approx(0.0105, abs=1e-15)
    assert r.iterations[0].cv_rmse is None
    assert r.source.bags == c.source.bags and r.source.bag_metadata_sha256 == ["ab" * 32, None]
    assert (r.source.n_profiles, r.source.n_points) == (123, len(X))
    em = r.error_model
    assert (em.kind, em.name, em.policy, em.max_angle, em.params) == ("hgbm_ray", "hgbm_ray_x", "clip", 0.7,
                                                                    {"max_iter": 30})
    for k, (lo, hi) in c.error_model.trained_ranges.items():
        assert em.trained_ranges[k] == pytest.approx((lo, hi), abs=1e-12)
    assert em.sha256 == hashlib.sha256((out / "error_model.skops").read_bytes()).hexdigest()
    assert isinstance(r.model, RayConstrainedRegressor)
    np.testing.assert_array_equal(r.model.predict(X), model.predict(X))
    assert r.hand_eye_for(traditional=True) is r.traditional
    # load_model=False describes but does not load
    r2 = load_calibration(out, load_model=False)
    assert r2.model is None and r2.error_model.sha256 == em.sha256


def test_hand_eye_only_calibration_and_leaderboard(tmp_path):
    X, Y = _data(600)
    res = run_automl(X, Y, lambda idx, yp: float(np.sqrt(np.mean((Y[idx] - yp) ** 2))),
                     preset=[Candidate("lin", "linear_ray", lambda: RayConstrainedRegressor(
                         LinearRegression()))])
    c = _calib(X, with_model=False)
    out = save_calibration(tmp_path / "cal", c, leaderboard=res)
    assert (out / "leaderboard.csv").is_file() and not (out / "error_model.skops").exists()
    r = load_calibration(out)
    assert r.error_model is None and r.model is None and r.leaderboard_file == "leaderboard.csv"
    assert r.hand_eye_std is not None and r.iterations[1].extra == {"warnings": 3}
    lines = (out / "leaderboard.csv").read_text().splitlines()
    assert lines[0].split(",")[:4] == ["rank", "name", "family", "mean_rmse_m"]
    assert float(lines[1].split(",")[3]) == pytest.approx(res.leaderboard[0]["mean_rmse"] / 1000)


def test_max_angle_none_round_trips(tmp_path, fitted):
    X, model = fitted
    c = _calib(X)
    c.error_model.max_angle = None
    c.error_model.policy = "nan"
    r = load_calibration(save_calibration(tmp_path / "cal", c, model=model))
    assert r.error_model.max_angle is None and r.error_model.policy == "nan"


def test_exists_overwrite_and_no_leftovers(tmp_path, fitted, saved):
    X, model = fitted
    with pytest.raises(CalibrationFileError, match="already exists"):
        save_calibration(saved, _calib(X), model=model)
    c = _calib(X)
    c.sphere_radius = 12.7075
    save_calibration(saved, c, model=model, overwrite=True)
    assert load_calibration(saved).sphere_radius == pytest.approx(12.7075)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal"]  # no .tmp / .old left


def test_failed_write_leaves_nothing_half_written(tmp_path, fitted, saved, monkeypatch):
    X, model = fitted

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(calibfile, "_write_yaml", boom)
    with pytest.raises(CalibrationFileError, match="disk full"):
        save_calibration(tmp_path / "new", _calib(X), model=model)
    assert not (tmp_path / "new").exists()
    # with overwrite, the old calibration stays intact
    before = (saved / "calibration.yaml").read_bytes()
    with pytest.raises(CalibrationFileError):
        save_calibration(saved, _calib(X), model=model, overwrite=True)
    assert (saved / "calibration.yaml").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal"]
    monkeypatch.undo()
    load_calibration(saved)


class _Unlisted(RegressorMixin, BaseEstimator):
    def fit(self, X, y):
        self.c_ = np.zeros(2)
        return self

    def predict(self, X):
        return np.zeros((len(X), 2))


def test_save_refuses_model_that_load_would_refuse(tmp_path, fitted):
    X, _ = fitted
    with pytest.raises(CalibrationFileError, match="would refuse"):
        save_calibration(tmp_path / "cal", _calib(X), model=_Unlisted().fit(X, None))
    assert not (tmp_path / "cal").exists()
    with pytest.raises(CalibrationFileError, match="does not describe"):
        save_calibration(tmp_path / "cal", _calib(X, with_model=False), model=_Unlisted())


# ---------------------------------------------------------------------------------------
# Refusals
def test_missing_dir_and_file(tmp_path, saved):
    with pytest.raises(CalibrationFileError, match="not found"):
        load_calibration(tmp_path / "nope")
    (saved / "calibration.yaml").unlink()
    with pytest.raises(CalibrationFileError, match="calibration.yaml is missing"):
        load_calibration(saved)


def test_truncated_yaml(saved):
    p = saved / "calibration.yaml"
    text = p.read_text()
    p.write_text(text[: len(text) // 2])
    with pytest.raises(CalibrationFileError, match="missing key|not valid YAML"):
        load_calibration(saved)
    p.write_text(text.split("hand_eye:")[0] + "hand_eye: {final: [1.0, 2.")
    with pytest.raises(CalibrationFileError, match="not valid YAML"):
        load_calibration(saved)
    p.write_text("")
    with pytest.raises(CalibrationFileError, match="empty"):
        load_calibration(saved)


def test_missing_key(saved):
    _edit_yaml(saved, lambda d: d["hand_eye"]["final"].pop("translation_m"))
    with pytest.raises(CalibrationFileError, match="missing key 'hand_eye.final.translation_m'"):
        load_calibration(saved)


def test_bad_value(saved):
    _edit_yaml(saved, lambda d: d["artifact"].__setitem__("radius_m", "ten"))
    with pytest.raises(CalibrationFileError, match="radius_m' must be a number"):
        load_calibration(saved)


def test_schema_from_the_future(saved):
    _edit_yaml(saved, lambda d: d.__setitem__("schema_version", 2))
    with pytest.raises(CalibrationFileError, match="written by a newer iabc_ros"):
        load_calibration(saved)


def test_hand_edited_euler_disagrees_with_matrix(saved):
    _edit_yaml(saved, lambda d: d["hand_eye"]["final"]["euler_xyz_rad"].__setitem__(0, 0.5))
    with pytest.raises(CalibrationFileError, match="disagrees"):
        load_calibration(saved)


def test_model_hash_mismatch(saved):
    p = saved / "error_model.skops"
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))
    with pytest.raises(CalibrationFileError, match="model file was modified"):
        load_calibration(saved)
    # load_model=False does not touch the model file
    assert load_calibration(saved, load_model=False).model is None


def test_model_file_missing_or_outside(saved):
    _edit_yaml(saved, lambda d: d["error_model"].__setitem__("file", "../evil.skops"))
    with pytest.raises(CalibrationFileError, match="file name inside"):
        load_calibration(saved)
    _edit_yaml(saved, lambda d: d["error_model"].__setitem__("file", "error_model.skops"))
    (saved / "error_model.skops").unlink()
    with pytest.raises(CalibrationFileError, match="model file missing"):
        load_calibration(saved)


class _Bomb:
    """Unpickling this creates a marker file (stands in for arbitrary code)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_pickle_model_is_refused_without_unpickling(tmp_path, saved):
    control = tmp_path / "control_marker"
    pickle.loads(pickle.dumps(_Bomb(control)))  # the bomb works ...
    assert control.exists()
    marker = tmp_path / "marker"
    _set_model_bytes(saved, pickle.dumps(_Bomb(marker)))
    with pytest.raises(CalibrationFileError, match="not a valid skops archive"):
        load_calibration(saved)
    assert not marker.exists()  # ... but loading the calibration never ran it


def test_skops_file_with_untrusted_type_is_refused(tmp_path, saved):
    import skops.io as sio

    _set_model_bytes(saved, sio.dumps({"f": os.system, "m": _Unlisted().fit(None, None)}))
    with pytest.raises(CalibrationFileError, match="untrusted types .*system"):
        load_calibration(saved)
