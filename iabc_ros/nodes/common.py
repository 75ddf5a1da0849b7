"""rclpy helpers shared by the nodes and the ``iabc`` ROS subcommands.

* :func:`run_node` — init, spin a MultiThreadedExecutor in a thread, wait for SIGINT /
  SIGTERM, then shut down in the order that keeps rclpy from aborting (exit 0);
* parameter declaration with descriptions (:class:`ParamSpec`) and validation helpers;
* message helpers (stamps, JSON String, diagnostics, XYZ clouds).
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

__all__ = [
    "ParamSpec",
    "declare_params",
    "declare_settings",
    "changed_parameters",
    "check_subscriptions",
    "param_values",
    "run_node",
    "ros_context",
    "json_string",
    "stamp_msg",
    "xyz_cloud_msg",
    "diagnostic_status",
    "jsonable",
]


# --------------------------------------------------------------------------- parameters


@dataclass
class ParamSpec:
    """One declared parameter: name, default, description (SI units), constraints text."""

    name: str
    default: Any
    description: str
    constraints: str = ""
    read_only: bool = False
    type_: str | None = None  # 'double', 'integer', 'string', 'bool', 'double_array', 'string_array'
    dynamic: bool = False     # dynamic typing (e.g. an optional array whose default is [])


def _ptype(spec: ParamSpec):
    from rcl_interfaces.msg import ParameterType

    t = spec.type_
    if t is None:
        d = spec.default
        if isinstance(d, bool):
            t = "bool"
        elif isinstance(d, int):
            t = "integer"
        elif isinstance(d, float):
            t = "double"
        elif isinstance(d, str):
            t = "string"
        elif isinstance(d, (list, tuple)) and d and isinstance(d[0], str):
            t = "string_array"
        else:
            t = "double_array"
    return {
        "bool": ParameterType.PARAMETER_BOOL,
        "integer": ParameterType.PARAMETER_INTEGER,
        "double": ParameterType.PARAMETER_DOUBLE,
        "string": ParameterType.PARAMETER_STRING,
        "double_array": ParameterType.PARAMETER_DOUBLE_ARRAY,
        "string_array": ParameterType.PARAMETER_STRING_ARRAY,
    }[t]


def declare_params(node: Any, specs: Sequence[ParamSpec]) -> None:
    """Declare every parameter with a ParameterDescriptor (description + constraints)."""
    from rcl_interfaces.msg import ParameterDescriptor

    for s in specs:
        if s.dynamic:
            desc = ParameterDescriptor(name=s.name, description=s.description,
                                       additional_constraints=s.constraints,
                                       read_only=s.read_only, dynamic_typing=True)
        else:
            desc = ParameterDescriptor(name=s.name, type=_ptype(s), description=s.description,
                                       additional_constraints=s.constraints,
                                       read_only=s.read_only)
        default = list(s.default) if isinstance(s.default, tuple) else s.default
        node.declare_parameter(s.name, default, desc)


def declare_settings(node: Any, specs: Sequence[Any], check: Callable[..., str | None],
                     node_name: str) -> dict[str, Any]:
    """Declare the node's parameters (the settings schema's options), read them, and refuse
    to start on a bad value: ValueError with the reason (the node does not come up)."""
    declare_params(node, specs)
    values = param_values(node, specs)
    for name, value in values.items():
        reason = check(name, value, startup=True)
        if reason:
            raise ValueError(f"{node_name}: bad parameter: {reason}")
    return values


def changed_parameters(params: Sequence[Any], known: dict[str, Any],
                       check: Callable[[str, Any], str | None]) -> tuple[dict[str, Any], str | None]:
    """The values of an ``on_set_parameters`` call that concern the node (``known``), as
    python values (arrays as lists), and the reason to refuse them (None = accept)."""
    new = {}
    for prm in params:
        if prm.name not in known:
            continue
        v = prm.value
        if hasattr(v, "tolist"):
            v = v.tolist()
        if isinstance(v, tuple):
            v = list(v)
        reason = check(prm.name, v)
        if reason:
            return {}, reason
        new[prm.name] = v
    return new, None


def check_subscriptions(node: Any, subs: Sequence[Any]) -> None:
    """Adapt the input subscriptions to the publishers on their topics (a timer calls it)."""
    for s in subs:
        try:
            s.check()
        except Exception as exc:  # noqa: BLE001 - graph queries during shutdown
            node.get_logger().debug(f"qos check failed: {exc}")


def param_values(node: Any, specs: Sequence[ParamSpec]) -> dict[str, Any]:
    """{name: python value} of the declared parameters (arrays as lists)."""
    out = {}
    for s in specs:
        v = node.get_parameter(s.name).value
        if isinstance(v, (tuple, list)) or hasattr(v, "tolist"):
            v = list(v.tolist() if hasattr(v, "tolist") else v)
        out[s.name] = v
    return out


def is_finite(x: Any) -> bool:
    try:
        return math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def safe_callback(func: Callable) -> Callable:
    """A subscription / timer callback that logs an exception instead of letting it stop
    the executor (which would take the whole node down)."""
    import functools

    @functools.wraps(func)
    def wrapper(self: Any, *args: Any) -> Any:
        try:
            return func(self, *args)
        except Exception as exc:  # noqa: BLE001
            self.get_logger().error(f"{func.__name__}: {type(exc).__name__}: {exc}",
                                    throttle_duration_sec=5.0)
            return None

    return wrapper


def safe_service(func: Callable) -> Callable:
    """A service callback whose exception becomes success=false with the reason."""
    import functools

    @functools.wraps(func)
    def wrapper(self: Any, request: Any, response: Any) -> Any:
        try:
            return func(self, request, response)
        except Exception as exc:  # noqa: BLE001
            self.get_logger().error(f"{func.__name__}: {type(exc).__name__}: {exc}")
            response.success = False
            response.message = f"internal error: {type(exc).__name__}: {exc}"
            return response

    return wrapper


# --------------------------------------------------------------------------- messages


def jsonable(obj: Any) -> Any:
    """numpy / dataclass / Path values → plain JSON types (NaN → None)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if hasattr(obj, "__dataclass_fields__"):
        from dataclasses import asdict

        return jsonable(asdict(obj))
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    return str(obj)


def json_string(data: dict) -> Any:
    from std_msgs.msg import String

    return String(data=json.dumps(jsonable(data), sort_keys=False, allow_nan=False))


def stamp_msg(stamp_ns: int) -> Any:
    from builtin_interfaces.msg import Time

    from ..io.cloud import ns_to_stamp

    sec, nsec = ns_to_stamp(int(stamp_ns))
    return Time(sec=sec, nanosec=nsec)


_FIELDS_CACHE: list = []


def xyz_cloud_msg(stamp_ns: int, frame_id: str, height: int, width: int,
                  xyz_m: np.ndarray) -> Any:
    """A sensor_msgs/PointCloud2 in the /iabc/points layout (x, y, z float32 metres)."""
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    from ..io.cloud import build_cloud_fields_xyz32, xyz_cloud_kwargs

    if not _FIELDS_CACHE:
        _FIELDS_CACHE.extend(build_cloud_fields_xyz32(PointField))
    return PointCloud2(header=Header(stamp=stamp_msg(stamp_ns), frame_id=frame_id),
                       fields=list(_FIELDS_CACHE), **xyz_cloud_kwargs(height, width, xyz_m))


def diagnostic_status(name: str, level: str, message: str, values: dict,
                      hardware_id: str = "") -> Any:
    """DiagnosticStatus with level 'ok' | 'warn' | 'error' | 'stale' and flat key values."""
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    lv = {"ok": DiagnosticStatus.OK, "warn": DiagnosticStatus.WARN,
          "error": DiagnosticStatus.ERROR, "stale": DiagnosticStatus.STALE}[level]
    kv = []

    def flat(prefix: str, v: Any) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                flat(f"{prefix}.{k}" if prefix else str(k), x)
        else:
            kv.append(KeyValue(key=prefix, value=json.dumps(jsonable(v))
                               if not isinstance(v, str) else v))

    flat("", values)
    return DiagnosticStatus(level=lv, name=name, message=message, hardware_id=hardware_id,
                            values=kv)


# --------------------------------------------------------------------------- running


class ros_context:
    """``with ros_context(args) as stop:`` — rclpy.init without rclpy's signal handlers;
    SIGINT / SIGTERM set the ``stop`` event; rclpy.try_shutdown() at exit."""

    def __init__(self, args: Sequence[str] | None = None) -> None:
        self.args = list(args) if args is not None else None
        self.stop = threading.Event()
        self._old: dict[int, Any] = {}

    def __enter__(self) -> threading.Event:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        rclpy.init(args=self.args, signal_handler_options=SignalHandlerOptions.NO)
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._on_signal)
        return self.stop

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.stop.set()

    def __exit__(self, *exc: Any) -> None:
        import rclpy

        rclpy.try_shutdown()
        for sig, old in self._old.items():
            signal.signal(sig, old)


def spin_in_thread(executor: Any) -> threading.Thread:
    """Spin ``executor`` in a daemon thread until it is shut down."""
    from rclpy.executors import ExternalShutdownException

    def spin() -> None:
        try:
            executor.spin()
        except ExternalShutdownException:
            pass
        except Exception as exc:  # noqa: BLE001 - reported, the main thread shuts down
            print(f"executor stopped: {type(exc).__name__}: {exc}", file=sys.stderr)

    t = threading.Thread(target=spin, name="ros-spin", daemon=True)
    t.start()
    return t


def run_node(factory: Callable[[], Any], args: Sequence[str] | None = None,
             num_threads: int = 3) -> int:
    """Create the node, spin it until SIGINT / SIGTERM, shut down cleanly; exit status.

    Order: node.close() (stops its worker threads), executor.shutdown(), spin thread
    joined, node.destroy_node(), rclpy.try_shutdown() — a different order makes rclpy
    abort at interpreter exit (status 134).
    """
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor

    if args is None:
        args = sys.argv
    kind = os.environ.get("IABC_EXECUTOR", "multi")
    with ros_context(args) as stop:
        try:
            node = factory()
        except Exception as exc:  # noqa: BLE001 - bad parameters etc.: one line, exit 2
            print(f"[FATAL] {exc}", file=sys.stderr)
            return 2
        if kind == "single":
            executor = SingleThreadedExecutor()
        elif kind == "events":
            from rclpy.experimental import EventsExecutor

            executor = EventsExecutor()
        else:
            executor = MultiThreadedExecutor(num_threads=num_threads)
        executor.add_node(node)
        thread = spin_in_thread(executor)
        status = 0
        try:
            while not stop.wait(0.2):
                if not thread.is_alive():
                    print("[FATAL] the executor stopped unexpectedly", file=sys.stderr)
                    status = 1
                    break
        finally:
            close = getattr(node, "close", None)
            if close is not None:
                try:
                    close()
                except Exception as exc:  # noqa: BLE001
                    print(f"error while closing: {exc}", file=sys.stderr)
            executor.shutdown(timeout_sec=5.0)
            thread.join(timeout=10.0)
            node.destroy_node()
    return status
