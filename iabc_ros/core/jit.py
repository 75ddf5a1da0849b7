"""Compiled kernels: ahead of time when built, else Numba's JIT, else the callers' NumPy paths.

:func:`njit` wraps a kernel in a :class:`Kernel`. A call goes to the kernel library compiled
ahead of time for this very source (``iabc build-kernels``, :mod:`iabc_ros.app.kernels`) when
it holds the call's argument types; that library is a plain extension module, so a process
that only calls built kernels never imports Numba (~1 s of CPU less at every start-up).
Any other call goes to Numba's JIT, which is imported and set up then, for the whole
module at once (its kernels call each other). Both compile the same source with the same
options, and give the same bits (``test/app/test_kernels.py``).

``IABC_NO_JIT=1`` disables compiled kernels (:data:`AVAILABLE` False: the callers take their
NumPy paths); ``IABC_NO_AOT=1`` ignores the ahead-of-time library (Numba's JIT only).
The JIT's compiled functions are cached on disk (``__pycache__`` beside the module, else
Numba's user-wide cache directory); its first use on a machine compiles for ~10 s
(:func:`iabc_ros.compensation.normals.warm_up_kernels`). Module constants that a kernel reads
(e.g. ``normals_jit.SEP_MIN_COLS``) are frozen into it when it is compiled; both caches only
notice edits of the source files: change them there, never by assignment at run time.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import sys
import threading
import types
from pathlib import Path
from typing import Any, Callable

import numpy as np

__all__ = ["AVAILABLE", "njit", "JIT_OPTIONS", "Kernel", "KERNEL_MODULES", "library_path",
           "library_key", "kernel_dir", "kernels"]

_DISABLED = os.environ.get("IABC_NO_JIT", "") not in ("", "0")
#: compiled kernels can run here (Numba is installed and IABC_NO_JIT is not set)
AVAILABLE = not _DISABLED and importlib.util.find_spec("numba") is not None

#: no GIL (row spans run in parallel threads), cached, IEEE semantics (NaN tests stay valid)
JIT_OPTIONS = dict(nogil=True, cache=True, fastmath=False, error_model="numpy")

#: the modules that define kernels (all of them go into one ahead-of-time library)
KERNEL_MODULES = ("iabc_ros.compensation.normals_jit", "iabc_ros.compensation.compensate_jit",
                  "iabc_ros.calibration.support", "iabc_ros.io.fastinput", "iabc_ros.io.cloud")

_PACKAGE = Path(__file__).resolve().parents[1]
_LOCK = threading.RLock()
_REGISTRY: list["Kernel"] = []


# ------------------------------------------------------------------ argument types
_SCALARS: dict[type, str] = {int: "i8", np.int64: "i8", float: "f8", np.float64: "f8",
                             bool: "b1", np.bool_: "b1", np.float32: "f4", np.int32: "i4",
                             np.uint8: "u1", np.int8: "i1", np.uint32: "u4", np.uint64: "u8",
                             np.int16: "i2", np.uint16: "u2"}


def _arg_key(a: Any) -> Any:
    """The part of Numba's type of an argument that selects a compiled signature: arrays by
    (dtype, ndim, layout, read-only), scalars by kind and width."""
    if type(a) is np.ndarray:
        f = a.flags
        layout = "C" if f.c_contiguous else ("F" if f.f_contiguous else "A")
        return (a.dtype.str, a.ndim, layout, not f.writeable)
    return _SCALARS.get(type(a))


def call_key(args: tuple) -> tuple:
    """The argument types of a call, as the library's manifest keys them."""
    return tuple([_arg_key(a) for a in args])


def _as_key(obj: Any) -> Any:
    """A manifest key (JSON lists) as :func:`call_key` makes it (tuples)."""
    return tuple(_as_key(v) for v in obj) if isinstance(obj, list) else obj


# ------------------------------------------------------------------ the library
def kernel_dir() -> Path | None:
    """Where ahead-of-time libraries live: ``$IABC_KERNEL_DIR``, else
    ``$XDG_CACHE_HOME/iabc_ros/kernels``, else ``~/.cache/iabc_ros/kernels`` (None without a
    home)."""
    d = os.environ.get("IABC_KERNEL_DIR")
    if d:
        return Path(d)
    base = os.environ.get("XDG_CACHE_HOME") or (
        os.path.join(os.environ["HOME"], ".cache") if os.environ.get("HOME") else None)
    return Path(base) / "iabc_ros" / "kernels" if base else None


def _stamp(module: str) -> str:
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        return f"{module}:missing"
    st = os.stat(spec.origin)
    return f"{module}:{spec.origin}:{st.st_size}:{st.st_mtime_ns}"


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return hashlib.sha256(line.encode()).hexdigest()[:16]
    except OSError:
        pass
    import platform
    return platform.machine() + platform.processor()


_KEY: str | None = None


def library_key() -> str:
    """A digest of everything the library's code depends on: the kernel modules' source (and
    this file), Numba's and llvmlite's installation, NumPy's and Python's versions and the CPU's
    features. A library built for anything else is never loaded."""
    global _KEY
    if _KEY is None:
        h = hashlib.sha256()
        for m in KERNEL_MODULES + ("iabc_ros.core.jit", "iabc_ros.app.kernels"):
            h.update((_PACKAGE.joinpath(*m.split(".")[1:]).with_suffix(".py")).read_bytes())
        for part in (_stamp("numba"), _stamp("llvmlite"), np.__version__, sys.version, _cpu()):
            h.update(part.encode())
        _KEY = h.hexdigest()[:20]
    return _KEY


def library_name() -> str:
    """The library's name: its directory, and the prefix of its extension modules."""
    return f"iabc_kernels_{library_key()}"


def library_path() -> Path | None:
    """The library directory this source would load (it may not exist), or None without a
    cache directory. It holds one extension module per kernel and ``manifest.json``, which
    is written last: a library without a manifest is not complete."""
    d = kernel_dir()
    return None if d is None else d / library_name()


def manifest_path(lib: Path) -> Path:
    """The manifest of the library directory ``lib`` (written last: the library is complete
    when it exists)."""
    return lib / "manifest.json"


_LIBRARY: Any = False      # False: not looked for yet; None: none usable


def use_jit_only() -> None:
    """This process ignores any built library from now on: every kernel call goes to
    Numba's JIT (what ``iabc build-kernels`` needs while it collects the signatures)."""
    global _LIBRARY
    with _LOCK:
        _LIBRARY = None
        for k in _REGISTRY:
            k._aot = {}


def look_for_library() -> None:
    """Forget what was found: the next kernel call looks for the library again (after a
    build in this process)."""
    global _LIBRARY
    with _LOCK:
        _LIBRARY = False
        for k in _REGISTRY:
            k._aot = None


def _library() -> tuple[Path, dict] | None:
    """(directory, manifest) of the library built for this source, read once; None if there
    is none (or IABC_NO_AOT is set)."""
    global _LIBRARY
    if _LIBRARY is False:
        with _LOCK:
            if _LIBRARY is False:
                _LIBRARY = _read_manifest()
    return _LIBRARY


def _read_manifest():
    if os.environ.get("IABC_NO_AOT", "") not in ("", "0"):
        return None
    path = library_path()
    try:
        manifest = json.loads(manifest_path(path).read_text()) if path else None
    except (OSError, ValueError):
        return None
    if not manifest or manifest.get("key") != library_key():
        return None
    return path, manifest["kernels"]


def _load_extension(path: Path, name: str):
    """Import one of the library's extension modules (None if it cannot be)."""
    import sysconfig

    try:
        spec = importlib.util.spec_from_file_location(
            name, path / (name + sysconfig.get_config_var("EXT_SUFFIX")))
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    except Exception:      # a damaged or foreign file: the JIT serves (never fails a call)
        return None


def _materialise(module_name: str) -> None:
    """Numba dispatchers for every kernel of a module, compiled against one copy of the
    module's globals in which the kernels are the dispatchers (kernels call kernels)."""
    from numba import njit as numba_njit

    mod = sys.modules[module_name]
    own = {n: k for n, k in vars(mod).items()
           if isinstance(k, Kernel) and k.py_func.__module__ == module_name}
    g = dict(vars(mod))
    for name, k in own.items():
        f = k.py_func
        fn = types.FunctionType(f.__code__, g, f.__name__, f.__defaults__, f.__closure__)
        fn.__qualname__, fn.__module__, fn.__doc__ = f.__qualname__, f.__module__, f.__doc__
        fn.__kwdefaults__ = f.__kwdefaults__
        try:
            k._dispatcher = numba_njit(**k.options)(fn)
        except RuntimeError:   # "cannot cache function ...: no locator available"
            k._dispatcher = numba_njit(**dict(k.options, cache=False))(fn)
    for name, k in own.items():
        g[name] = k._dispatcher


class Kernel:
    """A compiled function: the ahead-of-time library's code for the argument types it was
    built for, else Numba's JIT (see the module docstring). ``jit_calls`` counts the calls
    the JIT served (a process whose kernels were all built makes none)."""

    def __init__(self, func: Callable, options: dict):
        self.py_func = func
        self.options = dict(options)
        self.__name__ = func.__name__
        self.__qualname__ = func.__qualname__
        self.__module__ = func.__module__
        self.__doc__ = func.__doc__
        self.__wrapped__ = func
        self._aot: dict[tuple, Callable] | None = None
        self._dispatcher: Any = None
        self.jit_calls = 0
        _REGISTRY.append(self)

    @property
    def name(self) -> str:
        """``module:qualname`` (the manifest's key)."""
        return f"{self.__module__}:{self.__qualname__}"

    def _aot_table(self) -> dict[tuple, Callable]:
        with _LOCK:
            if self._aot is None:
                self._aot = self._load_aot()
        return self._aot

    def _load_aot(self) -> dict[tuple, Callable]:
        """{argument types: compiled function} of this kernel in the library (empty without)."""
        lib = _library()
        entry = lib[1].get(self.name) if lib is not None else None
        mod = _load_extension(lib[0], entry["module"]) if entry else None
        if mod is None:
            return {}
        table = {}
        for symbol, key in entry["exports"]:
            fn = getattr(mod, symbol, None)
            if fn is not None:
                table[_as_key(key)] = fn
        return table

    @property
    def dispatcher(self):
        """The Numba dispatcher (imports Numba and sets up the module's kernels)."""
        if self._dispatcher is None:
            with _LOCK:
                if self._dispatcher is None:
                    _materialise(self.__module__)
        return self._dispatcher

    @property
    def signatures(self) -> list:
        """The signatures Numba's JIT has compiled in this process (none if it never ran)."""
        return [] if self._dispatcher is None else list(self._dispatcher.signatures)

    def __call__(self, *args):
        table = self._aot if self._aot is not None else self._aot_table()
        if table:
            fn = table.get(call_key(args))
            if fn is not None:
                return fn(*args)
        self.jit_calls += 1
        return self.dispatcher(*args)

    def __repr__(self) -> str:
        return f"<Kernel {self.name}>"


def kernels() -> list[Kernel]:
    """Every kernel defined so far (import :data:`KERNEL_MODULES` to have them all)."""
    return list(_REGISTRY)


def njit(*args, **options):
    """Decorator: a :class:`Kernel` (``numba.njit(**options)`` behind it); without Numba (or
    with IABC_NO_JIT) the function itself."""
    if args and callable(args[0]) and len(args) == 1:
        return njit(**options)(args[0])

    def decorate(func):
        if not AVAILABLE:
            return func
        return Kernel(func, options)

    return decorate
