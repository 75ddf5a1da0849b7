"""Throughput and latency of the live compensation node (separate processes, DDS).

    .venv/bin/python bench/bench_node.py                       # 800 px at 1 kHz for 10 s
    .venv/bin/python bench/bench_node.py --calibration DIR --duration 5 --rate 200
    .venv/bin/python bench/bench_node.py --json out.json

Starts ``compensation_node`` as a subprocess, publishes synthetic laser profiles (a gently
curved surface under an ``--pixels``-pixel sensor sweeping at 20 mm/s across its laser
line, as a planned scan does; every 10th pixel invalid) and encoder samples at ``--rate``
Hz in real time from this process (each profile is stamped 0.5 ms before the encoder
sample published with it, as a triggered sensor would be), reads the node's ``~/status``
every second, then stops the node with SIGINT (its exit status must be 0) and prints:

* the machine (cpu model, cores, load average: with load > 1.5 on 2 cores the figures are
  pessimistic);
* input and output rate, output points/s, drops (overload, outside, gap), rejected
  messages, and whether the node kept up (output = input, no overload drop, backlog never
  above ``--max-backlog`` profiles and not growing);
* latency from the node's receipt of a profile to the publication of its cloud
  (p50 / p95 / max; the window of ±2 profiles costs 2 profile periods of that; the max
  includes the last profiles of the stream, which wait for ``flush_timeout`` = 0.5 s
  because no later profile comes);
* the compute capacity of Algorithm 2 alone (points/s of
  :class:`iabc_ros.live.stream.StreamCompensator` in this process, no DDS) for the same data.

Without ``--calibration`` a hand-eye-only calibration (the simulator's true hand-eye, no
error model) is written to a temporary directory: that measures the streaming machinery.
With a calibration that has an error model, the node runs the full Algorithm 2 (normals,
features, model) — see the compute capacity line for what the machine can sustain.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown cpu"


def machine() -> dict:
    la = os.getloadavg()
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "load": [round(v, 2) for v in la],
            "python": platform.python_version()}


def hand_eye_only_calibration(out: Path) -> Path:
    from iabc_ros.calibration.calibfile import Calibration, save_calibration
    from iabc_ros.sim import default_hand_eye

    he = default_hand_eye()
    return save_calibration(out, Calibration(hand_eye=he, traditional=he, sphere_radius=9.9969))


def wait_matched(pub_profiles, pub_encoders, timeout: float = 30.0) -> bool:
    """Until both publishers have a subscriber (then 1 s more for discovery to settle)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pub_profiles.get_subscription_count() and pub_encoders.get_subscription_count():
            time.sleep(1.0)
            return True
        time.sleep(0.05)
    return False


#: the synthetic scan: a straight sweep at this speed (m/s; the encoders publish metres) ...
SWEEP_SPEED = 0.020
#: ... at this machine Z (m): the surface near the middle of the measuring range
SWEEP_Z = 0.140


def sweep_direction(calibration: Path) -> np.ndarray:
    """(3,) unit horizontal direction across the laser line of ``calibration``'s hand-eye
    (:func:`iabc_ros.sim.scenarios.laser_axes_in_workpiece`), the direction planned scans sweep in.
    A sweep along the line would lay successive profiles on top of each other, shifted along
    it by about a pixel: a degenerate scan, and the slowest case of the normals' matching."""
    from iabc_ros.calibration.calibfile import load_calibration
    from iabc_ros.plan import laser_axes_in_workpiece

    return laser_axes_in_workpiece(load_calibration(calibration).hand_eye)[1]


def sweep_position(t_s: float, across: np.ndarray) -> tuple[float, float, float]:
    """Axis positions (m) ``t_s`` seconds into the synthetic sweep along ``across``."""
    d = SWEEP_SPEED * t_s
    return (float(d * across[0]), float(d * across[1]), SWEEP_Z + float(d * across[2]))


def synthetic_profile(k: int, pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """(x_s, z_s) metres of profile k: a gently curved surface, every 10th pixel NaN."""
    x = np.linspace(-7.5e-3, 7.5e-3, pixels)
    z = 1e-3 * np.sin(2 * np.pi * (x / 0.02 + k * 2e-4)) + 0.05 * x
    z[k % 10::10] = np.nan
    return x, z


class Publisher:
    """Profiles + encoders at a fixed rate from this process (rclpy)."""

    def __init__(self, node, pixels: int, profile_topic: str, encoder_topic: str,
                 across: np.ndarray, raw: bool = True) -> None:
        from rclpy.serialization import serialize_message
        from sensor_msgs.msg import JointState, PointCloud2, PointField

        from iabc_ros.io.cdr import joint_state_cdr_with_offset
        from iabc_ros.nodes.qos import output_qos

        self.node = node
        self.pixels = pixels
        self.across = across
        self.raw = raw
        self.pub_p = node.create_publisher(PointCloud2, profile_topic, output_qos(1000))
        self.pub_e = node.create_publisher(JointState, encoder_topic, output_qos(1000))
        self.cloud = PointCloud2(height=1, width=pixels, is_bigendian=False, point_step=12,
                                 row_step=12 * pixels, is_dense=False,
                                 fields=[PointField(name=n, offset=4 * i, datatype=7, count=1)
                                         for i, n in enumerate("xyz")])
        self.cloud.header.frame_id = "lds"
        self.js = JointState(name=["x", "y", "z"], position=[0.0, 0.0, 0.0])
        # a few distinct profiles, cycled (building 800-px payloads costs time too)
        self.payloads = []
        self.raw_clouds = []
        for k in range(50):
            x, z = synthetic_profile(k, pixels)
            xyz = np.stack([x, np.zeros_like(x), z], axis=1).astype("<f4")
            self.payloads.append(xyz.tobytes())
            self.cloud.data = self.payloads[-1]
            self.raw_clouds.append(bytearray(serialize_message(self.cloud)))
        # raw: the serialised messages with the stamp (and the positions) patched in, as
        # cheap for this process as a C++ driver's publishing would be for the machine
        self.raw_js = bytearray(serialize_message(self.js))
        self.js_pos_offset = joint_state_cdr_with_offset(bytes(self.raw_js))[1]

    def _publish(self, k: int, t_ns: int, period: float) -> None:
        from iabc_ros.io.cloud import ns_to_stamp

        sec, nsec = ns_to_stamp(t_ns)
        pos = sweep_position(k * period, self.across)
        psec, pnsec = ns_to_stamp(t_ns - 500_000)
        if self.raw:
            struct.pack_into("<iI", self.raw_js, 4, sec, nsec)
            struct.pack_into("<3d", self.raw_js, self.js_pos_offset, *pos)
            self.pub_e.publish(bytes(self.raw_js))
            buf = self.raw_clouds[k % len(self.raw_clouds)]
            struct.pack_into("<iI", buf, 4, psec, pnsec)
            self.pub_p.publish(bytes(buf))
            return
        self.js.header.stamp.sec, self.js.header.stamp.nanosec = sec, nsec
        self.js.position = list(pos)
        self.pub_e.publish(self.js)
        self.cloud.header.stamp.sec, self.cloud.header.stamp.nanosec = psec, pnsec
        self.cloud.data = self.payloads[k % len(self.payloads)]
        self.pub_p.publish(self.cloud)

    def wait_matched(self, timeout: float = 30.0) -> bool:
        return wait_matched(self.pub_p, self.pub_e, timeout)

    def run(self, rate: float, duration: float, stop: threading.Event) -> dict:
        from iabc_ros.io.cloud import ns_to_stamp

        period = 1.0 / rate
        n = int(round(rate * duration))
        t0 = time.monotonic()
        ros0 = self.node.get_clock().now().nanoseconds
        late_max = 0.0
        # one encoder sample before the first profile, so that every profile has a pose
        sec, nsec = ns_to_stamp(ros0 - int(period * 1e9))
        self.js.header.stamp.sec, self.js.header.stamp.nanosec = sec, nsec
        self.js.position = list(sweep_position(-period, self.across))
        self.pub_e.publish(self.js)
        k = 0
        for k in range(n):
            if stop.is_set():
                break
            due = t0 + k * period
            d = due - time.monotonic()
            if d > 0:
                time.sleep(d)
            else:
                late_max = max(late_max, -d)
            self._publish(k, ros0 + int(k * period * 1e9), period)
        dt = time.monotonic() - t0
        return {"profiles": k + 1, "seconds": round(dt, 3), "rate_hz": round((k + 1) / dt, 1),
                "publisher_late_max_ms": round(late_max * 1e3, 2)}


def compute_capacity(calibration: Path, pixels: int, n_profiles: int = 400, threads: int = 1) -> dict:
    """Points/s of the live Algorithm 2 path alone (StreamCompensator, no DDS)."""
    from threadpoolctl import threadpool_limits

    from iabc_ros.calibration.calibfile import load_calibration
    from iabc_ros.live.stream import StreamCompensator
    from iabc_ros.app.compensate import compensate_cell_points
    from iabc_ros.io.cloud import ParsedProfile

    from iabc_ros.compensation.compensate import warm_up_kernels

    cal = load_calibration(calibration)
    across = sweep_direction(calibration)
    warm_up_kernels()        # the node does this at start-up too; not part of the figure
    out = {}
    modes = [("hand_eye_only", False)] + ([("error_model", True)] if cal.model is not None
                                            else [])
    for name, use_model in modes:
        comp = StreamCompensator(
            lambda p, u=use_model: compensate_cell_points(p, cal, use_error_model=u, threads=threads),
            max_block=200)
        for k in range(n_profiles + 1):
            comp.push_encoder(k * 1_000_000, sweep_position(k * 1e-3, across))
        profs = []
        for k in range(n_profiles):
            x, z = synthetic_profile(k, pixels)
            ok = np.isfinite(z)
            profs.append(ParsedProfile(x[ok], z[ok], np.flatnonzero(ok).astype(np.int32), 1,
                                       pixels, k * 1_000_000 - 500_000, "lds"))
        with threadpool_limits(limits=1):
            t = time.perf_counter()
            for p in profs:
                comp.push_profile(p)
            outs = comp.process(flush=True)
            dt = time.perf_counter() - t
        pts = sum(o.n_valid for o in outs)
        out[name] = {"points_per_s": round(pts / dt), "profiles_per_s": round(len(outs) / dt, 1),
                     "seconds": round(dt, 3)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pixels", type=int, default=800)
    ap.add_argument("--rate", type=float, default=1000.0, help="profiles (and encoders) per s")
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of publishing")
    ap.add_argument("--calibration", type=Path, default=None,
                    help="calibration directory (default: a hand-eye-only one)")
    ap.add_argument("--max-backlog", type=int, default=None,
                    help="keeping up means the backlog never exceeds this (default: 0.2 s "
                         "of profiles)")
    ap.add_argument("--no-capacity", action="store_true", help="skip the compute-only figure")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--node-log", type=Path, default=None, help="write the node's output here")
    ap.add_argument("--rclpy-messages", action="store_true",
                    help="publish rclpy message objects (their conversion costs this process "
                         "~0.1 ms per 800-px profile, on the node's cores) instead of "
                         "serialised bytes")
    ap.add_argument("--threads", type=int, default=1,
                    help="the node's 'threads' parameter (compensation threads; 2 on 2 cores)")
    a = ap.parse_args(argv)

    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import String

    from iabc_ros.nodes.common import ros_context, spin_in_thread

    tmp = Path(tempfile.mkdtemp(prefix="iabc_bench_node_"))
    cal = a.calibration or hand_eye_only_calibration(tmp / "calibration")
    max_backlog = a.max_backlog or max(int(0.2 * a.rate), 20)
    exe = Path(sys.executable).parent / "compensation_node"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m",
                                           "iabc_ros.nodes.compensation_node"]
    cmd += ["--ros-args", "-p", f"calibration:={cal}", "-p", "flush_timeout:=0.5",
            "-p", f"threads:={a.threads}"]
    log = open(a.node_log or tmp / "node.log", "w")
    node_proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, text=True)
    statuses: list[dict] = []
    result: dict = {"machine": machine(), "pixels": a.pixels, "rate_hz": a.rate, "threads": a.threads,
                    "publisher_messages": "rclpy objects" if a.rclpy_messages else "serialised",
                    "duration_s": a.duration, "calibration": str(cal)}
    try:
        with ros_context([]) as stop:
            node = Node("iabc_bench_node")

            def on_status(msg):
                d = json.loads(msg.data)
                d["_t"] = time.monotonic()
                statuses.append(d)

            node.create_subscription(String, "/iabc_compensation/status", on_status, 10)
            pub = Publisher(node, a.pixels, "/lds/profile", "/axes/joint_states",
                            sweep_direction(cal), raw=not a.rclpy_messages)
            ex = SingleThreadedExecutor()
            ex.add_node(node)
            th = spin_in_thread(ex)
            if not pub.wait_matched():
                result["error"] = "the compensation node did not subscribe within 30 s"
            else:
                t_start = time.monotonic()
                result["publisher"] = pub.run(a.rate, a.duration, stop)
                # let the node finish (flush) and report
                n_in = result["publisher"]["profiles"]
                t_end = time.monotonic() + 15
                while time.monotonic() < t_end and not stop.is_set():
                    if statuses and statuses[-1]["published"] >= n_in \
                            and statuses[-1]["_t"] > t_start:
                        break
                    time.sleep(0.2)
                time.sleep(1.2)
            ex.shutdown()
            th.join(5)
            node.destroy_node()
    finally:
        if node_proc.poll() is None:
            node_proc.send_signal(signal.SIGINT)
        try:
            rc = node_proc.wait(30)
        except subprocess.TimeoutExpired:
            node_proc.kill()
            rc = node_proc.wait()
        log.close()
    result["node_exit_code"] = rc
    if statuses and "publisher" in result:
        last = statuses[-1]
        during = [s for s in statuses if s["profiles_in"] > 0]
        backlog = [s["backlog"] for s in during]
        half = len(backlog) // 2
        n_in = result["publisher"]["profiles"]
        growing = bool(half >= 2 and max(backlog[half:]) > max(backlog[:half]) + max_backlog / 2)
        result.update({
            "profiles_in": last["profiles_in"], "published": last["published"],
            "output_points_per_s": round(last["published"] * a.pixels * 0.9
                                         / result["publisher"]["seconds"]),
            "input_rate_hz": max((s["input_rate_hz"] for s in during), default=0.0),
            "output_rate_hz": max((s["output_rate_hz"] for s in during), default=0.0),
            "latency": last["latency"], "backlog_series": backlog,
            "backlog_max": max(backlog, default=0), "backlog_growing": growing,
            "drops": last["drops"], "rejected": last["rejected"], "errors": last["errors"],
            "mode": last.get("mode"),
        })
        result["keeps_up"] = bool(
            last["published"] == n_in and last["profiles_in"] == n_in
            and last["drops"]["overload"] == 0 and result["backlog_max"] <= max_backlog
            and not growing)
    else:
        result["keeps_up"] = False
    if not a.no_capacity:
        result["compute_capacity"] = compute_capacity(cal, a.pixels, threads=a.threads)

    m = result["machine"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, load {m['load'][0]:.2f} "
          f"{m['load'][1]:.2f} {m['load'][2]:.2f}"
          + (" (> 1.5: figures pessimistic)" if m["load"][0] > 1.5 else ""))
    if "publisher" in result and "published" in result:
        lat = result["latency"]
        print(f"compensation node ({result['mode']}): {a.pixels} px at {a.rate:g} Hz for "
              f"{a.duration:g} s: {result['profiles_in']} profiles in, {result['published']} "
              f"clouds out, {result['output_points_per_s']:,} points/s")
        print(f"  latency receive->publish: p50 {lat['p50_ms']} ms, p95 {lat['p95_ms']} ms, "
              f"max {lat['max_ms']} ms; backlog max {result['backlog_max']} profiles "
              f"({'growing' if result['backlog_growing'] else 'steady'})")
        print(f"  drops {result['drops']}, rejected {result['rejected']}, errors "
              f"{result['errors']}; publisher late by up to "
              f"{result['publisher']['publisher_late_max_ms']} ms")
        print(f"  keeps up: {'yes' if result['keeps_up'] else 'NO'}; node exit code "
              f"{result['node_exit_code']}")
    else:
        print(f"no measurement: {result.get('error', 'no status from the node')}")
    for name, c in result.get("compute_capacity", {}).items():
        print(f"compute capacity ({name}, {a.threads} thread(s), no DDS): {c['points_per_s']:,} points/s "
              f"= {c['profiles_per_s']} profiles/s of {a.pixels} px")
    if a.json:
        a.json.write_text(json.dumps(result, indent=2))
    print("JSON " + json.dumps(result))
    tidy_tmp(tmp, rc == 0)
    return 0 if result["keeps_up"] and rc == 0 else 1


def tidy_tmp(tmp: Path, ok: bool) -> None:
    """Remove the run's temporary directory (node log, default calibration), or keep it and
    say where it is when the node failed."""
    if ok:
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        print(f"kept {tmp} (the node's log, unless --node-log was given)")


if __name__ == "__main__":
    sys.exit(main())
