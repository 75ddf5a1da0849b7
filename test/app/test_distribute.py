"""app.distribute's forked workers: order, errors, a dead worker, an abort mid-send."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from iabc_ros.app.distribute import WorkerError, ordered_map

ROOT = Path(__file__).resolve().parents[2]
from iabc_ros.core.errors import IabcError


def _square(job, task):
    time.sleep(0.01 * ((task * 7) % 3))       # out-of-order finishes
    return job["k"] * task * task, os.getpid()


def _fail_on(job, task):
    if task == job:
        raise IabcError(f"bad task {task}")
    return task


def _die_on(job, task):
    if task == job:
        os.kill(os.getpid(), signal.SIGKILL)
    return task


def _big(job, task):
    return np.full(job, task, dtype=np.float64)   # larger than a pipe's buffer


def _children() -> set[int]:
    me = os.getpid()
    out = set()
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == me:
                        out.add(int(d))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _gone(pids: set[int], timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if not (pids & _children()):
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("workers, ahead", [(2, None), (3, 1), (2, 7)])
def test_results_in_task_order_from_several_processes(workers, ahead):
    before = _children()
    out = list(ordered_map(_square, {"k": 3}, range(23), workers=workers, ahead=ahead))
    assert [v for v, _ in out] == [3 * t * t for t in range(23)]
    pids = {p for _, p in out}
    assert os.getpid() not in pids and 1 < len(pids) <= workers
    assert _children() <= before                  # every worker joined


def test_a_worker_exception_reaches_the_caller_with_its_type():
    before = _children()
    it = ordered_map(_fail_on, 5, range(12), workers=2)
    got = []
    with pytest.raises(IabcError, match="bad task 5"):
        for v in it:
            got.append(v)
    assert got == [0, 1, 2, 3, 4]
    assert _gone(_children() - before)


def test_a_killed_worker_is_an_error_not_a_wait():
    before = _children()
    t0 = time.monotonic()
    with pytest.raises(WorkerError, match="died"):
        list(ordered_map(_die_on, 4, range(12), workers=2))
    assert time.monotonic() - t0 < 30
    assert _gone(_children() - before)


def test_closing_while_workers_block_on_big_results_returns_at_once():
    """The workers are blocked sending results the parent does not read (each larger than a
    pipe's buffer); the map is then closed: the workers are terminated mid-send, the close
    returns promptly and leaves no process behind (no lock a dead worker held)."""
    before = _children()
    for _ in range(5):
        it = ordered_map(_big, 1 << 18, range(40), workers=2, ahead=4)
        first = next(it)
        assert first.shape == (1 << 18,) and first[0] == 0
        time.sleep(0.2)                           # the workers fill their pipes
        t0 = time.monotonic()
        it.close()
        assert time.monotonic() - t0 < 10
    assert _gone(_children() - before)


def test_a_worker_does_not_outlive_its_parent(tmp_path):
    """The parent killed outright (SIGKILL: no clean-up runs): the workers see their task
    pipe's end and exit; none is left orphaned."""
    import subprocess
    import sys

    code = ("import os, time, sys; from iabc_ros.app.distribute import ordered_map\n"
            "def f(job, t):\n    time.sleep(0.2); return os.getpid()\n"
            "it = ordered_map(f, None, range(100), workers=2)\n"
            "print(next(it), flush=True); time.sleep(60)\n")
    mod = tmp_path / "parent_prog.py"
    mod.write_text(code)
    p = subprocess.Popen([sys.executable, str(mod)], stdout=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    p.stdout.readline()
    kids = {int(c) for c in open(f"/proc/{p.pid}/task/{p.pid}/children").read().split()}
    assert len(kids) == 2
    p.kill()
    p.wait()
    end = time.monotonic() + 20
    while time.monotonic() < end and any(os.path.exists(f"/proc/{k}") and
                                         open(f"/proc/{k}/stat").read().split()[2] != "Z"
                                         for k in kids):
        time.sleep(0.1)
    alive = [k for k in kids if os.path.exists(f"/proc/{k}")
             and open(f"/proc/{k}/stat").read().split()[2] != "Z"]
    assert not alive
