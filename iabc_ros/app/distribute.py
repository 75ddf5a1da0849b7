"""Ordered maps of a job's tasks: in this process, over forked worker processes, or on a
Dask cluster — the results always come back in task order, with a bounded number in flight.

``ordered_map(func, job, tasks, workers=N, dask_scheduler=ADDRESS)`` yields
``func(job, task)`` for every task, in order:

* ``workers <= 1`` and no scheduler: a plain loop in this process;
* ``workers > 1``: forked worker processes, each with its own task and result pipe;
  ``job`` is inherited by the fork (not pickled), only the tasks and the results travel, at
  most ``ahead`` (2 per worker) given out ahead of the one being taken. SIGINT / SIGTERM are
  blocked while the workers fork; the workers take SIGTERM's default action and ignore SIGINT
  (Ctrl-C reaches the parent, which terminates them). Nothing is locked across processes, so
  a worker terminated while it sends a result cannot hang the parent; a worker that dies
  (killed, out of memory) is a ``WorkerError``, not a wait for a result that never comes;
* ``dask_scheduler``: ``distributed.Client(address)``; ``job`` is scattered to every worker
  once, the tasks are submitted at most ``ahead`` at a time.
"""

from __future__ import annotations

import os
import signal
from collections import deque
from typing import Any, Callable, Iterable, Iterator

from ..core.errors import IabcError

__all__ = ["ordered_map", "resolve_workers", "DaskError", "WorkerError"]

_END = object()


class DaskError(IabcError):
    """The Dask cluster cannot be used (not installed, not reachable)."""


def resolve_workers(workers: int) -> int:
    """``workers`` processes; -1 = one per core."""
    w = int(workers)
    return max(os.cpu_count() or 1, 1) if w == -1 else max(w, 1)


class WorkerError(IabcError):
    """A worker process died before it returned its task's result."""


def _pool_init(close: list) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM, signal.SIGINT})
    for c in close:             # the other workers' pipe ends: their EOFs stay visible
        c.close()


def _worker(func: Callable, job: Any, tasks: Any, results: Any, close: list) -> None:
    """A worker's loop: (index, task) in, (index, ok, result or exception) out; None ends."""
    import pickle

    _pool_init(close)
    while True:
        try:
            msg = tasks.recv()
        except (EOFError, OSError):           # the parent is gone
            return
        if msg is None:
            return
        i, task = msg
        try:
            out = (i, True, func(job, task))
        except BaseException as exc:  # noqa: BLE001 - sent to the parent, raised there
            out = (i, False, exc)
        try:
            results.send(out)
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            results.send((i, False, IabcError(f"a worker's result cannot be sent: {exc}")))
        except (BrokenPipeError, OSError):    # the parent is gone
            return


class _ForkPool:
    """``n`` forked workers, each with its own task pipe and result pipe. No lock is shared
    between processes, so killing a worker at any moment (SIGTERM while it sends a result)
    cannot leave the parent waiting on a lock the dead worker held, which
    ``multiprocessing.Pool.terminate`` can (its workers share one result queue and lock)."""

    def __init__(self, n: int, func: Callable, job: Any) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("fork")
        self.procs: list = []
        self.tasks: list = []                 # the parent's ends
        self.results: list = []
        sigs = {signal.SIGINT, signal.SIGTERM}
        old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
        try:
            for _ in range(n):
                t_r, t_w = ctx.Pipe(duplex=False)
                r_r, r_w = ctx.Pipe(duplex=False)
                p = ctx.Process(target=_worker, daemon=True,
                                args=(func, job, t_r, r_w, self.tasks + self.results + [t_w, r_r]))
                try:
                    p.start()
                finally:
                    t_r.close()
                    r_w.close()
                self.procs.append(p)
                self.tasks.append(t_w)
                self.results.append(r_r)
        except BaseException:
            self.kill()
            raise
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)

    def close(self) -> None:
        """The workers told to stop after their tasks; joined."""
        for c in self.tasks:
            try:
                c.send(None)
            except OSError:
                pass
        for p in self.procs:
            p.join()
        self._close_pipes()

    def kill(self) -> None:
        """The workers terminated (SIGTERM: the default action) and joined."""
        for p in self.procs:
            if p.exitcode is None:
                p.terminate()
        for p in self.procs:
            p.join(5)
            if p.exitcode is None:
                p.kill()
                p.join()
        self._close_pipes()

    def _close_pipes(self) -> None:
        for c in self.tasks + self.results:
            c.close()


def _died(proc: Any) -> WorkerError:
    proc.join(1)
    return WorkerError(f"a worker process died (exit code {proc.exitcode})")


def _pool_map(func: Callable, job: Any, tasks: list, workers: int,
              ahead: int | None) -> Iterator[Any]:
    from multiprocessing.connection import wait

    workers = min(workers, max(len(tasks), 1))
    pool = _ForkPool(workers, func, job)
    ok = False
    try:
        # at most `limit` tasks given out and not yet taken: results do not pile up in this
        # process when it writes more slowly than the workers compute
        limit = max(int(ahead or 2 * workers), workers)
        load = [0] * workers                  # tasks given to each worker, not yet returned
        done: dict[int, tuple[bool, Any]] = {}
        sent = 0

        def give() -> None:
            nonlocal sent
            w = load.index(min(load))
            try:
                pool.tasks[w].send((sent, tasks[sent]))
            except OSError:
                raise _died(pool.procs[w]) from None
            load[w] += 1
            sent += 1

        while sent < min(limit, len(tasks)):
            give()
        for i in range(len(tasks)):
            while i not in done:
                for conn in wait([c for w, c in enumerate(pool.results) if load[w]]):
                    w = pool.results.index(conn)
                    try:
                        j, good, res = conn.recv()
                    except (EOFError, OSError):
                        raise _died(pool.procs[w]) from None
                    load[w] -= 1
                    done[j] = (good, res)
            good, res = done.pop(i)
            if not good:
                raise res
            if sent < len(tasks):
                give()
            yield res
        ok = True
    finally:
        if ok:
            pool.close()
        else:
            pool.kill()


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
