"""TF for the nodes: ``geometry_msgs/TransformStamped`` messages of the calibration and a
``/tf_static`` broadcaster that works with or without the tf2 packages.

What is published and why is in :mod:`iabc_ros.nodes.frames`. :class:`StaticBroadcaster`
uses ``tf2_ros.StaticTransformBroadcaster`` when tf2_ros is installed (a full ROS 2 install:
``ros-jazzy-tf2-ros-py``). Without it (the ros-jazzy-* PyPI wheels have no tf2 packages) it
publishes ``tf2_msgs/msg/TFMessage`` on ``/tf_static`` itself, with tf2_ros's static QoS
(depth 1, KEEP_LAST, RELIABLE, TRANSIENT_LOCAL) — the same bytes on the wire, so tf2
listeners elsewhere in the cell receive it. Without ``tf2_msgs`` too there is no
``/tf_static`` (the hand-eye is still on ``~/hand_eye``); ``scripts/build_tf2_msgs.sh``
builds the message package into a wheel venv. Which case applies is logged once.
"""

from __future__ import annotations

from typing import Any, Iterable

from geometry_msgs.msg import TransformStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .frames import StaticTransform

try:  # a full ROS 2 install (tf2_ros_py)
    from tf2_ros import StaticTransformBroadcaster as _Tf2Static
except ImportError:  # the PyPI wheels: no tf2 packages
    _Tf2Static = None
try:
    from tf2_msgs.msg import TFMessage
except ImportError:
    TFMessage = None

__all__ = ["STATIC_QOS", "StaticBroadcaster", "DynamicBroadcaster", "transform_msg", "backend"]

#: tf2_ros's StaticBroadcasterQoS: a late listener gets the one latched message
STATIC_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)


def backend() -> tuple[str | None, str]:
    """(``'tf2_ros'`` | ``'rclpy'`` | None, what that means, for the log)."""
    if _Tf2Static is not None:
        return "tf2_ros", "/tf_static through tf2_ros.StaticTransformBroadcaster"
    if TFMessage is not None:
        return "rclpy", ("tf2_ros is not installed: /tf_static is published by a plain "
                         "tf2_msgs/TFMessage publisher with tf2_ros's static QoS")
    return None, ("neither tf2_ros nor tf2_msgs is installed: no /tf_static (the hand-eye is "
                  "on ~/hand_eye; scripts/build_tf2_msgs.sh builds tf2_msgs into a wheel venv)")


def transform_msg(t: StaticTransform, stamp: Any) -> TransformStamped:
    """``geometry_msgs/TransformStamped``: header.frame_id = parent, child_frame_id = child,
    metres and a unit quaternion."""
    m = TransformStamped()
    m.header.stamp = stamp
    m.header.frame_id = t.parent
    m.child_frame_id = t.child
    m.transform.translation.x, m.transform.translation.y, m.transform.translation.z = (
        float(v) for v in t.translation_m)
    r = m.transform.rotation
    r.x, r.y, r.z, r.w = (float(v) for v in t.quaternion_xyzw)
    return m


def _key(msgs: Iterable[TransformStamped]) -> list:
    return [(m.header.frame_id, m.child_frame_id, m.transform.translation.x,
             m.transform.translation.y, m.transform.translation.z, m.transform.rotation.x,
             m.transform.rotation.y, m.transform.rotation.z, m.transform.rotation.w)
            for m in msgs]


class StaticBroadcaster:
    """Latches a node's whole set of static transforms on ``/tf_static``.

    :meth:`send` replaces what was sent before (one TFMessage holds every frame the node
    owns: with depth 1 a second message would replace the first for late listeners).
    tf2_ros's Python broadcaster has not always replaced a re-sent child frame, so when the
    set changes (a new calibration, renamed frames) its publisher is created anew.
    """

    def __init__(self, node: Any) -> None:
        self.node = node
        self.backend, note = backend()
        (node.get_logger().info if self.backend else node.get_logger().warning)(note)
        self._impl: Any = None
        self._pub: Any = None
        self._sent: list | None = None

    def send(self, msgs: list[TransformStamped]) -> bool:
        """Latch exactly ``msgs``; False when there is no /tf_static (no tf2_msgs)."""
        msgs = list(msgs)
        key = _key(msgs)
        if self.backend is None:
            return False
        if self.backend == "tf2_ros":
            if self._impl is not None and key != self._sent:
                self.node.destroy_publisher(self._impl.pub_tf)
                self._impl = None
            if self._impl is None:
                self._impl = _Tf2Static(self.node)
            self._impl.sendTransform(msgs)
        else:
            if self._pub is None:
                self._pub = self.node.create_publisher(TFMessage, "/tf_static", STATIC_QOS)
            self._pub.publish(TFMessage(transforms=msgs))
        self._sent = key
        return True


class DynamicBroadcaster:
    """``tf2_msgs/TFMessage`` on ``/tf`` (tf2_ros's TransformBroadcaster QoS: depth 100,
    RELIABLE, VOLATILE): one message may carry many stamps of one transform (a block of
    clouds). Created on first use; without tf2_msgs :meth:`send` returns False."""

    def __init__(self, node: Any) -> None:
        self.node = node
        self._pub: Any = None

    def ensure(self) -> bool:
        """Create the publisher now (listeners find the topic before the first transform)."""
        if TFMessage is None:
            return False
        if self._pub is None:
            self._pub = self.node.create_publisher(TFMessage, "/tf", 100)
        return True

    def send(self, msgs: list[TransformStamped]) -> bool:
        if not msgs or not self.ensure():
            return False
        self._pub.publish(TFMessage(transforms=list(msgs)))
        return True
