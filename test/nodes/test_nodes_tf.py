"""TF of the calibration over DDS: the compensation node's ``~/hand_eye`` and ``/tf_static``
(separate processes), the transforms themselves (iabc_ros.nodes.frames), and the
``tf2_ros`` path of the broadcaster (tf2_ros is not installable here: a stand-in with the
least convenient behaviour of tf2_ros's Python broadcaster, over DDS in this process).

``/tf_static`` needs ``tf2_msgs/msg/TFMessage``: on a ROS 2 install it is there; in the
PyPI-wheel venv ``scripts/build_tf2_msgs.sh`` builds it (``.ci/run`` does, and sets
``IABC_REQUIRE_TF2_MSGS=1`` so that these tests cannot skip it there).
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from test_nodes_support import (
    echo_once,
    node_exe,
    ros_params,
    set_param,
    shared_calibration,
)

pytestmark = pytest.mark.ros

REQUIRE_TF2_MSGS = os.environ.get("IABC_REQUIRE_TF2_MSGS") == "1"
FRAMES = dict(base_frame="cell_base", tool_frame="tool0", sensor_frame="lj",
              workpiece_frame="part")


def tf2_msgs_available() -> bool:
    """tf2_msgs importable with its type support libraries (not only the Python module)."""
    try:
        from rclpy.type_support import check_for_type_support
        from tf2_msgs.msg import TFMessage

        check_for_type_support(TFMessage)
        return True
    except Exception:  # noqa: BLE001 - ImportError, UnsupportedTypeSupport
        return False


def _tf(t: dict) -> tuple[np.ndarray, np.ndarray]:
    tr, q = t["transform"]["translation"], t["transform"]["rotation"]
    return (np.array([tr["x"], tr["y"], tr["z"]]), np.array([q["x"], q["y"], q["z"], q["w"]]))


def _assert_hand_eye(msg: dict, he, parent: str, child: str) -> None:
    """header.frame_id = parent, child_frame_id = child, metres, the unit quaternion of R."""
    from iabc_ros.core.geometry import quaternion_xyzw_to_matrix

    assert (msg["header"]["frame_id"], msg["child_frame_id"]) == (parent, child)
    t, q = _tf(msg)
    assert np.abs(t - he.translation * 1e-3).max() < 1e-15  # metres, not millimetres
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and q[3] >= 0
    assert np.abs(quaternion_xyzw_to_matrix(q) - he.rotation).max() < 1e-12


def test_transforms_of_a_calibration():
    """tool -> sensor is the traditional hand-eye in SI; base -> workpiece the identity
    (left out when the names are equal); an unknown choice in calibration.yaml is refused."""
    from iabc_ros.calibration.calibfile import Calibration
    from iabc_ros.core.errors import IabcError
    from iabc_ros.core.types import HandEye
    from iabc_ros.nodes.frames import (
        calibration_transforms,
        frames_from_params,
        tf_hand_eye,
    )

    final = HandEye(np.array([2.0, -1.0, -130.0]), np.array([0.01, -0.02, 0.03]))
    trad = HandEye(np.array([2.1, -1.1, -129.9]), np.array([0.011, -0.021, 0.031]))
    c = Calibration(hand_eye=final, traditional=trad, sphere_radius=10.0)
    frames = frames_from_params(FRAMES)
    he, base = calibration_transforms(c, frames)
    assert (he.parent, he.child, base.parent, base.child) == ("tool0", "lj", "cell_base", "part")
    assert np.allclose(he.translation_m, trad.translation * 1e-3, rtol=0, atol=1e-15)
    assert np.abs(he.rotation - trad.rotation).max() < 1e-12
    assert np.allclose(base.matrix, np.eye(4))
    assert np.allclose(calibration_transforms(c, frames, "final")[0].translation_m,
                       final.translation * 1e-3)
    assert len(calibration_transforms(c, {**frames, "workpiece": "cell_base"})) == 1
    assert tf_hand_eye(c) is trad
    c.frames = {**c.frames, "tf_hand_eye": "best"}
    with pytest.raises(IabcError, match="tf_hand_eye"):
        tf_hand_eye(c)


def test_compensation_node_publishes_the_calibration_on_tf(procs, tmp_path_factory):
    """~/hand_eye (and /tf_static where tf2_msgs is available) with the configured frames,
    metres and a unit quaternion; a renamed frame is published again, replacing the old."""
    from iabc_ros.calibration.calibfile import load_calibration

    cal = shared_calibration(tmp_path_factory)
    trad = load_calibration(cal, load_model=False).traditional
    node = procs(node_exe("compensation_node") + ros_params(calibration=str(cal), **FRAMES),
                 "compensation_node")
    node.wait_for("ready:")
    he = echo_once("/iabc_compensation/hand_eye", timeout=30)
    _assert_hand_eye(he, trad, "tool0", "lj")
    st = echo_once("/iabc_compensation/status", timeout=30)
    assert st["tf"]["hand_eye"] == "traditional" and st["tf"]["frames"]["sensor"] == "lj"

    has_tf = tf2_msgs_available()
    assert has_tf or not REQUIRE_TF2_MSGS, "IABC_REQUIRE_TF2_MSGS=1 but tf2_msgs is missing"
    if has_tf:
        assert st["tf"]["published"] is True and st["tf"]["backend"] == "rclpy"
        tfs = echo_once("/tf_static", timeout=30)["transforms"]  # latched: a late listener
        by_child = {t["child_frame_id"]: t for t in tfs}
        assert set(by_child) == {"lj", "part"}
        _assert_hand_eye(by_child["lj"], trad, "tool0", "lj")
        assert by_child["part"]["header"]["frame_id"] == "cell_base"
        t, q = _tf(by_child["part"])
        assert np.all(t == 0) and list(q) == [0, 0, 0, 1]
        assert node.output.count("tf2_ros is not installed") == 1, node.output
    else:
        assert st["tf"]["published"] is False
        assert node.output.count("no /tf_static") == 1, node.output

    assert set_param("/iabc_compensation", "sensor_frame", "lj2")["successful"]
    he2 = echo_once("/iabc_compensation/hand_eye", timeout=30, match='"lj2"')
    _assert_hand_eye(he2, trad, "tool0", "lj2")
    if has_tf:
        tfs = echo_once("/tf_static", timeout=30, match='"lj2"')["transforms"]
        assert sorted(t["child_frame_id"] for t in tfs) == ["lj2", "part"]  # lj replaced
    assert node.sigint() == 0, node.output
    assert "Traceback" not in node.output, node.output


@pytest.mark.skipif(not tf2_msgs_available() and not REQUIRE_TF2_MSGS,
                    reason="tf2_msgs not installed (scripts/build_tf2_msgs.sh)")
def test_tf2_ros_backend_replaces_a_changed_transform(monkeypatch):
    """With tf2_ros the broadcaster is tf2_ros's; a stand-in that keeps the first transform
    of a re-sent child frame (as tf2_ros's Python broadcaster has done) must still leave the
    new set latched: the broadcaster's publisher is created anew when the set changes."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions
    from tf2_msgs.msg import TFMessage

    from iabc_ros.nodes import tf as tfmod
    from iabc_ros.nodes.frames import StaticTransform

    class KeepsFirst:
        def __init__(self, node):
            self.pub_tf = node.create_publisher(TFMessage, "/tf_static", tfmod.STATIC_QOS)
            self.net = TFMessage()

        def sendTransform(self, transforms):
            seen = {t.child_frame_id for t in self.net.transforms}
            self.net.transforms = list(self.net.transforms) + [
                t for t in transforms if t.child_frame_id not in seen]
            self.pub_tf.publish(self.net)

    monkeypatch.setattr(tfmod, "_Tf2Static", KeepsFirst)
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        pub_node = Node("test_tf_pub", context=ctx)
        b = tfmod.StaticBroadcaster(pub_node)
        assert b.backend == "tf2_ros"
        stamp = pub_node.get_clock().now().to_msg()

        def st(x):
            return tfmod.transform_msg(StaticTransform("tool0", "lj", (x, 0.0, 0.0),
                                                       (0.0, 0.0, 0.0, 1.0)), stamp)
        base = tfmod.transform_msg(StaticTransform("base", "part", (0.0, 0.0, 0.0),
                                                   (0.0, 0.0, 0.0, 1.0)), stamp)
        assert b.send([st(1.0), base]) and b.send([st(1.0), base])  # same set: kept
        first = b._impl
        assert b.send([st(2.0), base]) and b._impl is not first
        got = []
        sub_node = Node("test_tf_sub", context=ctx)
        sub_node.create_subscription(TFMessage, "/tf_static", got.append,
                                     tfmod.STATIC_QOS)  # after the sends: the latched one
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(sub_node)
        ex.add_node(pub_node)
        t_end = time.monotonic() + 20
        while not got and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.1)
        time.sleep(0.5)
        ex.spin_once(timeout_sec=0.1)
        ex.shutdown()
        assert len(got) == 1, got
        xs = {t.child_frame_id: t.transform.translation.x for t in got[0].transforms}
        assert xs == {"lj": 2.0, "part": 0.0}
        sub_node.destroy_node()
        pub_node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
