"""The residuals.npz format (seeded subsample, SI, no pickles) and the residuals of a
calibration run (they reproduce its RMSE)."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.ensemble import HistGradientBoostingRegressor
from threadpoolctl import threadpool_limits

from iabc_ros.calibration.estimators import RayConstrainedRegressor
from iabc_ros.core.errors import CalibrationFileError
from iabc_ros.quality import residuals
from iabc_ros.quality.residuals import Residuals, load_residuals, write_residuals
from iabc_ros.sim import CALIBRATION_SPHERE_RADIUS

R = CALIBRATION_SPHERE_RADIUS


def _rms(a):
    return float(np.sqrt(np.mean(a * a)))


def test_residuals_file_format(tmp_path):
    n = 60_000
    rng = np.random.default_rng(1)
    x, z = rng.uniform(-7, 7, n), rng.uniform(-8, 8, n)
    p = rng.normal(size=(n, 3)) * 10
    rt, rf = rng.normal(0, 0.01, n), rng.normal(0, 0.003, n)
    X = np.column_stack([x, 80 - z, rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)])
    path = write_residuals(tmp_path, x, z, p, rt, rf, X, seed=3)
    with np.load(path, allow_pickle=False) as f:
        assert str(f["schema"]) == "iabc_ros/residuals/1"
        assert f["x_s_m"].shape == (50_000,) and f["tool_position_m"].shape == (50_000, 3)
        assert f["features"].shape == (50_000, 4) and list(f["feature_units"]) == ["m", "m", "rad", "rad"]
        assert int(f["n_total"]) == n and int(f["seed"]) == 3
        idx = f["index"]
        np.testing.assert_allclose(f["x_s_m"], x[idx] * 1e-3)
    res = load_residuals(tmp_path)
    assert isinstance(res, Residuals) and res.n == 50_000 and res.n_total == n
    assert np.all(np.diff(res.index) > 0)
    np.testing.assert_allclose(res.x_s, x[res.index])
    np.testing.assert_allclose(res.residual_final, rf[res.index])
    np.testing.assert_allclose(res.features, X[res.index])
    np.testing.assert_array_equal(load_residuals(write_residuals(tmp_path / "b", x, z, p, rt, rf, seed=3)).index,
                                  res.index)  # seeded
    assert load_residuals(tmp_path / "b").features is None
    assert load_residuals(tmp_path / "none") is None
    # refusals: object arrays (pickle), wrong schema
    np.savez(tmp_path / "obj.npz", schema=np.array(residuals.RESIDUALS_SCHEMA),
             x_s_m=np.array([{"a": 1}], dtype=object))
    with pytest.raises(CalibrationFileError):
        load_residuals(tmp_path / "obj.npz")
    np.savez(tmp_path / "old.npz", schema=np.array("something/else"))
    with pytest.raises(CalibrationFileError, match="schema"):
        load_residuals(tmp_path / "old.npz")
    with pytest.raises(ValueError):
        write_residuals(tmp_path, x, z, p, rt[:-1], rf)


def test_residuals_of_a_calibration_run_reproduce_its_rmse(tmp_path, monkeypatch, calib_points):
    """write_residuals_from_points (the ``iabc calibrate`` hook) defines the residuals as the
    IABC run defines its RMSE: over all points they reproduce calibration.yaml's values."""
    from iabc_ros.calibration import automl
    from iabc_ros.calibration.automl import AutoMLResult
    from iabc_ros.app.settings import CalibrationSettings
    from iabc_ros.app.calibrate import run_calibration, save_outcome

    def one_candidate(X, Y, scorer, **kw):  # Kernel 2 stand-in: one small HGBM, no CV
        m = RayConstrainedRegressor(HistGradientBoostingRegressor(max_iter=30, random_state=1))
        with threadpool_limits(1):
            m.fit(X, Y)
        row = {"rank": 1, "name": "hgbm_stub", "family": "hgbm", "params": {}, "mean_rmse": 0.004,
               "std_rmse": 0.0, "fold_rmse": [0.004], "mean_regression_rmse": 0.004,
               "fit_time_s": 0.1, "score_time_s": 0.0, "n_warnings": 0, "note": ""}
        return AutoMLResult(m, "hgbm_stub", [row], 0.1)

    monkeypatch.setattr(automl, "run_automl", one_candidate)
    pts = calib_points["pts"]
    outcome = run_calibration(pts, CalibrationSettings(sphere_radius_mm=R, max_iterations=1))
    assert outcome.calibration.model is not None
    path = save_outcome(outcome, tmp_path / "cal")
    for oc in (outcome, None):  # from the run, and from the directory alone
        residuals.write_residuals_from_points(path, pts, oc, max_points=10**7)
        res = load_residuals(path)
        assert res.n == pts.n_points and res.features is not None
        assert _rms(res.residual_traditional) == pytest.approx(outcome.calibration.rmse_traditional, rel=1e-6)
        assert _rms(res.residual_final) == pytest.approx(outcome.calibration.rmse_final, rel=1e-6)
    residuals.write_residuals_from_points(path, pts, outcome)  # default: the 50 k subsample
    assert load_residuals(path).n == 50_000
