"""The table between the calibration path's depth layers
(iabc_ros.calibration.modeltable.fill_between_layers; docs/NO_HARM.md)."""

from __future__ import annotations

import numpy as np
import pytest

from iabc_ros.calibration.modeltable import (UNSEEN_ALPHA_MAX, ModelTable, TableError,
                                             fill_between_layers)

LO = np.array([-8.0, 72.0, -0.7, -0.6])
HI = np.array([8.0, 88.0, 0.7, 0.6])
SHAPE = (9, 33, 7, 7)            # d_SZ nodes 0.5 mm apart
LAYERS = (76.0, 79.0, 82.0)      # the depths where the path put the sphere's crown (mm)


def _nodes():
    return [np.linspace(LO[d], HI[d], SHAPE[d]) for d in range(4)]


def _smooth(x, d, a, b):
    """Linear in d_SZ: what linear interpolation between layers reproduces exactly."""
    return 1e-3 * (2.0 + 0.3 * x + 0.8 * (d - 80.0) + 2.0 * a * a + b)


def _step(d):
    """What boosted trees put between two layers: a step at the split halfway."""
    return np.where((d > 77.5) & (d < 79.0), 5e-3, 0.0)


def _table(with_step=True):
    x, d, a, b = np.meshgrid(*_nodes(), indexing="ij")
    v = _smooth(x, d, a, b) + (_step(d) if with_step else 0.0)
    return ModelTable(LO, HI, v[..., None].astype(np.float32), ray=True)


def _layer_features(n=80_000, seed=0, layers=LAYERS):
    """Points at the layers' depths only (within a quarter node), everywhere else."""
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(LO[k], HI[k], n) for k in range(4)])
    X[:, 1] = rng.choice(np.asarray(layers), n) + rng.uniform(-0.12, 0.12, n)
    return X


def test_nodes_between_layers_take_the_line_between_them_and_nothing_else_moves():
    tab = _table()
    out, info = fill_between_layers(tab, _layer_features(), min_count=5, max_gap_mm=4.0,
                                    alpha_max=None)
    x, d, a, b = np.meshgrid(*_nodes(), indexing="ij")
    smooth = _smooth(x, d, a, b)[..., None]
    between = (d > LAYERS[0]) & (d < LAYERS[-1])
    # between the layers: the step is gone, the table is the linear field again
    assert np.abs(out.values[between] - smooth[between]).max() < 1e-7
    # at the layers and outside them (no layer beyond to interpolate to): untouched
    assert np.array_equal(out.values[~between], tab.values[~between])
    # 3 mm gaps of 0.5 mm nodes: 5 nodes without data in each, in every column
    assert info["nodes"] == 2 * 5 * SHAPE[0] * SHAPE[2] * SHAPE[3]
    assert info["of"] == int(np.prod(SHAPE))
    assert np.array_equal(tab.values, _table().values)     # the input is not modified


def test_a_gap_longer_than_the_bound_keeps_the_model_values():
    tab = _table()
    X = _layer_features(layers=(76.0, 82.0))              # 6 mm apart
    out, info = fill_between_layers(tab, X, min_count=5, max_gap_mm=4.0, alpha_max=None)
    assert info["nodes"] == 0 and np.array_equal(out.values, tab.values)
    out, info = fill_between_layers(tab, X, min_count=5, max_gap_mm=6.0, alpha_max=None)
    assert info["nodes"] == 11 * SHAPE[0] * SHAPE[2] * SHAPE[3]


def test_columns_the_scan_never_showed_keep_the_model_values():
    """Data at β > 0 only: with a 3-node box the β < 0 columns beyond its reach stay."""
    tab = _table()
    X = _layer_features()
    X = X[X[:, 3] > 0.25]
    out, _ = fill_between_layers(tab, X, min_count=5, box=(3, 3, 3), alpha_max=None)
    b = _nodes()[3]
    far = b < 0.0          # more than one β node (0.2 rad) from every point
    assert np.array_equal(out.values[:, :, :, far], tab.values[:, :, :, far])
    assert not np.array_equal(out.values[:, :, :, b > 0.25], tab.values[:, :, :, b > 0.25])


def test_the_table_of_a_field_linear_in_depth_is_unchanged():
    tab = _table(with_step=False)
    out, info = fill_between_layers(tab, _layer_features(), min_count=5)
    assert info["nodes"] > 0
    np.testing.assert_allclose(out.values, tab.values, atol=1e-8)


def test_by_default_only_columns_near_normal_incidence_are_filled():
    tab = _table()
    out, info = fill_between_layers(tab, _layer_features(), min_count=5)
    a = _nodes()[2]
    near = np.abs(a) <= UNSEEN_ALPHA_MAX          # the α = 0 node of seven 0.23 rad apart
    assert near.sum() == 1 and info["alpha_max"] == UNSEEN_ALPHA_MAX
    assert np.array_equal(out.values[:, :, ~near], tab.values[:, :, ~near])
    x, d, aa, b = np.meshgrid(*_nodes(), indexing="ij")
    between = (d > LAYERS[0]) & (d < LAYERS[-1]) & (np.abs(aa) <= UNSEEN_ALPHA_MAX)
    assert np.abs(out.values[between] - _smooth(x, d, aa, b)[..., None][between]).max() < 1e-7
    assert info["nodes"] == 2 * 5 * SHAPE[0] * 1 * SHAPE[3]


def test_features_must_be_four_columns():
    with pytest.raises(TableError, match=r"\(N, 4\)"):
        fill_between_layers(_table(), np.zeros((10, 3)))
