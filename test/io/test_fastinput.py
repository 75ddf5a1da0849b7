"""The compensation node's fast input path equals the generic one, bit for bit, or defers
to it (iabc_ros.io.fastinput)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from iabc_ros.core.errors import BagError, CloudError
from iabc_ros.core.jit import AVAILABLE
from iabc_ros.io.fastinput import EncoderDecoder, ProfileDecoder
from iabc_ros.io.joints import AxisError, AxisMapper

from test_cloud_fuzz import apply_mutations

rclpy_ser = pytest.importorskip("rclpy.serialization")
sensor_msgs = pytest.importorskip("sensor_msgs.msg")

needs_jit = pytest.mark.skipif(not AVAILABLE, reason="Numba is not installed")


def cloud_bytes(height=1, width=40, point_step=12, row_pad=0, offsets=(0, 4, 8),
                datatype=7, extra=(), seed=0, frame="lds", stamp=(12, 345), big=False) -> bytes:
    """A PointCloud2 serialised by rclpy: x, y, z at ``offsets`` (+ extra fields)."""
    from sensor_msgs.msg import PointCloud2, PointField

    rng = np.random.default_rng(seed)
    size = 4 if datatype == 7 else 8
    row_step = width * point_step + row_pad
    buf = bytearray(rng.integers(0, 256, height * row_step, dtype=np.uint8).tobytes())
    fmt = (">" if big else "<") + ("f" if size == 4 else "d")
    vals = rng.uniform(-0.02, 0.02, (height, width, 3))
    vals[rng.random((height, width)) < 0.2, 2] = np.nan
    vals[rng.random((height, width)) < 0.05, 0] = np.inf
    for r in range(height):
        for c in range(width):
            for i, off in enumerate(offsets):
                struct.pack_into(fmt, buf, r * row_step + c * point_step + off, vals[r, c, i])
    fields = [PointField(name=n, offset=o, datatype=datatype, count=1)
              for n, o in zip("xyz", offsets)]
    fields += [PointField(name=n, offset=o, datatype=7, count=1) for n, o in extra]
    msg = PointCloud2(height=height, width=width, fields=fields, is_bigendian=big,
                      point_step=point_step, row_step=row_step, data=bytes(buf), is_dense=False)
    msg.header.frame_id = frame
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    return rclpy_ser.serialize_message(msg)


def same(a, b) -> None:
    assert (a.stamp_ns, a.frame_id, a.height, a.width, a.n_far) == \
        (b.stamp_ns, b.frame_id, b.height, b.width, b.n_far)
    for name in ("x_mm", "z_mm", "pixel"):
        va, vb = getattr(a, name), getattr(b, name)
        assert va.dtype == vb.dtype and np.array_equal(va, vb), name


LAYOUTS = [
    dict(),                                                    # the usual x, y, z float32
    dict(height=3, width=17, row_pad=8),                       # rows with padding
    dict(point_step=32, offsets=(0, 4, 8), extra=[("intensity", 16)]),
    dict(point_step=16, offsets=(8, 4, 0)),                    # fields in another order
]


@needs_jit
@pytest.mark.parametrize("layout", LAYOUTS)
def test_fast_path_is_the_generic_path_bit_for_bit(layout):
    fast, ref = ProfileDecoder(), ProfileDecoder(fast=False)
    for seed in range(4):
        raw = cloud_bytes(seed=seed, stamp=(100 + seed, 7 * seed), **layout)
        same(fast.decode(raw), ref.decode(raw))
    assert fast.n_generic == 1 and fast.n_fast == 3   # learnt from the first message


@needs_jit
@pytest.mark.parametrize("layout", [dict(datatype=8, point_step=24, offsets=(0, 8, 16)),
                                    dict(big=True), dict(point_step=14, offsets=(0, 4, 10))])
def test_layouts_the_kernel_does_not_read_take_the_generic_path(layout):
    fast, ref = ProfileDecoder(), ProfileDecoder(fast=False)
    for seed in range(3):
        raw = cloud_bytes(seed=seed, **layout)
        same(fast.decode(raw), ref.decode(raw))
    assert fast.n_fast == 0 and fast.n_generic == 3


@needs_jit
def test_a_new_layout_or_frame_mid_stream_is_validated_again():
    fast, ref = ProfileDecoder(), ProfileDecoder(fast=False)
    stream = [cloud_bytes(seed=1), cloud_bytes(seed=2), cloud_bytes(width=41, seed=3),
              cloud_bytes(width=41, seed=4), cloud_bytes(width=41, seed=5, frame="lds2"),
              cloud_bytes(width=41, seed=6, frame="lds2")]
    for raw in stream:
        same(fast.decode(raw), ref.decode(raw))
    assert fast.n_generic == 3 and fast.n_fast == 3


@needs_jit
def test_units_count_and_truncated_data_after_a_learnt_layout():
    dec = ProfileDecoder(limit_m=0.01)
    raw = cloud_bytes(seed=3)
    prof = dec.decode(raw)
    r = np.hypot(prof.x_mm, prof.z_mm) / 1000.0
    assert prof.n_far == int(np.count_nonzero(r > 0.01)) > 0
    dec.decode(raw)
    assert dec.n_fast == 1
    with pytest.raises(CloudError, match="truncated"):
        dec.decode(raw[:-40])
    with pytest.raises(CloudError, match="no points"):
        dec.decode(cloud_bytes(width=0))


@st.composite
def mutated(draw):
    raw = bytearray(cloud_bytes(height=draw(st.integers(1, 2)), width=draw(st.integers(1, 12)),
                                seed=draw(st.integers(0, 3))))
    return apply_mutations(draw, raw, max_mutations=4)


@needs_jit
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated())
def test_a_primed_fast_path_agrees_with_the_generic_one_on_mutated_messages(raw):
    fast, ref = ProfileDecoder(), ProfileDecoder(fast=False)
    for h, w, s in ((1, 12, 0), (2, 12, 1), (1, 5, 2)):    # learn layouts the mutants share
        fast.decode(cloud_bytes(height=h, width=w, seed=s))
        fast.decode(cloud_bytes(height=h, width=w, seed=s))
    try:
        want = ref.decode(raw)
    except CloudError:
        with pytest.raises(CloudError):
            fast.decode(raw)
        return
    same(fast.decode(raw), want)


# ------------------------------------------------------------------ encoders


def joint_bytes(names=("x", "y", "z"), position=(0.1, 0.2, 0.3), stamp=(3, 4), frame="base",
                velocity=()) -> bytes:
    from sensor_msgs.msg import JointState

    js = JointState(name=list(names), position=list(position), velocity=list(velocity))
    js.header.frame_id = frame
    js.header.stamp.sec, js.header.stamp.nanosec = stamp
    return rclpy_ser.serialize_message(js)


def test_encoder_fast_path_matches_the_mapping():
    dec = EncoderDecoder(AxisMapper(["X", "Y", "Z"]))
    names = ("Z", "A", "X", "Y")
    for k in range(4):
        pos = (0.5 + k, -1.25 * k, 0.125, 3.0 + k)
        stamp_ns, xyz = dec.decode(joint_bytes(names, pos, stamp=(10 + k, 999)))
        assert stamp_ns == (10 + k) * 1_000_000_000 + 999
        assert xyz == (pos[2], pos[3], pos[0])
    assert dec.n_generic == 1 and dec.n_fast == 3


def test_encoder_changes_are_decoded_again_and_bad_ones_refused():
    dec = EncoderDecoder(AxisMapper(["x", "y", "z"]))
    dec.decode(joint_bytes())
    assert dec.decode(joint_bytes(("y", "x", "z"), (1.0, 2.0, 3.0)))[1] == (2.0, 1.0, 3.0)
    assert dec.decode(joint_bytes(velocity=(0.0, 0.0, 0.0)))[1] == (0.1, 0.2, 0.3)
    assert dec.n_generic == 3
    raw = joint_bytes()
    dec.decode(raw)
    with pytest.raises(BagError, match="truncated"):
        dec.decode(raw[:-20])   # into the positions
    with pytest.raises(AxisError, match="axis 'z'"):
        dec.decode(joint_bytes(("x", "y", "w")))
    assert dec.decode(raw)[1] == (0.1, 0.2, 0.3)
