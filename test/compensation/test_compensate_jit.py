"""The compiled per-point stages of Algorithm 2 (iabc_ros.compensation.compensate_jit) against the NumPy steps."""
import numpy as np
import pytest

import iabc_ros.compensation.compensate as C
from iabc_ros.compensation.compensate import compensate_points
from iabc_ros.calibration.modeltable import tabulate_model

from fixtures_models import Multilinear, Smooth, _scan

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


def test_fused_second_pass_takes_the_normals_of_the_compensated_points(monkeypatch):
    """passes=2 with a table (the fused kernel): the second pass's normals are those of the
    points the first pass compensated, and it ends where the NumPy steps' two passes end."""
    from iabc_ros.compensation.normals import laser_emitter_positions, normals_organised
    from iabc_ros.core.geometry import lds_to_workpiece

    he, s = _scan()
    fr = np.array([[-5, 6], [60, 100], [-0.4, 0.5], [-3, 3]], float)
    tab = tabulate_model(Smooth(), fr, (16, 8, 32, 16))
    args = (s.x_s, s.z_s, s.tool_position, s.profile_index, s.pixel, he, tab)
    one = compensate_points(*args, feature_ranges=fr)
    two = compensate_points(*args, feature_ranges=fr, passes=2)
    p = np.ascontiguousarray(s.tool_position, dtype=np.float64)
    P1 = lds_to_workpiece(s.x_s + one.delta[:, 0], s.z_s + one.delta[:, 1], p, he)
    n2 = normals_organised(P1, s.profile_index, s.pixel, laser_emitter_positions(p, he),
                           laser_plane_normal=he.rotation[:, 1], refine="separable")
    np.testing.assert_array_equal(two.normals_W, n2)
    assert not np.array_equal(two.normals_W, one.normals_W)
    np.testing.assert_array_equal(two.P_W_ideal, one.P_W_ideal)
    monkeypatch.setattr(C._cjit, "AVAILABLE", False)
    ref = compensate_points(*args, feature_ranges=fr, passes=2)
    np.testing.assert_array_equal(two.out_of_range, ref.out_of_range)
    # the first passes' Δ differ by the table's float32 rounding (~1e-12 mm), which moves a few
    # float32 grid coordinates by an ulp: the second normals agree to ~1e-7 (measured 1.3e-7)
    np.testing.assert_allclose(two.normals_W, ref.normals_W, rtol=0, atol=1e-6)
    np.testing.assert_allclose(two.delta, ref.delta, rtol=1e-6, atol=1e-9)   # float32 weights
    np.testing.assert_allclose(two.P_W, ref.P_W, rtol=0, atol=1e-8)


_STREAM_AFTER_WARM_UP = r"""
import numpy as np, sys
from iabc_ros.compensation import compensate, compensate_jit, normals_jit
from iabc_ros.io import cloud
from iabc_ros.compensation.compensate import compensate_points
from iabc_ros.calibration.modeltable import tabulate_model
from iabc_ros.io import fastinput
from iabc_ros.io.cdr import encode_xyz_cloud
from iabc_ros.live.stream import StreamCompensator
from iabc_ros.core.types import HandEye
from fixtures_models import Smooth

MODULES = (normals_jit, compensate_jit, cloud, fastinput)

def signatures():
    return {f"{m.__name__}.{k}": len(v.signatures) for m in MODULES for k, v in vars(m).items()
            if hasattr(v, "signatures") and hasattr(v, "py_func")}

decoder = fastinput.ProfileDecoder()
compensate.warm_up_kernels(); cloud.warm_up_kernels(); decoder.warm_up()   # as the node does
before = signatures()
he = HandEye(np.array([0.0, 0.0, -130.0]), np.zeros(3))
fr = np.array([[-8, 8], [40, 120], [-0.7, 0.7], [-3, 3]], float)
tab = tabulate_model(Smooth(), fr, (8, 8, 8, 8))
x = np.linspace(-7.5e-3, 7.5e-3, 400)
n_out = 0
for model in (tab, None):                    # the full IABC, then hand-eye only
    comp = StreamCompensator(lambda cp: compensate_points(
        cp.x_s, cp.z_s, cp.tool_position, cp.scan.profile_index(), cp.scan.pixel, he, model,
        feature_ranges=fr, threads=2).P_W, max_block=64)
    for k in range(300):
        comp.push_encoder(k * 1_000_000, (2e-5 * k, 0.0, 0.14))
        z = 0.08 + 1e-3 * np.sin(2 * np.pi * (x / 0.02 + k * 2e-4))
        z[k % 10::10] = np.nan
        xyz = np.stack([x, np.zeros_like(x), z], axis=1)
        p = decoder.decode(encode_xyz_cloud(k * 1_000_000 - 500_000, "lds", 1, x.size, xyz))
        comp.push_profile_mm(p.stamp_ns, p.x_mm, p.z_mm, p.pixel, p.height, p.width)
        if k % 50 == 49:
            n_out += len(comp.process())
    n_out += len(comp.process(flush=True))
after = signatures()
grew = {k: (before.get(k, 0), v) for k, v in after.items() if v != before.get(k, 0)}
assert decoder.n_fast > 500 and n_out > 500, (decoder.n_fast, n_out)
print("compiled while streaming:", grew)
for k in grew:
    m, name = k.rsplit(".", 1)
    for sig in getattr(sys.modules[m], name).signatures:
        print("  ", name, sig)
sys.exit(1 if grew else 0)
"""


def test_warm_up_compiles_every_kernel_signature_a_live_stream_uses(tmp_path):
    """The node warms its kernels up before it subscribes; a stream must then not compile
    anything (a first compile costs seconds, a stall the node would pay in latency). Run in a
    fresh process with its own Numba cache, so that nothing compiled by other tests counts,
    and on the JIT (IABC_NO_AOT): the library built ahead of time has the warm-ups' types."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"), IABC_NO_AOT="1",
               PYTHONPATH=os.pathsep.join([str(Path(__file__).parents[1]),
                                           os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-c", _STREAM_AFTER_WARM_UP], env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
