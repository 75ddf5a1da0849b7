"""The kernels compiled ahead of time (iabc_ros.app.kernels, ``iabc build-kernels``).

Two compilers of the same source must give the same bits: ``iabc compensate`` of a scan with
the built library (a process that never imports Numba) and with Numba's JIT
(``IABC_NO_AOT=1``) write the same output bag, message for message. A library built for
other source is never loaded; a call with argument types the library was not built for goes
to the JIT and gives the same result."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures_replay import bag_diff, sim_bags, smooth_calibration  # noqa: F401

pytest.importorskip("numba")

from iabc_ros.app import kernels as aot  # noqa: E402
from iabc_ros.core import jit  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def library():
    """This source's library: the one ``scripts/setup.sh`` built, else built now (~1 min)."""
    if os.environ.get("IABC_NO_AOT", "") not in ("", "0"):
        pytest.skip("IABC_NO_AOT is set")
    return aot.build_library()


def _env(**extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT), **extra)
    env.pop("IABC_NO_AOT", None)
    env.update(extra)
    return env


_PROBE = r"""
import json, sys
from iabc_ros.cli.parser import main
rc = main(sys.argv[1:])
from iabc_ros.core import jit
print(json.dumps({"rc": rc, "numba": "numba" in sys.modules,
                  "jit_calls": {k.name: k.jit_calls for k in jit.kernels() if k.jit_calls}}))
"""


def test_the_built_library_gives_the_jits_bits_without_numba(library, sim_bags,  # noqa: F811
                                                             tmp_path):
    from fixtures_models import RANGES
    from sklearn.linear_model import Ridge
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import PolynomialFeatures, StandardScaler

    from iabc_ros.calibration.calibfile import save_calibration
    from iabc_ros.calibration.modeltable import tabulate_model
    from iabc_ros.calibration.support import FeatureSupport

    cal = smooth_calibration()
    X = np.random.default_rng(1).uniform(RANGES[:, 0], RANGES[:, 1], (20000, 4))
    cal.model = Pipeline([("scale", StandardScaler()), ("poly", PolynomialFeatures(3)),
                          ("ridge", Ridge(alpha=1e-3))])
    cal.model.fit(X, smooth_calibration().model.predict(X))
    cal.model_table = tabulate_model(cal.model, RANGES, (12, 8, 8, 8))
    cal.support = FeatureSupport.from_features(X, bins=6, min_count=1)
    cdir = save_calibration(tmp_path / "cal", cal)
    outs = {}
    for mode, extra in (("aot", {}), ("jit", {"IABC_NO_AOT": "1"})):
        out = tmp_path / mode
        r = subprocess.run([sys.executable, "-c", _PROBE, "-q", "compensate",
                            str(sim_bags["sqlite3"]), "--calibration", str(cdir), "--out",
                            str(out), "--storage", "sqlite3"], env=_env(**extra),
                           capture_output=True, text=True, timeout=600, cwd=tmp_path)
        assert r.returncode == 0, r.stderr[-3000:]
        outs[mode] = (out, json.loads(r.stdout.strip().splitlines()[-1]))
    aot_run, jit_run = outs["aot"][1], outs["jit"][1]
    assert aot_run == {"rc": 0, "numba": False, "jit_calls": {}}, aot_run
    assert jit_run["numba"] and jit_run["jit_calls"], jit_run     # the JIT really ran
    assert bag_diff(outs["aot"][0], outs["jit"][0]) is None


def test_other_argument_types_go_to_the_jit_with_the_same_result(library):
    from iabc_ros.compensation import compensate_jit

    k = compensate_jit.forward
    rng = np.random.default_rng(2)
    x, z = rng.normal(size=50), rng.normal(size=50)
    p, t, R = rng.normal(size=(50, 3)), rng.normal(size=3), rng.normal(size=(3, 3))
    built = np.empty((50, 3))
    before = k.jit_calls
    k(x, z, p, t, R, built)
    assert k.jit_calls == before, "the built signature went to the JIT"
    strided = np.empty((50, 6))[:, ::2]          # a layout the library was not built for
    k(x, z, p, t, R, strided)
    assert k.jit_calls == before + 1
    np.testing.assert_array_equal(strided, built)
    np.testing.assert_array_equal(built, p + t + x[:, None] * R[:, 0] + z[:, None] * R[:, 2])


def test_a_library_of_other_source_is_not_loaded(library, tmp_path):
    """A manifest whose key is not this source's (an edited kernel file, another Numba) makes
    the process use the JIT: the library's name carries the key, and the key is checked."""
    code = ("import sys; from iabc_ros.core import jit; "
            "from iabc_ros.compensation import compensate_jit as c; import numpy as np; "
            "c.forward(np.zeros(2), np.zeros(2), np.zeros((2, 3)), np.zeros(3), np.eye(3), "
            "np.empty((2, 3))); print(c.forward.jit_calls, 'numba' in sys.modules)")
    fake = tmp_path / "kernels" / library.name
    fake.mkdir(parents=True)
    for f in library.iterdir():
        (fake / f.name).write_bytes(f.read_bytes())
    meta = json.loads((fake / "manifest.json").read_text())
    meta["key"] = "0" * 20
    (fake / "manifest.json").write_text(json.dumps(meta))
    for kdir, expect in ((library.parent, "0 False"), (fake.parent, "1 True")):
        r = subprocess.run([sys.executable, "-c", code], env=_env(IABC_KERNEL_DIR=str(kdir)),
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        assert r.stdout.split()[-2:] == expect.split(), (kdir, r.stdout)


def test_build_kernels_check_says_what_is_built(library, tmp_path):
    from iabc_ros.cli.parser import main

    assert main(["build-kernels", "--check"]) == 0
    env_dir = os.environ.get("IABC_KERNEL_DIR")
    os.environ["IABC_KERNEL_DIR"] = str(tmp_path / "empty")
    try:
        assert main(["build-kernels", "--check"]) == 1
    finally:
        if env_dir is None:
            os.environ.pop("IABC_KERNEL_DIR")
        else:
            os.environ["IABC_KERNEL_DIR"] = env_dir


def test_helpers_of_other_kernels_are_not_exported():
    """Kernels that other kernels call are compiled into their callers: the library holds
    what Python calls, whether Numba compiled the callers or loaded them from its cache."""
    from iabc_ros.compensation import normals_jit  # noqa: F401

    helpers = {k.__name__ for k in aot._helpers(jit.kernels())}
    assert {"_fit_frame", "_fit_solve", "_solve6m", "_refit"} <= helpers
    assert not {"row_tangents", "separable_rows", "window_cells", "emitters"} & helpers


def test_only_the_newest_libraries_are_kept(tmp_path):
    import time

    libs = []
    for i in range(7):
        d = tmp_path / f"iabc_kernels_{i:020d}"
        d.mkdir()
        os.utime(d, (time.time() - 100 * (7 - i),) * 2)
        libs.append(d)
    stale = tmp_path / ".iabc_kernels_x-build"
    stale.mkdir()
    os.utime(stale, (time.time() - 7200,) * 2)
    aot._prune(libs[2])                   # the one just built is kept, whatever its age
    kept = sorted(p.name for p in tmp_path.iterdir())
    assert kept == sorted([libs[2].name] + [d.name for d in libs[3:]]), kept
