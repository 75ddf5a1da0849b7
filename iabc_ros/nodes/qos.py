"""QoS of the iabc_ros nodes and tools.

Inputs (laser profiles, encoders) must neither lose capture data nor refuse a best-effort
driver. A RELIABLE subscriber does not connect to a BEST_EFFORT publisher, a BEST_EFFORT
subscriber connects to both but gives up retransmission. So the input subscriptions are
RELIABLE with a deep KEEP_LAST queue by default, and the ``qos_reliability`` parameter
chooses:

``reliable``     always RELIABLE (a best-effort driver is not heard; a warning says so);
``best_effort``  always BEST_EFFORT;
``auto``         (default) RELIABLE, switched to BEST_EFFORT while a BEST_EFFORT publisher
                 is on the topic (the node checks the publishers' QoS with
                 ``get_publishers_info_by_topic`` at start and every second), and back to
                 RELIABLE when only reliable publishers remain.

A deep queue (``qos_depth``, default 10000 messages ≈ 10 s of a 1 kHz profiler) matters
as much as reliability: a RELIABLE reader with KEEP_LAST 10 still loses messages when the
Python callback falls behind for a moment.

The standard ROS 2 QoS overrides work too (``QoSOverridingOptions``; read-only parameters,
read once when the subscription is created): ``qos_overrides.<topic>.subscription.depth``
and ``.history`` always, ``.reliability`` only with ``qos_reliability`` ``reliable`` or
``best_effort`` — in ``auto`` the reliability follows the publishers, and an override
declared at the first creation would pin it. The topic in the name is the resolved one
(``qos_overrides./lds/profile.subscription.depth``). ``BEST_AVAILABLE`` is not used for
the inputs: it is resolved once, when the subscription is created, from the publishers
known then — with none known yet (a node started with its driver) it resolves to
RELIABLE and never hears a best-effort driver that appears later (measured: deaf in 7 of
10 starts); ``auto`` re-checks every second.

Outputs: status / diagnostics RELIABLE depth 10; ``~/result``, the sphere marker and the
capture cloud TRANSIENT_LOCAL depth 1 (a late subscriber gets the last one); the
compensated clouds RELIABLE with a deep queue (any subscriber can connect).
"""

from __future__ import annotations

import contextlib
import threading
import time
from typing import Any, Callable

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSPolicyKind,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.qos_overriding_options import QoSOverridingOptions

from ..app.settings import RELIABILITY_CHOICES

__all__ = [
    "DirectReader",
    "input_qos",
    "status_qos",
    "latched_qos",
    "output_qos",
    "player_qos",
    "publishers_reliability",
    "AdaptiveSubscription",
]


def input_qos(reliable: bool, depth: int) -> QoSProfile:
    """Profile / encoder subscriptions: KEEP_LAST ``depth``, volatile."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=max(int(depth), 1),
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


def status_qos() -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched_qos() -> QoSProfile:
    """TRANSIENT_LOCAL depth 1: late subscribers get the last message."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def output_qos(depth: int = 1000) -> QoSProfile:
    """Compensated clouds: RELIABLE (best-effort and reliable subscribers both connect)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(int(depth), 1),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def player_qos(depth: int = 1000, keep_all: bool = True, reliable: bool = True) -> QoSProfile:
    """``iabc play``: RELIABLE; KEEP_ALL by default, so that a fast playback blocks in
    ``publish`` instead of overwriting samples not yet sent (KEEP_LAST writers drop them).
    ``reliable=False`` imitates a best-effort sensor driver."""
    return QoSProfile(history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST,
                      depth=max(int(depth), 1),
                      reliability=ReliabilityPolicy.RELIABLE if reliable
                      else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def publishers_reliability(node: Any, topic: str) -> set[str]:
    """{'reliable', 'best_effort'} of the publishers currently on ``topic``."""
    out = set()
    for info in node.get_publishers_info_by_topic(topic):
        rel = info.qos_profile.reliability
        out.add("best_effort" if rel == ReliabilityPolicy.BEST_EFFORT else "reliable")
    return out


def _never_group() -> Any:
    from rclpy.callback_groups import CallbackGroup

    class NeverExecuteGroup(CallbackGroup):
        def can_execute(self, entity: Any) -> bool:
            return False

        def beginning_execution(self, entity: Any) -> bool:
            return False

        def ending_execution(self, entity: Any) -> None:
            pass

    return NeverExecuteGroup()


class DirectReader:
    """Takes the messages of the input subscriptions in its own thread.

    rclpy's executors cost ~0.5–1 ms per message (a wait set is rebuilt over every entity
    of the node for each callback), i.e. ~1000–2000 messages/s on a loaded machine — less
    than a 1 kHz profiler plus a 1 kHz encoder. The input subscriptions are therefore in a
    callback group that the executor never runs; this thread waits on them alone and
    drains every message that is there (``take_message`` ≈ 0.1 ms), calling the callbacks
    in arrival order per topic, one at a time, the topics taken in turn ``batch`` messages
    at a time (so that an overloaded topic cannot starve the other).
    """

    def __init__(self, node: Any, wait_s: float = 0.05, batch: int = 16) -> None:
        self.node = node
        self.batch = max(int(batch), 1)  # messages of one topic before the next is served
        self.group = _never_group()
        self.wait_ns = int(wait_s * 1e9)
        self._subs: list["AdaptiveSubscription"] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.n_taken = 0

    def add(self, asub: "AdaptiveSubscription") -> None:
        self._subs.append(asub)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="iabc-input", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def _run(self) -> None:
        from rclpy.exceptions import InvalidHandle
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        ctx = self.node.context
        log = self.node.get_logger()
        while not self._stop.is_set():
            subs = [(a, a.sub) for a in self._subs if a.sub is not None]
            if not subs:
                self._stop.wait(0.05)
                continue
            try:
                with contextlib.ExitStack() as stack:
                    for _a, sub in subs:
                        stack.enter_context(sub.handle)
                    ws = _rclpy.WaitSet(len(subs), 0, 0, 0, 0, 0, ctx.handle)
                    stack.enter_context(ws)
                    ws.clear_entities()
                    for _a, sub in subs:
                        ws.add_subscription(sub.handle)
                    ws.wait(self.wait_ns)
                    ready = set(ws.get_ready_entities("subscription"))
                    # round robin in batches: a topic that never runs dry (an overloaded
                    # profile stream) must not starve the other (the encoders), or every
                    # profile waits for a pose until it is dropped as 'outside'
                    todo = [(a, sub) for a, sub in subs if sub.handle.pointer in ready]
                    while todo and not self._stop.is_set():
                        more = []
                        for a, sub in todo:
                            for _ in range(self.batch):
                                r = sub.handle.take_message(sub.msg_type, sub.raw)
                                if r is None:
                                    break
                                self.n_taken += 1
                                a.deliver(r[0])
                            else:
                                more.append((a, sub))
                        todo = more
            except InvalidHandle:
                continue  # a subscription was re-created (QoS switch) or the node is closing
            except Exception as exc:  # noqa: BLE001 - keep reading
                if self._stop.is_set() or not ctx.ok():
                    return
                log.error(f"input reader: {type(exc).__name__}: {exc}",
                          throttle_duration_sec=5.0)
                self._stop.wait(0.01)


class AdaptiveSubscription:
    """A subscription whose reliability follows the ``qos_reliability`` policy.

    ``check()`` (called at start and from a 1 s timer) re-creates the subscription with
    the other reliability when the publishers on the topic require it (``auto`` only).
    """

    def __init__(self, node: Any, msg_type: Any, topic: str, callback: Callable,
                 policy: str, depth: int, callback_group: Any = None,
                 raw: bool = False, reader: DirectReader | None = None) -> None:
        if policy not in RELIABILITY_CHOICES:
            raise ValueError(f"qos_reliability must be one of {', '.join(RELIABILITY_CHOICES)}, "
                             f"got {policy!r}")
        self.node = node
        self.msg_type = msg_type
        self.topic = topic
        self.callback = callback
        self.policy = policy
        self.depth = int(depth)
        self.group = callback_group
        self.raw = raw
        self.reader = reader
        if reader is not None:
            self.group = reader.group
            reader.add(self)
        self.sub = None
        self.reliable: bool | None = None
        self.switches = 0
        self.idle_before_reliable_s = 2.0
        self._last_msg = 0.0
        self._warned_best_effort = False
        self.check()

    def _create(self, reliable: bool) -> None:
        if self.sub is not None:
            self.node.destroy_subscription(self.sub)
            self.sub = None
            self.switches += 1
        kinds = [QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH]
        if self.policy != "auto":
            kinds.append(QoSPolicyKind.RELIABILITY)
        self.sub = self.node.create_subscription(
            self.msg_type, self.topic, self._on_msg, input_qos(reliable, self.depth),
            callback_group=self.group, raw=self.raw,
            qos_overriding_options=QoSOverridingOptions(kinds))
        q = self.sub.qos_profile
        self.reliable = q.reliability != ReliabilityPolicy.BEST_EFFORT

    def _on_msg(self, msg: Any) -> None:
        self._last_msg = time.monotonic()
        self.callback(msg)

    deliver = _on_msg

    def check(self) -> None:
        if self.policy != "auto":  # created once (a reliability override may apply)
            if self.sub is None:
                self._create(self.policy == "reliable")
            if (self.reliable and not self._warned_best_effort
                    and "best_effort" in publishers_reliability(self.node, self.topic)):
                self._warned_best_effort = True
                self.node.get_logger().warning(
                    f"{self.topic}: a BEST_EFFORT publisher cannot connect to this RELIABLE "
                    "subscription (qos_reliability:=reliable); use auto or best_effort")
            return
        pubs = publishers_reliability(self.node, self.topic)
        want = "best_effort" not in pubs
        if (want and self.reliable is False
                and time.monotonic() - self._last_msg < self.idle_before_reliable_s):
            want = False  # back to RELIABLE only once the queue is surely drained
        if self.sub is None or want != self.reliable:
            if self.sub is not None:
                self.node.get_logger().info(
                    f"{self.topic}: switching the subscription to "
                    f"{'RELIABLE' if want else 'BEST_EFFORT'} to match its publishers")
            self._create(want)

    def describe(self) -> dict[str, Any]:
        q = self.sub.qos_profile if self.sub is not None else None
        return {"topic": self.topic, "policy": self.policy,
                "reliability": "reliable" if self.reliable else "best_effort",
                "depth": int(q.depth) if q is not None else self.depth,
                "history": ("keep_all" if q is not None and q.history == HistoryPolicy.KEEP_ALL
                            else "keep_last"),
                "publishers": self.node.count_publishers(self.topic),
                "switches": self.switches}
