"""Process-wide allocator settings for long batch runs.

Each window of a long replay allocates its arrays afresh (tens of MB). glibc's malloc gives
memory above its trim threshold (by default twice the dynamic mmap threshold, at most 64 MB)
back to the kernel when it is freed, and the next window faults every page in again: 2.6–3.1 s
of system time of a 12.6 M-point replay (docs/PERFORMANCE.md). :func:`keep_freed_memory`
raises the trim threshold and the top pad, so freed memory is reused; the peak RSS does not
change (the memory is the same window's, again). Only the ``iabc`` command calls it: a
library does not change its host's allocator.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3


def keep_freed_memory(trim_threshold: int = 1 << 30, top_pad: int = 256 << 20,
                      mmap_threshold: int = 32 << 20) -> bool:
    """Set glibc's M_TRIM_THRESHOLD, M_TOP_PAD and M_MMAP_THRESHOLD (bytes; the mmap
    threshold's maximum on 64-bit is 32 MB). Returns False where there is no glibc
    (nothing changes)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold)) == 1
    ok &= mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)) == 1
    ok &= mallopt(_M_TOP_PAD, int(top_pad)) == 1
    return bool(ok)
