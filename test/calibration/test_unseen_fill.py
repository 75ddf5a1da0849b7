"""The table at (x_s, α) cells the scan did not show, near normal incidence
(iabc_ros.calibration.modeltable.fill_unseen_along_line; docs/NO_HARM.md)."""

from __future__ import annotations

import numpy as np
import pytest

from iabc_ros.calibration.modeltable import (UNSEEN_ALPHA_MAX, ModelTable, TableError,
                                             fill_unseen_along_line)

LO = np.array([-8.0, 72.0, -0.7, -0.6])
HI = np.array([8.0, 88.0, 0.7, 0.6])
SHAPE = (33, 5, 15, 7)
CROWNS = (-4.0, 0.0, 4.0)     # where the sphere's crown passed under the line (mm)


def _nodes():
    return [np.linspace(LO[d], HI[d], SHAPE[d]) for d in range(4)]


def _truth(x, d, a, b):
    """A smooth field: what the table should hold where nothing was invented."""
    return 1e-3 * (2.0 + 0.5 * x + 0.1 * (d - 80.0) + 3.0 * a * a + b)


def _invented(x, a):
    """Structure a model carried between the crowns at α ≈ 0, which the sphere never
    showed there: zero within 0.5 mm of a crown and beyond the outer ones."""
    gap = np.min(np.abs(x[..., None] - np.asarray(CROWNS)), axis=-1) > 0.5
    inner = (x > CROWNS[0]) & (x < CROWNS[-1])
    return np.where(gap & inner, 4e-3 * np.sin(3.0 * x) * np.exp(-(a / 0.1) ** 2), 0.0)


def _table():
    x, d, a, b = np.meshgrid(*_nodes(), indexing="ij")
    v = _truth(x, d, a, b) + _invented(x, a)
    return ModelTable(LO, HI, v[..., None].astype(np.float32), ray=True)


def _arc_features(n=60_000, seed=0):
    """Arcs across the line: α within 0.5 mm of a crown near normal incidence, every α
    far from it (the line's ends included)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(LO[0], HI[0], n)
    a = rng.uniform(LO[2], HI[2], n)
    near = np.min(np.abs(x[:, None] - np.asarray(CROWNS)), axis=1) <= 0.5
    keep = near | (np.abs(a) > 0.3) | (np.abs(x) > 4.5)
    return x[keep], a[keep]


def test_unseen_cells_between_the_crowns_lose_what_the_model_invented_there():
    tab = _table()
    xs, al = _arc_features()
    out, info = fill_unseen_along_line(tab, xs, al)
    x, d, a, b = np.meshgrid(*_nodes(), indexing="ij")
    truth = _truth(x, d, a, b)[..., None]
    near = np.abs(a) <= UNSEEN_ALPHA_MAX
    # near normal incidence the filled table is the smooth field (linear in x_s here: the
    # interpolation between the crowns is exact), the invented structure is gone
    assert np.abs(tab.values - truth)[near].max() > 3e-3
    assert np.abs(out.values - truth)[near].max() < 1e-6
    # farther from normal incidence nothing is touched, nor is the input table
    assert np.array_equal(out.values[~near], tab.values[~near])
    assert np.array_equal(tab.values, _table().values)
    n_near = int(np.sum(np.abs(_nodes()[2]) <= UNSEEN_ALPHA_MAX))
    assert info["of"] == n_near * SHAPE[0] and 0 < info["cells"] < info["of"]
    # the lookup reads the filled values (the packed pairs are rebuilt)
    q = np.array([[2.0, 80.0, 0.0, 0.0]])
    assert out.predict(q)[0, 1] == pytest.approx(_truth(2.0, 80.0, 0.0, 0.0), abs=1e-7)
    assert abs(tab.predict(q)[0, 1] - _truth(2.0, 80.0, 0.0, 0.0)) > 1e-3


def test_beyond_the_outermost_crowns_the_nearest_shown_correction_holds():
    tab = _table()
    xs, al = _arc_features()
    keep = np.abs(xs) <= 4.5            # nothing of the line's ends
    out, _ = fill_unseen_along_line(tab, xs[keep], al[keep])
    x_nodes, a_nodes = _nodes()[0], _nodes()[2]
    ia = int(np.argmin(np.abs(a_nodes)))
    last = int(np.flatnonzero(np.abs(x_nodes - CROWNS[-1]) <= 0.5)[-1])
    assert np.allclose(out.values[last + 1:, :, ia], out.values[last, :, ia])
    assert not np.allclose(tab.values[last + 1:, :, ia], tab.values[last, :, ia])


def test_a_scan_that_shows_the_whole_line_changes_nothing():
    tab = _table()
    rng = np.random.default_rng(1)
    xs, al = rng.uniform(LO[0], HI[0], 200_000), rng.uniform(LO[2], HI[2], 200_000)
    out, info = fill_unseen_along_line(tab, xs, al)
    assert info["cells"] == 0 and np.array_equal(out.values, tab.values)
    # the count bar: the same points under a bar above any cell's count show nothing,
    # and with no seen cell on a line there is nothing to interpolate from
    out, info = fill_unseen_along_line(tab, xs, al, min_count=10_000)
    assert info["cells"] == 0 and np.array_equal(out.values, tab.values)


def test_mismatched_features_are_refused():
    with pytest.raises(TableError, match="differ"):
        fill_unseen_along_line(_table(), np.zeros(3), np.zeros(4))


@pytest.mark.parametrize("shift, seen", [(0.45, True), (0.55, False), (-0.45, True), (-0.55, False)])
def test_a_cell_is_half_a_grid_step_either_side_of_its_node(shift, seen):
    tab = _table()
    x_nodes, a_nodes = _nodes()[0], _nodes()[2]
    step = x_nodes[1] - x_nodes[0]
    ia = int(np.argmin(np.abs(a_nodes)))
    j = 19                      # x_s = 1.5 mm: the invented structure differs from its neighbours'
    # every node of the α ≈ 0 line shown on the node itself, except node j: its points
    # sit ``shift`` grid steps off it
    others = np.delete(x_nodes, j)
    xs = np.concatenate([np.repeat(others, 20), np.full(20, x_nodes[j] + shift * step)])
    al = np.full(xs.size, a_nodes[ia])
    out, info = fill_unseen_along_line(tab, xs, al, min_count=20)
    change = float(np.abs(out.values[j, :, ia] - tab.values[j, :, ia]).max())
    assert (change == 0.0) if seen else (change > 1e-3)
    # the neighbour the points moved into was already seen: only node j can be filled
    assert np.array_equal(np.delete(out.values[:, :, ia], j, axis=0),
                          np.delete(tab.values[:, :, ia], j, axis=0))
