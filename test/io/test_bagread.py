"""The bag reader's batched parsing (iabc_ros.io.bagread) gives what the reference path gives:
the same Scan, EncoderTrack and BagReport bit for bit, the same errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from fixtures_bags import (
    EPOCH,
    JS,
    MS,
    PC2,
    TS,
    T,
    header,
    joint_state,
    raw_bag,
    simple_messages,
    xyz_cloud,
)
from fixtures_replay import sim_bags  # noqa: F401 - a fixture

from iabc_ros.core.types import Scan
from iabc_ros.io.bag import CellAccumulator, read_cell_bag
from iabc_ros.io.bagread import EncoderBatcher, ProfileBatcher
from iabc_ros.io.cdr import encode_xyz_cloud
from iabc_ros.io.cloud import parse_profile
from iabc_ros.io.joints import AxisMapper
from iabc_ros.io.rostypes import deserialize_cloud

BAGS = Path(__file__).resolve().parents[2] / "bags"


def assert_same_read(a, b):
    (sa, ea, ra), (sb, eb, rb) = a, b
    for f in dataclasses.fields(Scan):
        x, y = getattr(sa, f.name), getattr(sb, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), f.name
        else:
            assert x == y, f.name
    for n in ("stamp_ns", "position"):
        x, y = getattr(ea, n), getattr(eb, n)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), n
    assert dataclasses.asdict(ra) == dataclasses.asdict(rb)


@pytest.mark.parametrize("name", ["big_sphere_pos1", "calibration", "step_gauge_pos2"])
def test_batched_reader_equals_the_reference_on_the_bundled_bags(name):
    assert_same_read(read_cell_bag(BAGS / name, fast=False), read_cell_bag(BAGS / name))


@pytest.mark.parametrize("key", ["sqlite3", "mcap", "messy"])
def test_batched_reader_equals_the_reference(sim_bags, key):  # noqa: F811
    ref = read_cell_bag(sim_bags[key], fast=False)
    assert_same_read(ref, read_cell_bag(sim_bags[key]))
    if key == "messy":
        assert any("sorted" in n for n in ref[2].notes)


def test_several_bags_and_a_time_offset(sim_bags):  # noqa: F811
    bags = [sim_bags["sqlite3"], BAGS / "big_sphere_pos1"]
    assert_same_read(read_cell_bag(bags, time_offset_s=0.0123, fast=False),
                     read_cell_bag(bags, time_offset_s=0.0123))


def test_profile_batcher_falls_back_on_a_new_layout():
    """Same-layout messages are batched; another width, another frame id, a float64 cloud, an
    empty cloud go through the reference path and start a new plan; the values are those of
    parse_profile, in message order."""
    rng = np.random.default_rng(0)
    raws = []
    for k in range(40):
        w = 50 if k < 25 or k > 30 else 20
        xyz = rng.normal(scale=0.01, size=(w, 3))
        xyz[rng.random(w) < 0.2, 0] = np.nan
        raws.append(encode_xyz_cloud(1000 + k, "lds" if k != 33 else "other", 1, w, xyz))
    fields = [T["sensor_msgs/msg/PointField"](name=n, offset=8 * i, datatype=8, count=1)
              for i, n in enumerate("xyz")]
    data = rng.normal(scale=0.01, size=(7, 3)).astype("<f8")
    msg = T[PC2](header=header(5), height=1, width=7, fields=fields, is_bigendian=False,
                 point_step=24, row_step=168, data=np.frombuffer(data.tobytes(), np.uint8),
                 is_dense=True)
    raws.insert(12, bytes(TS.serialize_cdr(msg, PC2)))
    raws.insert(20, encode_xyz_cloud(7, "lds", 0, 0, np.zeros((0, 3))))
    sink = CellAccumulator()
    b = ProfileBatcher(sink, batch=8)
    for r in raws:
        b.add(r)
    b.flush()
    assert b.n_fast > 25 and b.n_generic >= 5
    ref = [parse_profile(deserialize_cloud(r)) for r in raws]
    assert sink.stamp == [p.stamp_ns for p in ref]
    assert sink.count == [p.n_points for p in ref]
    assert sink.height == [p.height for p in ref] and sink.width == [p.width for p in ref]
    assert list(sink.frames) == ["lds", "other"]
    assert sink.n_invalid == sum(p.n_invalid for p in ref)
    for name, attr in (("x", "x_m"), ("z", "z_m"), ("pixel", "pixel")):
        got = np.concatenate(getattr(sink, name))
        want = np.concatenate([getattr(p, attr) for p in ref])
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes()


def test_encoder_batcher_checks_the_counts_of_velocity_and_effort():
    """Two JointState layouts of the same length (velocity 3 / effort 0 and velocity 0 /
    effort 3) are told apart; other joints and their order are the mapper's."""
    e = np.zeros(0)
    msgs = []
    for k in range(30):
        v, f = (np.ones(3), e) if k % 10 < 5 else (e, np.ones(3))
        names = ["a", "x", "y", "z"] if k < 20 else ["z", "y", "x", "a"]
        m = T[JS](header=header(EPOCH + k * MS, ""), name=names,
                  position=np.arange(4.0) + k, velocity=np.r_[v, 0.0] if v.size else e,
                  effort=np.r_[f, 0.0] if f.size else e)
        msgs.append(bytes(TS.serialize_cdr(m, JS)))
    sink = CellAccumulator()
    b = EncoderBatcher(sink, AxisMapper(("x", "y", "z")), batch=4)
    for r in msgs:
        b.add(r)
    b.flush()
    assert b.n_fast > 15 and b.n_generic >= 5
    track = sink.encoder_track()
    want = np.array([np.arange(4.0)[[1, 2, 3]] + k if k < 20 else np.arange(4.0)[[2, 1, 0]] + k
                     for k in range(30)])
    assert track.position.tobytes() == want.tobytes()
    assert track.stamp_ns.tolist() == [EPOCH + k * MS for k in range(30)]


def test_errors_are_the_reference_errors(tmp_path):
    """A malformed cloud after a batch of good ones, and an unknown axis after good encoder
    messages: the same error, naming the same profile, as the reference path."""
    msgs = simple_messages(n_prof=12)
    bad = T[PC2](header=header(EPOCH + 30 * MS), height=1, width=4,
                 fields=[T["sensor_msgs/msg/PointField"](name="x", offset=0, datatype=7, count=1)],
                 is_bigendian=False, point_step=4, row_step=16,
                 data=np.zeros(16, np.uint8), is_dense=True)
    msgs.insert(12, ("/lds/profile", PC2, EPOCH + 30 * MS, bad))
    bag = raw_bag(tmp_path / "b", msgs)
    errs = []
    for fast in (False, True):
        with pytest.raises(Exception) as exc:
            read_cell_bag(bag, fast=fast)
        errs.append((type(exc.value), str(exc.value)))
    assert errs[0] == errs[1] and "profile 12 on /lds/profile" in errs[0][1]
    msgs = simple_messages(n_enc=30)
    msgs.append(("/axes/joint_states", JS, EPOCH + 40 * MS, joint_state(EPOCH + 40 * MS, ("x", "q", "z"), [0, 0, 0])))
    bag = raw_bag(tmp_path / "c", msgs)
    errs = []
    for fast in (False, True):
        with pytest.raises(Exception) as exc:
            read_cell_bag(bag, fast=fast)
        errs.append((type(exc.value), str(exc.value)))
    assert errs[0] == errs[1] and "'y'" in errs[0][1]


def test_profiles_of_another_frame_id_and_width_in_one_bag(tmp_path):
    rng = np.random.default_rng(4)
    msgs = simple_messages(n_prof=6)
    for i in range(6, 14):
        t = EPOCH + 3 * MS + i * 2 * MS + 17
        n = 16 if i % 3 else 9
        msgs.append(("/lds/profile", PC2, t, xyz_cloud(t, rng.uniform(-0.008, 0.008, (n, 2)),
                                                       frame_id="lds" if i < 10 else "lds2")))
    bag = raw_bag(tmp_path / "b", msgs)
    assert_same_read(read_cell_bag(bag, fast=False), read_cell_bag(bag))


def test_organised_clouds_with_padding_are_batched_exactly():
    """2 x 5 clouds with an unused float between x and z, padding after every point and after
    every row, NaN pixels: batched, the values of parse_profile."""
    rng = np.random.default_rng(7)
    fields = [T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=7, count=1)
              for n, o in (("x", 0), ("intensity", 4), ("z", 8))]
    raws = []
    for k in range(30):
        data = rng.normal(scale=0.01, size=(2, 6 * 5 + 2)).astype("<f4")   # 16-B points + 8-B pad
        pts = data[:, :30].reshape(2, 5, 6)
        pts[rng.random((2, 5)) < 0.3, 0] = np.nan
        pts[rng.random((2, 5)) < 0.1, 2] = np.inf
        msg = T[PC2](header=header(EPOCH + k * MS), height=2, width=5, fields=fields,
                     is_bigendian=False, point_step=24, row_step=128,
                     data=np.frombuffer(data.tobytes(), np.uint8), is_dense=False)
        raws.append(bytes(TS.serialize_cdr(msg, PC2)))
    sink = CellAccumulator()
    b = ProfileBatcher(sink, batch=7)
    for r in raws:
        b.add(r)
    b.flush()
    assert b.n_fast == 29
    ref = [parse_profile(deserialize_cloud(r)) for r in raws]
    assert sink.count == [p.n_points for p in ref]
    for name, attr in (("x", "x_m"), ("z", "z_m"), ("pixel", "pixel")):
        got = np.concatenate(getattr(sink, name))
        want = np.concatenate([getattr(p, attr) for p in ref])
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes()
