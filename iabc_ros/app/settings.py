"""Every setting of a calibration and a compensation, once.

:data:`OPTIONS` is the schema: each :class:`Option` has its name (the node parameter of
DESIGN §2), its SI default, its ``iabc`` flag, the nodes that declare it, the allowed values
and the help text. The command line (:func:`add_cli_options`, :func:`values_from_args`), the
two nodes (their parameters are declared from it) and the library (:class:`InputSettings`,
:class:`CalibrationSettings`, :class:`CompensationSettings`, in library units) are all built
from this one table, so a flag and a parameter cannot drift apart: same name, same default,
same check (``test/app/test_settings.py`` holds every flag and every parameter to it).

Conventions where a ROS parameter cannot be "unset": ``profile_time_offset`` NaN = the
calibration's ``time_offset_s`` (compensation) or 0 (calibration); ``sphere_radius`` 0 = not
set yet (the calibration node refuses ``~/calibrate`` until it is); ``max_carried`` 0 = all
finalists; ``max_angle`` 0 = no angle limit; empty strings = the library default.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field, fields
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from ..calibration.modeltable import DEFAULT_UNSEEN_FILL, UNSEEN_ALPHA_MAX, UNSEEN_FILLS
from ..core.errors import CalibrationError, IabcError
from ..core.sync import DEFAULT_MAX_ENCODER_GAP_S
from ..io.joints import AxisError, check_axis_names

__all__ = ["Option", "OPTIONS", "option", "check_value", "node_options", "cli_options",
           "add_cli_options", "values_from_args", "input_kwargs", "InputSettings", "CalibrationSettings",
           "CompensationSettings", "SettingsError", "RELIABILITY_CHOICES", "PRESETS"]

PRESETS = ("fast", "paper")
RELIABILITY_CHOICES = ("auto", "reliable", "best_effort")
NORMALS = ("", "organised", "organised-2d", "open3d")
# Kernel 2's modes (calibration.automl.SEARCH_MODES / LATER_CANDIDATES_MODES; spelled here so
# that parsing a command line does not import scikit-learn; a test keeps them equal)
SEARCH_MODES = ("auto", "exhaustive", "halving")
LATER_CANDIDATES = ("auto", "all", "finalists")
POLICIES = ("clip", "zero", "nan")
CAL, COMP = "calibration", "compensation"
BOTH = (CAL, COMP)
M = 1000.0  # metres -> mm
#: calibration.yaml's frames and the options that name them
_FRAMES = (("base", "base_frame"), ("tool", "tool_frame"), ("sensor", "sensor_frame"),
           ("workpiece", "workpiece_frame"))


class SettingsError(IabcError):
    """A setting has a value outside what it allows (one-line reason)."""


# --------------------------------------------------------------------------- checks
def _finite(v: Any) -> bool:
    try:
        return math.isfinite(float(v)) and not isinstance(v, bool)
    except (TypeError, ValueError):
        return False


def _int_at_least(lo: int, extra: Sequence[int] = ()) -> Callable[[str, Any], str | None]:
    def check(name: str, v: Any) -> str | None:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or \
                (v < lo and v not in extra):
            more = "".join(f" (or {e})" for e in extra)
            return f"{name} must be an integer >= {lo}{more}, got {v!r}"
        return None
    return check


def _positive(unit: str = "") -> Callable[[str, Any], str | None]:
    def check(name: str, v: Any) -> str | None:
        if not _finite(v) or not float(v) > 0.0:
            return f"{name} must be > 0{unit}, got {v!r}"
        return None
    return check


def _non_negative(unit: str = " s (0 = off)") -> Callable[[str, Any], str | None]:
    def check(name: str, v: Any) -> str | None:
        if not _finite(v) or float(v) < 0.0:
            return f"{name} must be >= 0{unit}, got {v!r}"
        return None
    return check


def _radius(name: str, v: Any, startup: bool = False) -> str | None:
    if not _finite(v):
        return f"{name} must be a finite number of metres, got {v!r}"
    if startup and float(v) == 0.0:
        return None  # not set yet
    if not 0.0 < float(v) <= 1.0:
        return (f"{name} must be > 0 and <= 1 m (it is in metres, e.g. 0.0099969), "
                f"got {v!r}")
    return None


def _metres_up_to_1(name: str, v: Any) -> str | None:
    if not _finite(v) or not 0.0 < float(v) <= 1.0:
        return f"{name} must be > 0 and <= 1 m, got {v!r}"
    return None


def _centre(name: str, v: Any) -> str | None:
    v = list(v) if v is not None else []
    if len(v) != 3 or not all(_finite(x) for x in v):
        return f"{name} must be 3 finite numbers (metres), got {v!r}"
    if max(abs(float(x)) for x in v) > 100.0:
        return f"{name} must be in metres (|value| <= 100)"
    return None


def _axes(name: str, v: Any) -> str | None:
    try:
        check_axis_names(list(v))
    except (AxisError, TypeError) as exc:
        return str(exc)
    return None


def _time_offset(name: str, v: Any) -> str | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return f"{name} must be a number of seconds (or NaN)"
    if not math.isnan(f) and (not math.isfinite(f) or abs(f) > 10.0):
        return f"{name} must be NaN or within ±10 s, got {v!r}"
    return None


def _hand_eye_guess(name: str, v: Any) -> str | None:
    v = list(v) if v is not None else []
    if len(v) not in (0, 6) or not all(_finite(x) for x in v):
        return f"{name} must be empty or [tx, ty, tz (m), a, b, c (rad)]"
    return None


def _string(name: str, v: Any) -> str | None:
    return None if isinstance(v, str) else f"{name} must be a string"


def _frame(name: str, v: Any) -> str | None:
    if not isinstance(v, str) or not v:
        return f"{name} must be a non-empty string"
    return None


def _angle(name: str, v: Any) -> str | None:
    if not _finite(v) or not 0.0 <= float(v) <= math.pi:
        return f"{name} must be in [0, pi] rad (0 = no limit), got {v!r}"
    return None


def _fraction(name: str, v: Any) -> str | None:
    if not _finite(v) or not 0.0 <= float(v) < 1.0:
        return f"{name} must be in [0, 1), got {v!r}"
    return None


# --------------------------------------------------------------------------- schema
@dataclass(frozen=True)
class Option:
    """One setting (see the module docstring).

    Attributes:
        name: node parameter name and key of the values (snake_case, DESIGN §2).
        default: SI value (metres, radians, seconds).
        help: what it does (SI units named).
        flag: the ``iabc`` flag, or None (a node-only setting).
        commands: the ``iabc`` subcommands that offer the flag.
        nodes: the nodes that declare the parameter.
        choices: the allowed values, if a closed set.
        check: ``check(name, value) -> reason | None`` beyond ``choices``.
        constraints: the allowed values in words (ParameterDescriptor.additional_constraints).
        read_only: the node reads it once at start-up.
        type_: ROS parameter type when the default cannot tell it (``double_array`` ...).
        dynamic: dynamic typing (an optional array whose default is []).
        nargs, metavar: for argparse.
        cli_default: the flag's default when it differs in form, not meaning (argparse
            ``None`` for "not given" of a required or optional value).
        required: the flag is required on the command line.
    """

    name: str
    default: Any
    help: str
    flag: str | None = None
    commands: tuple[str, ...] = ()
    nodes: tuple[str, ...] = ()
    choices: tuple = ()
    check: Callable[..., str | None] | None = None
    constraints: str = ""
    read_only: bool = False
    type_: str | None = None
    dynamic: bool = False
    nargs: int | None = None
    metavar: Any = None
    required: bool = False

    @property
    def description(self) -> str:  # ParameterDescriptor.description
        return self.help

    def reason(self, value: Any, *, startup: bool = False) -> str | None:
        """None if ``value`` is acceptable, else the one-line reason."""
        if self.choices:
            if value not in self.choices:
                shown = ", ".join(repr(c) if c == "" else str(c) for c in self.choices)
                return f"{self.name} must be one of {shown}, got {value!r}"
            return None
        if self.check is None:
            return None
        if self.check is _radius:
            return _radius(self.name, value, startup=startup)
        return self.check(self.name, value)


_INPUT_CMDS = ("calibrate", "compensate", "verify", "coverage", "calibrate-axis")
_COMP_CMDS = ("compensate", "verify")

OPTIONS: tuple[Option, ...] = (
    # ---- inputs and synchronisation (both nodes, calibrate / compensate / verify)
    Option("profile_topic", "/lds/profile",
           "sensor_msgs/PointCloud2 laser profiles in the sensor frame (x, z in metres)",
           "--profile-topic", _INPUT_CMDS, BOTH, check=_string, read_only=True, metavar="TOPIC"),
    Option("encoder_topic", "/axes/joint_states",
           "sensor_msgs/JointState axis positions (metres)",
           "--encoder-topic", _INPUT_CMDS, BOTH, check=_string, read_only=True, metavar="TOPIC"),
    Option("axis_names", ["x", "y", "z"], "joint names of the X, Y, Z axes in the JointState",
           "--axis-names", _INPUT_CMDS, BOTH, check=_axes, constraints="3 different names",
           nargs=3, metavar=("X", "Y", "Z")),
    Option("profile_time_offset", math.nan,
           "seconds added to every profile stamp for the pose lookup (drivers that stamp on "
           "receipt); NaN = the calibration's time_offset_s when compensating, 0 when "
           "calibrating", "--time-offset", _INPUT_CMDS, BOTH, check=_time_offset,
           constraints="NaN or finite, |offset| <= 10 s", metavar="S"),
    Option("max_encoder_gap", DEFAULT_MAX_ENCODER_GAP_S,
           "largest gap (s) between the two encoder samples bracketing a profile; profiles "
           "across a longer gap are dropped and counted", "--max-encoder-gap", _INPUT_CMDS,
           BOTH, check=_positive(" s"), constraints="> 0", metavar="S"),
    Option("rotary_axis", "",
           "joint name of the rotary table's axis in the JointState (radians, right-handed "
           "about the axis direction); empty = none: a 3-axis cell, or the joint a rotary "
           "calibration names", "--rotary-axis", ("calibrate-axis",), BOTH, check=_string,
           metavar="NAME"),
    # ---- the calibration (calibration node, iabc calibrate)
    Option("sphere_radius", 0.0,
           "calibration sphere radius in metres (e.g. 0.0099969); 0 = not set, ~/calibrate "
           "refuses until it is", "--sphere-radius", ("calibrate", "coverage", "calibrate-axis"), (CAL,),
           check=_radius,
           constraints="0 < r <= 1 m", metavar="R", required=True),
    Option("sphere_center", [0.0, 0.0, 0.0],
           "calibration sphere centre in the workpiece frame, metres [x, y, z]",
           "--sphere-center", ("calibrate", "coverage"), (CAL,), check=_centre,
           constraints="3 finite values", nargs=3, metavar=("X", "Y", "Z")),
    Option("emitter_z", 0.080,
           "z of the virtual emission point z_L of the laser fan in the sensor frame, metres "
           "(LJ-V7060: 0.080)", "--emitter-z", ("calibrate", "coverage"), (CAL,), check=_metres_up_to_1,
           constraints="> 0, <= 1 m", metavar="Z"),
    Option("preset", "fast", "AutoML candidates: fast (ray-constrained trend + trees) or "
           "paper (the paper's 108 candidates)", "--preset", ("calibrate",), (CAL,),
           choices=PRESETS, constraints="fast | paper"),
    Option("search", "auto",
           "AutoML search: halving (successive halving on growing subsamples, the finalists "
           "cross-validated on all points), exhaustive (every candidate on all points), "
           "auto = the preset's default (halving)", "--search", ("calibrate",), (CAL,),
           choices=SEARCH_MODES, constraints="auto | exhaustive | halving"),
    Option("later_candidates", "auto",
           "AutoML candidates of IABC iterations >= 2: all, finalists (those that reached the "
           "last round of iteration 1), auto = the preset's default (finalists for both)",
           "--later-candidates", ("calibrate",), (CAL,),
           choices=LATER_CANDIDATES,
           constraints="auto | all | finalists"),
    Option("max_carried", 0, "at most this many finalists carried into the later iterations "
           "(0 = all)", "--max-carried", ("calibrate",), (CAL,), check=_int_at_least(0),
           constraints=">= 0", metavar="N"),
    Option("max_points", 250_000, "random subsample used for training", "--max-points",
           ("calibrate",), (CAL,), check=_int_at_least(1000), constraints=">= 1000",
           metavar="N"),
    Option("cv_folds", 3, "cross-validation folds", "--cv-folds", ("calibrate",), (CAL,),
           check=_int_at_least(2), constraints=">= 2"),
    Option("max_iterations", 5, "IABC iterations at most", "--max-iterations", ("calibrate",),
           (CAL,), check=_int_at_least(0), constraints=">= 0"),
    Option("min_improvement", 0.01,
           "an IABC iteration must lower the sphere RMSE by this fraction for the iteration "
           "to go on", "--min-improvement", ("calibrate",), (CAL,), check=_fraction,
           constraints="0 <= f < 1", metavar="F"),
    Option("seed", 0, "random seed (same seed, same data -> same numbers)", "--seed",
           ("calibrate",), (CAL,), check=_int_at_least(0), constraints=">= 0"),
    Option("workers", 1, "parallel worker processes: AutoML candidates (calibrate), windows "
           "of a bag (compensate, verify); -1 = all cores", "--workers",
           ("calibrate", *_COMP_CMDS), (CAL,), check=_int_at_least(1, extra=(-1,)),
           constraints=">= 1 or -1"),
    Option("dask_scheduler", "",
           "Dask scheduler address (e.g. tcp://10.0.0.5:8786) for Kernel 2 (calibrate), the "
           "windows of a bag or a fleet of bags (compensate, verify: bags, outputs and spools "
           "on a filesystem the workers share); empty = local",
           "--dask-scheduler", ("calibrate", *_COMP_CMDS), (CAL,), check=_string,
           metavar="ADDRESS"),
    Option("residual", "tls", "Kernel 1 residual: tls or lls", "--residual", ("calibrate",),
           (CAL,), choices=("tls", "lls"), constraints="tls | lls"),
    Option("loss", "linear", "Kernel 1 loss: linear or huber", "--loss", ("calibrate",),
           (CAL,), choices=("linear", "huber"), constraints="linear | huber"),
    Option("method", "trf", "Kernel 1 solver: trf or lm", "--method", ("calibrate",), (CAL,),
           choices=("trf", "lm"), constraints="trf | lm"),
    Option("estimate_time_offset", False,
           "also solve the constant profile-stamp offset (s, tool position at stamp + offset; "
           "the time offset is the starting value); needs a path that reverses direction",
           "--estimate-time-offset", ("calibrate",), (CAL,)),
    Option("policy", "clip",
           "what the error model does with features outside its trained range: clip to the "
           "range, zero = no correction there, nan = drop the point", "--policy",
           ("calibrate",), (CAL,), choices=POLICIES, constraints="clip | zero | nan"),
    Option("cv_groups", "blocks",
           "Kernel 2's cross-validation folds: blocks (whole blocks of 50 profiles per fold: "
           "a model is scored on profiles it has not seen, so it cannot win by memorising "
           "neighbours) or random (points, the paper's KFold)", "--cv-groups", ("calibrate",),
           (CAL,), choices=("blocks", "random"), constraints="blocks | random"),
    Option("trim_sigma", 6.0,
           "drop Kernel-2 training targets more than this many robust sigmas off a quick "
           "model (spikes, multiple reflections, dust); 0 = keep all", "--trim-sigma",
           ("calibrate",), (CAL,), check=_non_negative(" (0 = off)"), constraints=">= 0",
           metavar="K"),
    Option("support_policy", "",
           "points whose features the calibration has not seen (outside the model's support): "
           "profile = a profile mostly outside is not corrected, point = each such point is not "
           "corrected, none = the model everywhere; empty = the calibration's (profile)",
           "--support-policy", ("calibrate", *_COMP_CMDS), BOTH,
           choices=("", "profile", "point", "none"), constraints="'' | profile | point | none"),
    Option("max_angle", 0.0,
           "|alpha|, |beta| beyond this (rad) get the policy too (the paper trusts the model "
           "up to 0.7); 0 = no limit", "--max-angle", ("calibrate",), (CAL,), check=_angle,
           constraints="0 <= a <= pi", metavar="RAD"),
    Option("unseen_fill", DEFAULT_UNSEEN_FILL,
           f"the table near normal incidence (|alpha| <= {UNSEEN_ALPHA_MAX:g} rad) where the scan did not show "
           "that part of the laser line at that angle: line = interpolated along the line "
           "between the places it showed (no structure the sphere never showed there), "
           "layers = that, and the table between the scan's depth layers interpolated along "
           "d_SZ, model = the model's own values", "--unseen-fill", ("calibrate",), (CAL,),
           choices=UNSEEN_FILLS, constraints=" | ".join(UNSEEN_FILLS)),
    Option("tabulate", True,
           "tabulate the error model on a 4-D grid after calibrating (the fast compensation "
           "path)", "--tabulate", ("calibrate",), (CAL,)),
    # ---- the compensation (compensation node, iabc compensate / verify)
    Option("calibration", "",
           "calibration directory (written by iabc calibrate / the calibration node); empty "
           "= none yet", "--calibration", (*_COMP_CMDS, "calibrate-axis"), (COMP,), check=_string,
           required=True, metavar="DIR"),
    Option("output_topic", "/iabc/points",
           "compensated clouds (sensor_msgs/PointCloud2, x y z float32 metres)",
           "--output-topic", ("compensate",), (COMP,), check=_string, read_only=True,
           metavar="TOPIC"),
    Option("workpiece_frame", "workpiece",
           "TF frame of the workpiece: frame_id of the compensated clouds (and of the "
           "calibration node's sphere marker and capture cloud)", "--workpiece-frame",
           ("calibrate", "compensate"), BOTH, check=_frame, metavar="FRAME"),
    Option("base_frame", "base", "TF frame of the robot base (the axes' frame B)",
           "--base-frame", ("calibrate",), BOTH, check=_frame, metavar="FRAME"),
    Option("tool_frame", "tool", "TF frame of the tool flange (moved by the axes, parallel to B)",
           "--tool-frame", ("calibrate",), BOTH, check=_frame, metavar="FRAME"),
    Option("sensor_frame", "lds", "TF frame of the laser-line sensor (the profiles' frame S)",
           "--sensor-frame", ("calibrate",), BOTH, check=_frame, metavar="FRAME"),
    Option("use_error_model", True,
           "true: the final hand-eye + the error model (IABC); false: the final hand-eye only "
           "(also the compensation node's ~/set_error_model)", "--error-model", _COMP_CMDS,
           (COMP,)),
    Option("traditional", False,
           "the iteration-0 (traditional) hand-eye without error model (overrides "
           "use_error_model)", "--traditional", _COMP_CMDS, (COMP,)),
    Option("threads", 2,
           "threads for the normals and the model lookup (the compiled kernels release the "
           "GIL; the result does not depend on it)", "--threads", _COMP_CMDS, (COMP,),
           check=_int_at_least(1), constraints=">= 1"),
    Option("exact_model", False,
           "predict with the error model itself instead of its tabulation (error_table.npz, "
           "the fast default; see docs/PERFORMANCE.md for its error vs the model)",
           "--exact-model", _COMP_CMDS, (COMP,)),
    Option("normals", "",
           "normal estimation for the error model: organised (profile grid + separable 1-D "
           "geometric refits), organised-2d (2-D height-field refit, ~1.4x the time), open3d "
           "(the paper's KD-tree path); empty = organised", "--normals", ("compensate",),
           (COMP,), choices=NORMALS, constraints="'' | organised | organised-2d | open3d"),
    # ---- the calibration node's capture and outputs
    Option("output_dir", "",
           "where calibrations (calibration_<time>/, latest -> newest) and saved captures "
           "(capture_<time>/) go; empty = $ROS_HOME/iabc (~/.ros/iabc)", nodes=(CAL,),
           check=_string),
    Option("axis_calibration", "",
           "the hand-eye calibration directory ~/calibrate_axis measures the table's sphere "
           "stations with; empty = <output_dir>/latest (the newest ~/calibrate)", nodes=(CAL,),
           check=_string),
    Option("preview_hand_eye", [],
           "optional [tx, ty, tz (m), a, b, c (rad)] tool_T_lds guess: at stop_capture the "
           "buffer is shown (marker + cloud) with it before any calibration", nodes=(CAL,),
           check=_hand_eye_guess, constraints="empty or 6 finite values", dynamic=True),
    Option("capture_cloud_max_points", 200_000,
           "at most this many points on ~/capture_cloud (random subsample)", nodes=(CAL,),
           check=_int_at_least(0), constraints=">= 0"),
    Option("max_capture_points", 50_000_000,
           "buffer limit (valid points); further profiles are dropped and counted",
           nodes=(CAL,), check=_int_at_least(1), constraints=">= 1"),
    Option("capture_storage", "mcap", "rosbag2 storage of ~/save_capture (mcap: Jazzy's "
           "default)", nodes=(CAL,),
           choices=("sqlite3", "mcap"), constraints="sqlite3 | mcap"),
    Option("spool", True, "spool the capture to disk as it is buffered (recovered after a "
           "crash)", nodes=(CAL,), read_only=True),
    Option("spool_dir", "",
           "directory of the capture spool <node name>.spool; empty = <output_dir>/spool",
           nodes=(CAL,), check=_string, read_only=True),
    # ---- the compensation node's stream
    Option("context_profiles", -1,
           "neighbouring profiles on each side needed by the normals; -1 = the organised "
           "normals' half window (2)", nodes=(COMP,), check=_int_at_least(-1),
           constraints=">= -1", read_only=True),
    Option("flush_timeout", 0.5,
           "seconds without profiles or encoders after which the profiles the encoder samples "
           "cover are decided and, if none waits for a later encoder sample, the scan is "
           "finished like the end of an offline scan", nodes=(COMP,), check=_positive(),
           constraints="> 0"),
    Option("encoder_wait", 10.0,
           "seconds without input after which profiles newer than the last encoder sample stop "
           "waiting for it (dropped and counted as outside, like offline) and the scan is "
           "finished; 0 = wait until encoder samples come, ~/flush, a new scan or "
           "max_pending_profiles", nodes=(COMP,), check=_non_negative(), constraints=">= 0"),
    Option("max_block_profiles", 200, "profiles compensated together at most", nodes=(COMP,),
           check=_int_at_least(1), constraints=">= 1"),
    Option("max_backlog_profiles", 5000,
           "profiles waiting for compensation beyond which the oldest are not published "
           "(counted as overload drops)", nodes=(COMP,), check=_int_at_least(1),
           constraints=">= 1"),
    Option("max_pending_profiles", 20_000,
           "profiles waiting for an encoder sample newer than their stamp beyond which the "
           "oldest are decided without one (dropped and counted as outside / gap): bounds the "
           "memory when the encoder stream stalls or lags", nodes=(COMP,),
           check=_int_at_least(1), constraints=">= 1", read_only=True),
    Option("max_latency", 2.0,
           "seconds: a profile whose cloud would be published later than this after it "
           "arrived is not computed (overload drop; it still serves as a neighbour); 0 = no "
           "limit (e.g. to play a bag faster than real time)", nodes=(COMP,),
           check=_non_negative(), constraints=">= 0"),
    Option("max_age", 0.0,
           "seconds: a profile whose header stamp is older than the node clock minus this "
           "when its turn comes is not computed (stale drop; it still serves as a neighbour). "
           "Needs stamps on the node's clock: synchronised clocks live, use_sim_time:=true "
           "with a bag played with --clock. 0 (default) = off", nodes=(COMP,),
           check=_non_negative(), constraints=">= 0"),
    Option("output_depth", 1000, "output queue depth (messages)", nodes=(COMP,),
           check=_int_at_least(1), constraints=">= 1", read_only=True),
    # ---- both nodes: QoS and status
    Option("qos_reliability", "auto",
           "input QoS: auto (RELIABLE, BEST_EFFORT while a best-effort publisher is on the "
           "topic), reliable, best_effort", nodes=BOTH, choices=RELIABILITY_CHOICES,
           constraints="auto | reliable | best_effort", read_only=True),
    Option("qos_depth", 10_000,
           "input queue depth of both topics (messages); 1000 gives a much lower latency under "
           "overload but loses encoder samples when a bag is played with iabc play --fast "
           "(docs/RELIABILITY.md)", nodes=BOTH, check=_int_at_least(10), constraints=">= 10",
           read_only=True),
    Option("status_rate", 1.0, "~/status and /diagnostics rate (Hz)", nodes=BOTH,
           check=_positive(" Hz"), constraints="> 0", read_only=True),
)

_BY_NAME = {o.name: o for o in OPTIONS}


def option(name: str) -> Option:
    return _BY_NAME[name]


def check_value(name: str, value: Any, *, startup: bool = False) -> str | None:
    """None if ``value`` is acceptable for the setting ``name``, else the reason (SI units).
    Unknown names are accepted (they are not settings of this package)."""
    o = _BY_NAME.get(name)
    return None if o is None else o.reason(value, startup=startup)


def node_options(node: str) -> list[Option]:
    """The parameters a node declares (``"calibration"`` or ``"compensation"``), in order."""
    return [o for o in OPTIONS if node in o.nodes]


def cli_options(command: str) -> list[Option]:
    return [o for o in OPTIONS if o.flag and command in o.commands]


# --------------------------------------------------------------------------- command line
def add_cli_options(parser: argparse.ArgumentParser, command: str,
                    group_titles: Mapping[str, str] | None = None) -> None:
    """Add the flags of ``command`` to ``parser`` (dest = the option name, SI values)."""
    titles = dict(group_titles or {})
    groups: dict[str, Any] = {}
    for o in cli_options(command):
        kind = ("input" if o.name in _INPUT_NAMES else "main")
        target = parser
        if kind in titles:
            if kind not in groups:
                groups[kind] = parser.add_argument_group(titles[kind])
            target = groups[kind]
        kw: dict[str, Any] = {"dest": o.name, "help": _cli_help(o)}
        if isinstance(o.default, bool):
            if o.default:
                kw["action"] = argparse.BooleanOptionalAction
                kw["default"] = True
            else:
                kw["action"] = "store_true"
            target.add_argument(o.flag, **kw)
            continue
        if o.nargs:
            kw["nargs"] = o.nargs
            kw["type"] = type(o.default[0]) if o.default else float
        else:
            kw["type"] = type(o.default)
        if o.choices:
            kw["choices"] = [c for c in o.choices if c != ""]
        if o.metavar is not None:
            kw["metavar"] = o.metavar
        elif kw.get("type") is int and not o.choices:
            kw["metavar"] = "N"
        if o.required:
            kw["required"] = True
        else:
            kw["default"] = list(o.default) if isinstance(o.default, list) else o.default
        target.add_argument(o.flag, **kw)


_INPUT_NAMES = {"profile_topic", "encoder_topic", "axis_names", "profile_time_offset",
                "max_encoder_gap"}


def _cli_help(o: Option) -> str:
    text = o.help.replace("%", "%%")
    if o.required:
        return text.split("; 0 = not set")[0].split("; empty = none")[0]
    if isinstance(o.default, bool):
        return text
    d = o.default
    shown = " ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in d) \
        if isinstance(d, list) else (repr(d) if d == "" else f"{d:g}" if isinstance(d, float)
                                     else str(d))
    return f"{text} (default: {shown})"


def values_from_args(args: argparse.Namespace, command: str) -> dict[str, Any]:
    """{option name: SI value} of ``command``'s flags, each checked.

    Raises:
        SettingsError: a value the option refuses (the one-line reason).
    """
    out = {}
    for o in cli_options(command):
        v = getattr(args, o.name, o.default)
        if isinstance(v, tuple):
            v = list(v)
        reason = o.reason(v)
        if reason:
            raise SettingsError(f"{o.flag}: {reason}")
        out[o.name] = v
    return out


def input_kwargs(args: argparse.Namespace, calibration: Any = None) -> dict[str, Any]:
    """``load_cell_points`` keyword arguments of a subcommand's input flags (``args.command``);
    the time offset NaN (not given) becomes the calibration's ``time_offset_s`` (or 0)."""
    values = values_from_args(args, args.command)
    return InputSettings.from_values(values).resolved(calibration).load_kwargs()


def _values(values: Mapping[str, Any], names: Iterable[str]) -> dict[str, Any]:
    return {n: values.get(n, _BY_NAME[n].default) for n in names}


# --------------------------------------------------------------------------- library objects
@dataclass
class InputSettings:
    """Topics and synchronisation of a job (SI: seconds). ``time_offset_s`` NaN = the
    calibration's value (compensation) or 0 (calibration): :meth:`resolved`."""

    profile_topic: str = option("profile_topic").default
    encoder_topic: str = option("encoder_topic").default
    axis_names: tuple = tuple(option("axis_names").default)
    time_offset_s: float = option("profile_time_offset").default
    max_encoder_gap_s: float = option("max_encoder_gap").default

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> "InputSettings":
        v = _values(values, _INPUT_NAMES)
        return cls(str(v["profile_topic"]), str(v["encoder_topic"]),
                   tuple(str(a) for a in v["axis_names"]), float(v["profile_time_offset"]),
                   float(v["max_encoder_gap"]))

    def resolved(self, calibration: Any = None) -> "InputSettings":
        """A copy with a real time offset: NaN → ``calibration.time_offset_s`` (or 0)."""
        off = self.time_offset_s
        if math.isnan(off):
            off = float(getattr(calibration, "time_offset_s", 0.0) or 0.0) \
                if calibration is not None else 0.0
        return InputSettings(self.profile_topic, self.encoder_topic, self.axis_names, off,
                             self.max_encoder_gap_s)

    def load_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`iabc_ros.app.inputs.load_cell_points`."""
        off = 0.0 if math.isnan(self.time_offset_s) else self.time_offset_s
        return dict(profile_topic=self.profile_topic, encoder_topic=self.encoder_topic,
                    axis_names=tuple(self.axis_names), time_offset_s=float(off),
                    max_encoder_gap_s=float(self.max_encoder_gap_s))


def _d(name: str, scale: float = 1.0) -> Any:
    """The library default of a field: the option's SI default in library units."""
    d = option(name).default
    if isinstance(d, list):
        return tuple(float(v) * scale for v in d)
    return d * scale if scale != 1.0 else d


@dataclass
class CalibrationSettings:
    """What a calibration run needs besides the points (library units: mm, rad).

    The node parameters and the ``iabc calibrate`` flags map one to one onto these
    (:data:`OPTIONS`; :meth:`from_values`); the defaults are the options' defaults.
    """

    sphere_radius_mm: float
    sphere_center_mm: tuple = _d("sphere_center", M)
    emitter_z_mm: float = _d("emitter_z", M)
    preset: str = _d("preset")
    #: Kernel-2 search: 'auto' (the preset's default: halving), 'exhaustive', 'halving'
    search: str = _d("search")
    #: Kernel-2 candidates of IABC iterations >= 2: 'auto' (the preset's default: 'finalists'
    #: for both), 'all', 'finalists' (``iabc.IabcConfig.later_candidates``)
    later_candidates: str = _d("later_candidates")
    #: at most this many finalists carried into the later iterations (None = all)
    max_carried: int | None = None
    max_points: int = _d("max_points")
    cv_folds: int = _d("cv_folds")
    max_iterations: int = _d("max_iterations")
    seed: int = _d("seed")
    workers: int = _d("workers")
    dask_scheduler: str | None = None
    residual: str = _d("residual")
    loss: str = _d("loss")
    method: str = _d("method")
    time_offset_s: float = 0.0
    estimate_time_offset: bool = _d("estimate_time_offset")
    policy: str = _d("policy")
    max_angle: float | None = None
    #: Kernel 2's CV folds ('blocks' of profiles, or 'random' points)
    cv_groups: str = _d("cv_groups")
    #: robust trimming of the training targets (robust sigmas; None = off)
    trim_sigma: float | None = _d("trim_sigma")
    #: the support policy recorded for compensation ('profile', 'point', 'none')
    support_policy: str = "profile"
    #: an iteration must lower the sphere RMSE by this fraction for IABC to go on (the
    #: paper stops when the RMSE rises; gains after the first iteration are < 1 % here)
    min_improvement: float = _d("min_improvement")
    #: tabulate the error model on a 4-D grid after calibration (the fast compensation
    #: path, :mod:`iabc_ros.calibration.modeltable`)
    tabulate: bool = _d("tabulate")
    #: the table at unseen (x_s, α) cells near normal incidence ('line' / 'layers' / 'model',
    #: :func:`iabc_ros.calibration.modeltable.fill_unseen_along_line`)
    unseen_fill: str = _d("unseen_fill")
    #: the table's grid; None = :data:`iabc_ros.calibration.modeltable.DEFAULT_SHAPE`
    table_shape: tuple | None = None
    #: TF frame names recorded in calibration.yaml (base, tool, sensor, workpiece)
    frames: dict = field(default_factory=lambda: {k: option(n).default for k, n in _FRAMES})

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> "CalibrationSettings":
        """From SI option values (CLI flags or node parameters); absent ones take the
        options' defaults. The time offset NaN means 0 (the starting value)."""
        names = [o.name for o in OPTIONS if CAL in o.nodes or "calibrate" in o.commands]
        v = _values(values, names)
        off = float(v["profile_time_offset"])
        return cls(
            sphere_radius_mm=float(v["sphere_radius"]) * M,
            sphere_center_mm=tuple(float(x) * M for x in v["sphere_center"]),
            emitter_z_mm=float(v["emitter_z"]) * M, preset=str(v["preset"]),
            search=str(v["search"]), later_candidates=str(v["later_candidates"]),
            max_carried=int(v["max_carried"]) or None, max_points=int(v["max_points"]),
            cv_folds=int(v["cv_folds"]), max_iterations=int(v["max_iterations"]),
            seed=int(v["seed"]), workers=int(v["workers"]),
            dask_scheduler=str(v["dask_scheduler"]) or None, residual=str(v["residual"]),
            loss=str(v["loss"]), method=str(v["method"]),
            time_offset_s=0.0 if math.isnan(off) else off,
            estimate_time_offset=bool(v["estimate_time_offset"]), policy=str(v["policy"]),
            max_angle=float(v["max_angle"]) or None,
            cv_groups=str(v["cv_groups"]), trim_sigma=float(v["trim_sigma"]) or None,
            support_policy=str(v["support_policy"]) or "profile",
            min_improvement=float(v["min_improvement"]), tabulate=bool(v["tabulate"]),
            unseen_fill=str(v["unseen_fill"]),
            frames={k: str(v[n]) for k, n in _FRAMES})

    def validate(self) -> None:
        """Raise CalibrationError with a one-line reason for an impossible setting."""
        if not np.isfinite(self.sphere_radius_mm) or self.sphere_radius_mm <= 0:
            raise CalibrationError(f"sphere radius must be positive, got {self.sphere_radius_mm / 1000:g} m")
        if self.sphere_radius_mm > 500:
            raise CalibrationError(
                f"sphere radius {self.sphere_radius_mm / 1000:g} m is implausible: give metres, not millimetres")
        if self.preset not in PRESETS:
            raise CalibrationError(f"unknown preset {self.preset!r}: use fast or paper")
        if self.search not in SEARCH_MODES:
            raise CalibrationError(f"unknown search {self.search!r}: use {', '.join(SEARCH_MODES)}")
        if self.later_candidates not in LATER_CANDIDATES:
            raise CalibrationError(f"unknown later_candidates {self.later_candidates!r}: use auto, all or finalists")
        if self.max_carried is not None and self.max_carried < 1:
            raise CalibrationError(f"max_carried must be at least 1, got {self.max_carried}")
        if self.max_points < 1000:
            raise CalibrationError(f"max_points must be at least 1000, got {self.max_points}")
        if self.cv_folds < 2:
            raise CalibrationError(f"cv_folds must be at least 2, got {self.cv_folds}")
        if self.max_iterations < 0:
            raise CalibrationError("max_iterations must be >= 0")
        if self.workers < 1 and self.workers != -1:
            raise CalibrationError("workers must be >= 1 (or -1 for all cores)")
        if not 1.0 <= self.emitter_z_mm <= 10_000.0:
            raise CalibrationError(f"emitter_z {self.emitter_z_mm / 1000:g} m is implausible (metres expected)")
        if self.policy not in POLICIES:
            raise CalibrationError(f"unknown policy {self.policy!r}: use {', '.join(POLICIES)}")
        if self.unseen_fill not in UNSEEN_FILLS:
            raise CalibrationError(f"unknown unseen_fill {self.unseen_fill!r}: use {', '.join(UNSEEN_FILLS)}")


@dataclass
class CompensationSettings:
    """How a job compensates (``iabc compensate / verify``, the compensation node)."""

    calibration: str = option("calibration").default
    output_topic: str = option("output_topic").default
    workpiece_frame: str = option("workpiece_frame").default
    use_error_model: bool = option("use_error_model").default
    traditional: bool = option("traditional").default
    threads: int = option("threads").default
    exact_model: bool = option("exact_model").default
    #: None = the library default (organised)
    normals: str | None = None
    #: None = the calibration's (``iabc_ros.calibration.support``)
    support_policy: str | None = None

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> "CompensationSettings":
        names = [f.name for f in fields(cls)]
        v = _values(values, names)
        return cls(str(v["calibration"]), str(v["output_topic"]), str(v["workpiece_frame"]),
                   bool(v["use_error_model"]), bool(v["traditional"]),
                   max(int(v["threads"]), 1), bool(v["exact_model"]), str(v["normals"]) or None,
                   str(v["support_policy"]) or None)

    def compensate_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`iabc_ros.app.compensate.compensate_cell_points`."""
        return dict(traditional=self.traditional, normals=self.normals,
                    use_error_model=self.use_error_model, exact_model=self.exact_model,
                    threads=self.threads, support_policy=self.support_policy)

