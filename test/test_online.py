"""ROS-free tests of iabc_ros.online: the live buffers equal the offline reader, the
streaming compensator equals the offline compensation of the whole scan."""

from __future__ import annotations

import numpy as np
import pytest

from iabc_ros.bagio import (
    _deserialize_cloud,
    decode_joint_state_cdr,
    read_cell_bag,
    write_cell_bag,
)
from iabc_ros.errors import InputUnitsError
from iabc_ros.geometry import lds_to_workpiece
from iabc_ros.normals import normals_organised
from iabc_ros.online import (
    AxisError,
    AxisMapper,
    CaptureBuffer,
    EncoderStore,
    LatencyStats,
    RateMeter,
    StreamCompensator,
    default_context_profiles,
    interpolate_positions,
)
from iabc_ros.pipeline import output_clouds, synchronise
from iabc_ros.pointcloud import ParsedProfile, parse_profile
from iabc_ros.sync import tool_positions
from iabc_ros.types import EncoderTrack, HandEye, Scan


# ----------------------------------------------------------------------------- data


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory):
    """A small simulated verification scan (big sphere) written as a rosbag2."""
    from iabc_ros.simulate import verification_scenarios

    scen = verification_scenarios(seed=3, names=["big_sphere_pos1"], n_pixels=64)[0]
    scan, enc, _truth = scen.run()
    path = tmp_path_factory.mktemp("online") / "big_sphere"
    write_cell_bag(path, scan, enc, storage="sqlite3")
    return path


def bag_messages(path):
    """(kind, payload) in log order, parsed as the nodes parse them."""
    from rosbags.rosbag2 import Reader

    out = []
    with Reader(path) as reader:
        for conn, _t, raw in reader.messages():
            if conn.topic == "/lds/profile":
                out.append(("profile", parse_profile(_deserialize_cloud(raw))))
            else:
                js = decode_joint_state_cdr(raw)
                out.append(("encoder", js))
    return out


HE = HandEye(np.array([2.3, -1.2, -130.0]), np.array([0.01, -0.02, 0.03]))


def fake_compensate(points):
    """An Algorithm-2-like function of neighbouring profiles: ideal points moved along
    organised normals (window ±2 profiles, like the library's default)."""
    P = lds_to_workpiece(points.x_s, points.z_s, points.tool_position, HE)
    n = normals_organised(P, points.scan.profile_index(), points.scan.pixel,
                          max_distance=2.0)
    out = P + 0.01 * np.nan_to_num(n)
    out[~np.isfinite(n).all(axis=1)] = np.nan
    return out


def assert_float32_equal(a, b, ulps=2):
    """Same NaN pattern, values within ``ulps`` float32 units in the last place.

    (The organised normals' refit works in float32 relative to the mean of the points it
    is given, so a block of a stream and the whole scan can differ by an ulp.)"""
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    assert a.shape == b.shape
    na, nb = np.isnan(a), np.isnan(b)
    assert np.array_equal(na, nb), f"NaN patterns differ in {int((na != nb).sum())} values"
    ok = ~na
    tol = ulps * np.spacing(np.abs(b[ok]))
    diff = np.abs(a[ok].astype(np.float64) - b[ok].astype(np.float64))
    assert np.all(diff <= tol), f"max difference {diff.max():.3g} m > {ulps} ulp"


# ----------------------------------------------------------------------------- encoders


def test_axis_mapper_any_order_and_errors():
    m = AxisMapper(["x", "y", "z"])
    assert list(m.positions(["z", "q", "x", "y"], [3.0, 9.0, 1.0, 2.0])) == [1.0, 2.0, 3.0]
    with pytest.raises(AxisError, match="axis 'y'"):
        m.positions(["x", "z"], [1.0, 2.0])
    with pytest.raises(AxisError, match="3 names but 1"):
        m.positions(["x", "y", "z"], [1.0])
    with pytest.raises(AxisError, match="'y' 2 times"):
        m.positions(["x", "y", "z", "y"], [1.0, 2.0, 3.0, 4.0])
    with pytest.raises(AxisError):
        AxisMapper(["x", "x", "z"])


def test_encoder_store_offline_policy():
    s = EncoderStore()
    assert s.add(10, [0.0, 0.0, 0.0]) == "ok"
    assert s.add(10, [0.0, 0.0, 0.0]) == "duplicate"
    assert s.add(10, [1.0, 0.0, 0.0]) == "conflict"
    assert s.add(5, [1.0, 0.0, 0.0]) == "backwards"
    assert s.add(20, [np.nan, 0.0, 0.0]) == "nonfinite"
    assert s.add(20, [0.001, 0.002, 0.003]) == "ok"
    tr = s.to_track()
    assert list(tr.stamp_ns) == [10, 20]
    assert np.array_equal(tr.position[1], np.array([0.001, 0.002, 0.003]) * 1000.0)
    s.add(30, [20.0, 0, 0])
    with pytest.raises(InputUnitsError):
        s.to_track()


def test_interpolation_equals_tool_positions():
    rng = np.random.default_rng(0)
    te_ns = np.cumsum(rng.integers(500_000, 3_000_000, 200)).astype(np.int64) + 10**18
    te_ns[50:] += 50_000_000  # a gap
    pos = rng.normal(size=(200, 3))
    tp_ns = np.sort(rng.integers(te_ns[0] - 10**7, te_ns[-1] + 10**7, 500)).astype(np.int64)
    tp_ns[:5] = te_ns[100:105]  # exactly on samples
    for off in (0.0, 0.0012345):
        ref = tool_positions(tp_ns, EncoderTrack(te_ns, pos), offset_s=off, max_gap_s=0.02)
        t0 = te_ns[0]
        got, ok, gap = interpolate_positions(
            (tp_ns - t0).astype(float) + off * 1e9, (te_ns - t0).astype(float), pos, 0.02e9)
        assert np.array_equal(ok, ref.ok)
        assert np.array_equal(got[ok], ref.position[ref.ok])  # bit for bit
        assert int(gap.sum()) == ref.n_gap


# ----------------------------------------------------------------------------- capture


def test_capture_buffer_equals_offline_reader(sim_bag):
    scan_ref, enc_ref, _ = read_cell_bag(sim_bag)
    buf = CaptureBuffer(["x", "y", "z"])
    buf.start()
    for kind, m in bag_messages(sim_bag):
        if kind == "profile":
            assert buf.add_profile(m)
        else:
            assert buf.add_encoder(m.stamp_ns, m.name, m.position) == "ok"
    buf.stop()
    scan, enc = buf.snapshot()
    for f in ("stamp_ns", "offsets", "x_s", "z_s", "pixel", "height", "width"):
        assert np.array_equal(getattr(scan, f), getattr(scan_ref, f)), f
    assert np.array_equal(enc.stamp_ns, enc_ref.stamp_ns)
    assert np.array_equal(enc.position, enc_ref.position)
    st = buf.status()
    assert st["profiles"] == scan_ref.n_profiles and st["points"] == scan_ref.n_points
    assert st["encoder_samples"] == len(enc_ref)
    assert 0 < st["coverage"]["pixel_fraction"] <= 1


def test_capture_preroll_tail_and_segments():
    buf = CaptureBuffer(["x", "y", "z"], preroll_s=0.05)
    names = ["x", "y", "z"]

    def prof(t):
        return ParsedProfile(np.array([0.001]), np.array([0.0]), np.array([0], np.int32),
                             1, 1, t, "lds")

    ms = 1_000_000
    for k in range(100):  # encoders before the capture: only the last 50 ms are kept
        buf.add_encoder(k * ms, names, [k * 1e-3, 0, 0])
    assert not buf.add_profile(prof(99 * ms))  # not capturing
    buf.start()
    buf.add_profile(prof(int(99.5 * ms)))
    buf.stop()
    buf.add_encoder(100 * ms, names, [0.1, 0, 0])   # tail: newer than the last profile
    buf.add_encoder(101 * ms, names, [0.101, 0, 0])  # tail closed
    scan, enc = buf.snapshot()
    assert scan.n_profiles == 1
    assert enc.stamp_ns[0] == 49 * ms and enc.stamp_ns[-1] == 100 * ms
    pts = synchronise(scan, enc)
    assert pts.scan.n_profiles == 1
    assert np.isclose(pts.profile_position[0, 0], 99.5)
    buf.add_encoder(101 * ms, names, [0.2, 0, 0])  # conflicting repeat: refused, counted
    assert buf.status()["rejected"]["encoders_rejected"] == 1
    buf.clear()
    assert buf.empty and len(buf.encoders) == 0


def test_capture_units_check():
    buf = CaptureBuffer(["x", "y", "z"])
    buf.start()
    buf.add_profile(ParsedProfile(np.array([5.0]), np.array([3.0]), np.array([0], np.int32),
                                  1, 1, 5, "lds"))
    buf.add_encoder(1, ["x", "y", "z"], [0, 0, 0])
    with pytest.raises(InputUnitsError, match="millimetres"):
        buf.snapshot()


# ----------------------------------------------------------------------------- streaming


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def offline_reference(path, compensate, offset_s=0.0, gap_s=0.02):
    scan, enc, _ = read_cell_bag(path)
    pts = synchronise(scan, enc, time_offset_s=offset_s, max_encoder_gap_s=gap_s)
    out = compensate(pts)
    return pts, list(output_clouds(pts.scan, out))


def finish(comp, clock):
    """The end of a stream: quiet for longer than the flush timeout, as the worker sees it
    (one look that finds nothing, then another after the timeout)."""
    outs = comp.process()
    clock.t += 10.0
    outs += comp.process()
    clock.t += 10.0
    return outs + comp.process()


def run_stream(msgs, comp, clock, every=7, delay_profiles=0, delay_encoders=0):
    """Feed messages in order (one topic optionally delayed by N messages of its own),
    process every `every` messages, then let the idle timeouts flush the end."""
    outs = []
    dp, de = [], []
    for k, (kind, m) in enumerate(msgs):
        clock.t += 1e-4
        if kind == "profile":
            dp.append(m)
            if len(dp) > delay_profiles:
                comp.push_profile(dp.pop(0))
        else:
            de.append(m)
            if len(de) > delay_encoders:
                e = de.pop(0)
                comp.push_encoder(e.stamp_ns, e.position[:3])
        if k % every == 0:
            outs += comp.process()
    for m in dp:
        comp.push_profile(m)
    for e in de:
        comp.push_encoder(e.stamp_ns, e.position[:3])
    return outs + finish(comp, clock)


@pytest.mark.parametrize("offset_s, delay, block", [(0.0, 0, 256), (0.0013, 5, 3)])
def test_stream_compensator_equals_offline(sim_bag, offset_s, delay, block):
    pts, ref = offline_reference(sim_bag, fake_compensate, offset_s)
    clock = FakeClock()
    comp = StreamCompensator(fake_compensate, context_profiles=default_context_profiles(),
                             time_offset_s=offset_s, clock=clock, max_block=block)
    outs = run_stream(bag_messages(sim_bag), comp, clock, delay_profiles=delay)
    assert len(outs) == len(ref) == pts.scan.n_profiles
    for o, (stamp, h, w, xyz) in zip(outs, ref):
        assert (o.stamp_ns, o.height, o.width) == (stamp, h, w)
        # the same float32 values (to an ulp), NaN in the same places: ends included,
        # because the end of the stream is treated as the end of the scan
        assert_float32_equal(o.xyz, xyz)
    st = comp.status()
    assert st["outside"] == pts.n_outside and st["gap"] == pts.n_gap
    assert st["late"] == 0 and st["overload"] == 0 and comp.backlog == 0


@pytest.mark.parametrize("delay_profiles, delay_encoders", [(0, 0), (40, 0), (0, 120)])
def test_stream_replayed_bag_is_a_new_scan(sim_bag, delay_profiles, delay_encoders):
    """The same bag twice in a row (``iabc play --loop``): both passes give the offline
    clouds, whichever topic jumps back in time first."""
    pts, ref = offline_reference(sim_bag, fake_compensate)
    clock = FakeClock()
    comp = StreamCompensator(fake_compensate, clock=clock)
    msgs = bag_messages(sim_bag)
    outs = run_stream(msgs + msgs, comp, clock, delay_profiles=delay_profiles,
                      delay_encoders=delay_encoders)
    assert len(outs) == 2 * len(ref), comp.status()
    for o, (stamp, h, w, xyz) in zip(outs, ref + ref):
        assert o.stamp_ns == stamp
        assert_float32_equal(o.xyz, xyz)
    st = comp.status()
    assert st["time_jumps"] == 2 and st["late"] == 0 and st["outside"] == 2 * pts.n_outside


def test_stream_compensator_gap_and_outside_counts():
    """Profiles before / after the record and across a gap are dropped like offline."""
    ms = 1_000_000
    te = np.array([10, 11, 12, 13, 60, 61, 62], dtype=np.int64) * ms
    enc = EncoderTrack(te, np.arange(21, dtype=float).reshape(7, 3))
    stamps = np.array([5, 10, 10.5, 12, 20, 40, 60, 61.5, 62, 70]) * ms
    scan = Scan(stamps.astype(np.int64), np.arange(11), np.zeros(10), np.zeros(10),
                np.zeros(10, np.int32), np.ones(10, np.int32), np.ones(10, np.int32))
    pts = synchronise(scan, enc)
    clock = FakeClock()
    comp = StreamCompensator(lambda p: lds_to_workpiece(p.x_s, p.z_s, p.tool_position, HE),
                             clock=clock)
    for k in range(10):
        comp.push_profile(ParsedProfile(np.zeros(1), np.zeros(1), np.zeros(1, np.int32), 1, 1,
                                        int(stamps[k]), "lds"))
    outs = []
    for t, p in zip(te, enc.position):
        comp.push_encoder(int(t), p / 1000.0)
        outs += comp.process()
    outs += finish(comp, clock)
    assert [o.stamp_ns for o in outs] == list(pts.scan.stamp_ns)
    assert comp.counts["outside"] == pts.n_outside and comp.counts["gap"] == pts.n_gap
    ref = lds_to_workpiece(pts.x_s, pts.z_s, pts.tool_position, HE)
    np.testing.assert_array_equal(np.stack([o.xyz[0] for o in outs]),
                                  (ref * 1e-3).astype(np.float32))


def test_stream_compensator_late_and_overload():
    clock = FakeClock()
    comp = StreamCompensator(lambda p: np.zeros((p.n_points, 3)), clock=clock, max_backlog=3,
                             context_profiles=1)

    def prof(t):
        return ParsedProfile(np.zeros(2), np.zeros(2), np.arange(2, dtype=np.int32), 1, 2, t,
                             "lds")

    for k in range(10):
        comp.push_encoder(k * 1000, np.zeros(3))
    for k in range(1, 9):
        comp.push_profile(prof(k * 1000))
    outs = comp.process()
    # 8 decided; 7 ready (1 waits for its right neighbour); backlog limit 3 -> 4 skipped
    assert comp.counts["overload"] == 4 and len(outs) == 3
    comp.push_profile(prof(500))  # older than the decided ones
    comp.process()
    assert comp.counts["late"] == 1
    outs = finish(comp, clock)
    assert len(outs) == 1 and comp.backlog == 0


def test_stream_end_is_not_declared_after_a_long_block():
    """A block that computes for longer than the flush timeout (a slow error model)
    must not make the worker think the stream ended: the profiles still waiting for
    their encoder samples are not dropped as 'outside'."""
    clock = FakeClock()

    def slow(points):
        clock.t += 2.0  # 2 s of compute
        return np.zeros((points.n_points, 3))

    comp = StreamCompensator(slow, clock=clock, context_profiles=0, flush_timeout_s=0.5)

    def prof(t):
        return ParsedProfile(np.zeros(1), np.zeros(1), np.zeros(1, np.int32), 1, 1, t, "lds")

    for k in range(1, 11):
        comp.push_profile(prof(k * 1000))
    for k in range(6):
        comp.push_encoder(k * 1000, (0.0, 0.0, 0.0))
    outs = comp.process()   # profiles 1..4 decided and computed (slowly)
    outs += comp.process()  # nothing new yet: not the end of the stream
    assert comp.counts["outside"] == 0 and len(outs) == 4
    for k in range(6, 12):
        comp.push_encoder(k * 1000, (0.0, 0.0, 0.0))
    outs += finish(comp, clock)
    assert len(outs) == 10 and comp.counts["outside"] == 0


def test_stream_compensator_latency_bound_skips_stale_profiles():
    """max_latency_s: profiles whose turn comes too late are not computed (overload), the
    fresh ones are, and the skipped ones still serve as neighbours."""
    clock = FakeClock()
    seen = []

    def comp_fn(p):
        seen.append(p.scan.n_profiles)
        return np.zeros((p.n_points, 3))

    comp = StreamCompensator(comp_fn, clock=clock, context_profiles=1, max_latency_s=1.0)

    def prof(t):
        return ParsedProfile(np.zeros(1), np.zeros(1), np.zeros(1, np.int32), 1, 1, t, "lds")

    for k in range(12):
        comp.push_encoder(k * 1000, (0.0, 0.0, 0.0))
    for k in range(1, 6):
        comp.push_profile(prof(k * 1000), recv_time=0.0)   # arrived at t = 0
    for k in range(6, 11):
        comp.push_profile(prof(k * 1000), recv_time=1.9)   # arrived at t = 1.9
    clock.t = 2.0
    outs = comp.process()
    assert [o.stamp_ns for o in outs] == [6000, 7000, 8000, 9000]  # 10000 waits for 11000
    assert comp.counts["overload"] == 5
    assert seen and seen[0] == 6  # 5000 (skipped) is the left neighbour of 6000


def test_stream_compensator_error_is_reported_not_raised():
    clock = FakeClock()

    def boom(p):
        raise ValueError("model exploded")

    comp = StreamCompensator(boom, clock=clock, context_profiles=0)
    comp.push_encoder(0, np.zeros(3))
    comp.push_encoder(10, np.zeros(3))
    comp.push_profile(ParsedProfile(np.zeros(1), np.zeros(1), np.zeros(1, np.int32), 1, 1, 5,
                                    "lds"))
    outs = comp.process()
    assert len(outs) == 1 and np.isnan(outs[0].xyz).all()
    assert comp.counts["errors"] == 1 and "model exploded" in comp.last_error


def test_stats():
    clock = FakeClock()
    r = RateMeter(window_s=1.0, clock=clock)
    for _ in range(10):
        r.add()
    assert r.rate() == 10.0
    clock.t = 2.0
    assert r.rate() == 0.0
    lat = LatencyStats()
    assert lat.summary()["mean_ms"] is None
    lat.add(0.001)
    lat.add(0.003)
    s = lat.summary()
    assert s["n"] == 2 and s["mean_ms"] == 2.0 and s["max_ms"] == 3.0
