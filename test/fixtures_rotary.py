"""Calibrations for the rotary-axis tests: a hand-eye from Kernel 1 on a clean sphere scan,
and a quick IABC (Kernel 1, one fast-preset error model, Kernel 1 again) on a small
calibration scan with the default error field. Built once per test run (lru_cache)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from threadpoolctl import threadpool_limits

from iabc_ros.calibration.calibfile import Calibration, ErrorModelInfo, feature_ranges
from iabc_ros.calibration.candidates import fast_candidates
from iabc_ros.calibration.features import apply_delta, sphere_features_targets
from iabc_ros.calibration.kernel1 import solve_hand_eye
from iabc_ros.core.sync import synchronise
from iabc_ros.sim import CALIBRATION_SPHERE_RADIUS, calibration_scenario
from iabc_ros.sim.errorfield import NoError

R = CALIBRATION_SPHERE_RADIUS


@lru_cache(maxsize=None)
def kernel1_calibration(seed: int = 5) -> Calibration:
    """Hand-eye only, from a sphere scan without error field (the traditional = the final)."""
    scan, enc, _ = calibration_scenario(seed=seed, n_layers=(3, 3), error_field=NoError()).run()
    pts = synchronise(scan, enc)
    he = solve_hand_eye(pts.x_s, pts.z_s, pts.tool_position, radius=R).hand_eye
    return Calibration(hand_eye=he, traditional=he, sphere_radius=R)


@lru_cache(maxsize=None)
def quick_iabc_calibration(seed: int = 2, n_points: int = 30_000) -> Calibration:
    """Iteration 0 (traditional) and one IABC iteration with the fast preset's degree-4
    candidate (what Kernel 2 chooses on the default field: it wins the CV and the region
    holdout there), on a 3 x 3 calibration scan with the default error field."""
    scan, enc, _ = calibration_scenario(seed=seed, n_layers=(3, 3)).run()
    pts = synchronise(scan, enc)
    x, z, p = pts.x_s, pts.z_s, pts.tool_position
    k0 = solve_hand_eye(x, z, p, radius=R)
    fs = sphere_features_targets(x, z, p, k0.hand_eye, radius=R, center=np.zeros(3))
    idx = np.random.default_rng(0).choice(len(x), min(n_points, len(x)), replace=False)
    cand = next(c for c in fast_candidates() if c.params["trend_degree"] == 4)
    model = cand.make()
    with threadpool_limits(1):  # OpenMP threads only contend on a shared 2-core machine
        model.fit(fs.X[idx], fs.Y[idx])
        xc, zc = apply_delta(x, z, model.predict(fs.X))
    k1 = solve_hand_eye(xc, zc, p, radius=R, init=k0.hand_eye)
    info = ErrorModelInfo(kind=cand.family, name=cand.name,
                          trained_ranges=feature_ranges(fs.X[idx]), max_angle=None,
                          params=dict(cand.params))
    return Calibration(hand_eye=k1.hand_eye, traditional=k0.hand_eye, sphere_radius=R,
                       error_model=info, model=model)
