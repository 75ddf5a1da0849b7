"""The model's feature support and the no-harm policies (iabc_ros.calibration.support), the
region holdout of Kernel 2, and the robust trimming of its targets."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.ensemble import HistGradientBoostingRegressor
from sklearn.linear_model import LinearRegression
from sklearn.multioutput import MultiOutputRegressor
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import PolynomialFeatures

from iabc_ros.calibration.automl import region_groups, run_automl
from iabc_ros.calibration.candidates import Candidate
from iabc_ros.calibration.features import sphere_features_targets
from iabc_ros.calibration.robust import trim_targets
from iabc_ros.calibration.support import (FeatureSupport, profile_vote, support_keep,
                                          support_stats)
from iabc_ros.core.errors import CalibrationError
from iabc_ros.core.sync import synchronise
from iabc_ros.sim.errorfield import NoError
from iabc_ros.sim.freeform import plate_scenario
from iabc_ros.sim.scenarios import calibration_scenario


def test_profile_vote_counts_only_points_with_a_normal():
    inside = np.array([1, 1, 1, 0, 0, 0, 1, 0, 1, 1], bool)
    prof = np.array([0, 0, 0, 0, 1, 1, 1, 1, 2, 2])
    valid = np.array([1, 1, 1, 0, 1, 1, 1, 1, 0, 0], bool)
    keep = profile_vote(inside, prof, valid, min_fraction=0.9)
    # profile 0: 3 of 3 valid inside; profile 1: 1 of 4; profile 2: no valid point
    np.testing.assert_array_equal(keep, [1, 1, 1, 1, 0, 0, 0, 0, 1, 1])
    # the same with profile numbers that do not start at 0 (a streaming window)
    np.testing.assert_array_equal(profile_vote(inside, prof + 1000, valid, 0.9), keep)
    assert profile_vote(inside, None, valid, 0.5).all() == (5 / 7 >= 0.5)


def test_grid_cells_box_edges_and_non_finite_rows():
    X = np.array([[0.0, 80.0, 0.0, 0.0]] * 20)
    s = FeatureSupport.from_features(X, bins=4, min_count=10, dilate=0)
    assert s.counts.sum() == 20 and (s.counts >= 10).sum() == 1
    q = np.array([[0.1, 80.1, 0.01, 0.01],       # same cell
                  [-8.0, 80.0, 0.0, 0.0],       # another x_s cell
                  [0.0, 80.0, np.nan, 0.0],     # no normal
                  [0.0, 80.0, 0.0, 5.0]])       # beyond the box: the edge cell (empty)
    np.testing.assert_array_equal(s.contains(q), [True, False, False, False])
    # one cell of dilation takes in the neighbours, not the far side of the box
    d = FeatureSupport.from_features(X, bins=4, min_count=10, dilate=1)
    assert d.contains(np.array([[4.5, 80.0, 0.0, 0.0]]))[0]
    assert not d.contains(np.array([[-8.0, 72.0, -1.3, 1.3]]))[0]


def test_support_file_round_trip_and_refuses_a_foreign_npz(tmp_path):
    rng = np.random.default_rng(1)
    s = FeatureSupport.from_features(rng.normal([0, 80, 0, 0], [3, 3, 0.3, 0.3], (5000, 4)))
    s.save(tmp_path / "s.npz")
    t = FeatureSupport.load(tmp_path / "s.npz")
    np.testing.assert_array_equal(t.occupied, s.occupied)
    np.savez(tmp_path / "other.npz", lo=np.zeros(4))
    with pytest.raises(CalibrationError):
        FeatureSupport.load(tmp_path / "other.npz")


def test_compiled_and_numpy_lookup_agree(monkeypatch):
    from iabc_ros.calibration import support as sup

    rng = np.random.default_rng(2)
    s = FeatureSupport.from_features(rng.normal([0, 80, 0, 0], [4, 4, 0.5, 0.5], (20000, 4)))
    Q = rng.normal([0, 80, 0, 0], [6, 6, 0.9, 0.9], (5000, 4))
    Q[::97, 2] = np.nan
    a = s.contains(Q)
    monkeypatch.setattr(sup, "_JIT", False)
    np.testing.assert_array_equal(s.contains(Q), a)


def _sphere_support(layers):
    """Support of the Algorithm-1 features of a noise-free sphere scan (true hand-eye)."""
    scen = calibration_scenario(0, layers, error_field=NoError(), n_pixels=64)
    scan, enc, _ = scen.run()
    pts = synchronise(scan, enc)
    fs = sphere_features_targets(pts.x_s, pts.z_s, pts.tool_position, scen.config.hand_eye,
                                 radius=scen.scene[0].radius, z_l=80.0)
    return FeatureSupport.from_features(fs.X[fs.valid])


def test_a_plate_seen_head_on_at_the_line_ends_is_outside_a_short_paths_support():
    """The sphere ties x_s to α: after a short path the line's ends were only seen at grazing
    angles, so a plate seen head-on there (|α| ≈ 0.1 rad at |x_s| ≈ 7 mm; the simulator's
    true features) is outside the support, while its centre and the sphere are inside."""
    short = _sphere_support((3, 2))
    scen, _ = plate_scenario(0.0, 0.0, error_field=NoError(), n_pixels=64, speed=40.0)
    _, _, tr = scen.run()
    pp = tr["per_point"]
    X = np.column_stack([pp["x_s_true"], pp["d_sz"] if "d_sz" in pp else 80.0 - pp["z_s_true"],
                         pp["alpha"], pp["beta"]])
    ends = np.abs(X[:, 0]) > 6.0
    centre = np.abs(X[:, 0]) < 2.0
    assert ends.sum() > 100 and centre.sum() > 100
    assert short.contains(X[ends]).mean() < 0.5
    # the sphere's own features: inside (it was built from them)
    sph = calibration_scenario(1, (3, 2), error_field=NoError(), n_pixels=64)
    scan, enc, _ = sph.run()
    p = synchronise(scan, enc)
    fs = sphere_features_targets(p.x_s, p.z_s, p.tool_position, sph.config.hand_eye,
                                 radius=sph.scene[0].radius, z_l=80.0)
    assert short.contains(fs.X[fs.valid]).mean() > 0.95


def test_support_keep_policies_and_window_counts():
    X = np.zeros((6, 4))
    X[:, 1] = 80.0
    s = FeatureSupport.from_features(np.repeat(X[:1], 20, axis=0), bins=4, dilate=0)
    X[3:, 0] = -8.0                                    # profile 1 outside
    prof = np.array([0, 0, 0, 1, 1, 1])
    hn = np.ones(6, bool)
    keep, inside = support_keep(s, X, prof, hn, "profile")
    np.testing.assert_array_equal(keep, [1, 1, 1, 0, 0, 0])
    st = support_stats(keep, inside, hn, prof, "profile")
    assert (st.points, st.outside, st.uncorrected, st.profiles, st.profiles_uncorrected) == (6, 3, 3, 2, 1)
    st0 = support_stats(keep, inside, hn, prof, "profile", select=prof == 0)
    assert (st0.points, st0.outside, st0.profiles_uncorrected) == (3, 0, 0)
    assert support_keep(s, X, prof, hn, "none")[0].all()
    with pytest.raises(CalibrationError):
        support_keep(s, X, prof, hn, "nearest")


# ---------------------------------------------------------------------------------------
# Kernel 2: a model that uses x_s as a stand-in for α wins random folds and loses the
# region holdout
def _tied_data(n=6000, seed=0):
    """Features where α is tied to x_s as on a sphere, a target that is a saturating function
    of α (it does not keep growing past the data, a polynomial in x_s does)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-7.0, 7.0, n)
    alpha = 0.15 * x + rng.normal(0.0, 0.002, n)
    X = np.column_stack([x, rng.uniform(73, 87, n), alpha, rng.normal(0, 0.3, n)])
    dz = 0.02 * np.tanh(2.0 * alpha) + rng.normal(0, 0.0005, n)
    Y = np.column_stack([np.zeros(n), dz])
    return X, Y


def _stand_in():
    """Degree-5 polynomial in x_s only (the stand-in for α)."""
    from sklearn.compose import ColumnTransformer

    return Pipeline([("x", ColumnTransformer([("x", "passthrough", [0])])),
                     ("poly", PolynomialFeatures(5)), ("reg", LinearRegression())])


def _trees():
    return MultiOutputRegressor(HistGradientBoostingRegressor(max_iter=40, random_state=1))


def test_a_stand_in_feature_model_wins_random_folds_but_loses_the_region_holdout():
    X, Y = _tied_data()

    def scorer(idx, pred):
        return float(np.sqrt(np.mean((Y[idx] - pred) ** 2)))

    cands = [Candidate("poly_x", "poly", _stand_in), Candidate("trees_alpha", "hgbm", _trees)]
    plain = run_automl(X, Y, scorer, preset=cands, cv_folds=3, region_top=0)
    assert plain.best_name == "poly_x"
    held = run_automl(X, Y, scorer, preset=cands, cv_folds=3, region_top=2)
    assert held.best_name == "trees_alpha"
    rows = {r["name"]: r for r in held.leaderboard}
    assert rows["poly_x"]["region_rmse"] > 2 * rows["trees_alpha"]["region_rmse"]
    # the CV score of the stand-in is the better one: only the region holdout sees it
    assert rows["poly_x"]["mean_rmse"] < rows["trees_alpha"]["mean_rmse"]
    assert "region holdout" in held.leaderboard[0]["note"]
    # the rule after a path that covers the line: the region holdout only vetoes, and the
    # stand-in is vetoed (its region score is more than twice the other's)
    veto = run_automl(X, Y, scorer, preset=cands, cv_folds=3, region_top=2, region_rule="veto")
    assert veto.best_name == "trees_alpha" and veto.region_rule == "veto"


def test_region_groups_are_thirds_of_x_s():
    X = np.column_stack([np.linspace(-7, 7, 300), np.zeros((300, 3))])
    g = region_groups(X)
    assert np.bincount(g).tolist() == [100, 100, 100]
    assert g[0] == 0 and g[-1] == 2


def test_trimming_drops_spikes_and_keeps_the_field():
    rng = np.random.default_rng(3)
    n = 20000
    X = np.column_stack([rng.uniform(-7, 7, n), rng.uniform(73, 87, n),
                         rng.uniform(-1.1, 1.1, n), rng.normal(0, 0.3, n)])
    dz = -0.15 * np.abs(X[:, 2]) ** 3 + rng.normal(0, 0.0015, n)   # up to -150 µm at grazing
    spikes = rng.choice(n, 100, replace=False)
    dz[spikes] += rng.choice([-1, 1], 100) * rng.uniform(0.05, 0.5, 100)
    tr = trim_targets(X, np.column_stack([np.zeros(n), dz]))
    assert not tr.keep[spikes].any()                   # every spike is dropped
    assert tr.n_trimmed < 100 + 0.002 * n              # and hardly anything else


def test_a_model_that_memorises_profiles_wins_random_folds_and_loses_grouped_ones():
    """Per-profile errors (a profile's pose jitter) are not a function of the features, but a
    model can memorise them through features that are nearly constant along a profile (d_SZ,
    β: stand-ins for the profile's identity). Random folds reward that, because the
    validation points' profiles are in the training data; folds of whole profiles do not."""
    from sklearn.compose import ColumnTransformer

    rng = np.random.default_rng(4)
    n_prof, per = 150, 80
    prof = np.repeat(np.arange(n_prof), per)
    x = np.tile(np.linspace(-7, 7, per), n_prof)
    d_sz = np.repeat(rng.uniform(73, 87, n_prof), per)
    beta = np.repeat(rng.normal(0, 0.3, n_prof), per)
    alpha = 0.15 * x
    X = np.column_stack([x, d_sz, alpha, beta])
    dz = 0.01 * np.tanh(2 * alpha) + np.repeat(rng.normal(0, 0.005, n_prof), per) \
        + rng.normal(0, 0.0005, n_prof * per)
    Y = np.column_stack([np.zeros_like(dz), dz])

    def scorer(idx, pred):
        return float(np.sqrt(np.mean((Y[idx] - pred) ** 2)))

    def memoriser():
        return MultiOutputRegressor(HistGradientBoostingRegressor(
            max_iter=300, max_leaf_nodes=63, min_samples_leaf=5, early_stopping=False,
            random_state=1))

    def alpha_only():
        return Pipeline([("a", ColumnTransformer([("a", "passthrough", [2])])),
                         ("m", MultiOutputRegressor(HistGradientBoostingRegressor(
                             max_iter=50, random_state=1)))])

    cands = [Candidate("memoriser", "hgbm", memoriser), Candidate("alpha_only", "hgbm", alpha_only)]
    rand = run_automl(X, Y, scorer, preset=cands, cv_folds=3)
    grouped = run_automl(X, Y, scorer, preset=cands, cv_folds=3, groups=prof)
    assert rand.best_name == "memoriser"
    assert grouped.best_name == "alpha_only"
    r = {row["name"]: row["mean_rmse"] for row in grouped.leaderboard}
    assert r["memoriser"] > 1.1 * r["alpha_only"]


@pytest.mark.parametrize("shape,iterations", [((6, 5, 7, 4), 1), ((12, 12, 12, 12), 2),
                                              ((3, 1, 5, 2), 3)])
def test_dilate_box_is_scipys_binary_dilation_by_the_full_box(shape, iterations):
    from scipy import ndimage

    from iabc_ros.calibration.support import dilate_box

    a = np.random.default_rng(sum(shape)).random(shape) > 0.93
    want = ndimage.binary_dilation(a, structure=np.ones((3,) * len(shape), bool),
                                   iterations=iterations)
    np.testing.assert_array_equal(dilate_box(a, iterations), want)
    assert dilate_box(a, iterations).sum() > a.sum()
