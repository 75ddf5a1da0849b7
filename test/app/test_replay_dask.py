"""The replay on a Dask cluster (``--dask-scheduler``): a ``distributed.LocalCluster`` with two
single-threaded worker processes stands in for the fleet. The windows of one bag as tasks,
and a fleet of bags as one task each: the output bags are those of one process, byte for
byte, and ``iabc verify`` prints the same fit. A truncated bag of a fleet is the one-line
error; an interrupted run (SIGINT, SIGTERM) leaves no output bag but those finished before,
nothing in the staging directories, and the cluster idle; ``--workers`` with
``--dask-scheduler`` is a one-line error."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fixtures_replay import bag_diff, repeat_bag, sim_bags, smooth_calibration  # noqa: F401 - sim_bags: a fixture

from iabc_ros.app.replay import ReplayOptions, compensate_bag, compensate_bags
from iabc_ros.calibration.calibfile import save_calibration
from iabc_ros.cli.parser import main

ROOT = Path(__file__).resolve().parents[2]

distributed = pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as c:
        yield c.scheduler_address


@pytest.fixture(scope="module")
def cal_dir(tmp_path_factory):
    """A hand-eye only calibration directory (the CLI's input)."""
    return save_calibration(tmp_path_factory.mktemp("cal") / "none", smooth_calibration(False))


@pytest.fixture(scope="module")
def long_bags(sim_bags, tmp_path_factory):  # noqa: F811
    """Two bags of 100 copies of the 64-px scan (~2.2 M points each): long enough to be
    interrupted."""
    d = tmp_path_factory.mktemp("long")
    a = repeat_bag(sim_bags["sqlite3"], d / "long_a", 100)
    shutil.copytree(a, d / "long_b")
    return [a, d / "long_b"]


def _idle(address: str, timeout: float = 60.0) -> float:
    """Seconds until no worker of the cluster runs a task (released ones included)."""
    t0 = time.monotonic()
    with distributed.Client(address, timeout="10s") as client:
        while sum(client.run(lambda dask_worker: dask_worker.state.executing_count).values()):
            assert time.monotonic() - t0 < timeout, "the cluster is still busy"
            time.sleep(0.1)
    return time.monotonic() - t0


@pytest.mark.slow
def test_windows_on_dask_equal_one_process(sim_bags, tmp_path, cluster):  # noqa: F811
    cal = smooth_calibration()
    bag = sim_bags["messy"]
    compensate_bag(bag, cal, tmp_path / "local", storage="sqlite3",
                   options=ReplayOptions(window_points=0))
    r = compensate_bag(bag, cal, tmp_path / "dask", storage="sqlite3",
                       options=ReplayOptions(window_points=2000, dask_scheduler=cluster))
    assert r.n_windows > 4
    assert bag_diff(tmp_path / "local", tmp_path / "dask") is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dask", "local"]


@pytest.mark.slow
def test_a_fleet_of_bags_on_dask_equals_one_process(sim_bags, tmp_path, cluster):  # noqa: F811
    cal = smooth_calibration()
    bags = [sim_bags["sqlite3"], sim_bags["mcap"], sim_bags["messy"]]
    pairs = [(b, tmp_path / "fleet" / b.name) for b in bags]
    res = compensate_bags(pairs, cal, storage="mcap",
                          options=ReplayOptions(window_points=3000, dask_scheduler=cluster))
    assert [r[0] for r in res] == [str((tmp_path / "fleet" / b.name).resolve()) for b in bags]
    for b in bags:
        compensate_bag(b, cal, tmp_path / f"one_{b.name}", storage="mcap")
        assert bag_diff(tmp_path / f"one_{b.name}", tmp_path / "fleet" / b.name) is None


def test_an_unreachable_scheduler_is_one_line(sim_bags, tmp_path):  # noqa: F811
    from iabc_ros.core.errors import IabcError

    with pytest.raises(IabcError, match="cannot reach the Dask scheduler"):
        compensate_bag(sim_bags["sqlite3"], smooth_calibration(), tmp_path / "o",
                       options=ReplayOptions(window_points=3000,
                                             dask_scheduler="tcp://127.0.0.1:9"))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_verify_on_dask_equals_one_process(sim_bags, cluster):  # noqa: F811
    from iabc_ros.cli.verify import verify_bag
    from iabc_ros.quality.verify import parse_artifact

    cal, spec = smooth_calibration(), parse_artifact("sphere:0.0127075", None)
    one = verify_bag(sim_bags["sqlite3"], cal, spec, input_kwargs={},
                     options=ReplayOptions(window_points=0))
    dask = verify_bag(sim_bags["sqlite3"], cal, spec, input_kwargs={},
                      options=ReplayOptions(window_points=800, dask_scheduler=cluster))
    assert list(one) == list(dask) == ["traditional", "iabc"]
    for m in one:
        assert (one[m].size_mm, one[m].rmse_mm, one[m].n_used) == \
            (dask[m].size_mm, dask[m].rmse_mm, dask[m].n_used)


@pytest.mark.slow
def test_a_truncated_bag_in_a_fleet_is_one_line(sim_bags, cal_dir, tmp_path, capsys, cluster):  # noqa: F811
    bad = tmp_path / "trunc"
    shutil.copytree(sim_bags["mcap"], bad)
    f = next(bad.glob("*.mcap"))
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    out = tmp_path / "fleet"
    rc = main(["-q", "compensate", str(sim_bags["sqlite3"]), str(bad), str(sim_bags["messy"]),
               "--calibration", str(cal_dir), "--out", str(out), "--dask-scheduler", cluster])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("iabc: error:"), err
    _idle(cluster)
    assert sorted(p.name for p in out.iterdir()) == ["scan_sqlite3"]   # the bag before it


def test_workers_and_a_dask_scheduler_are_one_line(sim_bags, cal_dir, tmp_path, capsys):  # noqa: F811
    rc = main(["-q", "compensate", str(sim_bags["sqlite3"]), "--calibration", str(cal_dir),
               "--out", str(tmp_path / "o"), "--workers", "2",
               "--dask-scheduler", "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err == [err[0]] and "--workers and --dask-scheduler" in err[0], err
    assert list(tmp_path.iterdir()) == []


def _default_sigint() -> None:
    """The child's SIGINT as a terminal gives it: a test run started in the background by a
    non-interactive shell inherits SIGINT ignored, and Python then keeps ignoring it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.slow
@pytest.mark.parametrize("fleet, sig", [(True, signal.SIGINT), (False, signal.SIGTERM)])
def test_an_interrupted_run_on_dask_leaves_no_output(sim_bags, long_bags, cal_dir, tmp_path,  # noqa: F811
                                                     cluster, fleet, sig):
    """A fleet (a short bag, then two long ones) is interrupted once the short bag is
    written: only that one stays. One long bag in windows: nothing stays."""
    bags = [sim_bags["sqlite3"], *long_bags] if fleet else long_bags[:1]
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "iabc_ros.cli", "compensate", *map(str, bags),
                          "--calibration", str(cal_dir), "--out", str(out),
                          "--window-points", "2000", "--dask-scheduler", cluster],
                         env=dict(os.environ, PYTHONPATH=str(ROOT)), stderr=subprocess.PIPE,
                         text=True,
                         preexec_fn=_default_sigint)
    deadline = time.monotonic() + 120
    for line in p.stderr:                 # the first bag written / the first window written
        if ("1/3 bags" if fleet else " compensate ") in line or time.monotonic() > deadline:
            break
    p.send_signal(sig)
    rc = p.wait(60)
    p.stderr.close()
    assert rc == 130, rc
    _idle(cluster)                        # the tasks still running have stopped
    if fleet:
        assert sorted(q.name for q in out.iterdir()) == ["scan_sqlite3"]
    else:
        assert not out.exists()
    assert sorted(q.name for q in tmp_path.iterdir()) == (["out"] if fleet else [])
