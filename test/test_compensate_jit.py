"""The compiled per-point stages of Algorithm 2 (iabc_ros.compensate_jit) against the NumPy steps."""
import numpy as np
import pytest

import iabc_ros.compensate as C
from iabc_ros.compensate import compensate_points
from iabc_ros.modeltable import tabulate_model

from test_modeltable import Multilinear, Smooth, _scan

pytest.importorskip("numba")


@pytest.mark.parametrize("model", [Smooth(), Multilinear()], ids=["smooth", "multilinear"])
@pytest.mark.parametrize("policy, max_angle", [("clip", 0.35), ("zero", 0.35), ("nan", None),
                                               ("clip", None)])
def test_fused_kernel_gives_the_numpy_results(monkeypatch, model, policy, max_angle):
    """Same normals (the normals' kernels are untouched), then features, policy, table lookup
    and output compiled vs NumPy: the same masks, the same features, Δ and P_W to float32
    rounding of the table."""
    he, s = _scan()
    fr = np.array([[-5, 6], [60, 100], [-0.4, 0.5], [-3, 3]], float)
    tab = tabulate_model(model, fr, (16, 8, 32, 16))
    args = (s.x_s, s.z_s, s.tool_position, s.profile_index, s.pixel, he, tab)
    kw = dict(feature_ranges=fr, policy=policy, max_angle=max_angle)
    fused = compensate_points(*args, **kw)
    monkeypatch.setattr(C._cjit, "AVAILABLE", False)
    ref = compensate_points(*args, **kw)
    assert 0 < ref.n_out_of_range < s.n
    np.testing.assert_array_equal(fused.normals_W, ref.normals_W)
    np.testing.assert_array_equal(fused.out_of_range, ref.out_of_range)
    assert (fused.n_out_of_range, fused.n_dropped, fused.n_no_normal) == \
        (ref.n_out_of_range, ref.n_dropped, ref.n_no_normal)
    np.testing.assert_allclose(fused.features, ref.features, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(fused.delta == 0, ref.delta == 0)
    np.testing.assert_allclose(fused.delta, ref.delta, rtol=1e-6, atol=1e-9)   # float32 weights
    np.testing.assert_array_equal(np.isnan(fused.P_W), np.isnan(ref.P_W))
    np.testing.assert_allclose(fused.P_W, ref.P_W, rtol=0, atol=1e-8)
    np.testing.assert_allclose(fused.P_W_ideal, ref.P_W_ideal, rtol=0, atol=1e-12)


def test_fused_kernel_handles_missing_normals(monkeypatch):
    """A point without a normal (NaN features) gets Δ = 0 under 'clip' and NaN under 'nan',
    as on the NumPy path."""
    he, s = _scan()
    fr = np.array([[-20, 20], [60, 100], [-1.5, 1.5], [-3, 3]], float)
    tab = tabulate_model(Smooth(), fr, (8, 4, 8, 8))
    n = s.n
    R = he.rotation
    n_W = np.tile(R[:, 2], (n, 1))
    n_W[::7] = np.nan
    for policy in ("clip", "nan"):
        got = C._fused_predict(s.x_s, s.z_s, np.ascontiguousarray(s.tool_position), n_W, he, 80.0,
                               tab, fr, policy, 0.7)
        P, Xc, delta, oor, no_normal = got
        assert no_normal.sum() == len(range(0, n, 7)) and np.all(oor[no_normal])
        assert np.all(delta[no_normal] == 0) and np.all(np.isnan(Xc[no_normal]))
        assert np.all(np.isnan(P[no_normal])) == (policy == "nan")
        assert np.all(np.isfinite(P[~no_normal]))
