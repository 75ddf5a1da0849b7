"""The compensation node over DDS (separate processes): the clouds it publishes for a
played bag equal ``iabc compensate`` on that bag; the error model switch, malformed
messages, reload, SIGINT; and the 800-px / 1 kHz throughput run of bench/bench_node.py."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from test_nodes_support import (  # noqa: F401 - procs is a fixture
    PY,
    ROOT,
    Watch,
    call,
    iabc_cmd,
    load_collected,
    make_bags,
    node_exe,
    procs,
    ros_params,
    run,
    shared_calibration,
)

pytestmark = pytest.mark.ros

SUPPORT = str(Path(__file__).with_name("test_nodes_support.py"))


@pytest.fixture(scope="module")
def verify_bag(tmp_path_factory):
    return make_bags(tmp_path_factory.mktemp("bags_comp"), calibration=False)["verify"]


def collect(procs, out: Path, name: str, expect: int = 549):
    """A collector process for /iabc/points; stops at ``expect`` clouds (or 20 s idle)."""
    c = procs([PY, SUPPORT, "collect", "/iabc/points", str(out), "--idle", "20",
               "--expect", str(expect), "--max-wait", "240"], name)
    c.wait_for("collector matched", timeout=60)
    return c


def offline_clouds(bag, cal, *, use_error_model=True):
    """What the offline pipeline writes for the bag (in this process)."""
    from threadpoolctl import threadpool_limits

    from iabc_ros.calibration.calibfile import load_calibration
    from iabc_ros.app.compensate import compensate_cell_points
    from iabc_ros.app.inputs import load_cell_points
    from iabc_ros.io.cloud import output_clouds

    c = load_calibration(cal)
    pts, _ = load_cell_points([bag], time_offset_s=c.time_offset_s)
    with threadpool_limits(limits=1):
        P = compensate_cell_points(pts, c, use_error_model=use_error_model)
    return list(output_clouds(pts.scan, P))


def assert_same_clouds(live, ref, strict_fraction=0.999, max_m=1e-6):
    """Same stamps, order, shapes and NaN pattern; the values equal to 2 float32 ulps —
    all but a few points (``strict_fraction``), which may differ by up to ``max_m``.

    Why not every point: the organised normals are not strictly local (their distance
    gate comes from median spacings over the points they are given, and their refit
    rounds to float32 relative to the mean of those points), so a block of a stream and
    the whole scan can differ by an ulp in a normal, and once in a while that moves a
    feature across a split of the tree model (a step of tens of nm)."""
    assert [c[0] for c in live] == [c[0] for c in ref]  # same stamps, same order
    n = n_bad = 0
    worst = 0.0
    for (s, h, w, xyz), (s2, h2, w2, xyz2) in zip(live, ref):
        assert (h, w) == (h2, w2)
        a = np.asarray(xyz, np.float32)
        b = np.asarray(xyz2, np.float32)
        na, nb = np.isnan(a), np.isnan(b)
        assert np.array_equal(na, nb), f"NaN patterns differ at stamp {s}"
        ok = ~na
        d = np.abs(a[ok].astype(np.float64) - b[ok].astype(np.float64))
        bad = d > 2 * np.spacing(np.abs(b[ok]))
        n += int(ok.sum())
        n_bad += int(bad.sum())
        worst = max(worst, float(d.max()) if d.size else 0.0)
    assert n_bad <= (1 - strict_fraction) * n, f"{n_bad} of {n} values differ by > 2 ulp"
    assert worst <= max_m, f"max difference {worst:.3g} m"
    return n, n_bad, worst


def test_live_clouds_equal_iabc_compensate(verify_bag, procs, tmp_path, tmp_path_factory):
    from iabc_ros.io.bag import read_points_bag
    from iabc_ros.calibration.calibfile import load_calibration

    cal = shared_calibration(tmp_path_factory)
    has_model = load_calibration(cal, load_model=False).has_error_model
    # the default flush_timeout (0.5 s): `iabc play --fast` ends the record abruptly, and on a
    # busy machine the last encoder messages can sit in the DDS queue for longer than that
    # (seen once in CI: 58 of 549 profiles then dropped as 'outside'); the profiles after
    # the last encoder sample now wait for it instead of being dropped by the quiet
    node = procs(node_exe("compensation_node") + ros_params(
        calibration=str(cal), max_latency=0.0), "compensation_node",
        env={"OMP_NUM_THREADS": "1"})
    node.wait_for("ready:")
    status = Watch(procs, "/iabc_compensation/status")

    coll = collect(procs, tmp_path / "live.npz", "collector")
    t0 = time.monotonic()
    run(iabc_cmd("play", str(verify_bag), "--fast"), timeout=120)
    assert coll.wait(240) == 0, coll.output
    t_live = time.monotonic() - t0
    live = load_collected(tmp_path / "live.npz")
    frames = np.load(tmp_path / "live.npz")["frames"]
    assert list(frames) == ["workpiece"]

    off_bag = tmp_path / "offline"
    run(iabc_cmd("--quiet", "compensate", str(verify_bag), "--calibration", str(cal),
                 "--out", str(off_bag)), timeout=300, env={"OMP_NUM_THREADS": "1"})
    ref = [(s, h, w, xyz.astype(np.float32)) for s, h, w, xyz in read_points_bag(off_bag)]
    def diag():
        last = status.messages()[-1] if status.messages() else {}
        d = {k: last.get(k) for k in ("profiles_in", "published", "backlog", "drops",
                                      "rejected", "stream", "last_error")}
        print("\nDIAG " + json.dumps(d) + "\n" + coll.output)
        return json.dumps(d)

    assert len(ref) == 549
    assert len(live) == len(ref), diag()
    n, n_bad, worst = assert_same_clouds(live, ref)  # every cloud, the scan's ends included

    st = status.wait(lambda s: s["published"] == len(ref), timeout=30, what="published all")
    assert st["mode"].startswith("iabc" if has_model else "hand-eye")
    assert st["drops"] == {"outside": 0, "gap": 0, "late": 0, "overload": 0, "stale": 0,
                           "no_calibration": 0}
    assert st["rejected"]["messages"] == 0 and st["errors"] == 0
    if has_model and load_calibration(cal, load_model=False).support is not None:
        # the points the calibration has not seen, counted over the published profiles
        sup = st["support"]
        # (profiles with at least one point that has a normal)
        assert sup["policy"] == "profile" and 0 < sup["profiles"] <= len(ref), sup
        assert 0 < sup["points"] <= sum(int(np.isfinite(c[3][:, 0]).sum()) for c in ref) + 1000
        assert 0.0 <= sup["outside_fraction"] <= 1.0
    print(f"\n{len(live)} clouds, model {'on' if has_model else 'absent'}: {n_bad} of {n} "
          f"values beyond 2 float32 ulps (max {worst:.3g} m); live run {t_live:.1f} s, "
          f"latency {json.dumps(st['latency'])}")

    # error model off: the final hand-eye only; the bag played again (a jump back in time)
    r = call("/iabc_compensation/set_error_model", "setbool", "--data", "false")
    assert "off" in r["message"]
    coll = collect(procs, tmp_path / "live_off.npz", "collector 2")
    run(iabc_cmd("play", str(verify_bag), "--fast"), timeout=120)
    assert coll.wait(240) == 0, coll.output
    live_off = load_collected(tmp_path / "live_off.npz")
    assert len(live_off) == len(ref), diag()
    # without the model there are no normals: equal to the ulp, every value
    assert_same_clouds(live_off, offline_clouds(verify_bag, cal, use_error_model=False),
                       strict_fraction=1.0)
    st = status.wait(lambda s: s["published"] == 2 * len(ref), timeout=30)
    assert st["mode"].startswith("hand-eye only") and st["drops"]["late"] == 0

    # malformed messages: refused one by one, counted; the node keeps running
    run([PY, SUPPORT, "badcloud", "/lds/profile"], timeout=60)
    st = status.wait(lambda s: s["rejected"]["messages"] >= 2, timeout=30,
                     what="counting the malformed clouds")
    assert "PointCloud2" in (st["last_error"] or "")
    r = call("/iabc_compensation/reload")
    assert "reloaded" in r["message"]
    if has_model:
        assert call("/iabc_compensation/set_error_model", "setbool", "--data",
                    "true")["success"]

    assert node.sigint() == 0, node.output
    assert "Traceback" not in node.output, node.output


def test_keeps_up_800px_1khz(tmp_path):
    """bench/bench_node.py: 800-px profiles and encoders at 1 kHz for 10 s into the node
    (hand-eye only: the streaming machinery); no growing backlog, no drop, every cloud
    out, exit 0; prints latency and points/s."""
    out = tmp_path / "bench.json"
    r = run([PY, str(ROOT / "bench" / "bench_node.py"), "--duration", "10", "--rate", "1000",
             "--pixels", "800", "--json", str(out), "--no-capacity",
             "--node-log", str(tmp_path / "node.log")], timeout=180, check=False)
    print("\n" + "\n".join(ln for ln in r.stdout.splitlines() if not ln.startswith("JSON")))
    res = json.loads(out.read_text())
    assert res["node_exit_code"] == 0, (tmp_path / "node.log").read_text()
    assert res["profiles_in"] == res["publisher"]["profiles"] == 10_000
    assert res["drops"]["overload"] == 0 and res["drops"]["outside"] == 0
    assert res["rejected"]["messages"] == 0 and res["errors"] == 0
    assert res["published"] == 10_000  # every profile out, none dropped, whatever the load
    # the rate itself is a speed target (bench/bench_node.py, bench/soak.py): asserted only on
    # a machine that is not busy with other work, where it held in every run
    if sys.platform.startswith("linux") and res["machine"]["load"][0] < 1.5:
        assert not res["backlog_growing"], res["backlog_series"]
        assert res["keeps_up"], r.stdout
    if sys.platform.startswith("linux") and res["machine"]["load"][0] < 1.0:
        assert res["latency"]["p95_ms"] < 50  # idle machine
