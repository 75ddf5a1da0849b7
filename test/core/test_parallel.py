"""core.parallel: the span pool, the span helpers and the scoped BLAS limit."""
import subprocess
import sys
import threading

import numpy as np
from threadpoolctl import threadpool_info

from iabc_ros.core import parallel
from iabc_ros.core.parallel import chunk_spans, row_spans, run_spans, single_thread_blas


def test_chunk_and_row_spans_cover_the_range_once():
    assert chunk_spans(0, 4) == []
    assert chunk_spans(10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert row_spans(10, 3, 1, 12) == [(0, 4), (4, 8), (8, 10)]      # 12 cells / 3 columns
    assert row_spans(10, 3, 4, 12) == [(0, 3), (3, 6), (6, 9), (9, 10)]  # one per thread at least
    assert row_spans(5, 100, 1, 12) == [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5)]   # >= 1 row
    for n_rows, n_cols, threads in ((1000, 812, 1), (1000, 812, 2), (7, 5000, 3)):
        sp = row_spans(n_rows, n_cols, threads, 16384)
        assert sp[0][0] == 0 and sp[-1][1] == n_rows
        assert all(a[1] == b[0] for a, b in zip(sp, sp[1:]))


def test_run_spans_runs_every_span_and_keeps_its_pool():
    seen = []
    run_spans(seen.append, chunk_spans(10, 3), 1)
    assert seen == [(0, 3), (3, 6), (6, 9), (9, 10)]                  # in order, this thread
    names = {}
    out = np.zeros(1000)

    def run(span):
        names[span] = threading.current_thread().name
        out[span[0]:span[1]] = np.arange(*span)

    run_spans(run, chunk_spans(1000, 100), 2)
    np.testing.assert_array_equal(out, np.arange(1000))
    assert all(n.startswith("iabc-spans") for n in names.values())
    assert parallel._span_pool(2) is parallel._span_pool(2)


def test_a_forked_child_makes_its_own_pool():
    """The parent's pool threads do not exist in a forked child: it must not wait on them.
    Forked from a fresh interpreter (not from the test process and its threads)."""
    code = """if True:
        import os
        from iabc_ros.core import parallel
        from iabc_ros.core.parallel import chunk_spans, run_spans
        run_spans(lambda sp: None, chunk_spans(4, 1), 2)
        pool = parallel._span_pool(2)
        pid = os.fork()
        if pid == 0:
            out = []
            run_spans(out.append, chunk_spans(4, 1), 2)
            ok = parallel._span_pool(2) is not pool and sorted(out) == chunk_spans(4, 1)
            os._exit(0 if ok else 3)
        _, st = os.waitpid(pid, 0)
        raise SystemExit(os.waitstatus_to_exitcode(st))
    """
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_single_thread_blas_is_scoped_to_the_call():
    def blas_threads():
        return [d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"]

    before = blas_threads()

    @single_thread_blas
    def inside(x):
        """doc"""
        return blas_threads(), x

    got, x = inside(5)
    assert x == 5 and inside.__doc__ == "doc" and inside.__name__ == "inside"
    assert all(t == 1 for t in got)
    assert blas_threads() == before
