"""Numba, when it is there: :func:`njit` compiles, else it returns the function unchanged and
:data:`AVAILABLE` is False (the callers then take their NumPy paths).

``IABC_NO_JIT=1`` disables the compiled kernels (to compare, or where Numba misbehaves).
Compiled functions are cached on disk (``__pycache__`` beside the module, else Numba's
user-wide cache directory); the first use on a machine compiles for ~10 s
(:func:`iabc_ros.compensation.normals.warm_up_kernels`). Module constants that a kernel reads (e.g.
``normals_jit.SEP_MIN_COLS``) are frozen into it when it is compiled, and the cache only
notices edits of the source file: change them there, never by assignment at run time (a
recompile after an assignment would store the changed constant in the cache).
"""

from __future__ import annotations

import os

__all__ = ["AVAILABLE", "njit", "JIT_OPTIONS"]

try:  # pragma: no cover - exercised by whichever branch the machine has
    if os.environ.get("IABC_NO_JIT", "") not in ("", "0"):
        raise ImportError("disabled by IABC_NO_JIT")
    from numba import njit as _numba_njit
    AVAILABLE = True
except ImportError:  # pragma: no cover
    AVAILABLE = False
    _numba_njit = None


def njit(*args, **options):
    """``numba.njit(*args, **options)``; without Numba the function itself. Where no cache
    directory is writable (a read-only install and no writable home), the kernels are
    compiled in every process instead of failing at import."""
    def decorate(func):
        if _numba_njit is None:
            return func
        try:
            return _numba_njit(*args, **options)(func)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            return _numba_njit(*args, **dict(options, cache=False))(func)

    return decorate


#: no GIL (row spans run in parallel threads), cached, IEEE semantics (NaN tests stay valid)
JIT_OPTIONS = dict(nogil=True, cache=True, fastmath=False, error_model="numpy")
