"""Kernel 2 on a Dask cluster (issue #5): the distributed run gives the local leaderboard.

A ``distributed.LocalCluster`` with two single-threaded worker *processes* stands in for
a real cluster; the AutoML run goes through ``pipeline._dask_automl(address)`` exactly as
``iabc calibrate --dask-scheduler ADDRESS`` does (joblib's dask backend, candidates x
folds as tasks, the scorer evaluated in this process).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

from iabc_ros import sim
from iabc_ros.calibration.automl import run_automl
from iabc_ros.calibration.features import sphere_features_targets  # noqa: E402
from iabc_ros.calibration.iabc import make_sphere_scorer  # noqa: E402
from iabc_ros.app.calibrate import _dask_automl
from iabc_ros.core.sync import synchronise

N_POINTS = 20_000


def _problem():
    """~20 k Algorithm-1 features/targets of a simulated sphere scan (nominal hand-eye)."""
    sc = sim.calibration_scenario(seed=3, n_layers=(3, 3))
    scan, enc, truth = sc.run()
    pts = synchronise(scan, enc)
    he = sim.default_hand_eye()
    radius = sim.CALIBRATION_SPHERE_RADIUS
    fs = sphere_features_targets(pts.x_s, pts.z_s, pts.tool_position, he, radius=radius)
    ok = np.all(np.isfinite(fs.X), axis=1) & np.all(np.isfinite(fs.Y), axis=1)
    idx = np.flatnonzero(ok)
    rng = np.random.default_rng(0)
    idx = np.sort(rng.choice(idx, size=min(N_POINTS, idx.size), replace=False))
    scorer = make_sphere_scorer(pts.x_s[idx], pts.z_s[idx], pts.tool_position[idx], he, radius)
    return fs.X[idx], fs.Y[idx], scorer


def _board(res):
    return [(r["name"], r["mean_rmse"], tuple(r["fold_rmse"])) for r in res.leaderboard]


@pytest.mark.slow
def test_dask_leaderboard_equals_local():
    X, Y, scorer = _problem()
    assert X.shape[0] >= 10_000
    local = run_automl(X, Y, scorer, preset="fast", cv_folds=3, seed=0, n_jobs=1, threads=1)

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        automl = _dask_automl(cluster.scheduler_address)
        remote = automl(X, Y, scorer, preset="fast", cv_folds=3, seed=0, threads=1)

    lb, rb = _board(local), _board(remote)
    assert [r[0] for r in rb] == [r[0] for r in lb]
    for (name, lm, lf), (_, rm, rf) in zip(lb, rb):
        assert math.isfinite(lm), name
        assert rm == pytest.approx(lm, rel=1e-9, abs=0.0), name
        assert rf == pytest.approx(lf, rel=1e-9, abs=0.0), name
    assert remote.best_name == local.best_name
    # the refit (in this process) gives the same model
    np.testing.assert_allclose(remote.best_estimator.predict(X[:500]),
                               local.best_estimator.predict(X[:500]), rtol=1e-9, atol=0)


@pytest.mark.slow  # waits for the 10 s connect timeout
def test_dask_automl_unreachable_scheduler_fails_within_the_timeout():
    """A scheduler that is not there fails after the 10 s connect timeout (today an OSError
    from distributed; an IabcError once pipeline._dask_automl wraps it)."""
    from iabc_ros.core.errors import IabcError

    automl = _dask_automl("tcp://127.0.0.1:9")  # discard port: nothing listens
    X = np.zeros((100, 4))
    Y = np.zeros((100, 2))
    t0 = time.monotonic()
    with pytest.raises((IabcError, OSError, TimeoutError), match="(?i)connect|scheduler|time"):
        automl(X, Y, lambda i, p: 0.0, preset="fast")
    assert time.monotonic() - t0 < 30
