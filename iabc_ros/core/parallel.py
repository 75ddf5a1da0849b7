"""Threads: the span pool and the BLAS thread limit.

- :func:`run_spans` runs ``run(span)`` over a list of ``(start, stop)`` spans, in a
  process-wide pool of worker threads when ``threads > 1``. The callers' spans write disjoint
  output rows and their work releases the GIL (NumPy, the ``nogil`` compiled kernels), so the
  result does not depend on the number of threads. The pools live as long as the process
  (starting threads per call cost the streaming node ~1 ms per block); a forked child makes
  its own.
- :func:`chunk_spans` / :func:`row_spans` cut ``range(n)`` / a grid's rows into such spans.
- :func:`single_thread_blas` scopes a single-threaded BLAS/LAPACK to a call (threadpoolctl).

Used by the organised normals (:mod:`iabc_ros.compensation.normals`), the fused prediction of
:mod:`iabc_ros.compensation.compensate` and the calibration's fits (features, Kernel 1).
"""

from __future__ import annotations

import functools
import os
import threading
from concurrent.futures import ThreadPoolExecutor

from threadpoolctl import ThreadpoolController

__all__ = ["run_spans", "chunk_spans", "row_spans", "single_thread_blas"]


def run_spans(run, spans, threads: int) -> None:
    """``run(span)`` for every span, in ``threads`` threads when > 1 (NumPy and the
    compiled kernels release the GIL; the spans write disjoint rows, so the result does not
    depend on it). The worker threads are kept for the next call (:func:`_span_pool`)."""
    if threads > 1 and len(spans) > 1:
        list(_span_pool(threads).map(run, spans))
    else:
        for sp in spans:
            run(sp)


def chunk_spans(n: int, size: int) -> list:
    """``[(0, size), (size, 2 size), …, (…, n)]``: ``range(n)`` in spans of ``size``."""
    return [(s0, min(s0 + size, n)) for s0 in range(0, n, size)]


def row_spans(n_rows: int, n_cols: int, threads: int, cells: int) -> list:
    """Row spans of about ``cells`` cells of an ``n_rows`` × ``n_cols`` grid (one per thread
    at least)."""
    rc = max(1, cells // max(n_cols, 1))
    if threads > 1:
        rc = min(rc, max(1, -(-n_rows // threads)))
    return chunk_spans(n_rows, rc)


_POOLS: dict = {}
_POOLS_LOCK = threading.Lock()


def _forget_pools_after_fork() -> None:
    """A forked child has none of the parent's worker threads: it makes its own pools."""
    global _POOLS_LOCK
    _POOLS.clear()
    _POOLS_LOCK = threading.Lock()


os.register_at_fork(after_in_child=_forget_pools_after_fork)


def _span_pool(threads: int) -> ThreadPoolExecutor:
    """A process-wide pool of ``threads`` workers (made once: starting threads per call cost
    the streaming node ~1 ms per block)."""
    with _POOLS_LOCK:
        pool = _POOLS.get(threads)
        if pool is None:
            pool = _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="iabc-spans")
        return pool


def single_thread_blas(func):
    """Run ``func`` with a single-threaded BLAS/LAPACK.

    The calibration's fits and the normals work on tall, skinny arrays (N × 3 … N × 12) where
    BLAS threads gain nothing, and on a loaded machine (AutoML workers, a ROS node, other jobs)
    a multi-threaded OpenBLAS spin-waits: a 250 k × 6 SVD takes ~3.5× longer, a dot product ~50×
    longer. The limit is scoped to the call (threadpoolctl). The controller that finds the
    loaded BLAS libraries is made once per process: making it per call (``threadpool_limits``)
    scanned the libraries every time, 4–8 ms per streamed block in the compensation node.
    """

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with _blas_controller().limit(limits=1, user_api="blas"):
            return func(*args, **kwargs)

    return wrapper


@functools.lru_cache(maxsize=1)
def _blas_controller() -> ThreadpoolController:
    """The process's threadpoolctl controller (libraries loaded by NumPy / SciPy at import)."""
    return ThreadpoolController()
