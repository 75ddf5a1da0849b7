"""Partial dependence and ICE of any estimator with predict (X (n, 4) -> (n, 2))."""

from __future__ import annotations

import numpy as np

from iabc_ros.quality import pdp
from iabc_ros.quality.pdp import partial_dependence_ice


class _Analytic:
    """Not a scikit-learn estimator: only predict (the PDP must not need more)."""

    def predict(self, X):
        return np.column_stack([0.001 * X[:, 0] + 0.0005 * X[:, 3], 0.002 * X[:, 2] ** 2])


def test_partial_dependence_and_ice_of_any_estimator():
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-7, 7, 3000), rng.uniform(72, 88, 3000),
                         rng.uniform(-1, 1, 3000), rng.uniform(-1, 1, 3000)])
    pd = partial_dependence_ice(_Analytic(), X, n_samples=400, n_grid=11, n_ice=20, seed=1)
    assert [d["feature"] for d in pd] == ["x_s", "d_sz", "alpha", "beta"]
    d0, d2 = pd[0], pd[2]
    assert d0["ice"].shape == (11, 20, 2) and d0["pdp"].shape == (11, 2)
    # PDP of x_s for dx_s: 0.001 x_s + mean(0.0005 beta) (additive model: exact)
    Xs = pdp._sample_rows(X, 400, 1)
    np.testing.assert_allclose(d0["pdp"][:, 0], 0.001 * d0["grid"] + 0.0005 * Xs[:, 3].mean(), atol=1e-12)
    np.testing.assert_allclose(d2["pdp"][:, 1], 0.002 * d2["grid"] ** 2, atol=1e-12)
    np.testing.assert_allclose(pd[1]["pdp"][:, 1], pd[1]["pdp"][0, 1])  # flat in d_SZ
    assert d0["grid"][0] >= X[:, 0].min() and d0["grid"][-1] <= X[:, 0].max()
    pd2 = pdp.partial_dependence_2d(_Analytic(), X, n_samples=50, n_grid=5)
    assert len(pd2) == 6 and pd2[0]["pdp"].shape == (5, 5, 2)
