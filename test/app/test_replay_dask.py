"""The replay on a Dask cluster (``--dask-scheduler``): a ``distributed.LocalCluster`` with two
single-threaded worker processes stands in for the fleet. The windows of one bag as tasks,
and a fleet of bags as one task each: the output bags are those of one process, byte for
byte."""

from __future__ import annotations

import pytest
from fixtures_replay import bag_diff, sim_bags, smooth_calibration  # noqa: F401 - sim_bags: a fixture

from iabc_ros.app.replay import ReplayOptions, compensate_bag, compensate_bags

distributed = pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as c:
        yield c.scheduler_address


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
