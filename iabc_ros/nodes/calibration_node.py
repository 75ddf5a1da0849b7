"""The calibration node ``iabc_calibration`` (executable ``calibration_node``).

Buffers sphere-scan data between ``~/start_capture`` and ``~/stop_capture`` and runs IABC
on it in a worker thread (``~/calibrate``), exactly as ``iabc calibrate`` does on a bag:
the raw profiles and encoder samples are kept as they arrive
(:class:`iabc_ros.live.stream.CaptureBuffer`) and synchronised at calibrate time by
:func:`iabc_ros.app.pipeline.synchronise`, so the same data gives the same numbers, and
``~/save_capture`` writes the buffer as a rosbag2 that ``iabc calibrate`` re-solves to the
same result.

Topics (``~`` = ``/iabc_calibration``)
    in   ``profile_topic`` (sensor_msgs/PointCloud2), ``encoder_topic`` (sensor_msgs/JointState)
    out  ``~/status`` (std_msgs/String JSON, 1 Hz and on change), ``/diagnostics``,
         ``~/result`` (std_msgs/String JSON, transient local), ``~/sphere_marker``
         (visualization_msgs/Marker SPHERE, transient local), ``~/capture_cloud``
         (sensor_msgs/PointCloud2 in ``workpiece_frame``, transient local)
Services (std_srvs/Trigger)
    ``~/start_capture``, ``~/stop_capture``, ``~/clear``, ``~/calibrate``, ``~/cancel``,
    ``~/save_capture``

Capture spool: while capturing, every buffered profile and encoder sample is appended to
``<spool_dir>/<node name>.spool`` (default ``spool_dir`` = ``<output_dir>/spool``; see
:mod:`iabc_ros.io.spool`). A node that was killed finds its capture there when it starts
again (not capturing; ``~/status`` ``spool.recovered`` says what was recovered); a torn
last record is dropped. The spool is emptied by ``~/clear`` and after a successful
calibration (what was captured while the job ran is kept); ``spool:=false`` turns it off.

Output directory: every calibration is written to ``<output_dir>/calibration_<UTC time>``
(``save_outcome``), and the symlink ``<output_dir>/latest`` is switched to it atomically,
so a compensation node with ``calibration:=<output_dir>/latest`` picks it up on
``~/reload``. ``~/save_capture`` writes ``<output_dir>/capture_<UTC time>`` (rosbag2).
``output_dir`` defaults to ``$ROS_HOME/iabc`` (``~/.ros/iabc``).
"""

from __future__ import annotations

import os
import sys
import threading
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rcl_interfaces.msg import SetParametersResult

from ..core.errors import CalibrationError, Cancelled, CloudError, IabcError, SyncError
from ..io.joints import AxisError, AxisMapper
from ..live.capture import CaptureBuffer
from ..io.cdr import decode_joint_state_cdr
from ..io.cloud import parse_profile
from ..io.cdr import decode_pointcloud2
from .common import (
    ParamSpec,
    safe_callback,
    safe_service,
    declare_params,
    diagnostic_status,
    is_finite,
    json_string,
    param_values,
    run_node,
    xyz_cloud_msg,
)
from .qos import RELIABILITY_CHOICES, AdaptiveSubscription, DirectReader, latched_qos, status_qos

__all__ = ["CalibrationNode", "main", "PARAMS", "validate_parameter", "default_output_dir"]

NODE_NAME = "iabc_calibration"
PRESETS = ("fast", "paper")


def default_output_dir() -> str:
    ros_home = os.environ.get("ROS_HOME") or os.path.join(os.path.expanduser("~"), ".ros")
    return os.path.join(ros_home, "iabc")


PARAMS = [
    ParamSpec("profile_topic", "/lds/profile",
              "sensor_msgs/PointCloud2 laser profiles in the sensor frame (x, z in metres)",
              read_only=True),
    ParamSpec("encoder_topic", "/axes/joint_states",
              "sensor_msgs/JointState axis positions (metres)", read_only=True),
    ParamSpec("axis_names", ["x", "y", "z"],
              "joint names of the X, Y, Z axes in the JointState", "3 different names"),
    ParamSpec("profile_time_offset", 0.0,
              "seconds added to every profile stamp for the pose lookup (drivers that stamp "
              "on receipt)", "finite, |offset| <= 10 s"),
    ParamSpec("estimate_time_offset", False,
              "also solve the constant profile-stamp offset (s) in the calibration, starting "
              "from profile_time_offset; the result is stored as the calibration's time_offset_s"),
    ParamSpec("max_encoder_gap", 0.02,
              "largest gap (s) between the two encoder samples bracketing a profile; "
              "profiles across a longer gap are dropped and counted", "> 0"),
    ParamSpec("sphere_radius", 0.0,
              "calibration sphere radius in metres (e.g. 0.0099969); 0 = not set, "
              "~/calibrate refuses until it is set", "0 < r <= 1 m"),
    ParamSpec("sphere_center", [0.0, 0.0, 0.0],
              "calibration sphere centre in the workpiece frame, metres [x, y, z]",
              "3 finite values"),
    ParamSpec("emitter_z", 0.080,
              "z of the virtual emission point of the laser fan in the sensor frame, metres "
              "(LJ-V7060: 0.080)", "> 0, <= 1 m"),
    ParamSpec("output_dir", "",
              "where calibrations (calibration_<time>/, latest -> newest) and saved captures "
              "(capture_<time>/) go; empty = $ROS_HOME/iabc (~/.ros/iabc)"),
    ParamSpec("preset", "fast", "AutoML candidates: fast or paper (the 108 candidates)",
              "fast | paper"),
    ParamSpec("max_points", 250_000, "random subsample used for training", ">= 1000"),
    ParamSpec("cv_folds", 3, "cross-validation folds", ">= 2"),
    ParamSpec("max_iterations", 5, "IABC iterations at most", ">= 0"),
    ParamSpec("seed", 0, "random seed (same seed, same data -> same numbers)", ">= 0"),
    ParamSpec("workers", 1, "parallel AutoML workers (-1 = all cores)", ">= 1 or -1"),
    ParamSpec("dask_scheduler", "",
              "optional Dask scheduler address (e.g. tcp://host:8786) for the AutoML; "
              "empty = local"),
    ParamSpec("residual", "tls", "Kernel 1 residual: tls or lls", "tls | lls"),
    ParamSpec("loss", "linear", "Kernel 1 loss: linear or huber", "linear | huber"),
    ParamSpec("method", "trf", "Kernel 1 solver: trf or lm", "trf | lm"),
    ParamSpec("workpiece_frame", "workpiece",
              "frame of the sphere marker and the capture cloud"),
    ParamSpec("preview_hand_eye", [],
              "optional [tx, ty, tz (m), a, b, c (rad)] tool_T_lds guess: at stop_capture "
              "the buffer is shown (marker + cloud) with it before any calibration",
              "empty or 6 finite values", dynamic=True),
    ParamSpec("capture_cloud_max_points", 200_000,
              "at most this many points on ~/capture_cloud (random subsample)", ">= 0"),
    ParamSpec("max_capture_points", 50_000_000,
              "buffer limit (valid points); further profiles are dropped and counted", ">= 1"),
    ParamSpec("capture_storage", "sqlite3", "rosbag2 storage of ~/save_capture",
              "sqlite3 | mcap"),
    ParamSpec("qos_reliability", "auto",
              "input QoS: auto (RELIABLE, BEST_EFFORT while a best-effort publisher is on "
              "the topic), reliable, best_effort", "auto | reliable | best_effort",
              read_only=True),
    ParamSpec("qos_depth", 10_000, "input queue depth (messages)", ">= 10", read_only=True),
    ParamSpec("status_rate", 1.0, "~/status and /diagnostics rate (Hz)", "> 0",
              read_only=True),
    ParamSpec("spool", True,
              "spool the capture to disk as it is buffered (recovered after a crash)",
              read_only=True),
    ParamSpec("spool_dir", "",
              "directory of the capture spool <node name>.spool; empty = <output_dir>/spool",
              read_only=True),
]

_CHOICES = {"preset": PRESETS, "residual": ("tls", "lls"), "loss": ("linear", "huber"),
            "method": ("trf", "lm"), "qos_reliability": RELIABILITY_CHOICES,
            "capture_storage": ("sqlite3", "mcap")}
_POSITIVE_INT = {"max_points": 1000, "cv_folds": 2, "max_iterations": 0, "seed": 0,
                 "workers": 1, "capture_cloud_max_points": 0, "max_capture_points": 1,
                 "qos_depth": 10}


def validate_parameter(name: str, value: Any, *, startup: bool = False) -> str | None:
    """None if ``value`` is acceptable for ``name``, else the reason (SI units)."""
    if name in _CHOICES:
        if value not in _CHOICES[name]:
            return f"{name} must be one of {', '.join(_CHOICES[name])}, got {value!r}"
    elif name == "workers" and value == -1:
        return None
    elif name in _POSITIVE_INT:
        if isinstance(value, bool) or not isinstance(value, int) or value < _POSITIVE_INT[name]:
            return f"{name} must be an integer >= {_POSITIVE_INT[name]}, got {value!r}"
    elif name == "sphere_radius":
        if not is_finite(value):
            return f"sphere_radius must be a finite number of metres, got {value!r}"
        if startup and value == 0.0:
            return None  # not set yet
        if not 0.0 < value <= 1.0:
            return (f"sphere_radius must be > 0 and <= 1 m (it is in metres, e.g. 0.0099969), "
                    f"got {value!r}")
    elif name == "emitter_z":
        if not is_finite(value) or not 0.0 < value <= 1.0:
            return f"emitter_z must be > 0 and <= 1 m, got {value!r}"
    elif name == "sphere_center":
        if len(value) != 3 or not all(is_finite(v) for v in value):
            return f"sphere_center must be 3 finite numbers (metres), got {list(value)!r}"
        if max(abs(float(v)) for v in value) > 100.0:
            return "sphere_center must be in metres (|value| <= 100)"
    elif name == "axis_names":
        try:
            AxisMapper(list(value))
        except AxisError as exc:
            return str(exc)
    elif name == "profile_time_offset":
        if not is_finite(value) or abs(value) > 10.0:
            return f"profile_time_offset must be finite and within ±10 s, got {value!r}"
    elif name == "max_encoder_gap":
        if not is_finite(value) or not value > 0.0:
            return f"max_encoder_gap must be > 0 s, got {value!r}"
    elif name == "status_rate":
        if not is_finite(value) or not value > 0.0:
            return f"status_rate must be > 0 Hz, got {value!r}"
    elif name == "preview_hand_eye":
        v = list(value) if value is not None else []
        if len(v) not in (0, 6) or not all(is_finite(x) for x in v):
            return "preview_hand_eye must be empty or [tx, ty, tz (m), a, b, c (rad)]"
    elif name in ("output_dir", "dask_scheduler", "workpiece_frame", "profile_topic",
                  "encoder_topic", "spool_dir"):
        if not isinstance(value, str):
            return f"{name} must be a string"
        if name == "workpiece_frame" and not value:
            return "workpiece_frame must not be empty"
    return None


def _utc_stamp() -> str:
    return datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S_%fZ")


def _hand_eye_from_si(v: list[float]):
    from ..core.types import HandEye

    return HandEye(np.array(v[:3], dtype=float) * 1000.0, np.array(v[3:6], dtype=float))


class CalibrationNode(Node):
    """See the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        declare_params(self, PARAMS)
        self.p = param_values(self, PARAMS)
        for name, value in self.p.items():
            reason = validate_parameter(name, value, startup=True)
            if reason:
                raise ValueError(f"{NODE_NAME}: bad parameter: {reason}")
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._lock = threading.RLock()
        self.capture = CaptureBuffer(self.p["axis_names"],
                                     max_points=self.p["max_capture_points"])
        self._received = {"profiles": 0, "encoder_samples": 0, "profiles_ignored": 0}
        self._state = "idle"  # last job outcome when no job runs: idle|done|failed|cancelled
        self._job: threading.Thread | None = None
        self._running = False
        self._cancel = threading.Event()
        self._progress = {"fraction": 0.0, "stage": "", "message": ""}
        self._last_error: str | None = None
        self._last_output: str | None = None
        self._last_result: dict | None = None
        self._capture_bag: str | None = None
        self._sync_cache: tuple | None = None
        self._sphere_fit: dict | None = None
        self._closing = False
        self._last_status_pub = 0.0
        self._job_started = 0.0
        self._job_frozen: tuple[int, int, int] | None = None  # generation, profiles, encoders
        self._spool_recovered: dict | None = None
        self._spool_error: str | None = None
        self._open_spool()

        self._srv_group = MutuallyExclusiveCallbackGroup()
        self._timer_group = MutuallyExclusiveCallbackGroup()

        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState, PointCloud2
        from std_msgs.msg import String
        from std_srvs.srv import Trigger
        from visualization_msgs.msg import Marker

        self._pub_status = self.create_publisher(String, "~/status", status_qos())
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", status_qos())
        self._pub_result = self.create_publisher(String, "~/result", latched_qos())
        self._pub_marker = self.create_publisher(Marker, "~/sphere_marker", latched_qos())
        self._pub_cloud = self.create_publisher(PointCloud2, "~/capture_cloud", latched_qos())

        # inputs are taken by their own thread, not the executor (see DirectReader)
        self._reader = DirectReader(self)
        self._subs = [
            AdaptiveSubscription(self, PointCloud2, self.p["profile_topic"], self._on_profile,
                                 self.p["qos_reliability"], self.p["qos_depth"],
                                 reader=self._reader, raw=True),
            AdaptiveSubscription(self, JointState, self.p["encoder_topic"], self._on_encoder,
                                 self.p["qos_reliability"], self.p["qos_depth"],
                                 reader=self._reader, raw=True),
        ]
        self._reader.start()
        for name, cb in (("start_capture", self._srv_start), ("stop_capture", self._srv_stop),
                         ("clear", self._srv_clear), ("calibrate", self._srv_calibrate),
                         ("cancel", self._srv_cancel), ("save_capture", self._srv_save)):
            self.create_service(Trigger, f"~/{name}", cb, callback_group=self._srv_group)
        self.create_timer(1.0 / float(self.p["status_rate"]), self._on_timer,
                          callback_group=self._timer_group)
        self.create_timer(1.0, self._check_qos, callback_group=self._timer_group)
        self.get_logger().info(
            f"ready: profiles on {self.p['profile_topic']}, encoders on "
            f"{self.p['encoder_topic']} (axes {', '.join(self.p['axis_names'])}), output in "
            f"{self.output_dir}, capture spool "
            f"{self.capture.spool.path if self.capture.spool is not None else 'off'}")
        self.publish_status(force=True)

    # ------------------------------------------------------------------ spool
    @property
    def spool_path(self) -> Path:
        """The spool in use (fixed at start-up), else where it would be."""
        sp = getattr(getattr(self, "capture", None), "spool", None)
        if sp is not None:
            return sp.path
        d = self.p["spool_dir"] or str(self.output_dir / "spool")
        name = self.get_fully_qualified_name().strip("/").replace("/", "__") or NODE_NAME
        return Path(os.path.expanduser(d)) / f"{name}.spool"

    def _open_spool(self) -> None:
        """Recover a capture left in the spool by a previous run, then append to it."""
        from ..io.spool import CaptureSpool, SpoolError, read_spool

        if not self.p["spool"]:
            return
        path = self.spool_path
        log = self.get_logger()
        contents = None
        if path.exists():
            try:
                contents = read_spool(path)
            except (SpoolError, OSError) as exc:
                bad = path.with_name(f"{path.name}.unreadable-{_utc_stamp()}")
                try:
                    os.replace(path, bad)
                    log.error(f"capture spool not readable ({exc}); kept as {bad}")
                except OSError:
                    log.error(f"capture spool not readable ({exc})")
        if contents is not None and not contents.empty:
            self.capture.restore(contents.profiles, contents.encoders,
                                 max(contents.segments, 1))
            self._spool_recovered = contents.summary()
            msg = (f"recovered the capture from {path}: {len(contents.profiles)} profiles, "
                   f"{contents.n_points} points, {len(contents.encoders)} encoder samples"
                   + (" (the node stopped while capturing)" if contents.capturing else ""))
            if contents.dropped_bytes:
                msg += (f"; {contents.dropped_bytes} bytes after the last complete record "
                        f"dropped ({contents.problem})")
            if contents.header.get("axis_names") not in (None, list(self.p["axis_names"])):
                msg += f"; spooled with axis_names {contents.header['axis_names']}"
            log.warning(msg)
        spool = CaptureSpool(path, {"node": self.get_fully_qualified_name(),
                                    "axis_names": list(self.p["axis_names"]),
                                    "profile_topic": self.p["profile_topic"],
                                    "encoder_topic": self.p["encoder_topic"]})
        try:
            if contents is not None and contents.good_bytes:
                spool.open(keep_bytes=contents.good_bytes, records=contents.records)
            else:
                spool.open()
        except SpoolError as exc:
            self._spool_error = str(exc)
            log.error(f"{exc}; capturing without a spool")
            return
        self.capture.spool = spool

    def _spool_status(self) -> dict:
        sp = self.capture.spool
        st = sp.status() if sp is not None else {"path": None, "active": False,
                                                  "error": self._spool_error}
        if not self.p["spool"]:
            st["error"] = "disabled (spool:=false)"
        st["recovered"] = self._spool_recovered
        return st

    # ------------------------------------------------------------------ parameters
    @property
    def output_dir(self) -> Path:
        d = self.p["output_dir"] or default_output_dir()
        return Path(os.path.expanduser(d))

    def _on_set_parameters(self, params: list) -> SetParametersResult:
        new = {}
        for prm in params:
            v = prm.value
            if hasattr(v, "tolist"):
                v = v.tolist()
            if isinstance(v, tuple):
                v = list(v)
            if prm.name not in self.p:
                continue
            reason = validate_parameter(prm.name, v)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            new[prm.name] = v
        with self._lock:
            if "axis_names" in new:
                self.capture.set_axis_names(new["axis_names"])
            if "max_capture_points" in new:
                self.capture.max_points = int(new["max_capture_points"])
            self.p.update(new)
            self._sync_cache = None
        return SetParametersResult(successful=True)

    @safe_callback
    def _check_qos(self) -> None:
        if self._closing:
            return
        for s in self._subs:
            try:
                s.check()
            except Exception as exc:  # noqa: BLE001 - graph queries during shutdown
                self.get_logger().debug(f"qos check failed: {exc}")

    # ------------------------------------------------------------------ data
    @safe_callback
    def _on_profile(self, raw: bytes) -> None:
        try:
            prof = parse_profile(decode_pointcloud2(raw), allow_empty=False)
        except (CloudError, ValueError, TypeError) as exc:
            with self._lock:
                self._received["profiles"] += 1
                self.capture.reject_profile(f"malformed PointCloud2 refused: {exc}")
            self.get_logger().warning(f"malformed PointCloud2 refused: {exc}",
                                      throttle_duration_sec=5.0)
            return
        with self._lock:
            self._received["profiles"] += 1
            if not self.capture.add_profile(prof) and not self.capture.capturing:
                self._received["profiles_ignored"] += 1

    @safe_callback
    def _on_encoder(self, raw: bytes) -> None:
        try:
            js = decode_joint_state_cdr(raw)
        except IabcError as exc:
            with self._lock:
                self._received["encoder_samples"] += 1
                self.capture.counts["encoders_rejected"] += 1
                self.capture.last_error = f"malformed JointState refused: {exc}"
            return
        with self._lock:
            self._received["encoder_samples"] += 1
            st = self.capture.add_encoder(js.stamp_ns, js.name, js.position,
                                          self.p["profile_time_offset"])
        if st in ("rejected", "backwards", "conflict"):
            self.get_logger().warning(f"encoder sample refused: {self.capture.last_error}",
                                      throttle_duration_sec=5.0)

    # ------------------------------------------------------------------ state
    def _job_running(self) -> bool:
        """True from ~/calibrate until the result is published (the visual check that
        follows in the same thread does not count)."""
        return self._running and self._job is not None and self._job.is_alive()

    def state(self) -> str:
        if self._job_running():
            return "calibrating"
        if self.capture.capturing:
            return "capturing"
        return self._state

    def _sync_counts(self) -> dict:
        """Synchronisation counts of the buffer (cached until it changes)."""
        from ..core.sync import tool_positions

        key = (self.capture.profiles.n_profiles, len(self.capture.encoders),
               self.p["profile_time_offset"], self.p["max_encoder_gap"])
        if self._sync_cache is not None and (
                self._sync_cache[0] == key
                or (self.capture.capturing and time.monotonic() - self._sync_cache[2] < 2.0)):
            return self._sync_cache[1]  # unchanged, or recomputed < 2 s ago while capturing
        out = {"profiles_synchronised": 0, "points_synchronised": 0, "outside": 0, "gap": 0}
        n_prof = key[0]
        if n_prof and key[1]:
            stamps = self.capture.profiles.stamps()
            enc = self.capture.encoders
            from ..core.types import EncoderTrack

            track = EncoderTrack(enc.stamps(), enc.positions_m())
            try:
                r = tool_positions(stamps, track, offset_s=key[2], max_gap_s=key[3])
                counts = np.array(self.capture.profiles._count, dtype=np.int64)
                out = {"profiles_synchronised": r.n_ok,
                       "points_synchronised": int(counts[r.ok].sum()),
                       "outside": r.n_outside, "gap": r.n_gap}
            except IabcError:
                pass
        elif n_prof:
            out["outside"] = n_prof
        self._sync_cache = (key, out, time.monotonic())
        return out

    def status(self) -> dict:
        with self._lock:
            cap = self.capture.status()
            sync = self._sync_counts()
            st = {
                "node": self.get_fully_qualified_name(),
                "state": self.state(),
                "capturing": cap["capturing"],
                "job_running": self._job_running(),
                "profiles": cap["profiles"],
                "points": cap["points"],
                "points_synchronised": sync["points_synchronised"],
                "profiles_synchronised": sync["profiles_synchronised"],
                "encoder_samples": cap["encoder_samples"],
                "empty_profiles": cap["empty_profiles"],
                "invalid_points": cap["invalid_points"],
                "segments": cap["segments"],
                "coverage": cap["coverage"],
                "drops": {"outside": sync["outside"], "gap": sync["gap"],
                          "profiles_buffer_full": cap["rejected"]["profiles_full"],
                          "profiles_malformed": cap["rejected"]["profiles_rejected"],
                          "encoders_rejected": cap["rejected"]["encoders_rejected"],
                          "encoders_nonfinite": cap["rejected"]["encoders_nonfinite"],
                          "encoders_duplicate": cap["rejected"]["encoders_duplicate"]},
                "received": dict(self._received),
                "progress": dict(self._progress),
                "last_error": self._last_error or self.capture.last_error,
                "output_dir": self._last_output,
                "capture_bag": self._capture_bag,
                "sphere_fit": self._sphere_fit,
                "elapsed_s": (round(time.monotonic() - self._job_started, 3)
                              if self._job_running() else None),
                "qos": [s.describe() for s in self._subs],
                "sphere_radius_m": self.p["sphere_radius"] or None,
                "spool": self._spool_status(),
            }
        return st

    def publish_status(self, force: bool = False) -> None:
        if self._closing:
            return
        now = time.monotonic()
        if not force and now - self._last_status_pub < 0.2:
            return
        self._last_status_pub = now
        st = self.status()
        try:
            self._pub_status.publish(json_string(st))
            self._pub_diag.publish(self._diagnostics(st))
        except Exception as exc:  # noqa: BLE001 - publishing while shutting down
            self.get_logger().debug(f"status not published: {exc}")

    def _diagnostics(self, st: dict) -> Any:
        from diagnostic_msgs.msg import DiagnosticArray

        level = "ok"
        msg = st["state"]
        drops = st["drops"]
        if st["state"] == "failed":
            level, msg = "error", f"failed: {st['last_error']}"
        elif any(drops[k] for k in ("profiles_buffer_full", "profiles_malformed",
                                    "encoders_rejected")):
            level, msg = "warn", f"{st['state']}: messages refused (see drops)"
        elif st["spool"]["error"] and self.p["spool"]:
            level, msg = "warn", f"{st['state']}: {st['spool']['error']}"
        elif any(not q["reliability"] == "reliable" for q in st["qos"]):
            level, msg = "warn", f"{st['state']}: best-effort input (may lose messages)"
        if st["state"] == "calibrating":
            msg = (f"calibrating {100 * st['progress']['fraction']:.0f} % "
                   f"{st['progress']['stage']}")
        values = {k: st[k] for k in ("state", "profiles", "points", "points_synchronised",
                                     "encoder_samples", "drops", "progress", "last_error",
                                     "output_dir", "capture_bag")}
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [diagnostic_status(f"{NODE_NAME}: calibration", level, msg, values,
                                        hardware_id=self.p["profile_topic"])]
        return arr

    @safe_callback
    def _on_timer(self) -> None:
        sp = self.capture.spool
        if sp is not None:
            sp.sync()  # fsync at most every second (SIGKILL loses nothing written anyway)
        self.publish_status(force=True)

    # ------------------------------------------------------------------ services
    def _answer(self, response: Any, ok: bool, message: str) -> Any:
        response.success = bool(ok)
        response.message = message
        if ok:  # one call site per severity (rclpy refuses a changing severity)
            self.get_logger().info(message)
        else:
            self.get_logger().warning(message)
        self.publish_status(force=True)
        return response

    @safe_service
    def _srv_start(self, request: Any, response: Any) -> Any:
        with self._lock:
            if self.capture.capturing:
                return self._answer(response, True, "already capturing")
            self.capture.start()
            self._capture_bag = None
            n = self.capture.profiles.n_profiles
        return self._answer(response, True, "capture started" + (
            f" (appending to {n} buffered profiles; ~/clear empties the buffer)" if n else ""))

    @safe_service
    def _srv_stop(self, request: Any, response: Any) -> Any:
        with self._lock:
            if not self.capture.capturing:
                return self._answer(response, False, "not capturing")
            self.capture.stop()
            st = self.capture.status()
            preview = list(self.p["preview_hand_eye"] or [])
        if len(preview) == 6 and st["points"]:
            threading.Thread(target=self._preview, args=(preview,), daemon=True).start()
        return self._answer(response, True,
                            f"capture stopped: {st['profiles']} profiles, {st['points']} points, "
                            f"{st['encoder_samples']} encoder samples buffered")

    @safe_service
    def _srv_clear(self, request: Any, response: Any) -> Any:
        with self._lock:
            n = self.capture.profiles.n_profiles
            self.capture.clear()
            self._capture_bag = None
            self._sync_cache = None
            if not self._job_running() and self._state in ("done", "failed", "cancelled"):
                self._state = "idle"
            self._last_error = None
        return self._answer(response, True, f"buffer cleared ({n} profiles dropped)")

    @safe_service
    def _srv_cancel(self, request: Any, response: Any) -> Any:
        if not self._job_running():
            return self._answer(response, False, "no calibration is running")
        self._cancel.set()
        return self._answer(response, True, "cancelling the calibration")

    def _settings_reason(self) -> str | None:
        if not self.p["sphere_radius"]:
            return ("the sphere radius is not set: set the sphere_radius parameter (metres, "
                    "e.g. ros2 param set /iabc_calibration sphere_radius 0.0099969)")
        return None

    @safe_service
    def _srv_calibrate(self, request: Any, response: Any) -> Any:
        with self._lock:
            if self._job_running():
                return self._answer(response, False,
                                    "a calibration is already running (~/cancel stops it)")
            if self.capture.capturing:
                return self._answer(response, False,
                                    "capture is still running: call ~/stop_capture first")
            if self.capture.empty:
                return self._answer(response, False,
                                    "the buffer is empty: ~/start_capture, scan the sphere, "
                                    "~/stop_capture, then ~/calibrate")
            if self.capture.profiles.n_points == 0:
                return self._answer(response, False,
                                    "the buffered profiles contain no valid point")
            if len(self.capture.encoders) == 0:
                return self._answer(response, False,
                                    f"no encoder sample buffered (topic "
                                    f"{self.p['encoder_topic']}, axes "
                                    f"{', '.join(self.p['axis_names'])})")
            reason = self._settings_reason()
            if reason:
                return self._answer(response, False, reason)
            try:
                from ..app.calibrate import run_calibration
            except ImportError as exc:
                return self._answer(response, False, f"calibration is not available: {exc}")
            profiles, encoders = self.capture.frozen()
            params = dict(self.p)
            capture_bag = self._capture_bag
            self._job_frozen = (self.capture.generation, profiles.n_profiles, len(encoders))
            self._cancel = threading.Event()
            self._progress = {"fraction": 0.0, "stage": "starting", "message": ""}
            self._last_error = None
            self._sphere_fit = None
            self._job_started = time.monotonic()
            self._running = True
            self._job = threading.Thread(
                target=self._run_job, args=(profiles, encoders, params, self._cancel,
                                            capture_bag),
                name="iabc-calibration", daemon=True)
            self._job.start()
        return self._answer(response, True,
                            f"calibration started on {profiles.n_profiles} profiles, "
                            f"{profiles.n_points} points (progress on ~/status, result on "
                            "~/result)")

    @safe_service
    def _srv_save(self, request: Any, response: Any) -> Any:
        from ..io.bag import write_cell_bag

        with self._lock:
            if self.capture.empty:
                return self._answer(response, False, "the buffer is empty: nothing to save")
            profiles, encoders = self.capture.frozen()
            params = dict(self.p)
            capturing = self.capture.capturing
        try:
            scan = profiles.to_scan(topic=params["profile_topic"])
            track = encoders.to_track(topic=params["encoder_topic"])
            out = self.output_dir / f"capture_{_utc_stamp()}"
            write_cell_bag(out, scan, track, storage=params["capture_storage"],
                           profile_topic=params["profile_topic"],
                           encoder_topic=params["encoder_topic"],
                           axis_names=params["axis_names"], frame_id=scan.frame_id)
        except (IabcError, OSError) as exc:
            return self._answer(response, False, f"save_capture failed: {exc}")
        with self._lock:
            if not capturing:
                self._capture_bag = str(out)
        return self._answer(response, True, str(out))

    # ------------------------------------------------------------------ worker
    def _on_progress(self, stage: Any = "", fraction: Any = None, message: Any = "",
                     *args: Any) -> None:
        with self._lock:
            if fraction is not None and is_finite(fraction):
                self._progress["fraction"] = max(0.0, min(1.0, float(fraction)))
            self._progress["stage"] = str(stage)
            self._progress["message"] = str(message)
        self.publish_status()

    def _settings(self, params: dict) -> Any:
        from ..app.settings import CalibrationSettings

        return CalibrationSettings(
            sphere_radius_mm=float(params["sphere_radius"]) * 1000.0,
            sphere_center_mm=tuple(float(v) * 1000.0 for v in params["sphere_center"]),
            emitter_z_mm=float(params["emitter_z"]) * 1000.0,
            preset=params["preset"], max_points=int(params["max_points"]),
            cv_folds=int(params["cv_folds"]), max_iterations=int(params["max_iterations"]),
            seed=int(params["seed"]), workers=int(params["workers"]),
            dask_scheduler=params["dask_scheduler"] or None,
            residual=params["residual"], loss=params["loss"], method=params["method"],
            time_offset_s=float(params["profile_time_offset"]),
            estimate_time_offset=bool(params["estimate_time_offset"]))

    def _source(self, params: dict, capture_bag: str | None) -> dict:
        """What the calibration was computed from (calibration.yaml 'source')."""
        return {"bags": [capture_bag] if capture_bag else [],
                "profile_topic": params["profile_topic"],
                "encoder_topic": params["encoder_topic"],
                "axis_names": list(params["axis_names"])}

    def _run_job(self, profiles: Any, encoders: Any, params: dict, cancel: threading.Event,
                 capture_bag: str | None) -> None:
        from ..app.calibrate import run_calibration, save_outcome
        from ..core.sync import synchronise

        t0 = time.monotonic()
        result: dict = {"success": False}
        state = "failed"
        points = None
        try:
            self._on_progress("synchronise", 0.0, "synchronising the buffer")
            scan = profiles.to_scan(topic=params["profile_topic"])
            track = encoders.to_track(topic=params["encoder_topic"])
            points = synchronise(scan, track, time_offset_s=params["profile_time_offset"],
                                 max_encoder_gap_s=params["max_encoder_gap"])
            if points.scan.n_profiles == 0:
                raise SyncError(
                    f"no profile overlaps the encoder record ({points.n_outside} outside, "
                    f"{points.n_gap} in gaps > {params['max_encoder_gap']:g} s); check the "
                    "encoder topic, the clocks and profile_time_offset")
            if points.n_points == 0:
                raise CalibrationError("the synchronised profiles contain no valid point")
            if cancel.is_set():
                raise Cancelled("cancelled")
            outcome = run_calibration(points, self._settings(params),
                                      progress=self._on_progress, cancel=cancel,
                                      source=self._source(params, capture_bag))
            if cancel.is_set():
                raise Cancelled("cancelled")
            out_root = Path(os.path.expanduser(params["output_dir"] or default_output_dir()))
            out_dir = out_root / f"calibration_{_utc_stamp()}"
            path = Path(save_outcome(outcome, out_dir))
            self._link_latest(out_root, path)
            state = "done"
            result = {"success": True, "output_dir": str(path),
                      "summary": getattr(outcome, "summary", None)}
            with self._lock:
                self._last_output = str(path)
                self._retire_spooled()
        except Cancelled:
            state = "cancelled"
            result = {"success": False, "error": "cancelled"}
        except IabcError as exc:
            result = {"success": False, "error": str(exc)}
        except Exception as exc:  # noqa: BLE001 - report every failure, keep the node up
            traceback.print_exc(file=sys.stderr)
            result = {"success": False, "error": f"{type(exc).__name__}: {exc}"}
        duration = time.monotonic() - t0
        result.update({
            "state": state, "duration_s": round(duration, 3),
            "profiles": profiles.n_profiles, "points": profiles.n_points,
            "encoder_samples": len(encoders),
            "profiles_synchronised": None if points is None else points.scan.n_profiles,
            "points_synchronised": None if points is None else points.n_points,
            "outside": None if points is None else points.n_outside,
            "gap": None if points is None else points.n_gap,
            "capture_bag": capture_bag,
            "finished": datetime.now(timezone.utc).isoformat(),
        })
        with self._lock:
            self._state = state
            self._running = False
            self._last_result = result
            if state == "failed":
                self._last_error = result.get("error")
            self._progress = {"fraction": 1.0 if state == "done" else self._progress["fraction"],
                              "stage": state, "message": result.get("error", "")}
        if self._closing:
            return
        log = self.get_logger()
        if state == "done":
            log.info(f"calibration done in {duration:.1f} s: {result['output_dir']}")
        else:
            log.warning(f"calibration {state}: {result.get('error')}")
        try:
            self._pub_result.publish(json_string(result))
        except Exception as exc:  # noqa: BLE001
            log.warning(f"result not published: {exc}")
        self.publish_status(force=True)
        if state == "done" and points is not None:
            self._visualise_calibrated(points, Path(result["output_dir"]), params)

    def _retire_spooled(self) -> None:
        """After a successful calibration: the calibrated part of the buffer leaves the
        spool (it stays in memory for ~/save_capture); what came since is kept."""
        frozen = self._job_frozen
        if self.capture.spool is None or frozen is None:
            return
        if self.capture.generation == frozen[0]:  # not cleared while the job ran
            self.capture.respool(skip_profiles=frozen[1], skip_encoders=frozen[2])
        self._spool_recovered = None

    @staticmethod
    def _link_latest(root: Path, target: Path) -> None:
        """``root/latest`` -> target, replaced atomically."""
        link = root / "latest"
        tmp = root / f".latest.{os.getpid()}.{threading.get_ident()}"
        try:
            if tmp.is_symlink() or tmp.exists():
                tmp.unlink()
            os.symlink(target.name, tmp)
            os.replace(tmp, link)
        except OSError:
            pass

    # ------------------------------------------------------------------ visual check
    def _publish_visual(self, P_mm: np.ndarray, params: dict, what: str) -> None:
        from ..calibration.fitting import fit_sphere
        from visualization_msgs.msg import Marker

        good = np.isfinite(P_mm).all(axis=1)
        P = P_mm[good]
        if P.shape[0] < 4:
            return
        try:
            fit = fit_sphere(P)
        except IabcError as exc:
            self.get_logger().warning(f"sphere fit for the marker failed: {exc}")
            return
        frame = params["workpiece_frame"]
        m = Marker()
        m.header.frame_id = frame
        m.header.stamp = self.get_clock().now().to_msg()
        m.ns = "iabc_calibration"
        m.id = 0
        m.type = Marker.SPHERE
        m.action = Marker.ADD
        c = fit.center * 1e-3
        m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in c)
        m.pose.orientation.w = 1.0
        d = 2.0 * fit.radius * 1e-3
        m.scale.x = m.scale.y = m.scale.z = float(d)
        m.color.r, m.color.g, m.color.b, m.color.a = (0.1, 0.8, 0.2, 0.5) if what == \
            "calibrated" else (0.9, 0.6, 0.1, 0.5)
        m.text = f"{what}: r = {fit.radius * 1e-3:.7f} m, rmse = {fit.rmse * 1e3:.2f} um"
        with self._lock:
            self._sphere_fit = {"what": what, "center_m": (fit.center * 1e-3).tolist(),
                                "radius_m": fit.radius * 1e-3, "rmse_m": fit.rmse * 1e-3,
                                "n": int(fit.n)}
        n_max = int(params["capture_cloud_max_points"])
        if n_max and P.shape[0] > n_max:
            idx = np.sort(np.random.default_rng(0).choice(P.shape[0], n_max, replace=False))
            P = P[idx]
        try:
            self._pub_marker.publish(m)
            if n_max:
                stamp = self.get_clock().now().nanoseconds
                self._pub_cloud.publish(xyz_cloud_msg(stamp, frame, 1, P.shape[0], P * 1e-3))
        except Exception as exc:  # noqa: BLE001
            self.get_logger().debug(f"visual not published: {exc}")
        self.publish_status(force=True)

    def _preview(self, preview: list) -> None:
        """Marker + cloud of the buffer with the preview hand-eye (no compensation)."""
        from ..core.geometry import lds_to_workpiece
        from ..core.sync import synchronise

        try:
            with self._lock:
                profiles, encoders = self.capture.frozen()
                params = dict(self.p)
            pts = synchronise(profiles.to_scan(), encoders.to_track(),
                              time_offset_s=params["profile_time_offset"],
                              max_encoder_gap_s=params["max_encoder_gap"])
            P = lds_to_workpiece(pts.x_s, pts.z_s, pts.tool_position, _hand_eye_from_si(preview))
            self._publish_visual(P, params, "preview")
        except Exception as exc:  # noqa: BLE001
            self.get_logger().warning(f"preview failed: {exc}")

    def _visualise_calibrated(self, points: Any, cal_dir: Path, params: dict) -> None:
        try:
            from ..calibration.calibfile import load_calibration
            from ..app.compensate import compensate_cell_points

            calib = load_calibration(cal_dir)
            P = compensate_cell_points(points, calib)
            self._publish_visual(np.asarray(P, dtype=float), params, "calibrated")
        except Exception as exc:  # noqa: BLE001 - the calibration itself is done
            self.get_logger().warning(f"visual check failed: {exc}")

    # ------------------------------------------------------------------ shutdown
    def close(self) -> None:
        """Cancel a running job and wait a little for it (called before destroy_node)."""
        if self._job_running():
            self.get_logger().info("shutting down: cancelling the running calibration")
            self._cancel.set()
            self._job.join(timeout=10.0)
        self._reader.stop()
        self._closing = True
        with self._lock:
            if self.capture.spool is not None:
                self.capture.spool.close()


def main(args: list[str] | None = None) -> int:
    return run_node(CalibrationNode, args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
