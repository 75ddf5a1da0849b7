"""PointCloud2 parsing and building (iabc_ros.io.cloud)."""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from iabc_ros.core.errors import CloudError
from iabc_ros.io import cloud
from iabc_ros.io.cloud import (
    XYZ32_LAYOUT,
    build_cloud_fields_xyz32,
    make_xyz_cloud_bytes,
    ns_to_stamp,
    parse_profile,
    parse_xyz,
    stamp_to_ns,
    xyz_cloud_kwargs,
)

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
PC2 = "sensor_msgs/msg/PointCloud2"

_FMT = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}


def make_cloud(values: dict[str, np.ndarray], fields: list[tuple[str, int, int]], *,
               height: int, width: int, point_step: int, row_pad: int = 0,
               bigendian: bool = False, extra_tail: int = 0, stamp=(12, 345),
               frame_id: str = "lds"):
    """A rosbags PointCloud2 packed point by point with struct (independent of the parser).

    values: name -> (height*width,) values; fields: (name, offset, datatype).
    Padding bytes are filled with 0xAB so a parser reading the wrong bytes fails.
    """
    row_step = width * point_step + row_pad
    buf = bytearray(b"\xab" * (height * row_step + extra_tail))
    e = ">" if bigendian else "<"
    for name, offset, dt in fields:
        vals = values[name]
        for r in range(height):
            for c in range(width):
                struct.pack_into(e + _FMT[dt], buf, r * row_step + c * point_step + offset,
                                 vals[r * width + c])
    pfs = [T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1)
           for n, o, d in fields]
    hdr = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=stamp[0], nanosec=stamp[1]), frame_id=frame_id)
    return T[PC2](header=hdr, height=height, width=width, fields=pfs, is_bigendian=bigendian,
                  point_step=point_step, row_step=row_step,
                  data=np.frombuffer(bytes(buf), dtype=np.uint8), is_dense=False)


def _values(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.008, 0.008, n)
    z = rng.uniform(-0.008, 0.008, n)
    y = np.zeros(n)
    if n >= 8:
        x[1] = np.nan
        z[3] = np.inf
        x[4] = -np.inf
        z[6] = np.nan
        y[7] = np.nan  # y is ignored: point 7 stays valid
    return {"x": x, "y": y, "z": z, "intensity": rng.uniform(0, 1000, n),
            "rgb": rng.uniform(0, 1, n)}


# (name, fields builder(size) -> fields, point_step(size))
LAYOUTS = {
    "xyz_packed": (lambda s: [("x", 0, None), ("y", s, None), ("z", 2 * s, None)],
                   lambda s: 3 * s),
    "zyx_reordered_padded": (lambda s: [("z", 0, None), ("intensity", s, 7),
                                        ("y", s + 4 + (s == 8) * 4, None),
                                        ("x", 2 * s + 8 + (s == 8) * 4, None)],
                             lambda s: 3 * s + 16 + (s == 8) * 8),
    "xz_only_odd_offsets": (lambda s: [("rgb", 0, 7), ("x", 5, None), ("z", 5 + s + 3, None)],
                            lambda s: 5 + 2 * s + 3 + 6),
}


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("datatype", [7, 8])
@pytest.mark.parametrize("bigendian", [False, True])
@pytest.mark.parametrize("shape", [(1, 37), (4, 9)])
def test_parse_every_layout(layout, datatype, bigendian, shape):
    height, width = shape
    n = height * width
    fb, ps = LAYOUTS[layout]
    s = 4 if datatype == 7 else 8
    fields = [(name, off, datatype if dt is None else dt) for name, off, dt in fb(s)]
    vals = _values(n, seed=datatype + 2 * bigendian)
    msg = make_cloud(vals, fields, height=height, width=width, point_step=ps(s),
                     row_pad=7 if height > 1 else 0, bigendian=bigendian)
    prof = parse_profile(msg)

    cast = np.float32 if datatype == 7 else np.float64
    x = vals["x"].astype(cast).astype(np.float64)
    z = vals["z"].astype(cast).astype(np.float64)
    valid = np.isfinite(x) & np.isfinite(z)
    assert prof.height == height and prof.width == width
    assert prof.stamp_ns == 12_000_000_345 and prof.frame_id == "lds"
    np.testing.assert_array_equal(prof.pixel, np.flatnonzero(valid))
    assert prof.pixel.dtype == np.int32 and prof.x_m.dtype == np.float64
    assert 7 in prof.pixel and 1 not in prof.pixel and 3 not in prof.pixel
    np.testing.assert_array_equal(prof.x_m, x[valid])
    np.testing.assert_array_equal(prof.z_m, z[valid])
    assert prof.n_invalid == 4


def test_parse_xyz_keeps_invalid_points():
    vals = _values(10)
    msg = make_cloud(vals, [("x", 0, 8), ("y", 8, 8), ("z", 16, 8)], height=2, width=5,
                     point_step=24, row_pad=3, bigendian=True)
    xyz = parse_xyz(msg)
    assert xyz.shape == (10, 3)
    np.testing.assert_array_equal(xyz[:, 0], vals["x"])
    np.testing.assert_array_equal(xyz[:, 1], vals["y"])
    np.testing.assert_array_equal(xyz[:, 2], vals["z"])


def test_extra_data_beyond_rows_is_ignored():
    vals = _values(9)
    msg = make_cloud(vals, [("x", 0, 7), ("z", 4, 7)], height=1, width=9, point_step=8,
                     extra_tail=5)
    assert parse_profile(msg).n_points == 5  # 9 points, 4 invalid


@pytest.mark.parametrize("shape", [(0, 0), (1, 0), (0, 800)])
def test_empty_cloud_is_an_empty_profile(shape):
    msg = make_cloud({}, [], height=shape[0], width=shape[1], point_step=0)
    prof = parse_profile(msg)
    assert prof.n_points == 0 and prof.x_m.shape == (0,) and prof.pixel.dtype == np.int32
    assert (prof.height, prof.width) == shape


def _good():
    return [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]


def test_reject_data_too_short():
    msg = make_cloud(_values(8), _good(), height=2, width=4, point_step=12, row_pad=4)
    msg.data = msg.data[:-1]
    with pytest.raises(CloudError, match=r"data has 103 bytes, needs height\*row_step = 2\*52"):
        parse_profile(msg)


def test_reject_field_outside_point_step():
    msg = make_cloud(_values(4), [("x", 0, 7), ("z", 8, 7)], height=1, width=4, point_step=12)
    msg.fields[1].offset = 10
    with pytest.raises(CloudError, match=r"field 'z' \(offset 10, 4 bytes\) does not fit "
                                         r"inside point_step 12"):
        parse_profile(msg)


def test_reject_float64_field_outside_point_step():
    msg = make_cloud(_values(4), [("x", 0, 7), ("z", 4, 7)], height=1, width=4, point_step=8)
    msg.fields[0].datatype = 8
    msg.fields[0].offset = 4
    with pytest.raises(CloudError, match="field 'x'.*does not fit"):
        parse_profile(msg)


def test_reject_missing_z():
    msg = make_cloud(_values(4), [("x", 0, 7), ("y", 4, 7), ("intensity", 8, 7)], height=1,
                     width=4, point_step=12)
    with pytest.raises(CloudError, match=r"no 'z' field \(fields: x, y, intensity\)"):
        parse_profile(msg)


@pytest.mark.parametrize("dt,name", [(1, "INT8"), (3, "INT16"), (6, "UINT32"), (42, "unknown")])
def test_reject_unsupported_datatype(dt, name):
    msg = make_cloud({"x": np.arange(4), "z": np.arange(4.0)}, [("x", 0, 5), ("z", 4, 7)],
                     height=1, width=4, point_step=8)
    msg.fields[0].datatype = dt
    with pytest.raises(CloudError, match=rf"'x' has datatype {dt} \({name}\); only FLOAT32"):
        parse_profile(msg)


def test_reject_row_step_too_small():
    msg = make_cloud(_values(8), _good(), height=2, width=4, point_step=12)
    msg.row_step = 40
    with pytest.raises(CloudError, match=r"row_step 40 < width\*point_step = 4\*12"):
        parse_profile(msg)


def test_reject_duplicate_field():
    msg = make_cloud(_values(4), _good(), height=1, width=4, point_step=12)
    msg.fields[1].name = "x"
    with pytest.raises(CloudError, match="field 'x' twice"):
        parse_profile(msg)


def test_rosbags_cdr_round_trip_then_parse():
    vals = _values(20)
    msg = make_cloud(vals, [("z", 0, 8), ("x", 8, 8)], height=2, width=10, point_step=20,
                     row_pad=1, bigendian=True)
    back = TS.deserialize_cdr(TS.serialize_cdr(msg, PC2), PC2)
    a, b = parse_profile(msg), parse_profile(back)
    np.testing.assert_array_equal(a.x_m, b.x_m)
    np.testing.assert_array_equal(a.pixel, b.pixel)


def test_rclpy_message_parses_and_builds():
    sensor_msgs = pytest.importorskip("sensor_msgs.msg")
    vals = _values(12)
    ref = make_cloud(vals, [("intensity", 0, 7), ("x", 4, 8), ("z", 12, 8)], height=3,
                     width=4, point_step=24, row_pad=5, stamp=(1_700_000_000, 999_999_999))
    msg = sensor_msgs.PointCloud2()
    msg.header.stamp.sec = 1_700_000_000
    msg.header.stamp.nanosec = 999_999_999
    msg.header.frame_id = "lds"
    msg.height, msg.width = 3, 4
    msg.fields = [sensor_msgs.PointField(name=f.name, offset=f.offset, datatype=f.datatype,
                                         count=1) for f in ref.fields]
    msg.is_bigendian = False
    msg.point_step, msg.row_step = 24, ref.row_step
    msg.data = ref.data.tobytes()
    assert not isinstance(msg.data, (bytes, np.ndarray))  # rclpy stores array.array
    prof = parse_profile(msg)
    want = parse_profile(ref)
    assert prof.stamp_ns == 1_700_000_000_999_999_999
    np.testing.assert_array_equal(prof.pixel, want.pixel)
    np.testing.assert_array_equal(prof.x_m, vals["x"][want.pixel])

    # building an /iabc/points cloud with rclpy classes, then reading it back
    xyz = np.column_stack([vals["x"], vals["y"], vals["z"]])
    out = sensor_msgs.PointCloud2(fields=build_cloud_fields_xyz32(sensor_msgs.PointField),
                                  **xyz_cloud_kwargs(3, 4, xyz))
    assert [(f.name, f.offset, f.datatype, f.count) for f in out.fields] == [
        ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]
    assert out.row_step == 48 and out.point_step == 12 and out.is_dense is False
    np.testing.assert_array_equal(parse_xyz(out), xyz.astype(np.float32))


def test_make_xyz_cloud_bytes_layout():
    xyz = np.array([[1.0, 2.0, 3.0], [np.nan, 0.5, -0.25]])
    data = make_xyz_cloud_bytes(xyz)
    assert len(data) == 2 * XYZ32_LAYOUT.point_step
    assert struct.unpack("<6f", data)[:3] == (1.0, 2.0, 3.0)
    assert np.isnan(struct.unpack("<6f", data)[3])
    assert XYZ32_LAYOUT.is_bigendian is False
    assert [f.offset for f in build_cloud_fields_xyz32()] == [0, 4, 8]
    with pytest.raises(CloudError, match=r"shape \(N, 3\)"):
        make_xyz_cloud_bytes(np.zeros((4, 2)))
    with pytest.raises(CloudError, match="cloud is 2x3"):
        xyz_cloud_kwargs(2, 3, np.zeros((5, 3)))
    assert xyz_cloud_kwargs(1, 2, np.ones((2, 3)))["is_dense"] is True


def test_stamp_conversions():
    assert ns_to_stamp(1_700_000_000_123_456_789) == (1_700_000_000, 123_456_789)
    assert ns_to_stamp(-1) == (-1, 999_999_999)
    stamp = T["builtin_interfaces/msg/Time"](sec=3, nanosec=7)
    assert stamp_to_ns(stamp) == 3_000_000_007


def test_parse_speed_800_points_well_above_2khz():
    vals = _values(800)
    msg = make_cloud(vals, _good(), height=1, width=800, point_step=12)
    msg = TS.deserialize_cdr(TS.serialize_cdr(msg, PC2), PC2)
    parse_profile(msg)
    n = 2000
    t = time.perf_counter()
    for _ in range(n):
        parse_profile(msg)
    rate = n / (time.perf_counter() - t)
    assert rate > 5000, f"only {rate:.0f} profiles/s"


@pytest.mark.skipif(not cloud._JIT, reason="Numba is not installed")
def test_a_pixel_outside_its_cloud_is_an_error_not_a_write():
    xyz = np.zeros((4, 3), np.float32)
    ok = cloud._scatter_clouds(np.ones((2, 3)), np.array([1, 4], np.int32),
                               np.array([0, 2]), np.zeros(1, np.int64), np.array([0, 4]),
                               xyz, np.zeros(1, np.int64))
    assert not ok
