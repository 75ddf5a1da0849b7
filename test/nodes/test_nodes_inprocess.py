"""The nodes' handlers called directly in this process (rclpy initialised, no executor, no
DDS traffic): malformed clouds refused one by one with a counter; a failing or cancelled
calibration leaves the previous calibration and the spool untouched and the node
serving; concurrent service calls, data and jobs never corrupt the buffer or the spool.

The IABC job itself is replaced by fakes (``pipeline.run_calibration`` / ``save_outcome``)
so that a job fails, blocks until cancelled or succeeds at once.
"""

from __future__ import annotations

import os
import random
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from fixtures_stream import sim_bag  # noqa: F401 - fixture

pytestmark = pytest.mark.ros
rclpy = pytest.importorskip("rclpy")

RADIUS = 0.0099969


@pytest.fixture
def ros():
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    made = []

    def make(cls, **params):
        from rclpy.parameter import Parameter

        node = cls(context=ctx, parameter_overrides=[Parameter(k, value=v)
                                                     for k, v in params.items()])
        made.append(node)
        return node

    yield make
    for node in made:
        node.close()
        node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def raw_messages(bag):
    """(topic kind, serialised CDR) of a bag, in log order (= what DDS delivers)."""
    from rosbags.rosbag2 import Reader

    out = []
    with Reader(bag) as reader:
        for conn, _t, raw in reader.messages():
            out.append(("profile" if conn.topic == "/lds/profile" else "encoder", bytes(raw)))
    return out


def feed(node, msgs):
    for kind, raw in msgs:
        (node._on_profile if kind == "profile" else node._on_encoder)(raw)


def trigger(handler):
    from std_srvs.srv import Trigger

    return handler(Trigger.Request(), Trigger.Response())


def wait_job(node, timeout=30.0):
    t_end = time.monotonic() + timeout
    while node._job_running():
        assert time.monotonic() < t_end, "job did not end"
        time.sleep(0.02)
    node._job.join(5)


# ------------------------------------------------------------------ malformed clouds
def malformed_clouds() -> dict[str, bytes]:
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import PointCloud2, PointField

    def pf(name, off, dt=7):
        return PointField(name=name, offset=off, datatype=dt, count=1)

    xyz = [pf("x", 0), pf("y", 4), pf("z", 8)]

    def cloud(h, w, fields, point_step, row_step, n_data):
        m = PointCloud2(height=h, width=w, fields=fields, point_step=point_step,
                        row_step=row_step, data=bytes(n_data), is_bigendian=False)
        m.header.frame_id = "lds"
        m.header.stamp.sec = 1_700_000_000
        return serialize_message(m)

    good = cloud(1, 10, xyz, 12, 120, 120)
    return {
        "row_step < width*point_step": cloud(1, 10, xyz, 12, 100, 120),
        "field outside point_step": cloud(1, 10, xyz, 8, 80, 80),
        "data shorter than height*row_step": cloud(2, 10, xyz, 12, 120, 200),
        "width inconsistent with data": cloud(1, 11, xyz, 12, 132, 120),
        "no x field": cloud(1, 10, xyz[1:], 12, 120, 120),
        "no z field": cloud(1, 10, xyz[:2], 12, 120, 120),
        "unsupported datatype": cloud(1, 10, [pf("x", 0, 3), pf("y", 4), pf("z", 8)],
                                      12, 120, 120),
        "height x width zero (height)": cloud(0, 10, xyz, 12, 120, 0),
        "height x width zero (width)": cloud(1, 0, xyz, 12, 0, 0),
        "truncated CDR": good[:50],
        "not CDR": b"\x07garbage" * 4,
    }


def test_malformed_clouds_are_refused_one_by_one_calibration_node(ros, tmp_path, sim_bag):
    from iabc_ros.nodes.calibration_node import CalibrationNode

    node = ros(CalibrationNode, output_dir=str(tmp_path / "out"))
    msgs = raw_messages(sim_bag)
    assert trigger(node._srv_start).success
    bad = malformed_clouds()
    for k, (what, raw) in enumerate(bad.items(), 1):
        node._on_profile(raw)
        st = node.status()
        assert st["drops"]["profiles_malformed"] == k, what
        assert st["last_error"].startswith("malformed PointCloud2 refused"), what
        assert st["profiles"] == 0, what
    feed(node, msgs)  # the node goes on: the good data is buffered
    st = node.status()
    assert st["profiles"] == sum(1 for m in msgs if m[0] == "profile")
    assert st["drops"]["profiles_malformed"] == len(bad)


def test_malformed_clouds_are_refused_one_by_one_compensation_node(ros, tmp_path):
    from iabc_ros.calibration.calibfile import Calibration, save_calibration
    from iabc_ros.io.cdr import encode_xyz_cloud
    from iabc_ros.nodes.compensation_node import CompensationNode
    from iabc_ros.sim import default_hand_eye

    he = default_hand_eye()
    cal = save_calibration(tmp_path / "cal", Calibration(hand_eye=he, traditional=he,
                                                         sphere_radius=9.9969))
    node = ros(CompensationNode, calibration=str(cal))
    bad = malformed_clouds()
    for k, (what, raw) in enumerate(bad.items(), 1):
        node._on_profile(raw)
        st = node.status()
        assert st["rejected"]["messages"] == k, what
        assert "PointCloud2" in st["last_error"], what
    xyz = np.zeros((10, 3), np.float32)
    node._on_profile(encode_xyz_cloud(1_700_000_000_000_000_000, "lds", 1, 10, xyz))
    st = node.status()
    assert st["rejected"]["messages"] == len(bad) and st["profiles_in"] >= 0
    assert node.comp.backlog + node.comp.counts["profiles_in"] == 1  # accepted


# ------------------------------------------------------------------ jobs
@pytest.fixture
def captured(ros, tmp_path, sim_bag):
    """A calibration node holding a stopped capture of the bag, with a previous
    calibration in output_dir (latest -> calibration_prev)."""
    from iabc_ros.nodes.calibration_node import CalibrationNode

    out = tmp_path / "out"
    prev = out / "calibration_prev"
    prev.mkdir(parents=True)
    (prev / "calibration.yaml").write_text("schema: 1  # the previous calibration\n")
    os.symlink("calibration_prev", out / "latest")
    node = ros(CalibrationNode, output_dir=str(out), sphere_radius=RADIUS)
    msgs = raw_messages(sim_bag)
    assert trigger(node._srv_start).success
    feed(node, msgs)
    assert trigger(node._srv_stop).success
    return node, out, msgs


def previous_untouched(out: Path) -> None:
    assert os.readlink(out / "latest") == "calibration_prev"
    assert sorted(p.name for p in out.iterdir()) == ["calibration_prev", "latest", "spool"]
    assert (out / "calibration_prev" / "calibration.yaml").read_text().startswith("schema: 1")


def spooled_profiles(node) -> int:
    from iabc_ros.io.spool import read_spool

    return len(read_spool(node.spool_path).profiles)


def test_failing_and_cancelled_jobs_leave_the_previous_calibration(captured, monkeypatch):
    import iabc_ros.app.calibrate as pipeline
    from iabc_ros.core.errors import CalibrationError, Cancelled

    node, out, _ = captured
    n_prof = node.status()["profiles"]
    assert spooled_profiles(node) == n_prof > 0

    def fails_cleanly(*a, **k):
        raise CalibrationError("the scan does not show the sphere")

    def crashes(*a, **k):
        raise RuntimeError("bug in a solver")

    def until_cancelled(points, settings, progress=None, cancel=None, source=None):
        while not cancel.is_set():
            time.sleep(0.01)
        raise Cancelled("cancelled")

    def writes_then_fails(outcome, out_dir):
        Path(str(out_dir) + ".tmp").mkdir()  # what an atomic writer leaves before rename
        os.rmdir(str(out_dir) + ".tmp")
        raise OSError(28, "No space left on device")

    cases = [("failed", fails_cleanly, None, "does not show the sphere"),
             ("failed", crashes, None, "RuntimeError: bug in a solver"),
             ("cancelled", until_cancelled, None, "cancelled"),
             ("failed", lambda *a, **k: SimpleNamespace(summary={}), writes_then_fails,
              "No space left")]
    for state, run, save, error in cases:
        monkeypatch.setattr(pipeline, "run_calibration", run)
        if save is not None:
            monkeypatch.setattr(pipeline, "save_outcome", save)
        r = trigger(node._srv_calibrate)
        assert r.success and "started" in r.message
        if state == "cancelled":
            time.sleep(0.2)
            assert trigger(node._srv_cancel).success
        wait_job(node)
        st = node.status()
        assert st["state"] == state and not st["job_running"], (state, st)
        assert error in node._last_result["error"]
        previous_untouched(out)
        # the capture is still there, in memory and in the spool; the node serves
        assert st["profiles"] == n_prof and spooled_profiles(node) == n_prof
        assert st["output_dir"] is None
        r = trigger(node._srv_calibrate)  # a new job can start right away
        assert r.success, r.message
        trigger(node._srv_cancel)  # (the fake may have failed already: then nothing runs)
        wait_job(node)
    # finally one that succeeds: latest switches, the spool is emptied, memory keeps it
    monkeypatch.undo()

    def succeeds(*a, **k):
        return SimpleNamespace(summary={"rmse_final_m": 1e-6})

    def saves(outcome, out_dir):
        Path(out_dir).mkdir()
        (Path(out_dir) / "calibration.yaml").write_text("schema: 1  # new\n")
        return out_dir

    monkeypatch.setattr(pipeline, "run_calibration", succeeds)
    monkeypatch.setattr(pipeline, "save_outcome", saves)
    assert trigger(node._srv_calibrate).success
    wait_job(node)
    st = node.status()
    assert st["state"] == "done" and os.readlink(out / "latest") != "calibration_prev"
    assert (out / "calibration_prev" / "calibration.yaml").exists()
    assert spooled_profiles(node) == 0 and st["profiles"] == n_prof
    saved = trigger(node._srv_save)
    assert saved.success and Path(saved.message).is_dir()


def test_concurrent_calls_data_and_jobs_never_corrupt_state(ros, tmp_path, sim_bag,
                                                            monkeypatch):
    """Eight threads call the services in random order while the bag is fed over and
    over and fake jobs fail / get cancelled; afterwards the buffer is self-consistent
    and the spool holds exactly the buffer."""
    import iabc_ros.app.calibrate as pipeline
    from iabc_ros.core.errors import CalibrationError, Cancelled
    from iabc_ros.nodes.calibration_node import CalibrationNode
    from iabc_ros.live.capture import CaptureBuffer
    from iabc_ros.io.spool import read_spool

    def job(points, settings, progress=None, cancel=None, source=None):
        t_end = time.monotonic() + random.uniform(0.0, 0.1)
        while time.monotonic() < t_end:
            if cancel.is_set():
                raise Cancelled("cancelled")
            progress("fake", 0.5, "working")
            time.sleep(0.005)
        raise CalibrationError("fake failure")

    monkeypatch.setattr(pipeline, "run_calibration", job)
    node = ros(CalibrationNode, output_dir=str(tmp_path / "out"), sphere_radius=RADIUS,
               capture_storage="mcap")
    msgs = raw_messages(sim_bag)
    stop = threading.Event()
    errors: list = []
    answers: list = []

    def feeder():
        while not stop.is_set():
            for m in msgs[:: random.choice((1, 2))]:
                feed(node, [m])
                if stop.is_set():
                    return

    services = [node._srv_start, node._srv_stop, node._srv_clear, node._srv_calibrate,
                node._srv_cancel, node._srv_save, node._srv_start, node._srv_stop]

    def caller(seed):
        rng = random.Random(seed)
        while not stop.is_set():
            try:
                h = rng.choice(services)
                r = trigger(h)
                answers.append((h.__name__, r.success, r.message))
                node.status()
                node._on_timer()
                time.sleep(rng.uniform(0, 0.02))
            except Exception as exc:  # noqa: BLE001 - collected, asserted below
                errors.append(repr(exc))

    threads = [threading.Thread(target=feeder)] + [
        threading.Thread(target=caller, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    time.sleep(8.0)
    stop.set()
    for t in threads:
        t.join(30)
    if node._job is not None:
        trigger(node._srv_cancel)
        wait_job(node)
    assert not errors, errors[:5]
    internal = [a for a in answers if "internal error" in a[2]]
    assert not internal, internal[:5]
    names = {a[0] for a in answers if a[1]}
    assert {"_srv_start", "_srv_stop", "_srv_clear", "_srv_calibrate"} <= names, names
    # the buffer is self-consistent
    ps = node.capture.profiles
    lens = {len(getattr(ps, k)) for k in ("_x", "_z", "_pix", "_count", "_stamp", "_h", "_w")}
    assert lens == {ps.n_profiles}
    assert ps.n_points == sum(ps._count) == sum(a.shape[0] for a in ps._x)
    t = node.capture.encoders.stamps()
    assert np.all(np.diff(t) > 0)
    assert node.status()["state"] in ("idle", "capturing", "failed", "cancelled")
    # the spool holds exactly the buffer
    c = read_spool(node.spool_path)
    assert c.problem is None
    back = CaptureBuffer(["x", "y", "z"])
    back.restore(c.profiles, c.encoders, c.segments)
    assert back.profiles.n_profiles == ps.n_profiles and back.profiles.n_points == ps.n_points
    assert np.array_equal(back.profiles.stamps(), ps.stamps())
    assert np.array_equal(back.encoders.stamps(), t)
    print(f"\n{len(answers)} service calls, "
          f"{sum(1 for a in answers if a[0] == '_srv_calibrate' and a[1])} jobs started, "
          f"buffer {ps.n_profiles} profiles at the end")


def test_compensation_reload_and_switch_under_load_keep_serving(ros, tmp_path, sim_bag):
    """~/reload (the target switching between two calibrations and a broken one) and
    ~/set_error_model from several threads while the stream flows through the worker:
    a failing reload keeps the previous calibration, no error, and every received
    profile is published or counted as a drop."""
    from std_srvs.srv import SetBool

    from iabc_ros.calibration.calibfile import Calibration, save_calibration
    from iabc_ros.nodes.compensation_node import CompensationNode
    from iabc_ros.sim import default_hand_eye

    he = default_hand_eye()
    he2 = type(he)(he.translation + np.array([0.01, 0.0, 0.0]), he.angles.copy())
    a = save_calibration(tmp_path / "a", Calibration(hand_eye=he, traditional=he,
                                                     sphere_radius=9.9969))
    b = save_calibration(tmp_path / "b", Calibration(hand_eye=he2, traditional=he2,
                                                     sphere_radius=9.9969))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "calibration.yaml").write_text((Path(a) / "calibration.yaml").read_text()[:200])
    latest = tmp_path / "latest"
    os.symlink(a, latest)
    node = ros(CompensationNode, calibration=str(latest), flush_timeout=0.2)
    msgs = raw_messages(sim_bag)
    stop = threading.Event()
    errors, answers = [], []

    def feeder():
        for _ in range(3):  # the bag three times (each a new scan: stamps jump back)
            for m in msgs:
                feed(node, [m])
            time.sleep(0.5)

    def switcher(seed):
        rng = random.Random(seed)
        while not stop.is_set():
            try:
                tmp = tmp_path / f".l{seed}"
                os.symlink(rng.choice([a, b, broken]), tmp)
                os.replace(tmp, latest)
                r = trigger(node._srv_reload)
                answers.append(("reload", r.success, r.message))
                req = SetBool.Request(data=rng.random() < 0.5)
                r = node._srv_set_error_model(req, SetBool.Response())
                answers.append(("set_error_model", r.success, r.message))
                assert node._active is not None
                node.status()
                time.sleep(rng.uniform(0, 0.03))
            except Exception as exc:  # noqa: BLE001 - asserted below
                errors.append(repr(exc))

    threads = [threading.Thread(target=switcher, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    feeder()
    stop.set()
    for t in threads:
        t.join(30)
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end:
        st = node.status()
        if st["backlog"] == 0 and st["pending_pose"] == 0 and st["waiting_context"] == 0:
            break
        time.sleep(0.2)
    assert not errors, errors[:5]
    assert not [x for x in answers if "internal error" in x[2]]
    failed = [x for x in answers if x[0] == "reload" and not x[1]]
    assert failed and all("keeping the previous calibration" in x[2] for x in failed)
    assert any(x[0] == "reload" and x[1] for x in answers)
    st = node.status()
    assert st["errors"] == 0, st["last_error"]
    n_prof = 3 * sum(1 for m in msgs if m[0] == "profile")
    d = st["drops"]
    dropped = sum(d[k] for k in ("outside", "gap", "late", "overload", "stale",
                                 "no_calibration"))
    assert st["profiles_in"] == n_prof, st
    assert st["published"] + dropped == n_prof, st
    print(f"\n{len(answers)} calls ({len(failed)} failed reloads), {st['published']} clouds, "
          f"drops {d}")


def test_compensation_late_encoders_wait_flush_and_max_age(ros, sim_bag, tmp_path):
    """The compensation node's worker: encoder messages arriving after a quiet longer than
    flush_timeout drop nothing (the profiles after the last sample wait for them); ~/flush
    ends the stream (the rest counted); max_age with the wall clock and a bag stamped in
    the past drops every profile as stale, counted (which is why it is off by default)."""
    from iabc_ros.io.bag import read_cell_bag
    from iabc_ros.calibration.calibfile import Calibration, save_calibration
    from iabc_ros.nodes.compensation_node import CompensationNode
    from iabc_ros.core.sync import synchronise
    from iabc_ros.sim import default_hand_eye

    he = default_hand_eye()
    cal = save_calibration(tmp_path / "cal", Calibration(hand_eye=he, traditional=he,
                                                         sphere_radius=9.9969))
    scan, enc, _ = read_cell_bag(sim_bag)
    n_kept = synchronise(scan, enc).scan.n_profiles
    msgs = raw_messages(sim_bag)
    n_prof = sum(1 for m in msgs if m[0] == "profile")
    enc_k = [k for k, m in enumerate(msgs) if m[0] == "encoder"]
    cut = enc_k[int(0.7 * len(enc_k))]
    late = [m for k, m in enumerate(msgs) if m[0] == "encoder" and k >= cut]

    def accounted(st):
        return st["published"] + sum(st["drops"].values()) + st["backlog"]

    def settle(node, cond, timeout=30.0):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            st = node.status()
            if cond(st):
                return st
            time.sleep(0.05)
        raise AssertionError(node.status())

    node = ros(CompensationNode, calibration=str(cal), flush_timeout=0.2, encoder_wait=0.0,
               max_latency=0.0)
    feed(node, [m for k, m in enumerate(msgs) if m[0] == "profile" or k < cut])
    time.sleep(1.5)  # quiet for 7 x flush_timeout
    st = node.status()
    assert st["profiles_in"] == n_prof and st["stream"]["outside_after"] == 0
    assert st["pending_pose"] > 50 and accounted(st) == n_prof
    feed(node, late)
    r = trigger(node._srv_flush)  # the worker drains the input first
    assert r.success and "end of stream" in r.message, r.message
    st = node.status()
    assert st["published"] == n_kept and st["backlog"] == 0, st
    assert st["drops"]["gap"] == 0 and st["drops"]["stale"] == 0 and accounted(st) == n_prof

    old = ros(CompensationNode, calibration=str(cal), max_age=1.0, max_latency=0.0)
    feed(old, msgs)
    time.sleep(0.3)
    assert trigger(old._srv_flush).success
    st = settle(old, lambda s: s["backlog"] == 0)
    assert st["published"] == 0 and st["drops"]["stale"] == n_kept and accounted(st) == n_prof
