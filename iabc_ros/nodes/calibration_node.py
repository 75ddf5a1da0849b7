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
         ``~/result`` (std_msgs/String JSON, transient local), ``~/hand_eye``
         (geometry_msgs/TransformStamped ``tool_frame -> sensor_frame``, transient local:
         the new calibration's TF hand-eye, published after each successful job, before
         ``~/result``), ``~/sphere_marker`` (visualization_msgs/Marker SPHERE, transient
         local), ``~/capture_cloud`` (sensor_msgs/PointCloud2 in ``workpiece_frame``,
         transient local)
Services (std_srvs/Trigger)
    ``~/start_capture``, ``~/stop_capture``, ``~/clear``, ``~/calibrate``, ``~/cancel``,
    ``~/save_capture``, ``~/calibrate_axis`` (the rotary table's axis from sphere stations
    in the buffer: the parameter ``rotary_axis`` names the joint, read with the axes; the
    stations are measured with ``axis_calibration`` or ``<output_dir>/latest``; the new
    directory ``calibration_<UTC time>_axis`` has the ``rotary_axis`` section and becomes
    ``latest``; the outcome on ``~/result``, :mod:`iabc_ros.app.axiscapture`; the joint's
    samples are not spooled)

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

import math
import os
from collections import deque
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker

from ..app.axiscapture import RotarySamples, calibrate_axis_capture
from ..app.calibrate import calibrate_capture, default_output_dir, utc_stamp
from ..app.compensate import compensate_cell_points
from ..app.settings import check_value, node_options
from ..calibration.calibfile import load_calibration
from ..calibration.fitting import fit_sphere
from ..core.errors import CloudError, IabcError
from ..core.geometry import lds_to_workpiece
from ..core.sync import synchronise
from ..core.types import HandEye
from ..io.bag import write_cell_bag
from ..io.cdr import decode_joint_state_cdr, decode_pointcloud2
from ..io.cloud import parse_profile
from ..live.capture import CaptureBuffer, open_spool, sync_counts
from ..quality.coverage import attach_coverage, coverage_summary_line
from .common import (
    changed_parameters,
    check_subscriptions,
    declare_settings,
    diagnostic_status,
    is_finite,
    json_string,
    run_node,
    safe_callback,
    safe_service,
    xyz_cloud_msg,
)
from .frames import calibration_transforms, frames_from_params
from .qos import AdaptiveSubscription, DirectReader, latched_qos, status_qos
from .tf import transform_msg

__all__ = ["CalibrationNode", "main", "PARAMS", "validate_parameter", "default_output_dir"]

NODE_NAME = "iabc_calibration"


#: the node's parameters: the calibration node's part of the settings schema
PARAMS = node_options("calibration")


def validate_parameter(name: str, value: Any, *, startup: bool = False) -> str | None:
    """None if ``value`` is acceptable for ``name``, else the reason (SI units)."""
    return check_value(name, value, startup=startup)


def _hand_eye_from_si(v: list[float]) -> HandEye:
    return HandEye(np.array(v[:3], dtype=float) * 1000.0, np.array(v[3:6], dtype=float))


class CalibrationNode(Node):
    """See the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.p = declare_settings(self, PARAMS, check_value, NODE_NAME)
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
        #: the rotary joint's samples of the captured JointStates (parameter rotary_axis)
        self._rotary = RotarySamples(str(self.p.get("rotary_axis") or ""))
        self._rotary_ring: deque = deque(maxlen=20_000)
        self._spool_error: str | None = None
        self._open_spool()

        self._srv_group = MutuallyExclusiveCallbackGroup()
        self._timer_group = MutuallyExclusiveCallbackGroup()

        self._pub_status = self.create_publisher(String, "~/status", status_qos())
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", status_qos())
        self._pub_result = self.create_publisher(String, "~/result", latched_qos())
        self._pub_marker = self.create_publisher(Marker, "~/sphere_marker", latched_qos())
        self._pub_cloud = self.create_publisher(PointCloud2, "~/capture_cloud", latched_qos())
        self._pub_hand_eye = self.create_publisher(TransformStamped, "~/hand_eye",
                                                   latched_qos())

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
                         ("cancel", self._srv_cancel), ("save_capture", self._srv_save),
                         ("calibrate_axis", self._srv_calibrate_axis)):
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
        if not self.p["spool"]:
            return
        header = {"node": self.get_fully_qualified_name(),
                  "axis_names": list(self.p["axis_names"]),
                  "profile_topic": self.p["profile_topic"],
                  "encoder_topic": self.p["encoder_topic"]}
        opened = open_spool(self.capture, self.spool_path, header, utc_stamp())
        log = self.get_logger()
        if opened.message:
            self._spool_recovered = opened.recovered
            log.warning(opened.message)
        if self.capture.spool is None:
            self._spool_error = opened.error
            log.error(f"{opened.error}; capturing without a spool")
        elif opened.error:
            log.error(opened.error)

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
    def time_offset_s(self) -> float:
        """profile_time_offset, NaN (the default) meaning 0 when calibrating."""
        off = float(self.p["profile_time_offset"])
        return 0.0 if math.isnan(off) else off

    @property
    def output_dir(self) -> Path:
        d = self.p["output_dir"]
        return Path(os.path.expanduser(d)) if d else default_output_dir()

    def _on_set_parameters(self, params: list) -> SetParametersResult:
        new, reason = changed_parameters(params, self.p, validate_parameter)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        with self._lock:
            if "axis_names" in new:
                self.capture.set_axis_names(new["axis_names"])
            if "max_capture_points" in new:
                self.capture.max_points = int(new["max_capture_points"])
            if "rotary_axis" in new and str(new["rotary_axis"]) != self._rotary.joint:
                if len(self._rotary):
                    self.get_logger().warning(f"rotary_axis changed: {len(self._rotary)} "
                                              "buffered samples of the old joint dropped")
                self._rotary.clear(joint=str(new["rotary_axis"]))
                self._rotary_ring.clear()
            self.p.update(new)
            self._sync_cache = None
        return SetParametersResult(successful=True)

    @safe_callback
    def _check_qos(self) -> None:
        if not self._closing:
            check_subscriptions(self, self._subs)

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
            recording = self.capture.recording  # (a stop's tail may close with this sample)
            st = self.capture.add_encoder(js.stamp_ns, js.name, js.position,
                                          self.time_offset_s)
            joint = self._rotary.joint
            if joint and st == "ok":
                hits = [i for i, n in enumerate(js.name) if n == joint]
                if len(hits) == 1 and hits[0] < len(js.position):
                    sample = (int(js.stamp_ns), float(js.position[hits[0]]))
                    if recording:
                        self._rotary.add(*sample)
                    else:
                        self._rotary_ring.append(sample)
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
        key = (self.capture.profiles.n_profiles, len(self.capture.encoders),
               self.time_offset_s, self.p["max_encoder_gap"])
        if self._sync_cache is not None and (
                self._sync_cache[0] == key
                or (self.capture.capturing and time.monotonic() - self._sync_cache[2] < 2.0)):
            return self._sync_cache[1]  # unchanged, or recomputed < 2 s ago while capturing
        out = sync_counts(self.capture, key[2], key[3])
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
                # the rotary table's joint (rotary_axis) and its buffered samples
                "rotary": ({"joint": self._rotary.joint, "samples": len(self._rotary)}
                           if self._rotary.joint else None),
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
            if self._rotary_ring:  # the table angle just before the capture, as the axes'
                lo = self._rotary_ring[-1][0] - int(self.capture.preroll_s * 1e9)
                for t, th in self._rotary_ring:
                    if t >= lo:
                        self._rotary.add(t, th)
                self._rotary_ring.clear()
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
            other = sorted(f for f in self.capture.profiles.frames
                           if f != self.p["sensor_frame"])
        if len(preview) == 6 and st["points"]:
            threading.Thread(target=self._preview, args=(preview,), daemon=True).start()
        note = ""
        if other:  # the TF name of the hand-eye's child should be the driver's frame
            note = (f"; the profiles' frame_id is {', '.join(repr(f) for f in other)}, not "
                    f"sensor_frame {self.p['sensor_frame']!r} (~/hand_eye names "
                    "sensor_frame: set it to the driver's frame_id)")
            self.get_logger().warning(note[2:])
        return self._answer(response, True,
                            f"capture stopped: {st['profiles']} profiles, {st['points']} points, "
                            f"{st['encoder_samples']} encoder samples buffered{note}")

    @safe_service
    def _srv_clear(self, request: Any, response: Any) -> Any:
        with self._lock:
            n = self.capture.profiles.n_profiles
            self.capture.clear()
            self._rotary.clear()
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

    def _job_refusal(self, empty_hint: str) -> str | None:
        """Why a job cannot start now (running, capturing, empty buffer), or None."""
        if self._job_running():
            return "a calibration is already running (~/cancel stops it)"
        if self.capture.capturing:
            return "capture is still running: call ~/stop_capture first"
        if self.capture.empty:
            return f"the buffer is empty: {empty_hint}"
        return None

    @safe_service
    def _srv_calibrate(self, request: Any, response: Any) -> Any:
        with self._lock:
            why = self._job_refusal("~/start_capture, scan the sphere, ~/stop_capture, then "
                                    "~/calibrate")
            if why:
                return self._answer(response, False, why)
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
    def _srv_calibrate_axis(self, request: Any, response: Any) -> Any:
        with self._lock:
            why = self._job_refusal("set rotary_axis, ~/start_capture, scan the table's sphere "
                                    "at three or more still table angles, ~/stop_capture, "
                                    "then ~/calibrate_axis")
            if why:
                return self._answer(response, False, why)
            if not self._rotary.joint:
                return self._answer(response, False,
                                    "rotary_axis is not set: name the table's joint in the "
                                    "JointState (ros2 param set /iabc_calibration rotary_axis "
                                    "c) and capture the stations again")
            reason = self._settings_reason()
            if reason:
                return self._answer(response, False, reason)
            try:
                rotary = self._rotary.track(self.p["encoder_topic"])
            except IabcError as exc:
                return self._answer(response, False, str(exc))
            profiles, encoders = self.capture.frozen()
            params = dict(self.p)
            self._job_frozen = None  # the buffer stays spooled: the axis does not retire it
            self._cancel = threading.Event()
            self._progress = {"fraction": 0.0, "stage": "starting", "message": ""}
            self._last_error = None
            self._job_started = time.monotonic()
            self._running = True
            self._job = threading.Thread(
                target=self._run_axis_job, args=(profiles, encoders, rotary, params, self._cancel),
                name="iabc-axis-calibration", daemon=True)
            self._job.start()
        return self._answer(response, True,
                            f"axis calibration started on {profiles.n_profiles} profiles and "
                            f"{len(rotary)} samples of '{rotary.joint}' (result on ~/result)")

    def _job_finished(self, state: str, result: dict, retire: bool = False) -> None:
        """A job's outcome into the node's state (``retire``: a calibrated buffer leaves the
        spool)."""
        with self._lock:
            if state == "done":
                self._last_output = result["output_dir"]
                if retire:
                    self._retire_spooled()
            self._state = state
            self._running = False
            self._last_result = result
            if state == "failed":
                self._last_error = result.get("error")
            self._progress = {"fraction": 1.0 if state == "done" else self._progress["fraction"],
                              "stage": state, "message": result.get("error", "")}

    def _publish_result(self, result: dict) -> None:
        """~/result (latched) and a fresh ~/status after a job."""
        try:
            self._pub_result.publish(json_string(result))
        except Exception as exc:  # noqa: BLE001
            self.get_logger().warning(f"result not published: {exc}")
        self.publish_status(force=True)

    def _run_axis_job(self, profiles: Any, encoders: Any, rotary: Any, params: dict,
                      cancel: threading.Event) -> None:
        job = calibrate_axis_capture(profiles, encoders, rotary, params, cancel=cancel,
                                     progress=self._on_progress)
        state, result = job.state, job.result
        self._job_finished(state, result)
        if self._closing:
            return
        log = self.get_logger()
        if state == "done":
            s = result["summary"]
            log.info(f"rotary axis calibrated in {result['duration_s']:.1f} s from "
                     f"{s['n_stations']} stations (residual {s['residual_rms_m'] * 1e6:.1f} um): "
                     f"{result['output_dir']}")
        else:
            log.warning(f"axis calibration {state}: {result.get('error')}")
        self._publish_result(result)

    @safe_service
    def _srv_save(self, request: Any, response: Any) -> Any:
        with self._lock:
            if self.capture.empty:
                return self._answer(response, False, "the buffer is empty: nothing to save")
            profiles, encoders = self.capture.frozen()
            params = dict(self.p)
            capturing = self.capture.capturing
        try:
            scan = profiles.to_scan(topic=params["profile_topic"])
            track = encoders.to_track(topic=params["encoder_topic"])
            out = self.output_dir / f"capture_{utc_stamp()}"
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

    def _run_job(self, profiles: Any, encoders: Any, params: dict, cancel: threading.Event,
                 capture_bag: str | None) -> None:
        job = calibrate_capture(profiles, encoders, params, cancel=cancel,
                                progress=self._on_progress, capture_bag=capture_bag,
                                before_save=attach_coverage)
        state, result = job.state, job.result
        self._job_finished(state, result, retire=True)
        if self._closing:
            return
        log = self.get_logger()
        if state == "done":
            log.info(f"calibration done in {result['duration_s']:.1f} s: {result['output_dir']}")
            cov = result["summary"].get("coverage")
            if cov:
                (log.info if cov["verdict"] == "ok" else log.warning)(
                    "; ".join([coverage_summary_line(cov), *cov["reasons"]]))
            self._publish_hand_eye(Path(result["output_dir"]), params)
        else:
            log.warning(f"calibration {state}: {result.get('error')}")
        self._publish_result(result)
        if state == "done" and job.points is not None:
            self._visualise_calibrated(job.points, Path(result["output_dir"]), params)

    def _publish_hand_eye(self, cal_dir: Path, params: dict) -> None:
        """~/hand_eye: the new calibration's TF hand-eye (iabc_ros.nodes.frames) under the
        job's frame parameters."""
        try:
            calib = load_calibration(cal_dir, load_model=False)
            tf = calibration_transforms(calib, frames_from_params(params))[0]
            self._pub_hand_eye.publish(transform_msg(tf, self.get_clock().now().to_msg()))
        except Exception as exc:  # noqa: BLE001 - the calibration itself is done
            self.get_logger().warning(f"~/hand_eye not published: {exc}")

    def _retire_spooled(self) -> None:
        """After a successful calibration: the calibrated part of the buffer leaves the
        spool (it stays in memory for ~/save_capture); what came since is kept."""
        frozen = self._job_frozen
        if self.capture.spool is None or frozen is None:
            return
        if self.capture.generation == frozen[0]:  # not cleared while the job ran
            self.capture.respool(skip_profiles=frozen[1], skip_encoders=frozen[2])
        self._spool_recovered = None

    # ------------------------------------------------------------------ visual check
    def _publish_visual(self, P_mm: np.ndarray, params: dict, what: str) -> None:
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
        try:
            with self._lock:
                profiles, encoders = self.capture.frozen()
                params = dict(self.p)
            pts = synchronise(profiles.to_scan(), encoders.to_track(),
                              time_offset_s=self.time_offset_s,
                              max_encoder_gap_s=params["max_encoder_gap"])
            P = lds_to_workpiece(pts.x_s, pts.z_s, pts.tool_position, _hand_eye_from_si(preview))
            self._publish_visual(P, params, "preview")
        except Exception as exc:  # noqa: BLE001
            self.get_logger().warning(f"preview failed: {exc}")

    def _visualise_calibrated(self, points: Any, cal_dir: Path, params: dict) -> None:
        try:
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
