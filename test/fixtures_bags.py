"""Small hand-made rosbag2 data shared by the bag-reading tests: profiles, encoder tracks,
raw bags written with the bare rosbags Writer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from iabc_ros.core.types import EncoderTrack, Scan


TS = get_typestore(Stores.ROS2_JAZZY)

T = TS.types

PC2 = "sensor_msgs/msg/PointCloud2"

JS = "sensor_msgs/msg/JointState"

EPOCH = 1_700_000_000_000_000_000

MS = 1_000_000

PLUGIN = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}


def make_scan(seed: int = 0, n: int = 30, height: int = 2, width: int = 40) -> Scan:
    """Organised profiles (mm) with missing pixels, one all-invalid and one 0x0 profile."""
    rng = np.random.default_rng(seed)
    counts, xs, zs, pix = [], [], [], []
    heights, widths = [], []
    for i in range(n):
        h, w = (0, 0) if i == 5 else (height, width)
        keep = rng.random(h * w) > 0.3
        if i == 7:
            keep[:] = False
        p = np.flatnonzero(keep)
        counts.append(p.size)
        pix.append(p)
        xs.append(rng.uniform(-8, 8, p.size))
        zs.append(rng.uniform(-8, 8, p.size))
        heights.append(h)
        widths.append(w)
    stamps = EPOCH + 2 * MS + np.arange(n, dtype=np.int64) * 1_234_567
    return Scan(stamps, np.concatenate([[0], np.cumsum(counts)]), np.concatenate(xs),
                np.concatenate(zs), np.concatenate(pix), heights, widths)


def make_encoders(n: int = 60) -> EncoderTrack:
    t = EPOCH + np.arange(n, dtype=np.int64) * MS
    s = np.arange(n) * 0.01
    return EncoderTrack(t, np.column_stack([100 + s, 250 - 2 * s, 30 + 0 * s]))


def header(stamp_ns: int, frame_id: str = "lds"):
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec,
                                                                           nanosec=nsec),
                                    frame_id=frame_id)


def xyz_cloud(stamp_ns: int, xz_m: np.ndarray, frame_id: str = "lds"):
    """1 x N float32 x,y,z cloud from (N, 2) x, z metres."""
    n = xz_m.shape[0]
    xyz = np.zeros((n, 3), "<f4")
    xyz[:, 0], xyz[:, 2] = xz_m[:, 0], xz_m[:, 1]
    fields = [T["sensor_msgs/msg/PointField"](name=k, offset=4 * i, datatype=7, count=1)
              for i, k in enumerate("xyz")]
    return T[PC2](header=header(stamp_ns, frame_id), height=1, width=n, fields=fields,
                  is_bigendian=False, point_step=12, row_step=12 * n,
                  data=np.frombuffer(xyz.tobytes(), np.uint8), is_dense=False)


def joint_state(stamp_ns: int, names, pos_m):
    e = np.zeros(0)
    return T[JS](header=header(stamp_ns, ""), name=list(names),
                 position=np.asarray(pos_m, float), velocity=e, effort=e)


def raw_bag(path: Path, messages, storage: str = "sqlite3", topics=None) -> Path:
    """Bag written with the bare rosbags Writer. messages: (topic, type, t, msg|bytes)."""
    with Writer(path, version=9, storage_plugin=PLUGIN[storage]) as w:
        conns = {}
        for topic, typ in (topics or []):
            conns[topic] = w.add_connection(topic, typ, typestore=TS)
        for topic, typ, t, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=TS)
            raw = msg if isinstance(msg, (bytes, memoryview)) else TS.serialize_cdr(msg, typ)
            w.write(conns[topic], t, raw)
    return path


def simple_messages(n_prof: int = 10, n_enc: int = 30, names=("x", "y", "z"), scale=1.0,
                    enc_scale=1.0, enc_times=None):
    """Small valid cell data: profiles every 2 ms, encoders every 1 ms (metres)."""
    rng = np.random.default_rng(1)
    msgs = []
    for i in range(n_prof):
        t = EPOCH + 3 * MS + i * 2 * MS + 17
        msgs.append(("/lds/profile", PC2, t,
                     xyz_cloud(t, rng.uniform(-0.008, 0.008, (16, 2)) * scale)))
    times = enc_times if enc_times is not None else [EPOCH + k * MS for k in range(n_enc)]
    for k, t in enumerate(times):
        # log (receive) time is always increasing; the header stamp is the encoder's
        msgs.append(("/axes/joint_states", JS, EPOCH + k * MS + 100_000,
                     joint_state(t, names, np.array([0.1, 0.2, 0.05 + 1e-5 * k]) * enc_scale)))
    return msgs
