"""ROS subcommands of ``iabc`` (rclpy): ``play``, ``call``, ``echo``, ``status``.

They make the nodes drivable without the ``ros2`` CLI (the test machines and many cell
PCs have rclpy but not ros2cli)::

    iabc play BAG [--rate X | --fast] [--topics T ...] [--loop] [--wait-subscribers S]
    iabc call /iabc_calibration/calibrate            # std_srvs/Trigger (default)
    iabc call /iabc_compensation/set_error_model setbool --data false
    iabc echo /iabc_calibration/result --once --timeout 600
    iabc echo /iabc_compensation/hand_eye --once     # any message type, as JSON
    iabc status [iabc_calibration | iabc_compensation]

``call`` prints the response as one JSON line and exits 0 if ``success`` is true, 1 if it
is false, 3 if the service is not available / does not answer within ``--timeout``.
``echo`` prints each std_msgs/String ``data`` on its own line (the nodes' status and
result JSON), any other message type as one JSON object per line (``/tf_static``,
``~/hand_eye``); exit 3 when nothing arrives within ``--timeout``.

Each handler is ``handler(args, progress) -> int``; their arguments are defined in
:mod:`iabc_ros.cli.parser`, which imports this module (and rclpy) only when one runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["cmd_play", "cmd_call", "cmd_echo", "cmd_status"]

EXIT_FALSE = 1
EXIT_TIMEOUT = 3


# --------------------------------------------------------------------------- helpers


def _msg_class(msgtype: str) -> Any:
    """'sensor_msgs/msg/PointCloud2' -> the rclpy message class (ImportError if absent)."""
    import importlib

    pkg, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def _node(name: str) -> Any:
    from rclpy.node import Node

    return Node(name, start_parameter_services=False, enable_rosout=False)


class _Ros:
    """rclpy.init without rclpy's signal handlers; SIGINT sets ``stop``; clean shutdown."""

    def __init__(self) -> None:
        from .common import ros_context

        self._ctx = ros_context([])
        self.stop: threading.Event | None = None

    def __enter__(self) -> "_Ros":
        self.stop = self._ctx.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._ctx.__exit__(*exc)


def _spin_until(node: Any, done: Any, timeout: float, stop: threading.Event) -> bool:
    """Spin ``node`` until ``done()`` is true (True) or timeout / SIGINT (False)."""
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor()
    ex.add_node(node)
    t_end = time.monotonic() + timeout if timeout > 0 else float("inf")
    try:
        while not done():
            if stop.is_set() or time.monotonic() > t_end:
                return False
            ex.spin_once(timeout_sec=min(0.1, max(t_end - time.monotonic(), 0.0)))
        return True
    finally:
        ex.shutdown()


# --------------------------------------------------------------------------- play


def _bag_readers(path: Path) -> list[Path]:
    if not path.exists():
        raise FileNotFoundError(f"bag not found: {path}")
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return [path]
        files = sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
        if not files:
            raise FileNotFoundError(f"not a rosbag2: {path}")
        return files
    return [path]


def _wait_subscribers(node: Any, pubs: dict, timeout: float, stop: threading.Event,
                      settle: float = 1.0) -> bool:
    """Wait until every publisher has a subscriber (True) or timeout (False).

    The writer sees the reader before the reader has matched the writer; a VOLATILE reader
    drops what was sent before its side of the match, so wait ``settle`` seconds more."""
    if timeout <= 0:
        return True
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end and not stop.is_set():
        missing = [t for t, p in pubs.items() if p.get_subscription_count() == 0]
        if not missing:
            stop.wait(settle)
            return True
        time.sleep(0.05)
    missing = [t for t, p in pubs.items() if p.get_subscription_count() == 0]
    if missing:
        print(f"iabc play: no subscriber on {', '.join(missing)} after {timeout:g} s; "
              "playing anyway", file=sys.stderr)
    return not missing


def _publish(pub: Any, raw: bytes, stop: threading.Event, stats: dict,
             timeout: float = 120.0) -> bool:
    """Publish, retrying while the KEEP_ALL history is full (the subscribers have not
    acknowledged enough yet: rmw gives up after its blocking time with 'cannot publish
    data'); that is the flow control of a fast playback. False on SIGINT / timeout."""
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    RCLError = _rclpy.RCLError
    t_end = None
    while True:
        try:
            pub.publish(raw)
            return True
        except RCLError:
            stats["retries"] += 1
            if t_end is None:
                t_end = time.monotonic() + timeout
            if stop.is_set() or time.monotonic() > t_end:
                return False
            stop.wait(0.005)


def _retries_note(stats: dict) -> str:
    n = stats.get("retries", 0)
    return f", waited {n} times for the subscribers to catch up" if n else ""


def _wait_acked(pubs: dict, timeout: float, stop: threading.Event) -> list[str]:
    """Wait until every subscriber acknowledged everything; the topics still unacked."""
    from rclpy.duration import Duration

    t_end = time.monotonic() + timeout
    pending = dict(pubs)
    while pending and not stop.is_set() and time.monotonic() < t_end:
        for topic, p in list(pending.items()):
            if p.get_subscription_count() == 0 or p.wait_for_all_acked(Duration(seconds=0.5)):
                del pending[topic]
    return sorted(pending)


def cmd_play(args: argparse.Namespace, progress: Any = None) -> int:
    """Publish a bag's messages (raw CDR, header stamps as recorded) at the recorded rate."""
    from rclpy.duration import Duration
    from rosbags.rosbag2 import Reader

    from .qos import player_qos

    if args.rate is not None and not args.rate > 0:
        print("iabc: error: --rate must be > 0", file=sys.stderr)
        return 2
    try:
        sources = _bag_readers(Path(args.bag))
    except FileNotFoundError as exc:
        print(f"iabc: error: {exc}", file=sys.stderr)
        return 2
    with _Ros() as ros:
        node = _node("iabc_play")
        try:
            pubs: dict[str, Any] = {}
            conns_by_src = []
            for src in sources:
                with Reader(src) as reader:
                    conns = []
                    for c in reader.connections:
                        if args.topics and c.topic not in args.topics:
                            continue
                        try:
                            cls = _msg_class(c.msgtype)
                        except (ImportError, AttributeError, ValueError):
                            print(f"iabc play: skipping {c.topic} ({c.msgtype}: no rclpy type)",
                                  file=sys.stderr)
                            continue
                        if c.topic not in pubs:
                            pubs[c.topic] = node.create_publisher(
                                cls, c.topic, player_qos(args.qos_depth,
                                                         reliable=not args.best_effort))
                        conns.append(c.id)
                    conns_by_src.append((src, conns))
            if args.topics:
                absent = sorted(set(args.topics) - set(pubs))
                if absent:
                    print(f"iabc: error: topic(s) not in the bag: {', '.join(absent)}",
                          file=sys.stderr)
                    return 2
            if not pubs:
                print("iabc: error: nothing to play", file=sys.stderr)
                return 2
            _wait_subscribers(node, pubs, args.wait_subscribers, ros.stop, args.settle)
            rate = None if args.fast else (args.rate or 1.0)
            stats = {"retries": 0}
            n_total = 0
            t_start = time.monotonic()
            loops = 0
            while not ros.stop.is_set():
                loops += 1
                t_wall0 = time.monotonic()
                t_log0 = None
                since_ack = 0
                for src, conn_ids in conns_by_src:
                    with Reader(src) as reader:
                        conns = [c for c in reader.connections if c.id in conn_ids]
                        for conn, t_log, raw in reader.messages(connections=conns):
                            if ros.stop.is_set():
                                break
                            if rate is not None:
                                if t_log0 is None:
                                    t_log0 = t_log
                                due = t_wall0 + (t_log - t_log0) * 1e-9 / rate
                                delay = due - time.monotonic()
                                if delay > 0:
                                    time.sleep(delay)
                            if not _publish(pubs[conn.topic], bytes(raw), ros.stop, stats):
                                break
                            n_total += 1
                            since_ack += 1
                            if args.ack_every and since_ack >= args.ack_every:
                                # flow control: the writers' history never overflows
                                for p in pubs.values():
                                    p.wait_for_all_acked(Duration(seconds=5))
                                since_ack = 0
                if not args.loop:
                    break
            if ros.stop.is_set():
                print(f"iabc play: interrupted after {n_total} messages", file=sys.stderr)
                return 0
            # a reader holds a few thousand samples; the rest waits in our (KEEP_ALL)
            # history until acknowledged: exiting before that would lose them
            unacked = _wait_acked(pubs, args.ack_timeout, ros.stop)
            dt = time.monotonic() - t_start
            if unacked:
                print(f"iabc play: {', '.join(unacked)}: not all messages acknowledged "
                      f"within {args.ack_timeout:g} s", file=sys.stderr)
                return 1
            if not args.quiet_play:
                print(f"iabc play: {n_total} messages on {len(pubs)} topic(s) in {dt:.2f} s"
                      f"{f' ({loops} loops)' if args.loop else ''}"
                      f"{_retries_note(stats)}",
                      file=sys.stderr)
        finally:
            node.destroy_node()
    return 0


# --------------------------------------------------------------------------- call


_SERVICE_TYPES = {
    "trigger": "std_srvs/srv/Trigger",
    "std_srvs/srv/trigger": "std_srvs/srv/Trigger",
    "std_srvs/trigger": "std_srvs/srv/Trigger",
    "setbool": "std_srvs/srv/SetBool",
    "std_srvs/srv/setbool": "std_srvs/srv/SetBool",
    "std_srvs/setbool": "std_srvs/srv/SetBool",
}


def cmd_call(args: argparse.Namespace, progress: Any = None) -> int:
    """Call a Trigger / SetBool service; print the response as JSON."""
    stype = args.type
    if stype is None:
        stype = "setbool" if args.data is not None else "trigger"
    full = _SERVICE_TYPES.get(stype.lower().replace("/msg/", "/srv/"))
    if full is None:
        print(f"iabc: error: unsupported service type {args.type!r} (Trigger or SetBool)",
              file=sys.stderr)
        return 2
    srv_cls = _msg_class(full)
    with _Ros() as ros:
        node = _node("iabc_call")
        try:
            client = node.create_client(srv_cls, args.service)
            t_end = time.monotonic() + args.timeout
            while not client.wait_for_service(timeout_sec=0.1):
                if ros.stop.is_set() or time.monotonic() > t_end:
                    print(json.dumps({"service": args.service, "success": False,
                                      "message": f"service not available within "
                                                 f"{args.timeout:g} s"}))
                    return EXIT_TIMEOUT
            # The server sees this client's reply reader a moment after the client sees the
            # server (DDS discovery runs both ways); rmw_fastrtps waits only 100 ms for it and
            # then drops the response ("failed to send response (timeout)" in the server's
            # log), so a request sent at once can go unanswered on a loaded machine.
            if args.settle > 0:
                _spin_until(node, lambda: False, min(args.settle, max(t_end - time.monotonic(),
                                                                      0.0)), ros.stop)
            req = srv_cls.Request()
            if full.endswith("SetBool"):
                if args.data is None:
                    print("iabc: error: SetBool needs --data true|false", file=sys.stderr)
                    return 2
                req.data = bool(args.data)
            fut = client.call_async(req)
            ok = _spin_until(node, fut.done, max(t_end - time.monotonic(), 0.1), ros.stop)
            if not ok or fut.result() is None:
                print(json.dumps({"service": args.service, "success": False,
                                  "message": f"no response within {args.timeout:g} s (if the "
                                             "server's log says 'failed to send response', "
                                             "call again with a longer --settle)"}))
                return EXIT_TIMEOUT
            res = fut.result()
            print(json.dumps({"service": args.service, "success": bool(res.success),
                              "message": res.message}))
            node.destroy_client(client)
            return 0 if res.success else EXIT_FALSE
        finally:
            node.destroy_node()


# --------------------------------------------------------------------------- echo


def message_to_dict(msg: Any) -> Any:
    """A ROS message as plain JSON types (nested messages as dicts, arrays as lists)."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {f: message_to_dict(getattr(msg, f)) for f in msg.get_fields_and_field_types()}
    if isinstance(msg, (bytes, bytearray)):
        return list(msg)
    if isinstance(msg, (list, tuple)) or hasattr(msg, "tolist"):
        return [message_to_dict(v) for v in (msg.tolist() if hasattr(msg, "tolist") else msg)]
    return msg


def _topic_type(node: Any, topic: str) -> str | None:
    for name, types in node.get_topic_names_and_types():
        if name == topic and types:
            return types[0]
    return None


def _matching_qos(node: Any, topic: str, wait_s: float, stop: threading.Event) -> Any:
    """QoS compatible with the topic's publishers (transient local if they all are)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    t_end = time.monotonic() + wait_s
    infos = []
    while not stop.is_set():
        infos = node.get_publishers_info_by_topic(topic)
        if infos or time.monotonic() > t_end:
            break
        time.sleep(0.05)
    reliable = bool(infos) and all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                                   for i in infos)
    latched = bool(infos) and all(
        i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE if reliable or not infos
                      else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                      else DurabilityPolicy.VOLATILE)


def cmd_echo(args: argparse.Namespace, progress: Any = None) -> int:
    """Print the messages of a topic: std_msgs/String ``data`` as it is, any other type as
    one JSON line. The type and the QoS are the publishers'; while no publisher is known
    the subscription is a String one, replaced once a publisher of another type appears."""
    from std_msgs.msg import String

    from .common import jsonable

    with _Ros() as ros:
        node = _node("iabc_echo")
        try:
            wait = min(args.timeout, 5.0) if args.timeout > 0 else 5.0
            got: list[str] = []
            want = 1 if args.once else (args.count or 0)
            current: dict = {"type": None, "sub": None}

            def subscribe(type_name: str, qos: Any) -> int:
                try:
                    cls = _msg_class(type_name)
                except (ImportError, AttributeError, ValueError):
                    print(f"iabc: error: {args.topic} has type {type_name}, which this Python "
                          "cannot import", file=sys.stderr)
                    return 2

                def cb(msg: Any) -> None:
                    text = msg.data if cls is String else json.dumps(
                        jsonable(message_to_dict(msg)), allow_nan=False)
                    if args.match and args.match not in text:
                        return
                    got.append(text)
                    print(text, flush=True)

                if current["sub"] is not None:
                    node.destroy_subscription(current["sub"])
                current.update(type=type_name, sub=node.create_subscription(
                    cls, args.topic, cb, qos))
                return 0

            qos = _matching_qos(node, args.topic, wait, ros.stop)
            rc = subscribe(_topic_type(node, args.topic) or "std_msgs/msg/String", qos)
            if rc:
                return rc

            def done() -> bool:
                if want and len(got) >= want:
                    return True
                if current["type"] == "std_msgs/msg/String" and not got:
                    found = _topic_type(node, args.topic)  # a publisher seen only now
                    if found and found != current["type"]:
                        subscribe(found, _matching_qos(node, args.topic, wait, ros.stop))
                return False

            _spin_until(node, done, args.timeout, ros.stop)
            if want and len(got) < want:
                print(f"iabc echo: {len(got)} of {want} message(s) on {args.topic} within "
                      f"{args.timeout:g} s", file=sys.stderr)
                return EXIT_TIMEOUT
            if not got and not ros.stop.is_set():
                return EXIT_TIMEOUT
            return 0
        finally:
            node.destroy_node()


def cmd_status(args: argparse.Namespace, progress: Any = None) -> int:
    """One status message of a node (pretty JSON)."""
    from std_msgs.msg import String

    name = args.node.strip("/")
    topic = f"/{name}/status"
    with _Ros() as ros:
        node = _node("iabc_status")
        try:
            got: list[str] = []
            node.create_subscription(String, topic, lambda m: got.append(m.data), 10)
            _spin_until(node, lambda: bool(got), args.timeout, ros.stop)
            if not got:
                print(f"iabc status: nothing on {topic} within {args.timeout:g} s (is the node "
                      "running, in this ROS_DOMAIN_ID?)", file=sys.stderr)
                return EXIT_TIMEOUT
            try:
                print(json.dumps(json.loads(got[0]), indent=2))
            except ValueError:
                print(got[0])
            return 0
        finally:
            node.destroy_node()
