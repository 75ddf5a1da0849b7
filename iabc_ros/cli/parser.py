"""The `iabc` command line: every subcommand's arguments, and the one dispatch.

Parsing is cheap on purpose: this module imports only argparse and the settings schema
(:mod:`iabc_ros.app.settings`, which gives calibrate / compensate / verify / coverage their
flags). Each subcommand's handler module (``iabc_ros.cli.<job>``, or
:mod:`iabc_ros.nodes.tools` for the ROS helpers) is imported when that subcommand runs, so
``iabc compensate`` never loads scikit-learn and ``iabc --help`` loads nothing heavy.

Lengths on the command line are metres (like the topics); exit status 0 on success,
2 with a one-line ``iabc: error: ...`` on bad input; nothing half-written is left.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from .. import __version__
from ..app.settings import add_cli_options
from ..core.errors import IabcError

__all__ = ["main", "build_parser"]

EPILOG = """\
examples:
  iabc demo
  iabc simulate /tmp/sim --seed 3
  iabc calibrate bags/calibration --sphere-radius 0.0099969 --out /tmp/calib
  iabc compensate bags/big_sphere_pos1 --calibration /tmp/calib --out /tmp/big_iabc
  iabc verify bags/big_sphere_pos1 --calibration /tmp/calib --artifact sphere:0.0127075
  iabc export /tmp/calib --format urdf

All lengths are metres, angles radians, times seconds (REP 103). See README.md.
"""


class _Progress:
    """Progress lines on stderr (one line per stage, throttled), quiet with --quiet."""

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet
        self._last = 0.0
        self._stage = None
        self.t0 = time.monotonic()

    def __call__(self, stage: str, fraction: float = 0.0, message: str = "") -> None:
        if self.quiet:
            return
        now = time.monotonic()
        if stage == self._stage and now - self._last < 2.0 and (fraction or 0.0) < 1.0:
            return
        self._stage, self._last = stage, now
        pct = f"{100 * fraction:5.1f} %" if fraction is not None else ""
        print(f"[{now - self.t0:7.1f} s] {stage:<12} {pct} {message}", file=sys.stderr, flush=True)

    def bag(self, done: int, total: int) -> None:
        self("reading", done / max(total, 1), f"{done}/{total} messages")


#: argument groups of the settings flags in --help
_GROUPS = {"input": "input topics and synchronisation"}


class _handler:
    """``handler(args, progress) -> int`` of a subcommand, imported when it is called."""

    def __init__(self, module: str, name: str) -> None:
        self.module, self.name = module, name

    def __call__(self, args: argparse.Namespace, progress: Any = None) -> int:
        func: Callable[..., int] = getattr(importlib.import_module(self.module), self.name)
        return func(args, progress)

    def __repr__(self) -> str:
        return f"<iabc handler {self.module}.{self.name}>"


# ------------------------------------------------------------------ subcommand arguments
def add_simulate_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``iabc simulate OUT_DIR`` (lengths in metres, like the topics)."""
    parser.add_argument("out_dir", metavar="OUT_DIR", help="directory for the bags and truth.yaml")
    parser.add_argument("--seed", type=int, default=0, help="noise / dropout / clock seed (default 0)")
    parser.add_argument("--storage", choices=("sqlite3", "mcap"), default=None,
                        help="storage of every bag (default: sqlite3 calibration, mcap verification)")
    parser.add_argument("--error-field", choices=("default", "realistic", "none", "linear"), default="default",
                        help="systematic sensor error field (default: the realistic default)")
    parser.add_argument("--field-seed", type=int, default=0,
                        help="DefaultField coefficient seed (0 = nominal)")
    parser.add_argument("--field-scale", type=float, default=1.0, help="error field multiplier")
    parser.add_argument("--noise", type=float, default=None, metavar="M",
                        help="range noise sigma along z_s in metres (default 1.5e-6)")
    parser.add_argument("--pixels", type=int, default=None, help="pixels per profile (default 128 for the bundled bags; the sensor has 800)")
    parser.add_argument("--profile-rate", type=float, default=None, metavar="HZ",
                        help="profile rate (default 200)")
    parser.add_argument("--encoder-rate", type=float, default=None, metavar="HZ",
                        help="encoder sample rate (default 500)")
    parser.add_argument("--speed", type=float, default=None, metavar="M_S",
                        help="sweep speed in m/s (default 0.02)")
    parser.add_argument("--layers", type=int, nargs="+", default=None, metavar="N",
                        help="calibration layers: N (both) or NX NZ (default 5 5)")
    parser.add_argument("--latency", type=float, default=0.0, metavar="S",
                        help="profile stamp latency added to the exposure time, seconds")
    parser.add_argument("--unidirectional", action="store_true",
                        help="calibration sweeps all in the same direction")
    parser.add_argument("--lengthwise", type=int, nargs=2, default=[0, 0], metavar=("NB", "NZ"),
                        help="after the arcs, straight sweeps along the laser line at NB "
                             "out-of-plane angles x NZ depths, as iabc plan-path plans them "
                             "(default 0 0: none; the bundled bag and iabc plan-path have 5 5)")
    parser.add_argument("--paper-path", action="store_true",
                        help="the paper's calibration path: 10 x 10 arcs over 30 mm, whole arcs "
                             "recorded (use with --pixels 800 --profile-rate 500 for the real sensor)")
    parser.add_argument("--hand-eye", type=float, nargs=6, default=None,
                        metavar=("TX", "TY", "TZ", "A", "B", "C"),
                        help="true hand-eye: translation m, XYZ Euler rad")
    parser.add_argument("--scenarios", default="calibration,verification",
                        help="comma list: calibration, verification, or scenario names")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output")
    return parser


def add_report_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``iabc report DIR``."""
    parser.add_argument("calibration", type=Path, metavar="DIR", help="calibration directory")
    parser.add_argument("--out", type=Path, default=None,
                        help="HTML file to write (default: DIR/report.html; PNGs in report/ beside it)")
    parser.add_argument("--top", type=int, default=10, help="leaderboard rows shown (default: %(default)s)")
    parser.add_argument("--no-pdp", action="store_true", help="skip the PDP / ICE plots")
    parser.add_argument("--pdp-samples", type=int, default=500,
                        help="rows sampled for the PDP / ICE plots (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="subsample seed (default: %(default)s)")
    g = parser.add_argument_group("recompute the residuals from bags (when DIR has no residuals.npz)")
    g.add_argument("--bags", type=Path, nargs="+", default=None, metavar="BAG",
                   help="the calibration bags; topics, axis names and time offset default to the "
                        "calibration's own")
    g.add_argument("--profile-topic", default=None)
    g.add_argument("--encoder-topic", default=None)
    g.add_argument("--axis-names", nargs=3, default=None, metavar=("X", "Y", "Z"))
    g.add_argument("--time-offset", type=float, default=None, metavar="S")
    return parser


def add_coverage_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``iabc coverage BAG... --sphere-radius R`` (metres, radians)."""
    parser.add_argument("bags", nargs="+", type=Path, help="rosbag2 sphere scans (directories or files)")
    add_cli_options(parser, "coverage", _GROUPS)
    g = parser.add_argument_group("bins and thresholds")
    g.add_argument("--fov-half-width", type=float, default=0.0075, metavar="M",
                   help="x_s bins over ±this, m (default: %(default)s)")
    g.add_argument("--measuring-range", type=float, nargs=2, default=[0.072, 0.088], metavar=("DMIN", "DMAX"),
                   help="d_SZ bins over this range, m (default: 0.072 0.088)")
    g.add_argument("--angle-range", type=float, default=1.0, metavar="RAD",
                   help="α, β bins over ±this (default: %(default)s)")
    g.add_argument("--bins", type=int, default=10, help="bins per axis (default: %(default)s)")
    g.add_argument("--min-count", type=int, default=20, help="points for a bin to count as occupied (default: %(default)s)")
    g.add_argument("--min-occupied", type=float, default=0.8,
                   help="fraction of occupied bins needed (default: %(default)s)")
    g.add_argument("--angle-extent", type=float, default=0.7, metavar="RAD",
                   help="α and β must reach ±this (default: %(default)s)")
    g = parser.add_argument_group("output")
    g.add_argument("--json", type=Path, default=None, help="also write the report as JSON here")
    g.add_argument("--png", type=Path, default=None, help="also write the occupancy heat maps here")
    g.add_argument("--seed", type=int, default=0, help="subsample seed of the hand-eye solve (default: 0)")
    return parser


def add_plan_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``iabc plan-path`` (lengths in metres, angles in radians)."""
    parser.add_argument("--sphere-radius", type=float, required=True, metavar="R",
                        help="calibration sphere radius, metres (e.g. 0.0099969)")
    parser.add_argument("--sphere-center", type=float, nargs=3, default=[0.0, 0.0, 0.0],
                        metavar=("X", "Y", "Z"), help="sphere centre in the workpiece frame, m (default: origin)")
    parser.add_argument("--translation", type=float, nargs=3, required=True, metavar=("TX", "TY", "TZ"),
                        help="hand-eye translation guess t_TS (tool_T_lds), metres, e.g. 0.002 -0.001 -0.130")
    parser.add_argument("--angles", type=float, nargs=3, default=[0.0, 0.0, 0.0], metavar=("A", "B", "C"),
                        help="hand-eye orientation guess, XYZ Euler rad (R = Rx(a) Ry(b) Rz(c)); "
                             "the sensor must look down (default: 0 0 0)")
    g = parser.add_argument_group("sensor (default: Keyence LJ-V7060)")
    g.add_argument("--fov-width", type=float, default=0.015, metavar="W",
                   help="laser line width at the reference distance, m (default: %(default)s)")
    g.add_argument("--measuring-range", type=float, nargs=2, default=[0.072, 0.088],
                   metavar=("DMIN", "DMAX"),
                   help="measuring range as distance d_SZ from the emission point, m (default: 0.072 0.088)")
    g.add_argument("--emitter-z", type=float, default=0.080, metavar="Z",
                   help="virtual emission point z_L in the sensor frame, m (default: %(default)s)")
    g = parser.add_argument_group("path (defaults derived from the sensor and the sphere)")
    g.add_argument("--layers", type=int, nargs=2, default=[5, 5], metavar=("NX", "NZ"),
                   help="arcs: offsets along the laser line x depth layers (default: 5 5, with the "
                        "sweeps along the line; the paper's path is 10 10 with --lengthwise 0 0)")
    # = iabc_ros.plan.planning.DEFAULT_LENGTHWISE (not imported: --help stays light)
    g.add_argument("--lengthwise", type=int, nargs=2, default=[5, 5],
                   metavar=("NB", "NZ"),
                   help="then straight sweeps along the laser line: NB out-of-plane angles x NZ "
                        "depths, the sphere's crown passing every pixel (default: 5 5; "
                        "0 0 = the arcs alone). They show each pixel the sphere head-on, which "
                        "the arcs show only where a crown passes")
    g.add_argument("--lengthwise-beta", type=float, default=0.6, metavar="RAD",
                   help="largest out-of-plane angle of the lengthwise sweeps (default: %(default)s)")
    g.add_argument("--x-span", type=float, default=None, metavar="M",
                   help="extent of the offsets along the laser line, m (default: fov + 2 r sin(max-angle))")
    g.add_argument("--y-span", type=float, default=None, metavar="M",
                   help="chord of each arc across the laser line, m (default: 2 r)")
    g.add_argument("--arc-radius", type=float, default=None, metavar="M",
                   help="radius of the sweep arcs, m (default: 1.25 r)")
    g.add_argument("--crown-depths", type=float, nargs=2, default=None, metavar=("ZFIRST", "ZLAST"),
                   help="z_s of the sphere crown at the first / last layer, m "
                        "(default: range top - 1/16 range, range bottom + 1/8 range)")
    g.add_argument("--max-angle", type=float, default=0.7, metavar="RAD",
                   help="in-plane angle reached at the line ends by the outermost offsets (default: 0.7)")
    g.add_argument("--speed", type=float, default=0.020, metavar="M_S",
                   help="sweep speed, m/s (default: %(default)s)")
    g.add_argument("--transit-speed", type=float, default=None, metavar="M_S",
                   help="speed between sweeps, m/s (default: 2 x speed)")
    g.add_argument("--unidirectional", action="store_true",
                   help="every sweep in the same direction (lifted returns)")
    g.add_argument("--record-half-width", type=float, default=None, metavar="M",
                   help="record only while the laser plane is within this distance of the sphere "
                        "centre, m (default: whole arcs)")
    g.add_argument("--chord-tolerance", type=float, default=5e-6, metavar="M",
                   help="largest chord sagitta replacing the arcs, m (default: %(default)s)")
    g = parser.add_argument_group("output")
    g.add_argument("--out", type=Path, required=True,
                   help="directory for calibration_path.csv / .yaml / .ngc")
    g.add_argument("--trigger-on", default=None, metavar="BLOCK",
                   help="G-code block that starts recording, e.g. 'M62 P0' (with --trigger-off)")
    g.add_argument("--trigger-off", default=None, metavar="BLOCK", help="block that stops recording")
    g.add_argument("--approach-clearance", type=float, default=0.020, metavar="M",
                   help="lift before the rapid approach to the start, m (default: %(default)s)")
    g.add_argument("--check", action="store_true",
                   help="simulate the path with the project's synthetic cell (guess = truth) and "
                        "run the coverage check on the simulated scan; exit status 1 if it does not pass")
    g.add_argument("--overwrite", action="store_true", help="replace existing files")
    return parser


def _parse_bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("true", "1", "yes", "on"):
        return True
    if t in ("false", "0", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def add_ros_subcommands(sub: Any) -> None:
    """Add play / call / echo / status to the ``iabc`` subparsers."""
    p = sub.add_parser("play", help="play a rosbag2 onto its topics (rclpy)",
                       description="Publish the messages of a rosbag2 (sqlite3 or mcap) with "
                                   "their recorded header stamps, at the recorded rate (or "
                                   "--rate X, or --fast), RELIABLE with a deep queue, after "
                                   "waiting for subscribers.")
    p.add_argument("bag", type=Path, help="bag directory or .mcap/.db3 file")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--rate", type=float, default=None, help="playback speed factor (default 1)")
    g.add_argument("--fast", action="store_true", help="as fast as the subscribers take it")
    p.add_argument("--topics", nargs="+", default=None, metavar="T",
                   help="only these topics (default: every topic with an rclpy type)")
    p.add_argument("--loop", action="store_true", help="play again and again (SIGINT stops)")
    p.add_argument("--wait-subscribers", type=float, default=10.0, metavar="S",
                   help="wait up to S seconds for a subscriber on every topic (default "
                        "%(default)s; 0 = do not wait)")
    p.add_argument("--settle", type=float, default=1.0, metavar="S",
                   help="seconds to wait after the subscribers are matched, so that their "
                        "side of the match completes too (default %(default)s)")
    p.add_argument("--qos-depth", type=int, default=1000, help="publisher queue depth")
    p.add_argument("--best-effort", action="store_true",
                   help="publish BEST_EFFORT (like many sensor drivers) instead of RELIABLE")
    p.add_argument("--ack-timeout", type=float, default=300.0, metavar="S",
                   help="at the end, wait up to S seconds until the subscribers acknowledged "
                        "every message (exit 1 if not; default %(default)s)")
    p.add_argument("--ack-every", type=int, default=0, metavar="N",
                   help="wait for the subscribers' acknowledgements every N messages "
                        "(slow flow control; default 0 = only at the end)")
    p.add_argument("--quiet-play", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(func=_handler("iabc_ros.nodes.tools", "cmd_play"))

    p = sub.add_parser("call", help="call a std_srvs Trigger / SetBool service (rclpy)",
                       description="Call a service and print the response as JSON; exit 0 "
                                   "if success is true, 1 if false, 3 on timeout.")
    p.add_argument("service", help="e.g. /iabc_calibration/calibrate")
    p.add_argument("type", nargs="?", default=None,
                   help="trigger (default) | setbool | std_srvs/srv/Trigger | "
                        "std_srvs/srv/SetBool")
    p.add_argument("--data", type=_parse_bool, default=None, metavar="true|false",
                   help="SetBool request data")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="give up after S seconds, waiting for the service included "
                        "(default 10)")
    p.add_argument("--settle", type=float, default=0.5, metavar="S",
                   help="wait S seconds after the service is found before calling, so that "
                        "the server has discovered this caller and its response is not "
                        "dropped (default 0.5; 0 calls at once)")
    p.set_defaults(func=_handler("iabc_ros.nodes.tools", "cmd_call"))

    p = sub.add_parser("echo", help="print the messages of a topic (rclpy)",
                       description="Print the data of std_msgs/String messages (the nodes' "
                                   "status and result JSON), one per line, and any other "
                                   "message type as one JSON object per line (~/hand_eye, "
                                   "/tf_static). Transient-local topics (~/result, "
                                   "~/hand_eye, /tf_static) deliver their last message.")
    p.add_argument("topic")
    p.add_argument("--once", action="store_true", help="exit after the first message")
    p.add_argument("--count", type=int, default=None, help="exit after N messages")
    p.add_argument("--match", default=None, metavar="TEXT",
                   help="only messages containing TEXT")
    p.add_argument("--timeout", type=float, default=0.0, metavar="S",
                   help="give up after S seconds (exit 3 if nothing arrived); 0 = no limit")
    p.set_defaults(func=_handler("iabc_ros.nodes.tools", "cmd_echo"))

    p = sub.add_parser("status", help="print one ~/status message of a node (rclpy)")
    p.add_argument("node", nargs="?", default="iabc_calibration",
                   help="iabc_calibration (default) or iabc_compensation")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S")
    p.set_defaults(func=_handler("iabc_ros.nodes.tools", "cmd_status"))


def _add_window_argument(parser: argparse.ArgumentParser) -> None:
    """``--window-points``: how ``iabc compensate / verify`` run (memory), not a setting."""
    parser.add_argument("--window-points", type=int, default=None, metavar="N",
                        help="profiles are compensated in windows of about N points, which sets "
                             "the peak memory (~0.3 GB at the default, +0.25 GB per million "
                             "points); a bag of at most N points is compensated at once, as is "
                             "any bag with 0 (default: 250000, "
                             "iabc_ros.app.replay.DEFAULT_WINDOW_POINTS)")


def _add_calibration_io(parser: argparse.ArgumentParser, command: str, overwrite_help: str) -> None:
    """The sphere-scan bags, the settings flags, ``--out`` and ``--overwrite`` of ``iabc
    calibrate`` and ``iabc calibrate-axis``."""
    parser.add_argument("bags", nargs="+", type=Path, help="rosbag2 directories or .mcap/.db3 files")
    add_cli_options(parser, command, _GROUPS)
    parser.add_argument("--out", type=Path, required=True, help="calibration directory to write")
    parser.add_argument("--overwrite", action="store_true", help=overwrite_help)


# ------------------------------------------------------------------ the parser


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="iabc",
        description="IABC hand-eye + laser-line sensor error calibration for on-machine measuring cells.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--version", action="version", version=f"iabc_ros {__version__}")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    # calibrate ---------------------------------------------------------------------
    p = sub.add_parser("calibrate", help="calibrate hand-eye + error model from sphere-scan bags",
                       description="Run IABC (Kernel 1 + AutoML Kernel 2, iterated) on one or more "
                                   "rosbag2 sphere scans and write a calibration directory.")
    _add_calibration_io(p, "calibrate", "replace an existing calibration directory")
    p.set_defaults(func=_handler("iabc_ros.cli.calibrate", "cmd_calibrate"))

    # calibrate-axis ----------------------------------------------------------------
    p = sub.add_parser("calibrate-axis", help="calibrate a rotary table's axis from sphere stations",
                       description="Measure the calibration sphere fixed on the rotary table at "
                                   "each station (table still) with a calibration's hand-eye and "
                                   "error model, fit the axis (direction, origin of the turning "
                                   "workpiece frame) and write a new calibration directory with a "
                                   "rotary_axis section; the input calibration is not changed.")
    _add_calibration_io(p, "calibrate-axis", "replace an existing --out directory")
    p.set_defaults(func=_handler("iabc_ros.cli.rotary", "cmd_calibrate_axis"))

    # compensate --------------------------------------------------------------------
    p = sub.add_parser("compensate", help="write /iabc/points (workpiece frame) for a bag",
                       description="Apply a calibration to the profiles of a bag and write the "
                                   "compensated clouds, exactly as the compensation node publishes them. "
                                   "Any length in bounded memory: the scan is compensated in windows "
                                   "of profiles (the same output as the whole scan at once). "
                                   "The windows run in worker processes (--workers) or on a Dask "
                                   "cluster (--dask-scheduler, several bags there as one task "
                                   "each; not both): the same output bags. Ctrl-C leaves no "
                                   "output bag but those of bags finished before.")
    p.add_argument("bag", type=Path, nargs="+",
                   help="input bag; several: each compensated on its own into OUT/<its name>")
    p.add_argument("--out", type=Path, required=True,
                   help="output bag (several input bags: a directory for their output bags)")
    p.add_argument("--storage", choices=["sqlite3", "mcap"], default="mcap", help="output storage (default: mcap)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output bag")
    _add_window_argument(p)
    add_cli_options(p, "compensate", _GROUPS)
    p.set_defaults(func=_handler("iabc_ros.cli.compensate", "cmd_compensate"))

    # verify ------------------------------------------------------------------------
    p = sub.add_parser("verify", help="fit a reference artifact: size deviation and form RMSE",
                       description="Compensate a verification scan with IABC and with the traditional "
                                   "hand-eye, fit the artifact geometrically, and print both.")
    p.add_argument("bag", type=Path)
    p.add_argument("--artifact", required=True, metavar="KIND:SIZE",
                   help="sphere:R (radius), cylinder:D (diameter), step:H (height), metres; or plane "
                        "(a flat plate: form RMSE / flatness, and with --plane its offset)")
    p.add_argument("--plane", type=float, nargs=6, default=None,
                   metavar=("X", "Y", "Z", "NX", "NY", "NZ"),
                   help="the true plane of --artifact plane: a point (m) and its normal in the "
                        "workpiece frame; the offset is measured along the normal")
    p.add_argument("--box", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                   help="crop to this workpiece-frame box first, metres")
    p.add_argument("--json", type=Path, help="also write the results as JSON here")
    p.add_argument("--report", type=Path, default=None, metavar="OUT.html",
                   help="also plot the residuals to the fitted artifact against x_s and alpha, "
                        "traditional and IABC side by side: a self-contained HTML page, or a PNG "
                        "when OUT ends in .png (the scan is compensated once more, in memory)")
    _add_window_argument(p)
    add_cli_options(p, "verify", _GROUPS)
    p.set_defaults(func=_handler("iabc_ros.cli.verify", "cmd_verify"))

    # simulate ----------------------------------------------------------------------
    p = sub.add_parser("simulate", help="the synthetic cell: write simulated bags + truth.yaml",
                       description="Ray-cast the laser fan against the calibration sphere and the "
                                   "verification artifacts, apply an error field, noise and dropouts, "
                                   "and write rosbag2 files with a truth.yaml.")
    add_simulate_arguments(p)
    p.set_defaults(func=_handler("iabc_ros.cli.simulate", "cmd_simulate"))

    # report, coverage, plan-path -----------------------------------------------------
    p = sub.add_parser("report", help="plots for a calibration directory (HTML + PNG)",
                       description="Write report.html (RMSE per iteration, leaderboard, residuals, "
                                   "coverage, PDP/ICE of the error model) for a calibration directory.")
    add_report_arguments(p)
    p.set_defaults(func=_handler("iabc_ros.cli.quality", "cmd_report"))

    p = sub.add_parser("coverage", help="how well a sphere scan covers x_s, d_SZ, alpha, beta",
                       description="Check a calibration scan's feature coverage before calibrating "
                                   "(exit 1 when it is too thin for a reliable error model).")
    add_coverage_arguments(p)
    p.set_defaults(func=_handler("iabc_ros.cli.quality", "cmd_coverage"))

    p = sub.add_parser("plan-path", help="calibration path (paper Fig. 7) as waypoints and G-code",
                       description="Plan the sphere calibration path from the sensor range, the sphere "
                                   "and the hand-eye guess; write CSV/YAML waypoints (metres) and G-code.")
    add_plan_arguments(p)
    p.set_defaults(func=_handler("iabc_ros.cli.plan", "cmd_plan_path"))

    # demo --------------------------------------------------------------------------
    p = sub.add_parser("demo", help="end to end on the bundled bags: calibrate, compensate, verify",
                       description="Calibrate on bags/ (manifest bags/demo.yaml), compensate every "
                                   "verification scan with the traditional method and with IABC, "
                                   "and print one comparison table.")
    p.add_argument("--bags", type=Path, default=None, help="folder with demo.yaml (default: the bundled bags/)")
    p.add_argument("--out", type=Path, default=Path("iabc_demo_output"),
                   help="where the calibration and the compensated bags go (default: %(default)s)")
    p.add_argument("--preset", choices=["fast", "paper"], default="fast")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--json", type=Path, help="also write the table as JSON here")

    p.set_defaults(func=_handler("iabc_ros.cli.demo", "cmd_demo"))

    # export ------------------------------------------------------------------------
    p = sub.add_parser("export", help="a calibration's TF transforms: URDF, "
                                      "static_transform_publisher or YAML",
                       description="Write tool -> sensor (the hand-eye) and base -> workpiece "
                                   "(identity) as the compensation node publishes them on "
                                   "/tf_static: a URDF <joint> snippet (URDF rpy, converted: the "
                                   "XYZ Euler angles are not rpy), the Jazzy "
                                   "static_transform_publisher command lines, or plain YAML.")
    p.add_argument("calibration", metavar="CAL", help="calibration directory")
    p.add_argument("--format", choices=("urdf", "static-tf", "yaml"), default="yaml",
                   help="output format (default: %(default)s)")
    p.add_argument("--hand-eye", choices=("traditional", "final"), default=None,
                   help="which hand-eye (default: the calibration's frames.tf_hand_eye, "
                        "traditional: valid for uncompensated points; final only with the "
                        "error model)")
    for frame in ("base", "tool", "sensor", "workpiece"):
        p.add_argument(f"--{frame}-frame", default=None, metavar="FRAME",
                       help=f"{frame} frame name (default: calibration.yaml's)")
    p.add_argument("--out", type=Path, default=None, help="write here instead of stdout")
    p.set_defaults(func=_handler("iabc_ros.cli.export", "cmd_export"))

    # build-kernels -----------------------------------------------------------------
    p = sub.add_parser("build-kernels", help="compile the kernels ahead of time (faster start-up)",
                       description="Compile the package's Numba kernels ahead of time into a "
                                   "library in ~/.cache/iabc_ros/kernels (or $IABC_KERNEL_DIR), "
                                   "for this source, Numba and CPU (~1 min, needs a C compiler). "
                                   "Processes then load it instead of starting Numba's JIT: "
                                   "~1 s of CPU less for every iabc compensate / verify and "
                                   "node start-up. Without it (or with IABC_NO_AOT=1) the JIT "
                                   "serves, with the same results bit for bit.")
    p.add_argument("--force", action="store_true", help="rebuild even if it is up to date")
    p.add_argument("--check", action="store_true",
                   help="only say whether it is built (exit 1 if not)")
    p.add_argument("--json", action="store_true", help="with --check: the status as JSON")
    p.add_argument("--verbose", action="store_true", help="show the C compiler's commands")
    p.set_defaults(func=_handler("iabc_ros.cli.kernels", "cmd_build_kernels"))

    # ROS helpers (rclpy, imported when they run) -------------------------------------
    add_ros_subcommands(sub)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not args.command:
        ap.print_help()
        return 2
    progress = _Progress(args.quiet)
    if args.command in ("compensate", "verify"):
        from ..core.memory import keep_freed_memory

        keep_freed_memory()   # windows reuse freed memory instead of faulting it in again
    try:
        return int(args.func(args, progress) or 0)
    except IabcError as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"iabc: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("iabc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
