"""ROS-free tests of iabc_ros.live.stream: the live buffers equal the offline reader, the
streaming compensator equals the offline compensation of the whole scan."""

from __future__ import annotations

import numpy as np
import pytest

from iabc_ros.io.bag import (
    read_cell_bag,
)
from iabc_ros.io import cloud
from iabc_ros.core.errors import InputUnitsError
from iabc_ros.core.geometry import lds_to_workpiece
from iabc_ros.compensation.normals import normals_organised
from iabc_ros.io.joints import AxisError, AxisMapper
from iabc_ros.live.capture import CaptureBuffer, EncoderStore
from iabc_ros.live.metrics import LatencyStats, RateMeter
from iabc_ros.live.stream import default_context_profiles, StreamCompensator
from iabc_ros.io.cloud import output_clouds
from iabc_ros.core.sync import synchronise
from iabc_ros.io.cloud import ParsedProfile
from iabc_ros.core.types import EncoderTrack, HandEye, Scan
from fixtures_stream import bag_messages, sim_bag  # noqa: F401 - sim_bag is a fixture


# ----------------------------------------------------------------------------- data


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
    (one look that finds nothing, then another after the timeout), then the explicit end
    (the profiles after the last encoder sample wait for one until then)."""
    outs = comp.process()
    clock.t += 10.0
    outs += comp.process()
    clock.t += 10.0
    outs += comp.process()
    return outs + comp.process(flush=True)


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


def test_late_encoders_after_a_quiet_longer_than_flush_timeout_drop_nothing(sim_bag):
    """The CI failure of `iabc play --fast`: every profile has arrived, the last encoder
    messages are still queued in DDS for longer than the flush timeout. The profiles after
    the last encoder sample wait (nothing decided as outside, the window waits with them);
    when the late samples arrive the result is the offline one, every cloud, no drop."""
    pts, ref = offline_reference(sim_bag, fake_compensate)
    msgs = bag_messages(sim_bag)
    enc_idx = [k for k, (kind, _) in enumerate(msgs) if kind == "encoder"]
    cut = enc_idx[int(0.7 * len(enc_idx))]  # the last 30 % of the encoder samples are late
    late = [m for k, m in enumerate(msgs) if m[0] == "encoder" and k >= cut]
    clock = FakeClock()
    comp = StreamCompensator(fake_compensate, clock=clock, flush_timeout_s=0.5)
    outs = []
    for k, (kind, m) in enumerate(msgs):
        if kind == "profile":
            comp.push_profile(m)
        elif k < cut:
            comp.push_encoder(m.stamp_ns, m.position[:3])
        if k % 7 == 0:
            outs += comp.process()
    outs += comp.process()
    n_before_quiet = len(outs)
    for _ in range(5):  # quiet for 5 s, far longer than the flush timeout
        clock.t += 1.0
        outs += comp.process()
    st = comp.status()
    assert st["outside_after"] == 0 and st["gap"] == 0 and st["late"] == 0
    assert st["pending_pose"] > 50  # they wait for their encoder samples ...
    assert len(outs) == n_before_quiet  # ... and so do their neighbours (no early end)
    for m in late:
        comp.push_encoder(m[1].stamp_ns, m[1].position[:3])
    outs += finish(comp, clock)
    assert len(outs) == len(ref) == pts.scan.n_profiles
    for o, (stamp, h, w, xyz) in zip(outs, ref):
        assert (o.stamp_ns, o.height, o.width) == (stamp, h, w)
        assert_float32_equal(o.xyz, xyz)
    st = comp.status()
    assert st["outside"] == pts.n_outside and st["gap"] == pts.n_gap == 0
    assert st["outside_after"] == 0 and comp.backlog == 0
    assert st["profiles_in"] == st["profiles_out"] + st["outside"]


def _prof1(t):
    return ParsedProfile(np.zeros(1), np.zeros(1), np.zeros(1, np.int32), 1, 1, t, "lds")


def _accounted(comp):
    c = comp.status()
    dropped = sum(c[k] for k in ("outside", "gap", "late", "overload", "stale"))
    return c["profiles_out"] + dropped + comp.backlog


def test_profiles_after_the_last_encoder_sample_wait_bounded_and_counted():
    """Profiles after the last encoder sample stay pending through the quiet, at most
    ``max_pending`` (the oldest beyond it are decided as they are: counted outside_after),
    and are counted outside_after only at the explicit end (or after encoder_wait)."""
    clock = FakeClock()
    comp = StreamCompensator(lambda p: np.zeros((p.n_points, 3)), clock=clock,
                             context_profiles=1, max_pending=5)
    for k in range(4):
        comp.push_encoder(k * 1000, (0.0, 0.0, 0.0))
    for k in range(1, 21):  # 1000 .. 20000: 1000 and 2000 decidable, 3000 on the last sample
        comp.push_profile(_prof1(k * 1000))
    outs = comp.process()
    st = comp.status()
    # 20 in: 2 decided (1 out, 1 waits for its right neighbour), 18 pending -> 13 beyond the
    # bound decided against the track as it is: 3000 kept (on the last sample), 12 outside
    assert st["pending_pose"] == 5 and st["outside_after"] == 12 and st["outside"] == 12
    assert [o.stamp_ns for o in outs] == [1000, 2000]
    assert _accounted(comp) == st["profiles_in"] == 20
    for _ in range(4):  # quiet: they keep waiting, the bound holds
        clock.t += 10.0
        outs += comp.process()
    st = comp.status()
    assert st["pending_pose"] == 5 and st["outside_after"] == 12 and _accounted(comp) == 20
    assert [o.stamp_ns for o in outs] == [1000, 2000]  # 3000 waits for its neighbour
    # an encoder sample arrives late: the profiles it covers are kept
    comp.push_encoder(17_500, (0.0, 0.0, 0.0))
    outs += comp.process()
    assert comp.status()["outside_after"] == 12
    outs += comp.process(flush=True)  # the explicit end: the rest is outside_after
    st = comp.status()
    assert [o.stamp_ns for o in outs] == [1000, 2000, 3000, 16000, 17000]
    assert st["outside_after"] == 15 and st["pending_pose"] == 0 and comp.backlog == 0
    assert _accounted(comp) == 20


def test_encoder_wait_ends_the_scan_without_a_flush():
    """encoder_wait_s > 0: after that much quiet the profiles after the last encoder sample
    are outside_after and the scan's last clouds come out (the node's default is 10 s);
    profiles without any encoder sample wait too, and count as outside_no_track."""
    clock = FakeClock()
    comp = StreamCompensator(lambda p: np.zeros((p.n_points, 3)), clock=clock,
                             context_profiles=2, flush_timeout_s=0.5, encoder_wait_s=5.0)
    for k in range(1, 6):
        comp.push_profile(_prof1(k * 1000))
    outs = comp.process()
    clock.t += 2.0
    outs += comp.process()
    clock.t += 2.0
    outs += comp.process()
    assert not outs and comp.status()["pending_pose"] == 5  # no encoder yet: waiting
    for k in range(4):
        comp.push_encoder(k * 1000, (0.0, 0.0, 0.0))   # covers 1000 .. 3000
    outs += comp.process()
    for _ in range(3):
        clock.t += 2.0
        outs += comp.process()
    # 4 s of quiet < 5 s: 1000 .. 3000 decided (the track covers them), 4000 and 5000
    # still wait, and so do 2000 and 3000, whose right neighbours they may become
    assert [o.stamp_ns for o in outs] == [1000] and comp.status()["outside_after"] == 0
    clock.t += 2.0
    outs += comp.process()
    st = comp.status()
    assert [o.stamp_ns for o in outs] == [1000, 2000, 3000]
    assert st["outside_after"] == 2 and comp.backlog == 0 and _accounted(comp) == 5

    comp = StreamCompensator(lambda p: np.zeros((p.n_points, 3)), clock=clock,
                             encoder_wait_s=5.0)
    comp.push_profile(_prof1(1000))
    outs = comp.process()
    for _ in range(2):
        clock.t += 3.0
        outs += comp.process()
    assert comp.status()["pending_pose"] == 1  # quiet seen for 3 s
    clock.t += 3.0
    outs += comp.process()
    assert comp.status()["outside_no_track"] == 1 and _accounted(comp) == 1


def test_max_age_drops_stale_profiles_by_stamp():
    """max_age_s: a profile stamped more than max_age before the node clock when its turn
    comes is not computed (stale), stays a neighbour; no clock (0) = no check; a stamp
    from the future (the clock jumped back) is never stale."""
    clock = FakeClock()
    now_ns = [10_000_000_000]  # the node clock: 10 s
    seen = []

    def comp_fn(p):
        seen.append(list(p.scan.stamp_ns))
        return np.zeros((p.n_points, 3))

    s = 1_000_000_000
    comp = StreamCompensator(comp_fn, clock=clock, context_profiles=1, max_age_s=2.0,
                             max_gap_s=2.0, stamp_clock=lambda: now_ns[0])
    for k in range(13):
        comp.push_encoder(k * s // 2 + 5 * s, (0.0, 0.0, 0.0))  # 5 s .. 11 s
    for k in range(6, 12):
        comp.push_profile(_prof1(k * s))  # 6 .. 11 s: 6 and 7 are older than 10 - 2 s
    outs = comp.process()
    assert comp.counts["stale"] == 2 and comp.counts["overload"] == 0
    # 11 s (on the last sample) waits for a later one, 10 s for 11 s as its neighbour
    assert [o.stamp_ns // s for o in outs] == [8, 9]
    assert seen[0][0] == 7 * s  # the stale 7 s profile is the left neighbour of 8 s
    now_ns[0] = 0  # sim time before the first /clock: no check
    comp.push_encoder(12 * s, (0.0, 0.0, 0.0))
    comp.push_profile(_prof1(int(11.5 * s)))
    outs = comp.process()
    assert [o.stamp_ns for o in outs] == [10 * s, 11 * s] and comp.counts["stale"] == 2
    now_ns[0] = 1 * s  # the clock jumped back: stamps from the future are not stale
    outs = comp.process(flush=True)
    assert [o.stamp_ns for o in outs] == [int(11.5 * s)] and comp.counts["stale"] == 2
    assert _accounted(comp) == comp.counts["profiles_in"] == 7


@pytest.mark.skipif(not cloud._JIT, reason="Numba is not installed")
def test_compiled_block_output_is_the_numpy_loop_bit_for_bit(sim_bag, monkeypatch):
    """StreamCompensator._finish_block (one compiled scatter per block) against the NumPy
    loop it replaces: the same float32 values, NaN pattern and n_valid."""
    runs = []
    for jit in (True, False):
        monkeypatch.setattr(cloud, "_JIT", jit)
        clock = FakeClock()
        comp = StreamCompensator(fake_compensate, clock=clock, max_block=5)
        runs.append(run_stream(bag_messages(sim_bag), comp, clock))
    a, b = runs
    assert len(a) == len(b) > 0
    for oa, ob in zip(a, b):
        assert (oa.stamp_ns, oa.height, oa.width, oa.n_valid) == \
            (ob.stamp_ns, ob.height, ob.width, ob.n_valid)
        assert oa.xyz.dtype == ob.xyz.dtype == np.float32
        assert np.array_equal(oa.xyz, ob.xyz, equal_nan=True)


