"""The calibration node's ``~/calibrate_axis`` (ROS-free): a frozen capture of sphere
stations on the rotary table → the axis fit of :func:`iabc_ros.app.rotary.calibrate_axis`
→ a new calibration directory ``<output_dir>/calibration_<UTC time>_axis`` with the
``rotary_axis`` section (and ``<output_dir>/latest`` pointing at it).

The hand-eye calibration the stations are measured with is the node's newest one,
``<output_dir>/latest`` (what ``~/calibrate`` wrote last), unless the parameter
``axis_calibration`` names another directory. The rotary joint's samples come with the
captured JointStates (:class:`RotarySamples`, kept by the node beside the capture buffer):
the same messages, so the same stamps, as ``iabc calibrate-axis`` reads from a bag.
"""

from __future__ import annotations

import os
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..calibration import calibfile
from ..core.errors import CalibrationError, IabcError
from ..io.rotary import RotaryJointError, RotaryTrack, check_rotary_units
from .calibrate import default_output_dir, link_latest, utc_stamp
from .inputs import capture_cell_points
from .rotary import calibrate_axis, rotary_for_points, save_axis_calibration
from .settings import InputSettings

__all__ = ["RotarySamples", "AxisCaptureJob", "calibrate_axis_capture", "axis_base_calibration"]

M = 1000.0  # m -> mm


@dataclass
class RotarySamples:
    """The rotary joint's samples of the captured JointStates (stamp ns, θ rad), in order.

    The node appends every JointState's sample while it captures (and the capture's encoder
    tail); :meth:`track` gives them to the axis job. Not thread-safe by itself."""

    joint: str = ""
    stamp_ns: list = field(default_factory=list)
    theta: list = field(default_factory=list)

    def add(self, stamp_ns: int, theta: float) -> None:
        if self.stamp_ns and int(stamp_ns) <= self.stamp_ns[-1]:
            return  # a repeat or an older sample: the axes' store refuses those too
        self.stamp_ns.append(int(stamp_ns))
        self.theta.append(float(theta))

    def clear(self, joint: str | None = None) -> None:
        self.stamp_ns.clear()
        self.theta.clear()
        if joint is not None:
            self.joint = str(joint)

    def __len__(self) -> int:
        return len(self.stamp_ns)

    def track(self, topic: str) -> RotaryTrack:
        """The samples as a :class:`~iabc_ros.io.rotary.RotaryTrack` (non-finite dropped)."""
        t = np.asarray(self.stamp_ns, dtype=np.int64)
        th = np.asarray(self.theta, dtype=np.float64)
        ok = np.isfinite(th)
        if not ok.any():
            raise RotaryJointError(f"the capture holds no sample of the rotary joint "
                                   f"'{self.joint}' on {topic}: set rotary_axis before "
                                   "~/start_capture")
        check_rotary_units(th[ok], self.joint, topic)
        return RotaryTrack(t[ok], th[ok], self.joint, topic)


@dataclass
class AxisCaptureJob:
    """What :func:`calibrate_axis_capture` did: state (done | failed | cancelled), the
    ``~/result`` document."""

    state: str
    result: dict


def axis_base_calibration(params: Mapping[str, Any]) -> Path:
    """The hand-eye calibration the stations are measured with: the parameter
    ``axis_calibration`` or ``<output_dir>/latest``.

    Raises:
        CalibrationError: neither exists (one line: what to do)."""
    named = str(params.get("axis_calibration") or "")
    if named:
        p = Path(os.path.expanduser(named))
        if not (p / calibfile.CALIBRATION_YAML).is_file():
            raise CalibrationError(f"axis_calibration {named}: no {calibfile.CALIBRATION_YAML} there")
        return p
    root = _out_root(params)
    latest = root / "latest"
    if not (latest / calibfile.CALIBRATION_YAML).is_file():
        raise CalibrationError(f"no hand-eye calibration to measure the stations with: call "
                               f"~/calibrate first (it writes {latest}) or set axis_calibration")
    return latest.resolve()


def _out_root(params: Mapping[str, Any]) -> Path:
    d = params.get("output_dir")
    return Path(os.path.expanduser(str(d))) if d else default_output_dir()


def calibrate_axis_capture(profiles: Any, encoders: Any, rotary: RotaryTrack,
                           params: Mapping[str, Any], *, cancel: threading.Event,
                           progress: Any = None) -> AxisCaptureJob:
    """The calibration node's ``~/calibrate_axis`` on a frozen capture.

    ``params``: the node's parameter values (SI). Never raises for bad data: the reason is
    in ``result["error"]`` (state failed)."""
    t0 = time.monotonic()
    result: dict = {"success": False, "job": "calibrate_axis"}
    state = "failed"
    inputs = InputSettings.from_values(params)
    try:
        base = axis_base_calibration(params)
        radius = float(params.get("sphere_radius") or 0.0) * M
        if not radius > 0:
            raise CalibrationError("the sphere radius is not set: set the sphere_radius "
                                   "parameter (metres)")
        if progress is not None:
            progress("synchronise", 0.0, "synchronising the buffer")
        kw = {k: v for k, v in inputs.load_kwargs().items()
              if k in ("time_offset_s", "max_encoder_gap_s")}
        points = capture_cell_points(profiles, encoders, profile_topic=inputs.profile_topic,
                                     encoder_topic=inputs.encoder_topic, **kw)
        pts, th, n_drop = rotary_for_points(points, rotary, **kw)
        if pts.scan.n_profiles == 0:
            raise RotaryJointError(f"no captured profile lies inside the record of the rotary "
                                   f"joint '{rotary.joint}'")
        if cancel.is_set():
            raise _Cancelled()
        calib = calibfile.load_calibration(base)
        outcome = calibrate_axis(pts, th, rotary, calib, radius,
                                 time_offset_s=float(kw.get("time_offset_s", 0.0)),
                                 progress=progress)
        outcome.summary["profiles_without_angle"] = n_drop
        outcome.summary["source"] = {"capture": True, "hand_eye_calibration": str(base),
                                     "profile_topic": inputs.profile_topic,
                                     "encoder_topic": inputs.encoder_topic}
        if cancel.is_set():
            raise _Cancelled()
        root = _out_root(params)
        path = save_axis_calibration(base, root / f"calibration_{utc_stamp()}_axis", outcome)
        link_latest(root, path)
        state = "done"
        result = {"success": True, "job": "calibrate_axis", "output_dir": str(path),
                  "hand_eye_calibration": str(base), "summary": outcome.summary,
                  "stations": [{"theta_rad": float(s.theta), "rmse_m": s.rmse / M,
                                "residual_m": (np.asarray(s.residual) / M).tolist(),
                                "n_points": int(s.n_points)} for s in outcome.stations],
                  "rejected_stations": outcome.rejected}
    except _Cancelled:
        state = "cancelled"
        result = {"success": False, "job": "calibrate_axis", "error": "cancelled"}
    except IabcError as exc:
        result = {"success": False, "job": "calibrate_axis", "error": str(exc)}
    except Exception as exc:  # noqa: BLE001 - report every failure, keep the node up
        traceback.print_exc(file=sys.stderr)
        result = {"success": False, "job": "calibrate_axis",
                  "error": f"{type(exc).__name__}: {exc}"}
    result.update({"state": state, "duration_s": round(time.monotonic() - t0, 3),
                   "profiles": profiles.n_profiles, "encoder_samples": len(encoders),
                   "rotary_samples": len(rotary),
                   "finished": datetime.now(timezone.utc).isoformat()})
    return AxisCaptureJob(state, result)


class _Cancelled(Exception):
    pass
