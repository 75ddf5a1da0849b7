"""The tolerant JointState CDR decoder (iabc_ros.io.cdr) on rclpy- and rosbags-serialised messages."""

from __future__ import annotations


import numpy as np
import pytest
from rosbags.serde import SerdeError

from iabc_ros.io.cdr import decode_joint_state_cdr
from iabc_ros.io.bag import (
    read_cell_bag,
)
from iabc_ros.core.errors import BagError
from fixtures_bags import EPOCH, JS, MS, T, TS, header, raw_bag, simple_messages


def test_rclpy_serialized_joint_state_with_empty_velocity(tmp_path):
    pytest.importorskip("rclpy")
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    def rclpy_js(stamp_ns, pos):
        m = JointState()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        m.header.frame_id = "base"
        m.name = ["z", "x", "extra", "y"]
        m.position = [float(v) for v in pos]
        return bytes(serialize_message(m))

    raw0 = rclpy_js(EPOCH, [0.1, 0.2, 9.0, 0.3])
    # the quirk this works around (rosbags 0.11.9): rmw adds 8 trailing padding bytes
    with pytest.raises(SerdeError, match="CDR message size mismatch"):
        TS.deserialize_cdr(raw0, JS)
    d = decode_joint_state_cdr(raw0)
    assert d.stamp_ns == EPOCH and d.frame_id == "base" and d.name == ["z", "x", "extra", "y"]
    np.testing.assert_array_equal(d.position, [0.1, 0.2, 9.0, 0.3])
    assert d.velocity.size == 0 and d.effort.size == 0

    msgs = [m for m in simple_messages(n_enc=0)]
    for k in range(30):
        t = EPOCH + k * MS
        msgs.append(("/axes/joint_states", JS, t, rclpy_js(t, [0.05 + 1e-5 * k, 0.1, 3.0,
                                                               0.2])))
    bag = raw_bag(tmp_path / "rec", msgs, storage="sqlite3")
    _, enc, rep = read_cell_bag([bag])
    assert rep.n_encoder_samples == 30
    k = np.arange(30)
    np.testing.assert_allclose(enc.position,
                               np.column_stack([np.full(30, 100.0), np.full(30, 200.0),
                                                50 + 0.01 * k]), atol=1e-9)


def test_joint_state_decoder_big_endian_and_velocity():
    m = T[JS](header=header(EPOCH + 3, "f"), name=["a", "bb"], position=np.array([1.5, -2.0]),
              velocity=np.array([0.25]), effort=np.array([7.0, 8.0, 9.0]))
    raw = bytearray(TS.serialize_cdr(m, JS))
    d = decode_joint_state_cdr(bytes(raw) + b"\0" * 8)
    assert d.name == ["a", "bb"] and d.stamp_ns == EPOCH + 3
    np.testing.assert_array_equal(d.velocity, [0.25])
    np.testing.assert_array_equal(d.effort, [7.0, 8.0, 9.0])
    be = TS.deserialize_cdr(bytes(raw), JS)
    raw_be = TS.serialize_cdr(be, JS, little_endian=False)
    assert decode_joint_state_cdr(raw_be).position.tolist() == [1.5, -2.0]
    with pytest.raises(BagError, match="truncated JointState"):
        decode_joint_state_cdr(bytes(raw)[:30])
    with pytest.raises(BagError, match="not plain CDR"):
        decode_joint_state_cdr(b"\x00\x03\x00\x00" + bytes(raw)[4:])
