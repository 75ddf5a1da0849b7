"""Ordered maps of a job's tasks: in this process, over forked worker processes, or on a
Dask cluster — the results always come back in task order, with a bounded number in flight.

``ordered_map(func, job, tasks, workers=N, dask_scheduler=ADDRESS)`` yields
``func(job, task)`` for every task, in order:

* ``workers <= 1`` and no scheduler: a plain loop in this process;
* ``workers > 1``: a ``multiprocessing`` pool of forked processes; ``job`` is inherited by
  the fork (not pickled), only the tasks and the results travel, at most ``ahead`` (2 per
  worker) submitted ahead of the one being taken. SIGINT / SIGTERM are
  blocked while the pool forks (a KeyboardInterrupt inside ``Pool.__init__`` would leave
  workers behind); the workers take SIGTERM's default action (``Pool.terminate`` sends it: a
  handler inherited from the parent that raises KeyboardInterrupt would leave the worker
  hanging on a lock) and ignore SIGINT (Ctrl-C reaches the parent, which terminates them);
* ``dask_scheduler``: ``distributed.Client(address)``; ``job`` is scattered to every worker
  once, the tasks are submitted at most ``ahead`` at a time.
"""

from __future__ import annotations

import os
import signal
from collections import deque
from typing import Any, Callable, Iterable, Iterator

from ..core.errors import IabcError

__all__ = ["ordered_map", "resolve_workers", "DaskError"]

_JOB: Any = None
_FUNC: Callable | None = None
_END = object()


class DaskError(IabcError):
    """The Dask cluster cannot be used (not installed, not reachable)."""


def resolve_workers(workers: int) -> int:
    """``workers`` processes; -1 = one per core."""
    w = int(workers)
    return max(os.cpu_count() or 1, 1) if w == -1 else max(w, 1)


def _pool_init() -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM, signal.SIGINT})


def _pool_task(task: Any) -> Any:
    return _FUNC(_JOB, task)


def _pool_map(func: Callable, job: Any, tasks: list, workers: int,
              ahead: int | None) -> Iterator[Any]:
    global _JOB, _FUNC
    import multiprocessing as mp

    _JOB, _FUNC = job, func
    workers = min(workers, max(len(tasks), 1))
    sigs = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        pool = mp.get_context("fork").Pool(workers, initializer=_pool_init)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
    try:
        # at most `ahead` tasks submitted and not yet taken: results do not pile up in this
        # process when it writes more slowly than the workers compute (Pool.imap has no bound)
        limit = max(int(ahead or 2 * workers), 1)
        pending: deque = deque()
        it = iter(tasks)
        for t in it:
            pending.append(pool.apply_async(_pool_task, (t,)))
            if len(pending) >= limit:
                break
        while pending:
            res = pending.popleft().get()
            t = next(it, _END)
            if t is not _END:
                pending.append(pool.apply_async(_pool_task, (t,)))
            yield res
        pool.close()
    finally:
        pool.terminate()
        pool.join()
        _JOB, _FUNC = None, None


def _dask_client(address: str) -> Any:
    try:
        from distributed import Client  # optional: only with --dask-scheduler
    except ImportError as exc:  # pragma: no cover - optional dependency
        raise DaskError(f"dask_scheduler is set but dask.distributed is not installed ({exc})")
    try:
        return Client(address, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise DaskError(f"cannot reach the Dask scheduler {address}: {exc}") from None


def _dask_map(func: Callable, job: Any, tasks: list, address: str,
              ahead: int | None) -> Iterator[Any]:
    client = _dask_client(address)
    try:
        n = max(1, sum(client.nthreads().values()))
        limit = max(int(ahead or 2 * n), 1)
        job_f = client.scatter(job, broadcast=True)
        pending: deque = deque()
        it = iter(tasks)
        for t in it:
            pending.append(client.submit(func, job_f, t, pure=False))
            if len(pending) >= limit:
                break
        while pending:
            res = pending.popleft().result()
            t = next(it, _END)
            if t is not _END:
                pending.append(client.submit(func, job_f, t, pure=False))
            yield res
    finally:
        client.close()


def ordered_map(func: Callable[[Any, Any], Any], job: Any, tasks: Iterable, *,
                workers: int = 1, dask_scheduler: str | None = None,
                ahead: int | None = None) -> Iterator[Any]:
    """``func(job, task)`` of every task, in task order (see the module docstring).
    ``func`` must be a module-level function (the workers import it)."""
    tasks = list(tasks)
    if dask_scheduler:
        return _dask_map(func, job, tasks, dask_scheduler, ahead)
    workers = resolve_workers(workers)
    if workers > 1 and len(tasks) > 1:
        return _pool_map(func, job, tasks, workers, ahead)
    return (func(job, t) for t in tasks)
