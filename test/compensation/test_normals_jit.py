"""The compiled separable normals (iabc_ros.compensation.normals_jit) against the NumPy reference."""
import os
import subprocess
import sys

import numpy as np
import pytest

import iabc_ros.compensation.normals as NM
from iabc_ros.compensation.normals import normals_organised

from test_normals import R, _err_deg, _scan

pytest.importorskip("numba")


def _both(monkeypatch, s, P, V, **kw):
    out = {}
    for jit in (True, False):
        monkeypatch.setattr(NM._jit, "AVAILABLE", jit)
        out[jit] = normals_organised(P, s.profile_index, s.pixel, V, laser_plane_normal=R[:, 1],
                                     refine="separable", return_info=True, **kw)
    return out


@pytest.mark.parametrize("name, dropout", [("sphere", 0.0), ("cylinder", 0.0), ("plane", 0.0),
                                           ("sphere", 0.03)])
def test_compiled_normals_match_the_numpy_reference(monkeypatch, name, dropout):
    """The same estimator: the normals agree to float32 rounding wherever both take the same
    path; they may differ at the edges of gaps, where the compiled kernel stops the across
    matching at the gap's last pixel instead of stepping on the empty cell's sentinel (NumPy) —
    there it must be at least as accurate."""
    s, P, V = _scan(name, n_pixels=800, n_prof=120)
    if dropout:
        keep = np.random.default_rng(3).random(s.n) > dropout
        s, P, V = s.subset(keep), P[keep], V[keep]
    out = _both(monkeypatch, s, P, V)
    (nj, ij), (nn, inn) = out[True], out[False]
    assert ij["n_nan"] == 0 and inn["n_nan"] == 0
    ang = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", nj, nn)), 0, 1)))
    ej, en = _err_deg(nj, s), _err_deg(nn, s)
    print(f"\n{name} dropout {dropout}: jit vs numpy > 0.01 deg: {np.mean(ang > 0.01) * 100:.3f} %, "
          f"max {ang.max():.4f} deg; separable {ij['n_separable']} vs {inn['n_separable']}; error med "
          f"{np.median(ej):.4f} / {np.median(en):.4f}, p99 {np.percentile(ej, 99):.4f} / "
          f"{np.percentile(en, 99):.4f} deg")
    assert abs(ij["n_separable"] - inn["n_separable"]) <= 0.01 * s.n
    assert np.median(ang) < 1e-4                       # float32 rounding (measured ~3e-6 deg)
    if not dropout:                                    # the edges of the scan: ≤ 0.7 % measured
        assert np.mean(ang > 0.01) < 0.01
    # 3 % dropouts put gap edges everywhere (27 % of the normals differ > 0.01 deg): the
    # compiled gap handling is the more accurate one there (measured med 0.1237 vs 0.1252 deg)
    assert np.median(ej) <= 1.005 * np.median(en)
    assert np.percentile(ej, 99) <= 1.01 * np.percentile(en, 99)
    # oriented towards the sensor like the reference
    assert np.all(np.einsum("ij,ij->i", nj, V - P) > 0)


@pytest.mark.parametrize("n_pixels", [40, 77])
def test_compiled_normals_match_the_numpy_reference_on_narrow_scans(monkeypatch, n_pixels):
    """The kernels run over tiles of ``normals_jit.TILE`` columns: a scan narrower than one
    tile (40 + 2k columns) and one just over it (77 + 2k) agree with the reference too."""
    s, P, V = _scan("sphere", n_pixels=n_pixels, n_prof=60)
    out = _both(monkeypatch, s, P, V)
    (nj, ij), (nn, inn) = out[True], out[False]
    assert ij["n_nan"] == 0 and inn["n_nan"] == 0
    ang = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", nj, nn)), 0, 1)))
    assert abs(ij["n_separable"] - inn["n_separable"]) <= 0.01 * s.n
    assert np.median(ang) < 1e-4
    assert np.mean(ang > 0.01) < 0.02


def test_compiled_threads_are_bit_identical(monkeypatch):
    """The kernels release the GIL; row spans in 2 threads give the same bits as one."""
    s, P, V = _scan("cylinder", n_pixels=800, n_prof=120)
    monkeypatch.setattr(NM._jit, "AVAILABLE", True)
    n1 = normals_organised(P, s.profile_index, s.pixel, V, laser_plane_normal=R[:, 1], refine="separable")
    n2 = normals_organised(P, s.profile_index, s.pixel, V, laser_plane_normal=R[:, 1], refine="separable",
                           threads=2)
    np.testing.assert_array_equal(n1, n2)


def test_iabc_no_jit_selects_the_numpy_path():
    """IABC_NO_JIT=1 (or Numba missing) keeps everything working on the NumPy path."""
    code = ("import numpy as np; import iabc_ros.compensation.normals_jit as J; assert not J.AVAILABLE; "
            "from iabc_ros.compensation.normals import normals_organised; "
            "P = np.c_[np.tile(np.arange(20.0), 5) * 0.02, np.repeat(np.arange(5.0), 20) * 0.1, np.zeros(100)]; "
            "n = normals_organised(P, np.repeat(np.arange(5), 20), np.tile(np.arange(20), 5), "
            "np.array([0, 0, 50.0]), refine='separable'); "
            "assert np.allclose(n, [0, 0, 1]), n[:3]; print('numpy path ok')")
    env = dict(os.environ, IABC_NO_JIT="1")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "numpy path ok" in r.stdout


def test_spacing_found_without_the_index_grid_is_the_same(monkeypatch):
    """A scan in (profile, pixel) order takes the compiled spacing sample (a forward walk, no
    index grid); the same points shuffled take the index grid: with every point in the sample
    (N < 50 000) both give the same spacings bit for bit, and the same normals to rounding."""
    monkeypatch.setattr(NM._jit, "AVAILABLE", True)
    s, P, V = _scan("sphere", n_pixels=300, n_prof=40)
    assert 20_000 < s.n < NM._SPACING_SAMPLE
    assert NM._jit.sorted_organised(s.profile_index.astype(np.int64), s.pixel.astype(np.int64))
    perm = np.random.default_rng(0).permutation(s.n)
    kw = dict(laser_plane_normal=R[:, 1], refine="separable", return_info=True)
    n_fast, i_fast = normals_organised(P, s.profile_index, s.pixel, V, **kw)
    n_grid, i_grid = normals_organised(P[perm], s.profile_index[perm], s.pixel[perm], V[perm], **kw)
    for key in ("pixel_spacing", "profile_spacing", "max_distance"):
        assert i_fast[key] == i_grid[key], key
    back = np.empty_like(n_grid)
    back[perm] = n_grid
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n_fast, back), -1, 1)))
    assert np.median(ang) < 1e-4 and np.mean(ang > 0.01) < 0.01


def test_emitter_positions_compiled_are_numpys_bits(monkeypatch):
    from iabc_ros.core.types import HandEye

    he = HandEye(np.array([2.3, -1.2, -130.0]), np.array([0.01, -0.02, 0.03]))
    p = np.random.default_rng(1).normal(0, 300, (1000, 3))
    monkeypatch.setattr(NM._jit, "AVAILABLE", True)
    a = NM.laser_emitter_positions(p, he, 81.5)
    monkeypatch.setattr(NM._jit, "AVAILABLE", False)
    b = NM.laser_emitter_positions(p, he, 81.5)
    np.testing.assert_array_equal(a, b)
