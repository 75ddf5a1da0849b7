"""The compensation node ``iabc_compensation`` (executable ``compensation_node``).

Loads a calibration directory (parameter ``calibration``), subscribes to the profile and
encoder topics and publishes ``output_topic`` (default ``/iabc/points``): one
sensor_msgs/PointCloud2 per input profile whose pose can be interpolated, with the input's
stamp and height × width, fields x, y, z float32 metres in ``workpiece_frame``, NaN where
a point was invalid or dropped — the clouds ``iabc compensate`` writes for the same bag.

The streaming engine is :class:`iabc_ros.live.stream.StreamCompensator`: a profile is given its
pose once an encoder sample newer than its stamp (+ ``profile_time_offset``) has arrived;
Algorithm 2's normals need the neighbouring profiles, so a profile is published once
``context_profiles`` (default: the organised normals' ±half window, 2) later profiles have
their pose too. Latency = that many profile periods + about one encoder period + the
compute time of a block. The end of a scan (no input for ``flush_timeout`` seconds, and
no profile left waiting for an encoder sample) is flushed with the neighbours that exist,
like the end of an offline scan. Profiles newer than the last encoder sample are not
dropped by the quiet (encoder messages can sit in DDS queues for seconds): they wait for
the encoder samples, for ``encoder_wait`` seconds of quiet, or for ``~/flush``.

Services: ``~/reload`` (std_srvs/Trigger: load the calibration directory again, fully,
then swap one reference — every cloud is computed with one calibration), ``~/flush``
(std_srvs/Trigger: the end of the stream now — the profiles waiting for a pose are decided
against the encoder samples received, those after the last one counted as ``outside``, and
the clouds still waiting for neighbours are published), and
``~/set_error_model`` (std_srvs/SetBool: false = hand-eye only — the final hand-eye
without the error model; true = the full IABC calibration). The parameter
``traditional:=true`` gives the iteration-0 hand-eye without model instead, i.e. exactly
``iabc compensate --traditional``.
TF (:mod:`iabc_ros.nodes.frames`): with a calibration loaded the node latches on
``/tf_static`` ``tool_frame -> sensor_frame`` (the hand-eye valid for uncompensated points,
``frames.tf_hand_eye`` of calibration.yaml) and ``base_frame -> workpiece_frame`` (the
identity), and the same hand-eye on ``~/hand_eye`` (geometry_msgs/TransformStamped,
transient local); again after ``~/reload`` and when a frame parameter changes.
Status on ``~/status`` (std_msgs/String JSON) and ``/diagnostics``: input / output rates,
latency, drops (outside the encoder record, encoder gaps, late, overload, stale, no
calibration), rejected messages (malformed PointCloud2, refused encoder samples).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.time import Time
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger

from ..app.compensate import compensate_cell_points
from ..calibration.support import SupportStats
from ..app.settings import check_value, node_options
from ..calibration.calibfile import load_calibration
from ..compensation.compensate import warm_up_kernels
from ..core.errors import CloudError, IabcError
from ..io.cdr import encode_xyz_cloud
from ..io.cloud import warm_up_kernels as warm_up_clouds
from ..io.fastinput import EncoderDecoder, ProfileDecoder
from ..io.joints import AxisError, AxisMapper
from ..io.units import PROFILE_UNITS_LIMIT_M
from ..live.metrics import LatencyStats, RateMeter
from ..live.stream import StreamCompensator, default_context_profiles
from .common import (
    changed_parameters,
    check_subscriptions,
    declare_settings,
    diagnostic_status,
    json_string,
    run_node,
    safe_callback,
    safe_service,
)
from .frames import (
    FRAME_PARAMS,
    calibration_transforms,
    frames_from_params,
    rotary_transform,
    tf_hand_eye_choice,
)
from .qos import AdaptiveSubscription, DirectReader, latched_qos, output_qos, status_qos
from .tf import DynamicBroadcaster, StaticBroadcaster, transform_msg

__all__ = ["CompensationNode", "main", "PARAMS", "validate_parameter"]

NODE_NAME = "iabc_compensation"

#: the node's parameters: the compensation node's part of the settings schema
PARAMS = node_options("compensation")


def validate_parameter(name: str, value: Any) -> str | None:
    """None if acceptable, else the reason."""
    return check_value(name, value)


@dataclass(frozen=True)
class _Active:
    """What the next block is computed with (swapped as one reference)."""

    calibration: Any
    use_model: bool
    normals: str | None
    path: str
    traditional: bool = False
    #: the calibration's rotary workpiece axis (``core.rotary.RotaryAxis``) or None, and the
    #: JointState joint it is read from (the parameter ``rotary_axis``, else the file's)
    axis: Any = None
    joint: str = ""

    def mode(self) -> str:
        if self.traditional:
            return "traditional (iteration-0 hand-eye, no error model)"
        if self.use_model and getattr(self.calibration, "has_error_model", False):
            return "iabc (final hand-eye + error model)"
        return "hand-eye only (final hand-eye, no error model)"


class CompensationNode(Node):
    """See the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.p = declare_settings(self, PARAMS, check_value, NODE_NAME)
        self._lock = threading.RLock()
        self._active: _Active | None = None
        self._load_error: str | None = None
        self._support = SupportStats()  # since the calibration was loaded
        self.mapper = AxisMapper(self.p["axis_names"])
        ctx = self.p["context_profiles"]
        self.comp = StreamCompensator(
            self._compensate, context_profiles=default_context_profiles() if ctx < 0 else ctx,
            time_offset_s=0.0, max_gap_s=self.p["max_encoder_gap"],
            flush_timeout_s=self.p["flush_timeout"], max_block=self.p["max_block_profiles"],
            max_backlog=self.p["max_backlog_profiles"],
            max_pending=self.p["max_pending_profiles"],
            max_latency_s=self.p["max_latency"] or None,
            encoder_wait_s=self.p["encoder_wait"], max_age_s=self.p["max_age"],
            stamp_clock=self._now_ns)
        self._counts = {"rejected_messages": 0, "rejected_units": 0, "encoder_axis_errors": 0,
                        "no_calibration": 0, "published": 0, "publish_errors": 0}
        self._last_reject: str | None = None
        self._rate_in = RateMeter()
        self._rate_out = RateMeter()
        self._latency = LatencyStats()
        self._closing = False
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._flush_cv = threading.Condition()
        self._flush_asked = 0   # ~/flush calls so far
        self._flush_done = 0    # ... served by the worker
        self._flush_result = ""
        self._tf_state: dict = {"published": False, "hand_eye": None, "error": None}
        # TF before the calibration is loaded: _activate publishes it
        self._pub_hand_eye = self.create_publisher(TransformStamped, "~/hand_eye",
                                                   latched_qos())
        self._tf = StaticBroadcaster(self)
        self._tf_dynamic = DynamicBroadcaster(self)

        if self.p["calibration"]:
            try:
                self._activate(self._load(self.p["calibration"]))
            except IabcError as exc:
                self._load_error = str(exc)
                self.get_logger().error(f"calibration not loaded: {exc}")
        else:
            self.get_logger().warning("no calibration set (parameter 'calibration'); profiles "
                                      "are counted as dropped until one is loaded")
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._srv_group = MutuallyExclusiveCallbackGroup()
        self._timer_group = MutuallyExclusiveCallbackGroup()
        # qos_overrides./iabc/points.publisher.{depth,history,reliability} (read-only)
        self._pub_points = self.create_publisher(
            PointCloud2, self.p["output_topic"], output_qos(self.p["output_depth"]),
            qos_overriding_options=QoSOverridingOptions.with_default_policies())
        self._pub_status = self.create_publisher(String, "~/status", status_qos())
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", status_qos())
        # compile the compensation's kernels before the first scan arrives (Numba; cached on disk)
        t_jit = warm_up_kernels() + warm_up_clouds()
        if t_jit > 1.0:
            self.get_logger().info(f"compensation kernels compiled in {t_jit:.1f} s (cached from now on)")
        # inputs are taken by their own thread, not the executor (see DirectReader)
        self._decoder = ProfileDecoder(PROFILE_UNITS_LIMIT_M)
        self._decoder.warm_up()
        self._enc_decoder = EncoderDecoder(self.mapper)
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
        self.create_service(Trigger, "~/reload", self._srv_reload,
                            callback_group=self._srv_group)
        self.create_service(SetBool, "~/set_error_model", self._srv_set_error_model,
                            callback_group=self._srv_group)
        self.create_service(Trigger, "~/flush", self._srv_flush,
                            callback_group=self._srv_group)
        self.create_timer(1.0 / float(self.p["status_rate"]), self.publish_status,
                          callback_group=self._timer_group)
        self.create_timer(1.0, self._check_qos, callback_group=self._timer_group)
        self._worker = threading.Thread(target=self._work, name="iabc-compensation",
                                        daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"ready: {self.p['profile_topic']} + {self.p['encoder_topic']} -> "
            f"{self.p['output_topic']} (frame {self.p['workpiece_frame']}, "
            f"{self.comp.context} context profiles each side)")

    # ------------------------------------------------------------------ calibration
    def _load(self, path: str, params: dict | None = None) -> _Active:
        """Load a calibration completely (model verified) into a new _Active."""
        p = self.p if params is None else params
        from ..app.rotary import load_rotary_axis

        calib = load_calibration(Path(path).expanduser(), load_model="lazy")
        axis = load_rotary_axis(Path(path).expanduser())
        joint = (str(p.get("rotary_axis") or "") or axis.joint) if axis is not None else ""
        self._support = SupportStats(policy=str(p.get("support_policy") or "")
                                     or getattr(calib.error_model, "support_policy", "profile"))
        return _Active(calib, bool(p["use_error_model"]), p["normals"] or None, str(path),
                       bool(p["traditional"]), axis, joint)

    def _set_mapper(self, axis_names: Any, act: "_Active | None") -> None:
        """The JointState decoding of the axes (and of the rotary joint with a rotary
        calibration: the stream then interpolates the table angle with the axes)."""
        extra = (act.joint,) if act is not None and act.axis is not None else ()
        if getattr(self, "mapper", None) is not None and self.mapper.extra == extra \
                and self.mapper.axis_names == tuple(axis_names):
            return
        self.mapper = AxisMapper(axis_names, extra=extra)
        self._enc_decoder = EncoderDecoder(self.mapper)

    def _activate(self, act: _Active) -> None:
        """Swap the active calibration (one reference) and the time offset."""
        off = self.p["profile_time_offset"]
        if math.isnan(off):
            off = float(getattr(act.calibration, "time_offset_s", 0.0) or 0.0)
        self.comp.set_timing(time_offset_s=off)
        new_calibration = self._active is None or self._active.calibration is not act.calibration
        self._set_mapper(self.p["axis_names"], act)
        self._active = act
        self._load_error = None
        self.get_logger().info(f"calibration {act.path} active: {act.mode()}, time offset "
                               f"{off:g} s" + (f", points in the turning workpiece frame "
                                               f"(rotary joint '{act.joint}')"
                                               if act.axis is not None else ""))
        if new_calibration:
            self._publish_tf()

    def _publish_tf(self) -> None:
        """~/hand_eye and /tf_static of the active calibration under the frame parameters."""
        act = self._active
        if act is None:
            return
        frames = frames_from_params(self.p)
        log = self.get_logger()
        try:
            which = tf_hand_eye_choice(act.calibration)
            transforms = calibration_transforms(act.calibration, frames, which,
                                                rotary=act.axis is not None)
        except IabcError as exc:
            self._tf_state = {"published": False, "hand_eye": None, "error": str(exc)}
            log.error(f"TF not published: {exc}")
            return
        if act.axis is not None:
            self._tf_dynamic.ensure()
        stamp = self.get_clock().now().to_msg()
        msgs = [transform_msg(t, stamp) for t in transforms]
        self._pub_hand_eye.publish(msgs[0])
        on_tf = self._tf.send(msgs)
        recorded = getattr(act.calibration, "frames", None) or {}
        other = {k: recorded[k] for k in FRAME_PARAMS if recorded.get(k, frames[k]) != frames[k]}
        if other:
            log.warning(f"calibration.yaml names other frames ({other}) than this node's "
                        f"parameters; publishing under the parameters' names {frames}")
        self._tf_state = {"published": on_tf, "hand_eye": which, "error": None,
                          "backend": self._tf.backend, "frames": frames}
        log.info(f"TF: {frames['tool']} -> {frames['sensor']} ({which} hand-eye) on "
                 f"~/hand_eye{' and /tf_static' if on_tf else ''}"
                 + (f", {frames['base']} -> {frames['workpiece']} (identity)"
                    if on_tf and len(msgs) > 1 else "")
                 + (f"; {frames['base']} -> {frames['workpiece']} turns with the rotary joint "
                    f"'{act.joint}': on /tf at every cloud's stamp"
                    if act.axis is not None and frames["base"] != frames["workpiece"] else ""))

    def _compensate(self, points: Any) -> np.ndarray:
        act = self._active  # read once: the whole block uses one calibration
        if act is None:
            return np.full((points.n_points, 3), np.nan)
        kw = dict(traditional=act.traditional, normals=act.normals,
                  use_error_model=act.use_model,
                  exact_model=bool(self.p.get("exact_model", False)),
                  threads=max(int(self.p.get("threads", 1) or 1), 1),
                  support_policy=str(self.p.get("support_policy") or "") or None,
                  stats=self._support, count_profiles=getattr(self.comp, "own_profiles", None))
        if act.axis is None:
            return compensate_cell_points(points, act.calibration, **kw)
        from ..app.rotary import compensate_cell_points_turning

        extra = self.comp.own_extra
        if extra.shape[0] != points.scan.n_profiles or extra.shape[1] < 1 \
                or not np.all(np.isfinite(extra[:, 0])):
            raise AxisError(f"no table angle (joint '{act.joint}') for some profiles of the "
                            "block: were they decided before the rotary calibration was loaded?")
        return compensate_cell_points_turning(points, extra[:, 0], act.calibration, act.axis, **kw)

    def _on_set_parameters(self, params: list) -> SetParametersResult:
        new, reason = changed_parameters(params, self.p, validate_parameter)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        act = self._active
        if "calibration" in new and new["calibration"] != self.p["calibration"]:
            if new["calibration"]:
                try:
                    act = self._load(new["calibration"], {**self.p, **new})
                except IabcError as exc:
                    return SetParametersResult(successful=False,
                                               reason=f"calibration not loaded: {exc}")
            else:
                act = None
        with self._lock:
            self.p.update(new)
            if "axis_names" in new:
                self._set_mapper(new["axis_names"], act)
            if "max_encoder_gap" in new:
                self.comp.set_timing(max_gap_s=new["max_encoder_gap"])
            if "flush_timeout" in new:
                self.comp.flush_timeout_s = float(new["flush_timeout"])
            if "max_block_profiles" in new:
                self.comp.max_block = int(new["max_block_profiles"])
            if "max_backlog_profiles" in new:
                self.comp.max_backlog = int(new["max_backlog_profiles"])
            if "max_latency" in new:
                self.comp.max_latency_s = float(new["max_latency"]) or None
            if "max_age" in new:
                self.comp.max_age_s = float(new["max_age"])
            if "encoder_wait" in new:
                self.comp.encoder_wait_s = float(new["encoder_wait"])
            if act is not None and any(k in new for k in ("use_error_model", "normals",
                                                          "traditional", "rotary_axis")):
                joint = ((str(self.p.get("rotary_axis") or "") or act.axis.joint)
                         if act.axis is not None else "")
                act = _Active(act.calibration, bool(self.p["use_error_model"]),
                              self.p["normals"] or None, act.path, bool(self.p["traditional"]),
                              act.axis, joint)
            if act is None:
                self._active = None
            elif act is not self._active or "profile_time_offset" in new:
                self._activate(act)
            if any(p in new for p in FRAME_PARAMS.values()):
                self._publish_tf()
        return SetParametersResult(successful=True)

    def _now_ns(self) -> int:
        """The node clock (ROS time: follows use_sim_time), ns; 0 = no time yet."""
        return int(self.get_clock().now().nanoseconds)

    # ------------------------------------------------------------------ services
    @safe_service
    def _srv_flush(self, request: Any, response: Any) -> Any:
        with self._flush_cv:
            self._flush_asked += 1
            ticket = self._flush_asked
            self._wake.set()
            done = self._flush_cv.wait_for(lambda: self._flush_done >= ticket
                                           or self._stop.is_set(), timeout=30.0)
            result = self._flush_result
        response.success = bool(done) and self._flush_done >= ticket
        response.message = result if response.success else "flush not done (node stopping " \
            "or the worker busy for 30 s)"
        return response

    @safe_service
    def _srv_reload(self, request: Any, response: Any) -> Any:
        path = self.p["calibration"]
        if not path:
            response.success = False
            response.message = "no calibration directory set (parameter 'calibration')"
            return response
        try:
            act = self._load(path)  # load fully first ...
        except IabcError as exc:
            self._load_error = str(exc)
            response.success = False
            response.message = f"reload failed, keeping the previous calibration: {exc}"
            self.get_logger().error(response.message)
            return response
        with self._lock:
            self._activate(act)  # ... then swap one reference
        real = Path(path).expanduser().resolve()
        response.success = True
        response.message = f"calibration reloaded from {real}"
        self.publish_status()
        return response

    @safe_service
    def _srv_set_error_model(self, request: Any, response: Any) -> Any:
        on = bool(request.data)
        with self._lock:
            act = self._active
            if act is None:
                response.success = False
                response.message = "no calibration loaded"
                return response
            if on and not getattr(act.calibration, "has_error_model", False):
                response.success = False
                response.message = ("the calibration has no error model (hand-eye only); "
                                    "the output stays hand-eye only")
                return response
            self.p["use_error_model"] = on
            new = _Active(act.calibration, on, act.normals, act.path, act.traditional)
            self._activate(new)
        response.success = True
        response.message = f"error model {'on' if on else 'off'}: {new.mode()}"
        self.publish_status()
        return response

    # ------------------------------------------------------------------ data
    @safe_callback
    def _on_profile(self, raw: bytes) -> None:
        recv = time.monotonic()
        self._rate_in.add()
        try:
            prof = self._decoder.decode(raw)
        except (CloudError, ValueError, TypeError) as exc:
            self._counts["rejected_messages"] += 1
            self._last_reject = f"malformed PointCloud2 refused: {exc}"
            self.get_logger().warning(self._last_reject, throttle_duration_sec=5.0)
            return
        # median |(x, z)| > limit  <=>  more than half of the points beyond it
        if 2 * prof.n_far > prof.n_points:
            self._counts["rejected_units"] += 1
            self._last_reject = ("profile refused: points look like millimetres (most "
                                 f"are more than {PROFILE_UNITS_LIMIT_M:g} from the "
                                 "sensor); PointCloud2 must be in metres")
            self.get_logger().warning(self._last_reject, throttle_duration_sec=5.0)
            return
        if self._active is None:
            self._counts["no_calibration"] += 1
            return
        self.comp.push_profile_mm(prof.stamp_ns, prof.x_mm, prof.z_mm, prof.pixel,
                                  prof.height, prof.width, recv)
        self._wake.set()

    @safe_callback
    def _on_encoder(self, raw: bytes) -> None:
        try:
            stamp_ns, pos = self._enc_decoder.decode(raw)
        except (AxisError, IabcError) as exc:
            self._counts["encoder_axis_errors"] += 1
            self._last_reject = str(exc)
            self.get_logger().warning(f"encoder sample refused: {exc}",
                                      throttle_duration_sec=5.0)
            return
        self.comp.push_encoder(stamp_ns, pos)
        self._wake.set()

    def _work(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.05)
            self._wake.clear()
            with self._flush_cv:
                ticket = self._flush_asked
            flush = ticket > self._flush_done
            before = dict(self.comp.counts)
            pending = self.comp.status()["pending_pose"] if flush else 0
            try:
                outs = self.comp.process(flush=flush)
            except Exception as exc:  # noqa: BLE001 - keep streaming
                self.comp.counts["errors"] += 1
                self.comp.last_error = f"{type(exc).__name__}: {exc}"
                self.get_logger().error(f"compensation error: {exc}",
                                        throttle_duration_sec=5.0)
                outs = []
            if outs and not self._closing:
                self._publish(outs)
            if flush:  # answered once its clouds are published
                c = self.comp.counts
                msg = (f"end of stream: {len(outs)} clouds finished; {pending} profiles were "
                       f"waiting for a pose, {c['outside'] - before['outside']} dropped as "
                       f"outside the encoder record, {c['gap'] - before['gap']} as gap")
                with self._flush_cv:
                    self._flush_result = msg
                    self._flush_done = ticket
                    self._flush_cv.notify_all()

    def _publish(self, outs: list) -> None:
        frame = self.p["workpiece_frame"]
        for o in outs:
            try:
                self._pub_points.publish(encode_xyz_cloud(o.stamp_ns, frame, o.height,
                                                          o.width, o.xyz))
            except Exception as exc:  # noqa: BLE001
                self._counts["publish_errors"] += 1
                if self._closing:
                    return
                self.get_logger().error(f"publish failed: {exc}", throttle_duration_sec=5.0)
                continue
            self._counts["published"] += 1
            self._latency.add(time.monotonic() - o.recv_time)
        self._rate_out.add(len(outs))
        act = self._active
        if act is not None and act.axis is not None:
            self._publish_turning_tf(outs, act)

    def _publish_turning_tf(self, outs: list, act: "_Active") -> None:
        """base -> workpiece on /tf at the stamp of every cloud of the block (one message)."""
        base, wp = self.p["base_frame"], self.p["workpiece_frame"]
        msgs = []
        for o in outs:
            if o.extra is None or not o.extra.size or base == wp:
                continue
            th = float(o.extra[0])
            t = rotary_transform(act.axis.direction, act.axis.origin, th, base, wp)
            msgs.append(transform_msg(t, Time(nanoseconds=int(o.stamp_ns)).to_msg()))
        try:
            self._tf_dynamic.send(msgs)
        except Exception as exc:  # noqa: BLE001 - the clouds are out; TF is best effort
            self.get_logger().warning(f"/tf not published: {exc}", throttle_duration_sec=5.0)

    # ------------------------------------------------------------------ status
    @safe_callback
    def _check_qos(self) -> None:
        if not self._closing:
            check_subscriptions(self, self._subs)

    def status(self) -> dict:
        act = self._active
        cs = self.comp.status()
        st = {
            "node": self.get_fully_qualified_name(),
            "state": "running" if act is not None else "no_calibration",
            "calibration": act.path if act is not None else self.p["calibration"] or None,
            "calibration_loaded": act is not None,
            "calibration_error": self._load_error,
            "error_model": bool(act.use_model) if act is not None else None,
            "mode": act.mode() if act is not None else None,
            "time_offset_s": self.comp.time_offset_s,
            "context_profiles": self.comp.context,
            "input_rate_hz": round(self._rate_in.rate(), 2),
            "output_rate_hz": round(self._rate_out.rate(), 2),
            "latency": self._latency.summary(),
            "profiles_in": cs["profiles_in"],
            "published": self._counts["published"],
            "backlog": self.comp.backlog,
            "pending_pose": cs["pending_pose"],
            "waiting_context": cs["waiting_context"],
            "drops": {"outside": cs["outside"], "gap": cs["gap"], "late": cs["late"],
                      "overload": cs["overload"], "stale": cs["stale"],
                      "no_calibration": self._counts["no_calibration"]},
            "rejected": {"messages": self._counts["rejected_messages"],
                         "units": self._counts["rejected_units"],
                         "encoder_samples": cs["encoder_rejected"]
                         + self._counts["encoder_axis_errors"],
                         "encoder_nonfinite": cs["encoder_nonfinite"],
                         "encoder_duplicate": cs["encoder_duplicate"]},
            "errors": cs["errors"] + self._counts["publish_errors"],
            "stream": {k: cs[k] for k in ("time_jumps", "epochs", "encoder_in", "forced",
                                          "outside_before", "outside_after",
                                          "outside_no_track")},
            "last_error": self.comp.last_error or self._last_reject,
            "qos": [s.describe() for s in self._subs],
            "tf": dict(self._tf_state),
            # points whose features the calibration has not seen, and what the policy did
            "support": (self._support.as_dict() if act is not None
                        and getattr(act.calibration, "support", None) is not None else None),
        }
        return st

    @safe_callback
    def publish_status(self) -> None:
        if self._closing:
            return
        st = self.status()
        level, msg = "ok", (f"{st['output_rate_hz']:.0f} clouds/s, latency p95 "
                            f"{st['latency']['p95_ms']} ms")
        if not st["calibration_loaded"]:
            level, msg = "error", f"no calibration loaded: {st['calibration_error'] or 'not set'}"
        elif st["drops"]["overload"] or st["drops"]["stale"] or st["errors"]:
            level, msg = "warn", f"overload / errors: {st['last_error']}"
        elif st["rejected"]["messages"] or st["rejected"]["units"]:
            level, msg = "warn", f"malformed messages refused: {st['last_error']}"
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [diagnostic_status(f"{NODE_NAME}: compensation", level, msg,
                                        {k: st[k] for k in ("calibration", "error_model",
                                                            "input_rate_hz", "output_rate_hz",
                                                            "latency", "drops", "rejected",
                                                            "backlog", "last_error")},
                                        hardware_id=self.p["profile_topic"])]
        try:
            self._pub_status.publish(json_string(st))
            self._pub_diag.publish(arr)
        except Exception as exc:  # noqa: BLE001
            self.get_logger().debug(f"status not published: {exc}")

    # ------------------------------------------------------------------ shutdown
    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        with self._flush_cv:
            self._flush_cv.notify_all()
        self._worker.join(timeout=10.0)
        self._reader.stop()
        self._closing = True


def main(args: list[str] | None = None) -> int:
    return run_node(CompensationNode, args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
