"""The kernel library compiled ahead of time (``iabc build-kernels``).

Every kernel of :data:`iabc_ros.core.jit.KERNEL_MODULES` is compiled with Numba's ``pycc``
for the argument types the package's warm-ups give it (those of the replay, the nodes and
the live stream), with the JIT's options (no GIL, IEEE semantics, NumPy's error model, this
CPU), into a directory of :func:`iabc_ros.core.jit.kernel_dir` named after
:func:`iabc_ros.core.jit.library_key`, with a JSON manifest (kernel → its extension module
and an exported symbol per argument types). A process then loads it instead of importing
Numba; a call with other types goes to the JIT. Building needs Numba and a C compiler (the
Python headers), once per source and machine: ~1 min. One extension module per kernel
(pycc types the functions of a module together, and kernels that inline the same helpers
fail to type in one module).
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

from ..core import jit

__all__ = ["build_library", "collect_signatures", "library_status"]


def _type_key(t):
    """The :func:`iabc_ros.core.jit.call_key` entry of one Numba argument type (None if a
    call cannot be matched to it)."""
    import numpy as np
    from numba.core import types
    from numba.np.numpy_support import as_dtype

    if isinstance(t, types.Array):
        return [np.dtype(as_dtype(t.dtype)).str, int(t.ndim), str(t.layout), not t.mutable]
    if isinstance(t, types.Boolean):
        return "b1"
    if isinstance(t, types.Integer):
        return ("i" if t.signed else "u") + str(t.bitwidth // 8)
    if isinstance(t, types.Float):
        return "f" + str(t.bitwidth // 8)
    return None


def collect_signatures() -> dict[jit.Kernel, list]:
    """Run the package's kernel warm-ups on Numba's JIT (this process ignores any built
    library) and return every kernel's compiled signatures."""
    jit.use_jit_only()                        # the JIT only, in this process
    for m in jit.KERNEL_MODULES:
        importlib.import_module(m)
    from ..compensation.compensate import warm_up_kernels
    from ..io.cloud import warm_up_kernels as warm_up_clouds
    from ..io.fastinput import ProfileDecoder

    warm_up_kernels()
    warm_up_clouds()
    ProfileDecoder().warm_up()
    helpers = _helpers(jit.kernels())
    return {k: k.signatures for k in jit.kernels() if k.signatures and k not in helpers}


def _helpers(kernels: list) -> set:
    """The kernels that other kernels of their module call: compiled into their callers,
    never called from Python. (Numba lists their signatures only when it compiles the
    callers, not when it loads them from its cache: leaving them out makes the library the
    same either way.)"""
    by_name = {(k.__module__, k.__name__): k for k in kernels}
    out = set()
    for k in kernels:
        for name in k.py_func.__code__.co_names:
            h = by_name.get((k.__module__, name))
            if h is not None and h is not k:
                out.add(h)
    return out


@contextmanager
def _pycc_flags(options: dict):
    """pycc compiles with default flags; give them the kernels' options (the GIL released
    around a call, NumPy's error model)."""
    import numba.pycc.compiler as pc

    base = pc.Flags

    class KernelFlags(base):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.release_gil = bool(options.get("nogil", False))
            self.error_model = options.get("error_model", "python")
            if options.get("fastmath"):
                self.fastmath = True

    pc.Flags = KernelFlags
    try:
        yield
    finally:
        pc.Flags = base


def build_library(force: bool = False, progress: Callable[[str], None] = lambda s: None,
                  verbose: bool = False) -> Path:
    """Build the library for this source (unless it exists and not ``force``); returns its
    path. Raises RuntimeError when it cannot be built here."""
    if not jit.AVAILABLE:
        raise RuntimeError("no Numba here (or IABC_NO_JIT is set): nothing to build")
    path = jit.library_path()
    if path is None:
        raise RuntimeError("no cache directory: set HOME, XDG_CACHE_HOME or IABC_KERNEL_DIR")
    if jit.manifest_path(path).exists() and not force:
        progress(f"up to date: {path}")
        return path
    t0 = time.perf_counter()
    progress("collecting the kernels' signatures (the package's warm-ups)")
    sigs = collect_signatures()
    options = {json.dumps(k.options, sort_keys=True) for k in sigs}
    if len(options) != 1:
        raise RuntimeError(f"kernels with different options cannot share one library: {options}")
    opts = next(iter(sigs)).options

    from numba.pycc import CC

    path.parent.mkdir(parents=True, exist_ok=True)
    manifest: dict[str, dict] = {}
    todo = sorted(sigs.items(), key=lambda kv: kv[0].name)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}-"))
    try:
        # one extension module per kernel: pycc types a module's functions together, and
        # kernels that inline the same helpers fail to type in one module (Numba 0.68)
        for j, (k, sig_list) in enumerate(todo):
            name = f"{jit.library_name()}_k{j}"
            cc = CC(name)
            cc.output_dir = str(tmp)
            cc.target_cpu = "host"
            cc.verbose = verbose
            fn = k.dispatcher.py_func          # compiled against the module's dispatchers
            exports = []
            for i, sig in enumerate(sig_list):
                key = [_type_key(t) for t in sig]
                if any(v is None for v in key):
                    continue
                ret = k.dispatcher.overloads[sig].signature.return_type
                cc.export(f"s{i}", ret(*sig))(fn)
                exports.append([f"s{i}", key])
            if not exports:
                continue
            progress(f"[{j + 1}/{len(todo)}] compiling {k.name} "
                     f"({len(exports)} signature{'s' * (len(exports) > 1)})")
            with _pycc_flags(opts):
                cc.compile()
            manifest[k.name] = {"module": name, "exports": exports}
        meta = {"key": jit.library_key(), "built": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "kernels": manifest}
        (tmp / "manifest.json").write_text(json.dumps(meta, indent=1))
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)                 # the manifest comes with the modules, at once
        _prune(path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        jit.look_for_library()                # this process may load it from now on
    progress(f"built {path} in {time.perf_counter() - t0:.0f} s")
    return path


#: libraries kept in the kernel directory (the newest; each ~10 MB): other checkouts and
#: versions of the package share the directory, each under its own key
KEEP_LIBRARIES = 4


def _prune(current: Path) -> None:
    """Remove all but the :data:`KEEP_LIBRARIES` newest libraries beside ``current``, and
    build directories left by a killed build (older than an hour)."""
    libs = sorted((d for d in current.parent.glob("iabc_kernels_*") if d.is_dir()),
                  key=lambda d: d.stat().st_mtime, reverse=True)
    for d in libs:
        if d != current and libs.index(d) >= KEEP_LIBRARIES:
            shutil.rmtree(d, ignore_errors=True)
    for d in current.parent.glob(".iabc_kernels_*"):
        if time.time() - d.stat().st_mtime > 3600:
            shutil.rmtree(d, ignore_errors=True)


def library_status() -> dict:
    """What a process of this source would load: path, whether it is built, its kernels."""
    path = jit.library_path()
    out = {"key": jit.library_key(), "path": str(path) if path else None,
           "built": bool(path and jit.manifest_path(path).exists()),
           "disabled": os.environ.get("IABC_NO_AOT", "") not in ("", "0") or not jit.AVAILABLE}
    if out["built"]:
        meta = json.loads(jit.manifest_path(path).read_text())
        out["kernels"] = {k: len(v["exports"]) for k, v in meta["kernels"].items()}
        out["built_at"] = meta.get("built")
    return out
