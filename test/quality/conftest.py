"""Fixtures of the quality tests: a small simulated calibration (hand-eye, error model,
leaderboard, points), shared by the residuals and report tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sklearn.ensemble import HistGradientBoostingRegressor
from threadpoolctl import threadpool_limits

from iabc_ros.calibration.estimators import RayConstrainedRegressor
from iabc_ros.calibration.calibfile import (Calibration, ErrorModelInfo, feature_ranges,
    IterationRecord, SourceInfo)
from iabc_ros.calibration.features import apply_delta, sphere_features_targets
from iabc_ros.calibration.kernel1 import solve_hand_eye
from iabc_ros.core.sync import synchronise
from iabc_ros.core.types import HandEye
from iabc_ros.sim import CALIBRATION_SPHERE_RADIUS, calibration_scenario

R = CALIBRATION_SPHERE_RADIUS


def _resid(he, x, z, p):
    Rm = he.rotation
    P = p + he.translation + np.outer(x, Rm[:, 0]) + np.outer(z, Rm[:, 2])
    return np.linalg.norm(P, axis=1) - R


def _rms(a):
    return float(np.sqrt(np.mean(a * a)))


def _leaderboard(trad):
    rows = []
    spec = [("hgbm_ray_a", "hgbm_ray", 0.0042), ("hgbm_b", "hgbm", 0.0045), ("hgbm_c", "hgbm", 0.0051),
            ("mlp_10", "mlp", 0.0080), ("mlp_50", "mlp", 0.0070), ("linear_d3", "linear", 0.0110),
            ("enet_0.5", "elasticnet", trad * 1.05), ("svr_bad", "svr", math.inf)]
    for name, fam, v in spec:
        rows.append({"rank": 0, "name": name, "family": fam, "mean_rmse": v,
                     "std_rmse": 0.0002 if math.isfinite(v) else math.inf,
                     "fold_rmse": [v, v, v], "mean_regression_rmse": v * 1.5, "fit_time_s": 0.5,
                     "score_time_s": 0.01, "n_warnings": 0, "note": "", "params": {"x": 1}})
    rows.sort(key=lambda r: r["mean_rmse"])
    for i, r in enumerate(rows):
        r["rank"] = i + 1
    return rows


@pytest.fixture(scope="package")
def calib_points():
    """A small simulated calibration (3 × 3 arcs, default error field) and its points."""
    scan, enc, _ = calibration_scenario(seed=2, n_layers=(3, 3)).run()
    pts = synchronise(scan, enc)
    x, z, p = pts.x_s, pts.z_s, pts.tool_position
    k0 = solve_hand_eye(x, z, p, radius=R)
    fs = sphere_features_targets(x, z, p, k0.hand_eye, radius=R, center=np.zeros(3))
    idx = np.random.default_rng(0).choice(len(x), 12000, replace=False)
    model = RayConstrainedRegressor(HistGradientBoostingRegressor(max_iter=40, random_state=1))
    with threadpool_limits(1):  # OpenMP threads only contend on a shared 2-core machine
        model.fit(fs.X[idx], fs.Y[idx])
        pred = model.predict(fs.X)
    xc, zc = apply_delta(x, z, pred)
    k1 = solve_hand_eye(xc, zc, p, radius=R, init=k0.hand_eye)
    rt, rf = _resid(k0.hand_eye, x, z, p), _resid(k1.hand_eye, xc, zc, p)
    std = HandEye(k1.std_errors[:3], k1.std_errors[3:6])
    iters = [IterationRecord(0, _rms(rt), k0.hand_eye, n_points=len(x), time_s=0.3),
             IterationRecord(1, _rms(rf), k1.hand_eye, model_name="hgbm_ray_a", cv_rmse=0.0042,
                             n_points=len(x), time_s=4.5, note="best"),
             IterationRecord(2, _rms(rf) * 1.02, k1.hand_eye, model_name="hgbm_ray_a",
                             cv_rmse=0.0043, n_points=len(x), time_s=4.4, note="RMSE rose: stop")]
    cal = Calibration(hand_eye=k1.hand_eye, traditional=k0.hand_eye, sphere_radius=R, emitter_z=80.0,
                      hand_eye_std=std, traditional_std=std, rmse_traditional=_rms(rt),
                      rmse_final=_rms(rf), iterations=iters,
                      source=SourceInfo(bags=["sim/calibration"], n_profiles=scan.n_profiles,
                                        n_points=len(x)),
                      error_model=ErrorModelInfo(kind="hgbm_ray", name="hgbm_ray_a",
                                                 trained_ranges=feature_ranges(fs.X[idx])))
    return {"cal": cal, "model": model, "pts": pts, "rt": rt, "rf": rf, "X": fs.X,
            "lb": _leaderboard(_rms(rt))}
