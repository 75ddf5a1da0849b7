"""Helpers for the DDS tests of the nodes (real processes on localhost), plus quick
checks of the helpers' own pieces that need no DDS traffic.

Every process gets the environment of the test run (conftest: HOME, ROS_LOG_DIR,
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a random ROS_DOMAIN_ID).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
VENV_BIN = Path(sys.executable).parent
PY = sys.executable

#: What the node tests calibrate with: the bundled sphere's radius (m), one BLAS/OpenMP
#: thread per process, and a small, fast solve (node parameters / their CLI spelling).
RADIUS = 0.0099969
ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
SOLVE = dict(preset="fast", max_points=3000, max_iterations=1, cv_folds=2, seed=0)


def node_exe(name: str) -> list[str]:
    """The console script if installed next to the interpreter, else ``python -m``."""
    exe = VENV_BIN / name
    if exe.exists():
        return [str(exe)]
    return [PY, "-m", f"iabc_ros.nodes.{name}"]


def iabc_cmd(*args: str) -> list[str]:
    return [PY, "-m", "iabc_ros.cli", *args]


def ros_params(**params) -> list[str]:
    out = ["--ros-args"]
    for k, v in params.items():
        if isinstance(v, (list, tuple)):
            v = "[" + ",".join(json.dumps(x) if isinstance(x, str) else repr(x) for x in v) + "]"
        elif isinstance(v, bool):
            v = "true" if v else "false"
        out += ["-p", f"{k}:={v}"]
    return out


class Proc:
    """A child process with its output collected in the background."""

    def __init__(self, cmd: list[str], name: str, env: dict | None = None,
                 cwd: str | Path | None = None) -> None:
        self.name = name
        self.cmd = cmd
        e = dict(os.environ)
        e.setdefault("PYTHONUNBUFFERED", "1")
        e["RCUTILS_LOGGING_BUFFERED_STREAM"] = "0"
        if env:
            e.update(env)
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, env=e, cwd=cwd or ROOT)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def wait_for(self, text: str, timeout: float = 30.0) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if any(text in ln for ln in self.lines):
                return
            if self.p.poll() is not None:
                time.sleep(0.2)
                if any(text in ln for ln in self.lines):
                    return
                raise AssertionError(f"{self.name} exited ({self.p.returncode}) before "
                                     f"{text!r}:\n{self.output}")
            time.sleep(0.05)
        raise AssertionError(f"{self.name}: no {text!r} within {timeout} s:\n{self.output}")

    def wait(self, timeout: float = 60.0) -> int:
        try:
            rc = self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait(5)
            raise AssertionError(f"{self.name} did not exit within {timeout} s:\n{self.output}")
        self._t.join(5)
        return rc

    def sigint(self, timeout: float = 30.0) -> int:
        """SIGINT, then wait; the exit status (must be 0 for the nodes)."""
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
        return self.wait(timeout)

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(5)


@pytest.fixture
def procs():
    """Start processes with procs(cmd, name); whatever is still running at the end is
    killed (the test itself checks the exit codes of the ones it stops)."""
    started: list[Proc] = []

    def start(cmd, name, **kw):
        p = Proc(cmd, name, **kw)
        started.append(p)
        return p

    yield start
    for p in started:
        p.kill()


def run(cmd: list[str], timeout: float = 60.0, check: bool = True,
        env: dict | None = None) -> subprocess.CompletedProcess:
    e = dict(os.environ)
    e.setdefault("PYTHONUNBUFFERED", "1")
    if env:
        e.update(env)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=e, cwd=ROOT)
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} -> {r.returncode}\nstdout:\n{r.stdout}\n"
                             f"stderr:\n{r.stderr}")
    return r


def call(service: str, *extra: str, timeout: float = 20.0, check: bool = True) -> dict:
    """``iabc call`` in its own process; the parsed JSON response."""
    r = run(iabc_cmd("call", service, *extra, "--timeout", str(timeout)),
            timeout=timeout + 30, check=False)
    try:
        resp = json.loads(r.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        raise AssertionError(f"iabc call {service}: no JSON ({r.returncode}):\n{r.stdout}\n"
                             f"{r.stderr}") from None
    resp["returncode"] = r.returncode
    if check and r.returncode != 0:
        raise AssertionError(f"iabc call {service} failed: {resp}\n{r.stderr}")
    return resp


def echo_once(topic: str, timeout: float = 30.0, match: str | None = None) -> dict:
    args = ["echo", topic, "--once", "--timeout", str(timeout)]
    if match:
        args += ["--match", match]
    r = run(iabc_cmd(*args), timeout=timeout + 30)
    return json.loads(r.stdout.strip().splitlines()[-1])


def wait_status(node: str, pred, timeout: float = 60.0, what: str = "") -> dict:
    """Poll ``iabc status`` style via echo until pred(status) holds."""
    t_end = time.monotonic() + timeout
    last = None
    while time.monotonic() < t_end:
        try:
            last = echo_once(f"/{node}/status", timeout=10)
        except (AssertionError, subprocess.TimeoutExpired):
            continue
        if pred(last):
            return last
        time.sleep(0.3)
    raise AssertionError(f"/{node}/status never {what}; last: {json.dumps(last, indent=1)}")


class Watch:
    """A long-running ``iabc echo TOPIC`` process; JSON messages as they arrive
    (cheaper than a process per look: discovery alone takes a second or two)."""

    def __init__(self, start, topic: str) -> None:
        self.topic = topic
        self.p = start(iabc_cmd("echo", topic), f"echo {topic}")

    def messages(self) -> list[dict]:
        out = []
        for ln in list(self.p.lines):
            if ln.startswith("{"):
                try:
                    out.append(json.loads(ln))
                except ValueError:
                    pass
        return out

    def wait(self, pred, timeout: float = 60.0, what: str = "", since: int = 0) -> dict:
        """The first message (from index ``since``) with pred(msg) true."""
        t_end = time.monotonic() + timeout
        while True:
            msgs = self.messages()
            for m in msgs[since:]:
                if pred(m):
                    return m
            if time.monotonic() > t_end:
                last = msgs[-1] if msgs else None
                raise AssertionError(f"{self.topic} never {what} within {timeout} s; last: "
                                     f"{json.dumps(last, indent=1)}\n{self.p.output[-3000:]}")
            time.sleep(0.1)

    def count(self) -> int:
        return len(self.messages())


def make_bags(out: Path, *, calibration: bool = True, verification: bool = True,
              n_layers=(3, 3), seed: int = 1) -> dict:
    """Small simulated bags written in the test (fast): {'calibration': path, 'verify': path}."""
    from iabc_ros.io.bag import write_cell_bag
    from iabc_ros.sim.scenarios import calibration_scenario, verification_scenarios

    out.mkdir(parents=True, exist_ok=True)
    res = {}
    if calibration:
        scan, enc, _ = calibration_scenario(seed=seed, n_layers=n_layers).run()
        res["calibration"] = write_cell_bag(out / "calibration", scan, enc, storage="sqlite3")
    if verification:
        scen = verification_scenarios(seed=seed, names=["big_sphere_pos1"])[0]
        scan, enc, _ = scen.run()
        res["verify"] = write_cell_bag(out / "verify", scan, enc, storage="mcap")
    return res


def offline_calibrate(bag, out, radius: float, solve: list[str]):
    """What ``iabc calibrate BAG --sphere-radius R <solve> --out OUT`` computes (its
    implementation, in this process, single-threaded like the nodes under test, without
    the HTML report the command adds)."""
    from threadpoolctl import threadpool_limits

    from iabc_ros.cli.parser import build_parser
    from iabc_ros.cli.calibrate import calibrate_bags
    from iabc_ros.app.settings import input_kwargs as _input_kwargs
    from iabc_ros.cli.calibrate import settings_from_args as _settings_from_args

    args = build_parser().parse_args(["calibrate", str(bag), "--sphere-radius", str(radius),
                                      *solve, "--out", str(out)])
    with threadpool_limits(limits=1):  # = OMP_NUM_THREADS=1 of the node
        return calibrate_bags(args.bags, _settings_from_args(args),
                              input_kwargs=_input_kwargs(args), out=args.out,
                              write_report=False)


# ----------------------------------------------------------------------------- quick checks


@pytest.mark.ros
def test_parameter_validation_rejects_bad_values():
    pytest.importorskip("rclpy")
    from iabc_ros.nodes.calibration_node import validate_parameter as vcal
    from iabc_ros.nodes.compensation_node import validate_parameter as vcomp

    assert vcal("sphere_radius", -0.01) and "metres" in vcal("sphere_radius", -0.01)
    assert vcal("sphere_radius", 9.9969)  # millimetres given
    assert vcal("sphere_radius", 0.0) and vcal("sphere_radius", 0.0, startup=True) is None
    assert vcal("sphere_radius", 0.0099969) is None
    assert "fast, paper" in vcal("preset", "slow")
    assert vcal("sphere_center", [0.0, 0.0]) and vcal("sphere_center", [0, 0, 0.1]) is None
    assert vcal("axis_names", ["x", "x", "z"]) and vcal("axis_names", ["a", "b", "c"]) is None
    assert vcal("max_points", 10) and vcal("cv_folds", 1) and vcal("workers", 0)
    assert vcal("max_encoder_gap", 0.0) and vcal("emitter_z", 80.0)
    assert vcal("preview_hand_eye", [1.0]) and vcal("preview_hand_eye", []) is None
    assert vcal("qos_reliability", "sometimes")
    assert vcomp("normals", "kdtree") and vcomp("normals", "") is None
    assert vcomp("normals", "organised-2d") is None
    assert vcomp("threads", 0) and vcomp("threads", 2) is None
    assert vcomp("profile_time_offset", float("nan")) is None
    assert vcomp("profile_time_offset", 20.0)
    assert vcomp("workpiece_frame", "") and vcomp("max_block_profiles", 0)
    assert vcomp("max_age", -1.0) and vcomp("max_age", 0.0) is None
    assert vcomp("encoder_wait", float("inf")) and vcomp("encoder_wait", 0.0) is None
    assert vcomp("qos_depth", 5) and vcomp("qos_depth", 1000) is None


def test_tools_parser_and_handlers():
    import argparse

    from iabc_ros.cli.parser import build_parser

    ap = build_parser()
    a = ap.parse_args(["play", "some_bag", "--fast", "--topics", "/a", "/b", "--loop"])
    assert a.fast and a.topics == ["/a", "/b"] and a.loop and callable(a.func)
    a = ap.parse_args(["call", "/iabc_compensation/set_error_model", "setbool", "--data",
                       "false"])
    assert a.data is False and a.type == "setbool"
    a = ap.parse_args(["echo", "/iabc_calibration/result", "--once", "--timeout", "5"])
    assert a.once and a.timeout == 5.0
    with pytest.raises(SystemExit):
        ap.parse_args(["play", "bag", "--fast", "--rate", "2"])
    assert isinstance(ap, argparse.ArgumentParser)


@pytest.mark.ros
def test_cdr_codec_equals_rclpy():
    """The nodes' raw CDR paths: encode gives the message rclpy would send; decode +
    parse_profile == parse_profile of the rclpy message, for an odd layout too."""
    pytest.importorskip("rclpy")
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import PointCloud2, PointField

    from iabc_ros.io.cdr import decode_pointcloud2, encode_xyz_cloud
    from iabc_ros.nodes.common import xyz_cloud_msg
    from iabc_ros.io.cloud import parse_profile

    xyz = np.random.default_rng(0).random((2 * 40, 3)).astype(np.float32)
    xyz[::7] = np.nan
    raw = encode_xyz_cloud(1_700_000_000_123_456_789, "workpiece", 2, 40, xyz)
    ref = xyz_cloud_msg(1_700_000_000_123_456_789, "workpiece", 2, 40, xyz)
    assert len(raw) == len(serialize_message(ref))  # (alignment padding bytes are undefined)
    back = deserialize_message(raw, PointCloud2)
    assert back == ref  # every field, data included
    # odd input layout: intensity between x and z, float64 z, row padding, 2 rows
    dt = np.dtype({"names": ["x", "i", "z"], "formats": ["<f4", "<u2", "<f8"],
                   "offsets": [0, 4, 8], "itemsize": 24})
    arr = np.zeros((2, 50), dt)
    arr["x"] = np.random.default_rng(1).random((2, 50))
    arr["z"] = np.random.default_rng(2).random((2, 50))
    arr["x"][0, 3] = np.nan
    rows = [np.concatenate([np.frombuffer(arr[r].tobytes(), np.uint8), np.zeros(8, np.uint8)])
            for r in range(2)]
    m = PointCloud2(height=2, width=50, point_step=24, row_step=24 * 50 + 8, is_dense=False,
                    fields=[PointField(name="x", offset=0, datatype=7, count=1),
                            PointField(name="intensity", offset=4, datatype=4, count=1),
                            PointField(name="z", offset=8, datatype=8, count=1)],
                    data=np.concatenate(rows).tobytes())
    m.header.frame_id = "lds"
    m.header.stamp.sec, m.header.stamp.nanosec = 5, 7
    a, b = parse_profile(m), parse_profile(decode_pointcloud2(serialize_message(m)))
    for f in ("x_m", "z_m", "pixel"):
        assert np.array_equal(getattr(a, f), getattr(b, f))
    assert (b.stamp_ns, b.frame_id, b.height, b.width) == (5_000_000_007, "lds", 2, 50)
    from iabc_ros.core.errors import CloudError

    with pytest.raises(CloudError):
        decode_pointcloud2(serialize_message(m)[:60])


@pytest.mark.ros
def test_call_times_out_without_service():
    """A real process: no such service -> exit 3 after --timeout, JSON on stdout."""
    r = run(iabc_cmd("call", "/no_such_node/trigger", "--timeout", "1"), check=False,
            timeout=60)
    assert r.returncode == 3, r.stderr
    assert json.loads(r.stdout)["success"] is False


@pytest.mark.ros
def test_play_loop_sigint_exits_0(tmp_path):
    """``iabc play --loop`` runs until SIGINT, then exits 0 (no rclpy abort)."""
    from iabc_ros.io.bag import write_cell_bag
    from iabc_ros.sim.scenarios import verification_scenarios

    scan, enc, _ = verification_scenarios(seed=5, names=["step_gauge_pos1"],
                                          n_pixels=32)[0].run()
    bag = write_cell_bag(tmp_path / "bag", scan, enc)
    p = Proc(iabc_cmd("play", str(bag), "--loop", "--rate", "5", "--wait-subscribers", "0"),
             "play")
    try:
        time.sleep(4.0)
        assert p.p.poll() is None, p.output
        assert p.sigint() == 0, p.output
        assert "interrupted" in p.output
    finally:
        p.kill()


# ----------------------------------------------------------------------------- collector
def _collect_main(argv: list[str]) -> int:
    """``python test/test_nodes_support.py collect TOPIC OUT.npz [--idle S] [--max-wait S]``

    Subscribes to a PointCloud2 topic (RELIABLE, deep queue) and writes every cloud
    (stamp, height, width, xyz float32) to OUT.npz once no cloud arrived for --idle
    seconds after the first one (or at --max-wait, or SIGINT). Prints 'collector ready'.
    """
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("topic")
    ap.add_argument("out")
    ap.add_argument("--idle", type=float, default=3.0)
    ap.add_argument("--max-wait", type=float, default=120.0)
    ap.add_argument("--expect", type=int, default=0, help="stop after this many clouds")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import PointCloud2

    from iabc_ros.nodes.common import ros_context
    from iabc_ros.nodes.qos import output_qos
    from iabc_ros.io.cloud import parse_xyz, stamp_to_ns

    clouds: list = []
    last = [None]
    with ros_context([]) as stop:
        from rclpy.node import Node

        node = Node("test_collector")

        def cb(msg):
            clouds.append((stamp_to_ns(msg.header.stamp), msg.height, msg.width,
                           msg.header.frame_id, parse_xyz(msg).astype(np.float32)))
            last[0] = time.monotonic()

        node.create_subscription(PointCloud2, a.topic, cb, output_qos(100_000))
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        print("collector ready", flush=True)
        t0 = time.monotonic()
        matched = False
        reason = "signal"
        while not stop.is_set():
            ex.spin_once(timeout_sec=0.1)
            now = time.monotonic()
            if not matched and node.count_publishers(a.topic) > 0:
                matched = True
                print("collector matched", flush=True)
            if last[0] is not None and now - last[0] > a.idle:
                reason = f"idle {a.idle:g} s"
                break
            if a.expect and len(clouds) >= a.expect:
                reason = "expected count"
                break
            if now - t0 > a.max_wait:
                reason = "max wait"
                break
        ex.shutdown()
        node.destroy_node()
    frames = sorted({c[3] for c in clouds})
    np.savez(a.out, stamp=np.array([c[0] for c in clouds], np.int64),
             height=np.array([c[1] for c in clouds], np.int64),
             width=np.array([c[2] for c in clouds], np.int64),
             frames=np.array(frames),
             xyz=np.concatenate([c[4] for c in clouds]) if clouds else np.zeros((0, 3), np.float32))
    print(f"collected {len(clouds)} ({reason})", flush=True)
    return 0


def assert_float32_equal(a, b, ulps: int = 2) -> None:
    """Same NaN pattern, values within ``ulps`` float32 ulps (see test_online)."""
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    assert a.shape == b.shape, (a.shape, b.shape)
    na, nb = np.isnan(a), np.isnan(b)
    assert np.array_equal(na, nb), f"NaN patterns differ in {int((na != nb).sum())} values"
    ok = ~na
    tol = ulps * np.spacing(np.abs(b[ok]))
    diff = np.abs(a[ok].astype(np.float64) - b[ok].astype(np.float64))
    assert np.all(diff <= tol), f"max difference {diff.max():.3g} m > {ulps} ulp"


def shared_calibration(tmp_path_factory) -> Path:
    """A calibration with an error model: the calibration node's from
    test_nodes_calibration when it ran earlier in this pytest run, else one computed here."""
    base = tmp_path_factory.getbasetemp()
    latest = base / "node_calibrations" / "latest"
    if (latest / "calibration.yaml").exists():
        return latest.resolve()
    out = base / "offline_calibration"
    if not (out / "calibration.yaml").exists():
        bags = make_bags(base / "bags_for_offline_calibration", verification=False)
        offline_calibrate(bags["calibration"], out, 0.0099969,
                          ["--preset", "fast", "--max-points", "3000", "--max-iterations",
                           "1", "--cv-folds", "2", "--seed", "0"])
    return out


def load_collected(path) -> list[tuple[int, int, int, np.ndarray]]:
    d = np.load(path)
    out = []
    k = 0
    for s, h, w in zip(d["stamp"], d["height"], d["width"]):
        n = int(h * w)
        out.append((int(s), int(h), int(w), d["xyz"][k:k + n]))
        k += n
    return out


def _setparam_main(argv: list[str]) -> int:
    """``python test/test_nodes_support.py setparam NODE NAME JSON_VALUE`` -> prints
    {"successful": bool, "reason": str} (the node's on-set-parameters answer)."""
    node_name, name, value = argv[0], argv[1], json.loads(argv[2])
    sys.path.insert(0, str(ROOT))
    from rcl_interfaces.srv import SetParameters
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from iabc_ros.nodes.common import ros_context

    with ros_context([]) as stop:
        node = Node("test_setparam")
        cli = node.create_client(SetParameters, f"{node_name}/set_parameters")
        if not cli.wait_for_service(timeout_sec=20.0):
            print(json.dumps({"successful": False, "reason": "no parameter service"}))
            node.destroy_node()
            return 3
        time.sleep(0.5)  # the server must discover the reply reader too (iabc call --settle)
        req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        fut = cli.call_async(req)
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        t_end = time.monotonic() + 20
        while not fut.done() and time.monotonic() < t_end and not stop.is_set():
            ex.spin_once(timeout_sec=0.1)
        ex.shutdown()
        res = fut.result().results[0] if fut.done() else None
        print(json.dumps({"successful": bool(res and res.successful),
                          "reason": res.reason if res else "timeout"}))
        node.destroy_node()
    return 0


def _getparams_main(argv: list[str]) -> int:
    """``python test/test_nodes_support.py getparams NODE NAME...`` -> prints
    {name: value} (None for a parameter that is not set) from the node's get_parameters
    service."""
    node_name, names = argv[0], argv[1:]
    sys.path.insert(0, str(ROOT))
    from rcl_interfaces.srv import GetParameters
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import parameter_value_to_python

    from iabc_ros.nodes.common import jsonable, ros_context

    with ros_context([]) as stop:
        node = Node("test_getparams")
        cli = node.create_client(GetParameters, f"{node_name}/get_parameters")
        if not cli.wait_for_service(timeout_sec=20.0):
            print(json.dumps({"error": "no parameter service"}))
            node.destroy_node()
            return 3
        time.sleep(0.5)  # the server must discover the reply reader too (iabc call --settle)
        fut = cli.call_async(GetParameters.Request(names=names))
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        t_end = time.monotonic() + 20
        while not fut.done() and time.monotonic() < t_end and not stop.is_set():
            ex.spin_once(timeout_sec=0.1)
        ex.shutdown()
        out: dict = {"error": "timeout"}
        if fut.done():
            out = {}
            for n, v in zip(names, fut.result().values):
                value = parameter_value_to_python(v)
                if isinstance(value, float) and value != value:
                    value = "nan"  # JSON has no NaN
                out[n] = {"type": int(v.type), "value": value}
        print(json.dumps(jsonable(out)))
        node.destroy_node()
    return 0


def get_params(node: str, names: list[str]) -> dict:
    """{name: {"type": ParameterType, "value": python value ("nan" for NaN)}} of a running
    node, over DDS (its get_parameters service)."""
    r = run([PY, str(Path(__file__)), "getparams", node, *names], timeout=60)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert "error" not in out, out
    return out


def _badcloud_main(argv: list[str]) -> int:
    """``python test/test_nodes_support.py badcloud TOPIC``: publish two malformed
    PointCloud2 (no z field; data shorter than height*row_step) once a subscriber is
    matched."""
    topic = argv[0]
    sys.path.insert(0, str(ROOT))
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2, PointField

    from iabc_ros.nodes.common import ros_context
    from iabc_ros.nodes.qos import output_qos

    with ros_context([]) as stop:
        node = Node("test_badcloud")
        pub = node.create_publisher(PointCloud2, topic, output_qos(10))
        t_end = time.monotonic() + 20
        while pub.get_subscription_count() == 0 and time.monotonic() < t_end:
            time.sleep(0.05)
        time.sleep(1.0)
        no_z = PointCloud2(height=1, width=2, point_step=8, row_step=16,
                           fields=[PointField(name="x", offset=0, datatype=7, count=1),
                                   PointField(name="y", offset=4, datatype=7, count=1)],
                           data=bytes(16))
        short = PointCloud2(height=1, width=100, point_step=12, row_step=1200,
                            fields=[PointField(name=n, offset=4 * i, datatype=7, count=1)
                                    for i, n in enumerate("xyz")], data=bytes(12))
        for m in (no_z, short):
            m.header.frame_id = "lds"
            pub.publish(m)
        from rclpy.duration import Duration

        pub.wait_for_all_acked(Duration(seconds=5))
        time.sleep(0.5)
        node.destroy_node()
        del stop
    print("published 2 malformed clouds", flush=True)
    return 0


def set_param(node: str, name: str, value) -> dict:
    r = run([PY, str(Path(__file__)), "setparam", node, name, json.dumps(value)], timeout=60)
    return json.loads(r.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "collect":
        sys.exit(_collect_main(sys.argv[2:]))
    if len(sys.argv) > 1 and sys.argv[1] == "setparam":
        sys.exit(_setparam_main(sys.argv[2:]))
    if len(sys.argv) > 1 and sys.argv[1] == "badcloud":
        sys.exit(_badcloud_main(sys.argv[2:]))
    if len(sys.argv) > 1 and sys.argv[1] == "getparams":
        sys.exit(_getparams_main(sys.argv[2:]))
    sys.exit(f"usage: {sys.argv[0]} collect TOPIC OUT.npz | setparam NODE NAME VALUE")
