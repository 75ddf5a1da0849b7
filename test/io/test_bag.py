"""rosbag2 reading and writing (iabc_ros.io.bag)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from iabc_ros.io.bag import (
    BagReport,
    bag_topics,
    read_cell_bag,
    read_points_bag,
    write_cell_bag,
    write_points_bag,
)
from iabc_ros.core.errors import BagError, CloudError, InputUnitsError, SyncError
from iabc_ros.core.types import EncoderTrack
from fixtures_bags import EPOCH, JS, MS, PC2, T, TS, header, joint_state, make_encoders, make_scan, raw_bag, simple_messages, xyz_cloud


# --------------------------------------------------------------------------- helpers


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_cell_bag_round_trip(tmp_path, storage):
    scan, enc = make_scan(), make_encoders()
    bag = write_cell_bag(tmp_path / "cell", scan, enc, storage=storage)
    assert bag == tmp_path / "cell" and (bag / "metadata.yaml").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cell"]  # no temp leftovers
    seen = []
    s2, e2, rep = read_cell_bag([bag], progress=lambda d, t: seen.append((d, t)))

    np.testing.assert_array_equal(s2.stamp_ns, scan.stamp_ns)
    np.testing.assert_array_equal(s2.offsets, scan.offsets)
    np.testing.assert_array_equal(s2.pixel, scan.pixel)
    np.testing.assert_array_equal(s2.height, scan.height)
    np.testing.assert_array_equal(s2.width, scan.width)
    assert np.abs(s2.x_s - scan.x_s).max() < 1e-4
    assert np.abs(s2.z_s - scan.z_s).max() < 1e-4
    assert s2.frame_id == "lds"
    np.testing.assert_array_equal(e2.stamp_ns, enc.stamp_ns)
    assert np.abs(e2.position - enc.position).max() < 1e-9

    assert isinstance(rep, BagReport) and rep.storage_ids == [storage]
    assert rep.n_profiles == 30 and rep.n_empty_profiles == 2
    assert rep.n_points == scan.n_points
    assert rep.n_invalid_points == 29 * 80 - scan.n_points
    assert rep.n_encoder_samples == 60 and rep.n_encoder_duplicates == 0
    assert rep.topics == {"/lds/profile": PC2, "/axes/joint_states": JS}
    assert seen[-1] == (90, 90)
    assert "30 profiles (2 empty)" in rep.summary()


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_written_bag_layout(tmp_path, storage):
    """What other programs see: organised float32 clouds, NaN holes, JointState in m."""
    scan, enc = make_scan(n=3), make_encoders(5)
    bag = write_cell_bag(tmp_path / "b", scan, enc, storage=storage, frame_id="lj_v7060",
                         axis_names=("ax", "ay", "az"))
    with Reader(bag) as r:
        clouds = [(t, TS.deserialize_cdr(raw, c.msgtype)) for c, t, raw in r.messages()
                  if c.topic == "/lds/profile"]
        states = [TS.deserialize_cdr(raw, c.msgtype) for c, t, raw in r.messages()
                  if c.topic == "/axes/joint_states"]
    t0, m0 = clouds[0]
    assert t0 == scan.stamp_ns[0] == m0.header.stamp.sec * 10**9 + m0.header.stamp.nanosec
    assert m0.header.frame_id == "lj_v7060" and (m0.height, m0.width) == (2, 40)
    assert [(f.name, f.offset, f.datatype) for f in m0.fields] == [("x", 0, 7), ("y", 4, 7),
                                                                   ("z", 8, 7)]
    xyz = np.frombuffer(m0.data.tobytes(), "<f4").reshape(-1, 3)
    a, b = scan.offsets[:2]
    hole = np.setdiff1d(np.arange(80), scan.pixel[a:b])
    assert np.isnan(xyz[hole]).all()
    np.testing.assert_allclose(xyz[scan.pixel[a:b], 0], scan.x_s[a:b] / 1000, rtol=1e-6)
    assert (xyz[scan.pixel[a:b], 1] == 0).all()
    assert states[0].name == ["ax", "ay", "az"]
    np.testing.assert_allclose(states[0].position, enc.position[0] / 1000)
    assert states[0].velocity.size == 0 and states[0].effort.size == 0


def test_read_storage_file_directly_and_several_bags(tmp_path):
    scan, enc = make_scan(n=20), make_encoders()
    first, second = scan.select_profiles(np.arange(20) < 12), scan.select_profiles(
        np.arange(20) >= 12)
    cut = 30
    e1 = EncoderTrack(enc.stamp_ns[:cut + 1], enc.position[:cut + 1])  # sample 30 in both
    e2 = EncoderTrack(enc.stamp_ns[cut:], enc.position[cut:])
    write_cell_bag(tmp_path / "a", first, e1, storage="mcap")
    write_cell_bag(tmp_path / "b", second, e2, storage="sqlite3")
    # bags given out of time order, one as its bare storage file
    s2, enc2, rep = read_cell_bag([tmp_path / "b" / "b.db3", tmp_path / "a"])
    np.testing.assert_array_equal(s2.stamp_ns, scan.stamp_ns)
    np.testing.assert_array_equal(s2.pixel, scan.pixel)
    assert np.abs(s2.x_s - scan.x_s).max() < 1e-4
    np.testing.assert_array_equal(enc2.stamp_ns, enc.stamp_ns)
    assert rep.n_encoder_duplicates == 1 and rep.storage_ids == ["sqlite3", "mcap"]
    assert any("sorted" in n for n in rep.notes)
    s3, _, _ = read_cell_bag(tmp_path / "a" / "a.mcap")
    assert s3.n_profiles == 12
    # an interrupted recording: storage file without metadata.yaml
    (tmp_path / "a" / "metadata.yaml").unlink()
    s4, _, rep4 = read_cell_bag(tmp_path / "a")
    assert s4.n_profiles == 12 and "no metadata.yaml" in rep4.notes[0]


def test_time_offset_is_applied_to_profile_stamps(tmp_path):
    scan, enc = make_scan(n=4), make_encoders()
    write_cell_bag(tmp_path / "b", scan, enc)
    s2, e2, _ = read_cell_bag([tmp_path / "b"], time_offset_s=-0.0015)
    np.testing.assert_array_equal(s2.stamp_ns, scan.stamp_ns - 1_500_000)
    np.testing.assert_array_equal(e2.stamp_ns, enc.stamp_ns)


@pytest.mark.parametrize("storage,compression", [("sqlite3", "message"), ("mcap", "storage"),
                                                 ("mcap", "file")])
def test_compressed_round_trip(tmp_path, storage, compression):
    scan, enc = make_scan(n=5), make_encoders()
    write_cell_bag(tmp_path / "b", scan, enc, storage=storage, compression=compression)
    s2, _, _ = read_cell_bag([tmp_path / "b"])
    np.testing.assert_array_equal(s2.pixel, scan.pixel)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_points_bag_round_trip(tmp_path, storage):
    rng = np.random.default_rng(3)
    clouds = []
    for h, w in [(1, 50), (3, 7), (0, 0)]:
        xyz = rng.uniform(-0.5, 0.5, (h * w, 3)).astype(np.float32)
        xyz[::5] = np.nan
        clouds.append((h, w, xyz))
    stamps = [EPOCH + 5, EPOCH + 10, EPOCH + 2]
    n = write_points_bag(tmp_path / "out", stamps, clouds, storage=storage)
    assert n == 3
    back = read_points_bag(tmp_path / "out")
    # bags replay in log-time order, and log time = stamp
    assert [b[:3] for b in back] == [(EPOCH + 2, 0, 0), (EPOCH + 5, 1, 50), (EPOCH + 10, 3, 7)]
    for (_, _, _, xyz), (_, _, want) in zip(back, [clouds[2], clouds[0], clouds[1]]):
        assert xyz.dtype == np.float64
        np.testing.assert_array_equal(xyz, want.astype(np.float64))  # NaN == NaN here
    assert bag_topics(tmp_path / "out") == {"/iabc/points": PC2}
    with Reader(tmp_path / "out") as r:
        m = TS.deserialize_cdr(next(iter(r.messages()))[2], PC2)
    assert m.header.frame_id == "workpiece"
    with pytest.raises(BagError, match="topic /nope is not in .*topics: /iabc/points"):
        read_points_bag(tmp_path / "out", topic="/nope")


def test_writes_are_atomic_and_refuse_to_overwrite(tmp_path):
    scan, enc = make_scan(n=3), make_encoders()
    write_cell_bag(tmp_path / "b", scan, enc)
    with pytest.raises(BagError, match="exists; refusing to overwrite"):
        write_cell_bag(tmp_path / "b", scan, enc)
    small = scan.select_profiles(np.array([True, False, False]))
    write_cell_bag(tmp_path / "b", small, enc, storage="mcap", overwrite=True)
    assert read_cell_bag([tmp_path / "b"])[2].n_profiles == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]

    def failing():
        yield 1, 2, np.zeros((2, 3))
        raise RuntimeError("compensation crashed")

    with pytest.raises(RuntimeError, match="crashed"):
        write_points_bag(tmp_path / "pts", [1, 2], failing())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]  # nothing half-written
    with pytest.raises(BagError, match="more stamps than clouds"):
        write_points_bag(tmp_path / "pts", [1, 2, 3], [(1, 1, np.zeros((1, 3)))])
    assert not (tmp_path / "pts").exists()


# --------------------------------------------------------------------------- foreign bags


def _odd_cloud(stamp_ns: int, x: np.ndarray, z: np.ndarray, width: int, height: int):
    """float64 big-endian, z@4, intensity@12 (float32), x@20, point_step 36, row padding."""
    ps, row_step = 36, 36 * width + 12
    buf = bytearray(b"\x5a" * (row_step * height))
    for r in range(height):
        for c in range(width):
            k = r * width + c
            base = r * row_step + c * ps
            struct.pack_into(">d", buf, base + 4, z[k])
            struct.pack_into(">f", buf, base + 12, 77.0)
            struct.pack_into(">d", buf, base + 20, x[k])
    PF = T["sensor_msgs/msg/PointField"]
    fields = [PF(name="z", offset=4, datatype=8, count=1),
              PF(name="intensity", offset=12, datatype=7, count=1),
              PF(name="x", offset=20, datatype=8, count=1)]
    return T[PC2](header=header(stamp_ns, "keyence_optical"), height=height, width=width,
                  fields=fields, is_bigendian=True, point_step=ps, row_step=row_step,
                  data=np.frombuffer(bytes(buf), np.uint8), is_dense=False)


def test_bag_written_by_another_program(tmp_path):
    rng = np.random.default_rng(7)
    h, w = 2, 25
    msgs, truth = [], []
    for i in range(8):
        t = EPOCH + 4 * MS + i * 3 * MS + 401
        x = rng.uniform(-0.008, 0.008, h * w)
        z = rng.uniform(-0.008, 0.008, h * w)
        x[::4] = np.nan
        z[1] = -np.inf
        truth.append((t, x, z))
        msgs.append(("/keyence/profile_xz", PC2, t, _odd_cloud(t, x, z, w, h)))
    names = ["gantry_z", "spindle", "gantry_x", "gantry_y"]
    for k in range(40):
        t = EPOCH + k * MS
        pos = [0.3 + k * 1e-5, 12.5, 0.1 - k * 2e-5, 0.2]  # z, spindle (rad), x, y
        msgs.append(("/cell/joint_states", JS, t, joint_state(t, names, pos)))
    bag = raw_bag(tmp_path / "foreign", msgs, storage="mcap")

    with pytest.raises(BagError, match=r"profile topic /lds/profile is not in .*topics: "
                                       r"/cell/joint_states \(sensor_msgs/msg/JointState\), "
                                       r"/keyence/profile_xz"):
        read_cell_bag([bag])
    scan, enc, rep = read_cell_bag([bag], profile_topic="/keyence/profile_xz",
                                   encoder_topic="/cell/joint_states",
                                   axis_names=("gantry_x", "gantry_y", "gantry_z"))
    assert scan.n_profiles == 8 and scan.frame_id == "keyence_optical"
    assert (scan.height == 2).all() and (scan.width == 25).all()
    for i, (t, x, z) in enumerate(truth):
        a, b = scan.offsets[i:i + 2]
        valid = np.flatnonzero(np.isfinite(x) & np.isfinite(z))
        assert scan.stamp_ns[i] == t
        np.testing.assert_array_equal(scan.pixel[a:b], valid)
        np.testing.assert_allclose(scan.x_s[a:b], x[valid] * 1000, rtol=0, atol=1e-12)
        np.testing.assert_allclose(scan.z_s[a:b], z[valid] * 1000, rtol=0, atol=1e-12)
    k = np.arange(40)
    want = np.column_stack([100 - k * 0.02, np.full(40, 200.0), 300 + k * 0.01])
    np.testing.assert_allclose(enc.position, want, atol=1e-9)
    assert rep.storage_ids == ["mcap"] and rep.n_invalid_points == 8 * (13 + 1)


def test_cloud_with_trailing_rmw_padding_is_read(tmp_path):
    msgs = simple_messages()
    msgs = [(tp, ty, t, bytes(TS.serialize_cdr(m, ty)) + b"\0" * 8) if tp == "/lds/profile"
            else (tp, ty, t, m) for tp, ty, t, m in msgs]
    scan, _, _ = read_cell_bag([raw_bag(tmp_path / "b", msgs)])
    assert scan.n_profiles == 10 and scan.n_points == 160


def test_profiles_out_of_stamp_order_are_sorted(tmp_path):
    msgs = [m for m in simple_messages(n_prof=0)]
    s = [EPOCH + 3 * MS + i * 2 * MS for i in range(4)]
    header_stamps, counts = [s[0], s[2], s[1], s[3]], [16, 3, 5, 16]
    for i, (hs, n) in enumerate(zip(header_stamps, counts)):
        xz = np.full((n, 2), 0.001 * (i + 1))
        msgs.append(("/lds/profile", PC2, EPOCH + 3 * MS + i * 2 * MS, xyz_cloud(hs, xz)))
    scan, _, rep = read_cell_bag([raw_bag(tmp_path / "b", msgs)])
    np.testing.assert_array_equal(scan.stamp_ns, s)
    assert scan.points_per_profile().tolist() == [16, 5, 3, 16]
    # the points moved with their profile: profile written 3rd (x = 3 mm) is now 2nd
    np.testing.assert_allclose(scan.x_s[scan.offsets[1]:scan.offsets[2]], 3.0, rtol=1e-6)
    np.testing.assert_allclose(scan.x_s[scan.offsets[2]:scan.offsets[3]], 2.0, rtol=1e-6)
    assert any("sorted" in n for n in rep.notes)


def test_repeated_identical_encoder_samples_are_deduplicated(tmp_path):
    times = [EPOCH + k * MS for k in range(20)]
    msgs = simple_messages(n_prof=3, enc_times=times)
    enc_msgs = [m for m in msgs if m[0] == "/axes/joint_states"]
    dup = enc_msgs[5]
    msgs.insert(msgs.index(dup) + 1, (dup[0], dup[1], dup[2] + 1, dup[3]))  # republished
    enc_msgs[9][3].position[1] = np.nan  # an encoder glitch: dropped and counted
    _, enc, rep = read_cell_bag([raw_bag(tmp_path / "b", msgs)])
    assert rep.n_encoder_duplicates == 1 and rep.n_encoder_nonfinite == 1
    assert len(enc) == 19 and rep.n_encoder_samples == 19 and rep.n_encoder_messages == 21
    assert EPOCH + 9 * MS not in enc.stamp_ns


# --------------------------------------------------------------------------- bad input


def test_missing_and_non_bags(tmp_path):
    with pytest.raises(BagError, match="bag not found: .*nope"):
        read_cell_bag([tmp_path / "nope"])
    (tmp_path / "d").mkdir()
    with pytest.raises(BagError, match="not a rosbag2: .*no metadata.yaml"):
        read_cell_bag([tmp_path / "d"])
    (tmp_path / "f.txt").write_text("hi")
    with pytest.raises(BagError, match=r"not a rosbag2: .*f\.txt"):
        read_cell_bag([tmp_path / "f.txt"])
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(BagError, match=r"cannot open bag .*junk\.mcap"):
        read_cell_bag([tmp_path / "junk.mcap"])
    with pytest.raises(BagError, match="no bag given"):
        read_cell_bag([])


def test_empty_bag(tmp_path):
    bag = raw_bag(tmp_path / "e", [], topics=[("/lds/profile", PC2), ("/axes/joint_states", JS)])
    with pytest.raises(BagError, match="empty bag: .* contains no messages"):
        read_cell_bag([bag])


def test_missing_encoder_topic(tmp_path):
    msgs = [m for m in simple_messages() if m[0] == "/lds/profile"]
    with pytest.raises(BagError, match=r"encoder topic /axes/joint_states is not in .*topics: "
                                       r"/lds/profile \(sensor_msgs/msg/PointCloud2\)"):
        read_cell_bag([raw_bag(tmp_path / "b", msgs)])


def test_topic_without_messages(tmp_path):
    msgs = [m for m in simple_messages() if m[0] == "/lds/profile"]
    bag = raw_bag(tmp_path / "b", msgs, topics=[("/axes/joint_states", JS)])
    with pytest.raises(BagError, match="encoder topic /axes/joint_states has no messages"):
        read_cell_bag([bag])


def test_wrong_message_type(tmp_path):
    msgs = simple_messages()
    msgs.append(("/status", "std_msgs/msg/String", EPOCH, T["std_msgs/msg/String"](data="hi")))
    bag = raw_bag(tmp_path / "b", msgs)
    with pytest.raises(BagError, match="profile topic /status has type std_msgs/msg/String, "
                                       "expected sensor_msgs/msg/PointCloud2"):
        read_cell_bag([bag], profile_topic="/status")
    with pytest.raises(BagError, match="encoder topic /lds/profile has type "
                                       "sensor_msgs/msg/PointCloud2, expected "
                                       "sensor_msgs/msg/JointState"):
        read_cell_bag([bag], encoder_topic="/lds/profile")


def test_unknown_axis_name(tmp_path):
    bag = raw_bag(tmp_path / "b", simple_messages(names=("X", "Y", "Z")))
    with pytest.raises(BagError, match=r"axis 'x' is not among the JointState names on "
                                       r"/axes/joint_states \(names: 'X', 'Y', 'Z'\)"):
        read_cell_bag([bag])
    assert len(read_cell_bag([bag], axis_names=("X", "Y", "Z"))[1]) == 30
    with pytest.raises(BagError, match="3 different joints"):
        read_cell_bag([bag], axis_names=("X", "X", "Z"))


def test_duplicate_axis_name_in_message(tmp_path):
    bag = raw_bag(tmp_path / "b", simple_messages(names=("x", "y", "x")))
    with pytest.raises(BagError, match="names the joint 'x' 2 times"):
        read_cell_bag([bag])


def test_backwards_encoder_stamps(tmp_path):
    times = [EPOCH + k * MS for k in range(20)]
    times[12] = EPOCH + 3 * MS + 250_000
    bag = raw_bag(tmp_path / "b", simple_messages(enc_times=times))
    with pytest.raises(SyncError, match=r"/axes/joint_states in .*: encoder stamps go "
                                        r"backwards at sample 12: 1700000000\.003250000 s"):
        read_cell_bag([bag])


def test_unstamped_messages(tmp_path):
    bag = raw_bag(tmp_path / "e", simple_messages(enc_times=[0] * 20))
    with pytest.raises(BagError, match="all header stamps on /axes/joint_states in .* are zero"):
        read_cell_bag([bag])
    msgs = [(tp, ty, t, xyz_cloud(0, np.full((4, 2), 0.001)) if tp == "/lds/profile" else m)
            for tp, ty, t, m in simple_messages()]
    with pytest.raises(BagError, match="all header stamps on /lds/profile are zero"):
        read_cell_bag([raw_bag(tmp_path / "p", msgs)])


def test_millimetres_on_metre_topics(tmp_path):
    bag = raw_bag(tmp_path / "p", simple_messages(scale=1000.0))
    with pytest.raises(InputUnitsError, match="profile points on /lds/profile look like "
                                              "millimetres.*scale the driver output by 0.001"):
        read_cell_bag([bag])
    bag = raw_bag(tmp_path / "e", simple_messages(enc_scale=1000.0))
    with pytest.raises(InputUnitsError, match="axis positions on /axes/joint_states look like "
                                              "millimetres"):
        read_cell_bag([bag])


def test_nan_only_profiles(tmp_path):
    msgs = [(tp, ty, t, xyz_cloud(t, np.full((16, 2), np.nan)) if tp == "/lds/profile" else m)
            for tp, ty, t, m in simple_messages()]
    with pytest.raises(BagError, match="no valid points: all 10 profiles on /lds/profile are "
                                       "empty or NaN/Inf"):
        read_cell_bag([raw_bag(tmp_path / "b", msgs)])


def test_malformed_cloud_names_the_profile(tmp_path):
    msgs = simple_messages()
    bad = msgs[2][3]
    bad.row_step = 4
    with pytest.raises(CloudError, match=r"profile 2 on /lds/profile in .*: PointCloud2 "
                                         r"row_step 4 < width\*point_step"):
        read_cell_bag([raw_bag(tmp_path / "b", msgs)])


def test_bad_writer_arguments(tmp_path):
    scan, enc = make_scan(n=2), make_encoders(3)
    with pytest.raises(BagError, match="unknown storage 'rosbag1'"):
        write_cell_bag(tmp_path / "b", scan, enc, storage="rosbag1")
    with pytest.raises(BagError, match="compression 'storage' needs the mcap storage"):
        write_cell_bag(tmp_path / "b", scan, enc, compression="storage")
    assert list(tmp_path.iterdir()) == []
