"""The calibration node's capture spool (iabc_ros.io.spool, ROS-free): what goes into the
buffer is on disk as it arrives, a torn last record is dropped (not fatal), clear and
respool empty it, a disk error stops the spool but not the capture."""

from __future__ import annotations

import errno
import os
import struct
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from iabc_ros.live.capture import CaptureBuffer
from iabc_ros.io.cloud import ParsedProfile
from iabc_ros.io.spool import MAGIC, CaptureSpool, SpoolError, read_spool

from fixtures_stream import bag_messages, sim_bag  # noqa: F401 - sim_bag is a fixture

NAMES = ["x", "y", "z"]


def fill(buf, msgs, n_profiles=None):
    k = 0
    for kind, m in msgs:
        if kind == "profile":
            if n_profiles is not None and k >= n_profiles:
                break
            buf.add_profile(m)
            k += 1
        else:
            buf.add_encoder(m.stamp_ns, m.name, m.position)


def spooled_buffer(path):
    buf = CaptureBuffer(NAMES)
    buf.spool = CaptureSpool(path, {"axis_names": NAMES})
    buf.spool.open()
    return buf


def restored(path):
    c = read_spool(path)
    buf = CaptureBuffer(NAMES)
    buf.restore(c.profiles, c.encoders, c.segments)
    return c, buf


def assert_same_capture(a, b):
    (sa, ea), (sb, eb) = a.snapshot(), b.snapshot()
    for f in ("stamp_ns", "offsets", "x_s", "z_s", "pixel", "height", "width"):
        assert np.array_equal(getattr(sa, f), getattr(sb, f)), f
    assert sa.frame_id == sb.frame_id
    assert np.array_equal(ea.stamp_ns, eb.stamp_ns)
    assert np.array_equal(ea.position, eb.position)


def test_spool_round_trip_is_exact(sim_bag, tmp_path):
    msgs = bag_messages(sim_bag)
    path = tmp_path / "cal.spool"
    buf = spooled_buffer(path)
    buf.start()
    fill(buf, msgs)
    buf.stop()
    buf.start()  # a second segment (no new data)
    c, back = restored(path)
    assert c.problem is None and c.dropped_bytes == 0
    assert c.segments == 2 and c.capturing and c.header["axis_names"] == NAMES
    assert len(c.profiles) == buf.profiles.n_profiles and c.n_points == buf.profiles.n_points
    assert_same_capture(buf, back)
    assert back.status()["points"] == buf.status()["points"] and not back.capturing
    assert buf.spool.status()["bytes"] == path.stat().st_size


def test_torn_last_record_is_dropped_not_fatal(sim_bag, tmp_path):
    msgs = bag_messages(sim_bag)
    path = tmp_path / "cal.spool"
    buf = spooled_buffer(path)
    buf.start()
    fill(buf, msgs, n_profiles=40)
    buf.spool.close()
    full = path.read_bytes()
    ref = read_spool(path)
    rng = np.random.default_rng(0)
    for cut in sorted(set(rng.integers(len(MAGIC), len(full), 60).tolist())) + [len(full) - 1]:
        path.write_bytes(full[:cut])
        c = read_spool(path)
        assert c.good_bytes <= cut and c.good_bytes + c.dropped_bytes == cut
        assert c.records <= ref.records
        assert len(c.profiles) <= len(ref.profiles)
        for p, q in zip(c.profiles, ref.profiles):  # a prefix, exactly
            assert p.stamp_ns == q.stamp_ns and np.array_equal(p.x_m, q.x_m)
        assert c.encoders == ref.encoders[:len(c.encoders)]
    # the spool goes on after the torn record (cut off first)
    path.write_bytes(full[:-7])
    c = read_spool(path)
    assert c.problem and "torn" in c.problem and c.dropped_bytes > 0
    sp = CaptureSpool(path)
    sp.open(keep_bytes=c.good_bytes, records=c.records)
    sp.encoder(10**19 // 10, (0.5, 0.25, 0.125))
    sp.close()
    c2 = read_spool(path)
    assert c2.problem is None and c2.records == c.records + 1
    assert c2.encoders[-1] == (10**18, (0.5, 0.25, 0.125))


def test_corrupt_record_ends_the_readable_part(tmp_path):
    path = tmp_path / "s.spool"
    sp = CaptureSpool(path)
    sp.open()
    for k in range(10):
        sp.encoder(k, (k, 0.0, 0.0))
    sp.close()
    raw = bytearray(path.read_bytes())
    raw[-20] ^= 0xFF  # inside the last encoder record
    path.write_bytes(bytes(raw))
    c = read_spool(path)
    assert len(c.encoders) == 9 and "CRC" in c.problem
    raw = bytearray(path.read_bytes())
    struct.pack_into("<I", raw, len(MAGIC), 2**31)  # the header record's length
    path.write_bytes(bytes(raw))
    c = read_spool(path)
    assert c.records == 0 and "length" in c.problem
    path.write_bytes(b"PK\x03\x04 not a spool")
    with pytest.raises(SpoolError, match="not an iabc capture spool"):
        read_spool(path)
    path.write_bytes(MAGIC[:3])  # torn while being created
    assert read_spool(path).empty


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400), st.booleans())
def test_arbitrary_bytes_after_the_magic_never_raise(tail, valid_first):
    import tempfile

    body = b""
    if valid_first:
        payload = b"E" + struct.pack("<qddd", 5, 1.0, 2.0, 3.0)
        body = struct.pack("<II", len(payload), zlib.crc32(payload)) + payload
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "f.spool")
        with open(p, "wb") as f:
            f.write(MAGIC + body + tail)
        c = read_spool(p)
    assert c.good_bytes + c.dropped_bytes == len(MAGIC) + len(body) + len(tail)
    assert len(c.encoders) >= int(valid_first)
    for prof in c.profiles:
        assert prof.x_m.shape == prof.z_m.shape == prof.pixel.shape


def test_clear_respool_and_second_writer(sim_bag, tmp_path):
    msgs = bag_messages(sim_bag)
    path = tmp_path / "cal.spool"
    buf = spooled_buffer(path)
    with pytest.raises(SpoolError, match="in use by another process"):
        CaptureSpool(path).open()
    buf.start()
    fill(buf, msgs, n_profiles=30)
    n_p, n_e = buf.profiles.n_profiles, len(buf.encoders)
    gen = buf.generation
    fill(buf, msgs[200:260])  # more data arrives (e.g. while a job runs)
    buf.respool(skip_profiles=n_p, skip_encoders=n_e)  # the job used the first part
    c = read_spool(path)
    assert len(c.profiles) == buf.profiles.n_profiles - n_p
    assert len(c.encoders) == len(buf.encoders) - n_e and c.capturing
    buf.clear()
    assert buf.generation == gen + 1
    c = read_spool(path)
    assert c.empty and c.problem is None and c.segments == 1  # still capturing
    buf.stop()
    buf.spool.close()


def test_disk_error_stops_the_spool_not_the_capture(sim_bag, tmp_path, monkeypatch):
    msgs = bag_messages(sim_bag)
    buf = spooled_buffer(tmp_path / "cal.spool")
    buf.start()
    fill(buf, msgs, n_profiles=10)

    def full(fd, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "write", full)
    fill(buf, msgs, n_profiles=20)
    monkeypatch.undo()
    assert buf.profiles.n_profiles == 30  # nothing lost in memory (10 + 20 more)
    assert "No space left" in buf.spool.error and not buf.spool.active
    buf.spool.sync(force=True)
    buf.clear()  # no-op on a stopped spool, no exception
    buf.spool.close()
    assert len(read_spool(tmp_path / "cal.spool").profiles) == 10


def test_restore_then_append_a_segment(tmp_path):
    ms = 1_000_000
    path = tmp_path / "s.spool"
    buf = spooled_buffer(path)
    for k in range(5):
        buf.add_encoder(k * ms, NAMES, [k * 1e-3, 0, 0])
    buf.start()  # preroll samples are spooled too
    for k in range(5, 10):
        buf.add_encoder(k * ms, NAMES, [k * 1e-3, 0, 0])
        buf.add_profile(ParsedProfile(np.array([0.001]), np.array([0.002]),
                                      np.array([3], np.int32), 1, 8, k * ms + 1, "lds"))
    buf.spool.close()
    c = read_spool(path)
    assert [t for t, _ in c.encoders] == [k * ms for k in range(10)]
    back = CaptureBuffer(NAMES)
    back.restore(c.profiles, c.encoders, c.segments)
    assert back.status()["segments"] == 1 and back.profiles.n_profiles == 5
    back.start()
    back.add_encoder(11 * ms, NAMES, [0.011, 0, 0])
    assert back.status()["segments"] == 2 and len(back.encoders) == 11
