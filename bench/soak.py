"""Soak test of the live compensation node (issue #7): bounded load for minutes.

    .venv/bin/python bench/soak.py                          # 800 px at 2 kHz for 180 s
    .venv/bin/python bench/soak.py --duration 20 --json out.json
    .venv/bin/python bench/soak.py --calibration DIR        # with an error model

Starts ``compensation_node`` as a separate process, and a listener process on
``/iabc/points``; this process publishes synthetic 800-pixel profiles and encoder
samples at ``--rate`` Hz in real time (serialised CDR, RELIABLE), for ``--duration``
seconds, then stops everything (the node must exit 0 on SIGINT). Everything is bounded:
the load ends after ``--duration``, every wait has a time-out, traffic stays on this
machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless set).

Reports (and writes with ``--json``):

* the machine (cpu, cores, load average before and after — above 1.5 on 2 cores the
  figures are pessimistic);
* memory of the node: RSS every ``--sample`` seconds; RSS after the warm-up (the first
  ``--warmup`` seconds), at the end, the growth in between and the slope over the second
  half (MB/min); bounded = growth <= ``--max-rss-growth-mb``;
* latency: the node's own receive -> publish percentiles (``~/status``, last 2000
  clouds), and end to end (profile stamp -> the listener's receipt, every cloud of the
  run: p50 / p95 / p99 / max);
* counts: profiles published, received by the node, clouds published by the node,
  received by the listener; the node's drops (overload, outside, gap, late), rejected
  messages, errors; lost = published - received by the listener.

Exit status 0 when the node exited 0, memory stayed bounded and lost + dropped
<= ``--max-drop-fraction`` of the profiles.
"""

from __future__ import annotations

import argparse
import json
import os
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
sys.path.insert(0, str(HERE))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from bench_node import (hand_eye_only_calibration, machine, sweep_direction,  # noqa: E402
                        sweep_position, synthetic_profile, tidy_tmp, wait_matched)


def rss_mb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of a process in MB (Linux)."""
    rss = hwm = float("nan")
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1]) / 1024.0
                elif line.startswith("VmHWM:"):
                    hwm = int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return rss, hwm


# ----------------------------------------------------------------------------- CDR
def _align(buf: bytearray, n: int) -> None:
    while (len(buf) - 4) % n:
        buf.append(0)


def joint_state_cdr(stamp_ns: int, names: tuple[str, ...], pos: tuple[float, ...]) -> bytes:
    """Serialised sensor_msgs/JointState (plain CDR, little-endian), empty velocity and
    effort — checked against rclpy's deserialisation at start-up."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    b = bytearray(b"\x00\x01\x00\x00")
    b += struct.pack("<iII", sec, nsec, 1) + b"\x00"
    _align(b, 4)
    b += struct.pack("<I", len(names))
    for n in names:
        _align(b, 4)
        e = n.encode() + b"\x00"
        b += struct.pack("<I", len(e)) + e
    _align(b, 4)
    b += struct.pack("<I", len(pos))
    _align(b, 8)
    b += struct.pack(f"<{len(pos)}d", *pos)
    _align(b, 4)
    b += struct.pack("<II", 0, 0)
    return bytes(b)


# ----------------------------------------------------------------------------- listener
def listen_main(argv: list[str]) -> int:
    """``soak.py --listen OUT.json [--topic T] [--max-wait S]``: receive every cloud
    (raw), record stamp -> receipt latency; write OUT.json at SIGINT / SIGTERM."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", type=Path, required=True)
    ap.add_argument("--topic", default="/iabc/points")
    ap.add_argument("--max-wait", type=float, default=900.0)
    a = ap.parse_args(argv)
    from rclpy.node import Node
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import PointCloud2

    from iabc_ros.nodes.common import ros_context
    from iabc_ros.nodes.qos import output_qos

    lat: list[float] = []
    stamps: list[int] = []
    unpack = struct.Struct("<iI").unpack_from
    with ros_context([]) as stop:
        node = Node("iabc_soak_listener")
        clock = node.get_clock()

        def cb(raw: bytes) -> None:
            now = clock.now().nanoseconds
            sec, nsec = unpack(raw, 4)
            t = sec * 1_000_000_000 + nsec
            stamps.append(t)
            lat.append((now - t) * 1e-9)

        node.create_subscription(PointCloud2, a.topic, cb, output_qos(10_000), raw=True)
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        print("listener ready", flush=True)
        t_end = time.monotonic() + a.max_wait
        while not stop.is_set() and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.1)
        ex.shutdown()
        node.destroy_node()
    arr = np.array(lat)
    s = np.array(stamps, dtype=np.int64)
    out = {"received": int(arr.shape[0]),
           "out_of_order": int(np.count_nonzero(np.diff(s) <= 0)) if s.size > 1 else 0}
    if arr.size:
        out.update({f"p{q}_ms": round(1e3 * float(np.percentile(arr, q)), 3)
                    for q in (50, 95, 99)})
        out["max_ms"] = round(1e3 * float(arr.max()), 3)
        out["mean_ms"] = round(1e3 * float(arr.mean()), 3)
    a.listen.write_text(json.dumps(out))
    print(f"listener: {out['received']} clouds", flush=True)
    return 0


# ----------------------------------------------------------------------------- publisher
class Publisher:
    def __init__(self, node, pixels: int, across: np.ndarray) -> None:
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import JointState, PointCloud2

        from iabc_ros.io.cdr import encode_xyz_cloud
        from iabc_ros.nodes.qos import output_qos

        self.node = node
        self.pub_p = node.create_publisher(PointCloud2, "/lds/profile", output_qos(2000))
        self.pub_e = node.create_publisher(JointState, "/axes/joint_states", output_qos(2000))
        self.encode = encode_xyz_cloud
        self.names = ("x", "y", "z")
        self.across = across
        ref = JointState(name=list(self.names), position=[0.1, 0.0, 0.14])
        ref.header.stamp.sec, ref.header.stamp.nanosec = 12, 34
        mine = joint_state_cdr(12_000_000_034, self.names, (0.1, 0.0, 0.14))
        if deserialize_message(mine, JointState) != ref:
            raise RuntimeError("JointState CDR encoder disagrees with rclpy")
        self.xyz = []
        for k in range(50):
            x, z = synthetic_profile(k, pixels)
            self.xyz.append(np.stack([x, np.zeros_like(x), z], axis=1).astype("<f4"))
        self.pixels = pixels

    def wait_matched(self, timeout: float = 30.0) -> bool:
        return wait_matched(self.pub_p, self.pub_e, timeout)

    def run(self, rate: float, duration: float, stop: threading.Event) -> dict:
        period = 1.0 / rate
        n = int(round(rate * duration))
        clock = self.node.get_clock()
        ros0 = clock.now().nanoseconds
        t0 = time.monotonic()
        late_max = 0.0
        self.pub_e.publish(joint_state_cdr(ros0 - int(period * 1e9), self.names,
                                           sweep_position(-period, self.across)))
        k = -1
        for k in range(n):
            if stop.is_set():
                break
            due = t0 + k * period
            d = due - time.monotonic()
            if d > 0:
                time.sleep(d)
            else:
                late_max = max(late_max, -d)
            t_ns = ros0 + int(k * period * 1e9)
            self.pub_e.publish(joint_state_cdr(t_ns, self.names,
                                               sweep_position(k * period, self.across)))
            # stamped 0.5 ms before its encoder sample, on the schedule (the end-to-end
            # latency therefore includes any lateness of this publisher)
            self.pub_p.publish(self.encode(t_ns - 500_000, "lds", 1, self.pixels,
                                           self.xyz[k % len(self.xyz)]))
        dt = time.monotonic() - t0
        return {"profiles": k + 1, "seconds": round(dt, 3), "rate_hz": round((k + 1) / dt, 1),
                "late_max_ms": round(late_max * 1e3, 2)}


def _stop(proc: subprocess.Popen, timeout: float = 30.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--listen" in argv:
        return listen_main(argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=180.0, help="seconds of load")
    ap.add_argument("--rate", type=float, default=2000.0, help="profiles (and encoders)/s")
    ap.add_argument("--pixels", type=int, default=800)
    ap.add_argument("--calibration", type=Path, default=None,
                    help="calibration directory (default: a hand-eye-only one)")
    ap.add_argument("--sample", type=float, default=1.0, help="RSS sampling period (s)")
    ap.add_argument("--warmup", type=float, default=None,
                    help="seconds before the RSS reference (default 25%% of the run, "
                         "at most 30 s)")
    ap.add_argument("--max-rss-growth-mb", type=float, default=30.0)
    ap.add_argument("--max-drop-fraction", type=float, default=0.005)
    ap.add_argument("--no-listener", action="store_true",
                    help="no end-to-end latency (one process fewer on the cores)")
    ap.add_argument("--qos-depth", type=int, default=None,
                    help="the node's input queue depth (default: the node's, 10000)")
    ap.add_argument("--max-backlog", type=int, default=None,
                    help="the node's max_backlog_profiles (default: the node's, 5000)")
    ap.add_argument("--max-pending", type=int, default=None,
                    help="the node's max_pending_profiles (default: the node's, 20000)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--node-log", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.duration <= 0 or a.duration > 1800:
        ap.error("--duration must be in (0, 1800] s")
    warmup = a.warmup if a.warmup is not None else min(0.25 * a.duration, 30.0)

    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import String

    from iabc_ros.nodes.common import ros_context, spin_in_thread

    tmp = Path(tempfile.mkdtemp(prefix="iabc_soak_"))
    cal = a.calibration or hand_eye_only_calibration(tmp / "calibration")
    exe = Path(sys.executable).parent / "compensation_node"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m",
                                           "iabc_ros.nodes.compensation_node"]
    cmd += ["--ros-args", "-p", f"calibration:={cal}", "-p", "flush_timeout:=0.5"]
    if a.qos_depth:
        cmd += ["-p", f"qos_depth:={a.qos_depth}"]
    if a.max_backlog:
        cmd += ["-p", f"max_backlog_profiles:={a.max_backlog}"]
    if a.max_pending:
        cmd += ["-p", f"max_pending_profiles:={a.max_pending}"]
    result: dict = {"machine": machine(), "pixels": a.pixels, "rate_hz": a.rate,
                    "duration_s": a.duration, "warmup_s": warmup, "calibration": str(cal),
                    "qos_depth": a.qos_depth, "max_backlog": a.max_backlog,
                    "max_pending": a.max_pending}
    log = open(a.node_log or tmp / "node.log", "w")
    node_proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, text=True)
    lis_json = tmp / "listener.json"
    listener = None
    if not a.no_listener:
        listener = subprocess.Popen([sys.executable, str(Path(__file__).resolve()),
                                     "--listen", str(lis_json),
                                     "--max-wait", str(a.duration + 120)],
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    text=True)
    statuses: list[dict] = []
    rss: list[tuple[float, float, float]] = []  # (t since load start, rss, hwm)
    try:
        with ros_context([]) as stop:
            node = Node("iabc_soak")

            def on_status(msg):
                d = json.loads(msg.data)
                d["_t"] = time.monotonic()
                statuses.append(d)

            node.create_subscription(String, "/iabc_compensation/status", on_status, 10)
            pub = Publisher(node, a.pixels, sweep_direction(cal))
            ex = SingleThreadedExecutor()
            ex.add_node(node)
            th = spin_in_thread(ex)
            if listener is not None:
                line = listener.stdout.readline()
                if "listener ready" not in line:
                    result["error"] = f"listener did not start: {line}"
            t_load = time.monotonic()
            sampling = threading.Event()

            def sampler():
                while not sampling.is_set():
                    r, h = rss_mb(node_proc.pid)
                    rss.append((round(time.monotonic() - t_load, 2), round(r, 2),
                                round(h, 2)))
                    sampling.wait(a.sample)

            if "error" not in result and not pub.wait_matched():
                result["error"] = "the compensation node did not subscribe within 30 s"
            if "error" not in result:
                t_load = time.monotonic()
                smp = threading.Thread(target=sampler, daemon=True)
                smp.start()
                result["publisher"] = pub.run(a.rate, a.duration, stop)
                n_in = result["publisher"]["profiles"]
                t_end = time.monotonic() + 20
                while time.monotonic() < t_end and not stop.is_set():
                    if statuses and statuses[-1]["_t"] > t_load + a.duration and (
                            statuses[-1]["published"] + _dropped(statuses[-1]) >= n_in):
                        break
                    time.sleep(0.2)
                time.sleep(1.5)
                sampling.set()
                smp.join(5)
            ex.shutdown()
            th.join(5)
            node.destroy_node()
    finally:
        rc = _stop(node_proc)
        log.close()
        if listener is not None:
            _stop(listener)
    result["node_exit_code"] = rc
    if listener is not None and lis_json.exists():
        result["end_to_end"] = json.loads(lis_json.read_text())
    if statuses and "publisher" in result:
        result.update(_summarise(statuses, rss, result, warmup, a))
    else:
        result["ok"] = False
    _print(result)
    if a.json:
        a.json.write_text(json.dumps(result, indent=1))
    tidy_tmp(tmp, bool(result.get("ok")))
    return 0 if result.get("ok") else 1


def _dropped(st: dict) -> int:
    d = st["drops"]
    return int(sum(v for k, v in d.items() if isinstance(v, (int, float))
                   and k in ("overload", "outside", "gap", "late", "stale",
                             "no_calibration")))


def _summarise(statuses, rss, result, warmup, a) -> dict:
    last = statuses[-1]
    n_pub = result["publisher"]["profiles"]
    out: dict = {"profiles_in": last["profiles_in"], "published": last["published"],
                 "drops": last["drops"], "rejected": last["rejected"],
                 "errors": last["errors"], "latency_node": last["latency"],
                 "mode": last.get("mode"), "stream": last.get("stream"),
                 "pending_pose_max": max(s.get("pending_pose", 0) for s in statuses),
                 "backlog_max": max(s.get("backlog", 0) for s in statuses)}
    # the node's p95 over time (each a window of the last 2000 clouds)
    p95 = [s["latency"].get("p95_ms") for s in statuses if s["latency"].get("p95_ms")]
    out["latency_node_p95_worst_ms"] = max(p95) if p95 else None
    out["dds_lost_in"] = n_pub - last["profiles_in"]
    out["dropped"] = _dropped(last)
    out["backlog_at_end"] = last.get("backlog", 0)
    # every profile the node received is published, dropped with a count, or still
    # waiting: nothing may vanish
    out["unaccounted"] = (last["profiles_in"] - last["published"] - out["dropped"]
                          - out["backlog_at_end"])
    out["drained"] = out["backlog_at_end"] == 0
    e2e = result.get("end_to_end")
    out["lost_out"] = (last["published"] - e2e["received"]) if e2e else None
    lost = out["dds_lost_in"] + out["dropped"] + max(out["lost_out"] or 0, 0)
    out["lost_or_dropped"] = lost
    out["lost_or_dropped_fraction"] = round(lost / max(n_pub, 1), 6)
    t = np.array([r[0] for r in rss])
    m = np.array([r[1] for r in rss])
    ok_m = np.isfinite(m)
    t, m = t[ok_m], m[ok_m]
    mem: dict = {"samples": [[float(x), float(y)] for x, y in zip(t, m)]}
    if m.size >= 4:
        after = t >= warmup
        ref = float(m[after][0]) if after.any() else float(m[0])
        mem.update({"start_mb": float(m[0]), "after_warmup_mb": ref, "end_mb": float(m[-1]),
                    "max_mb": float(m.max()), "hwm_mb": float(rss[-1][2]),
                    "growth_after_warmup_mb": round(float(m[-1]) - ref, 2)})
        half = t >= t[-1] / 2
        if half.sum() >= 3:
            slope = np.polyfit(t[half], m[half], 1)[0] * 60.0
            mem["slope_second_half_mb_per_min"] = round(float(slope), 3)
        mem["bounded"] = bool(mem["growth_after_warmup_mb"] <= a.max_rss_growth_mb)
    else:
        mem["bounded"] = False
    out["memory"] = mem
    out["machine_after"] = machine()
    out["ok"] = bool(result["node_exit_code"] == 0 and mem["bounded"]
                     and out["lost_or_dropped_fraction"] <= a.max_drop_fraction
                     and last["errors"] == 0 and out["unaccounted"] == 0)
    return out


def _print(r: dict) -> None:
    m = r["machine"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, load {m['load'][0]:.2f} {m['load'][1]:.2f} "
          f"{m['load'][2]:.2f} before"
          + (f", {r['machine_after']['load'][0]:.2f} after" if "machine_after" in r else "")
          + (" (> 1.5: figures pessimistic)" if m["load"][0] > 1.5 else ""))
    if "publisher" not in r or "memory" not in r:
        print(f"no measurement: {r.get('error', 'no status from the node')}")
        return
    p = r["publisher"]
    print(f"soak ({r['mode']}): {r['pixels']} px at {r['rate_hz']:g} Hz for {p['seconds']} s "
          f"(achieved {p['rate_hz']} Hz, publisher late by up to {p['late_max_ms']} ms)")
    print(f"  profiles published {p['profiles']}, received by the node {r['profiles_in']}, "
          f"clouds out {r['published']}"
          + (f", received by the listener {r['end_to_end']['received']}"
             if r.get("end_to_end") else ""))
    print(f"  drops {r['drops']}, rejected {r['rejected']}, errors {r['errors']}; lost or "
          f"dropped {r['lost_or_dropped']} ({100 * r['lost_or_dropped_fraction']:.3f} %); "
          f"still waiting at the end {r['backlog_at_end']}, unaccounted {r['unaccounted']}")
    ln = r["latency_node"]
    print(f"  latency receive->publish (node, last 2000): p50 {ln['p50_ms']} ms, p95 "
          f"{ln['p95_ms']} ms, max {ln['max_ms']} ms; worst p95 during the run "
          f"{r['latency_node_p95_worst_ms']} ms")
    e = r.get("end_to_end")
    if e and e.get("received"):
        print(f"  latency stamp->listener (every cloud): p50 {e['p50_ms']} ms, p95 "
              f"{e['p95_ms']} ms, p99 {e['p99_ms']} ms, max {e['max_ms']} ms")
    mem = r["memory"]
    if "end_mb" in mem:
        print(f"  node RSS: {mem['start_mb']:.1f} MB at start, {mem['after_warmup_mb']:.1f} MB "
              f"after {r['warmup_s']:g} s, {mem['end_mb']:.1f} MB at the end (max "
              f"{mem['max_mb']:.1f}, growth {mem['growth_after_warmup_mb']:+.1f} MB, "
              f"second-half slope {mem.get('slope_second_half_mb_per_min', float('nan')):+.2f}"
              f" MB/min): {'bounded' if mem['bounded'] else 'NOT bounded'}")
    print(f"  node exit code {r['node_exit_code']}; {'OK' if r['ok'] else 'FAILED'}")


if __name__ == "__main__":
    sys.exit(main())
