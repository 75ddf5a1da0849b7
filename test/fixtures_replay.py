"""Bags and a calibration for the fast bag I/O and the streaming replay tests: a small
simulated scan (sqlite3, mcap, and a 'messy' copy: header stamps out of log order, a gap in
the encoder record), a calibration with a smooth error model and its table, and a
message-by-message comparison of two bags."""

from __future__ import annotations

import hashlib
import struct
from pathlib import Path

import numpy as np
import pytest
from fixtures_models import RANGES, Smooth

from iabc_ros.calibration.calibfile import Calibration, ErrorModelInfo
from iabc_ros.calibration.modeltable import tabulate_model
from iabc_ros.core.types import EncoderTrack, HandEye
from iabc_ros.io.bag import _bag_sources, _open_reader, write_cell_bag
from iabc_ros.io.bagwrite import atomic_bag_writer
from iabc_ros.io.rostypes import typestore


def bag_messages(bag):
    """(topic, type, log time, raw bytes) of every message, in the bag's order."""
    for src in _bag_sources(Path(bag)):
        with _open_reader(src) as reader:
            for c, t, raw in reader.messages():
                yield c.topic, c.msgtype, int(t), bytes(raw)


def bag_diff(a, b) -> str | None:
    """None if the two bags hold the same messages (topic, type, log time, bytes), in the
    same order; else the first difference."""
    ia, ib = bag_messages(a), bag_messages(b)
    k = 0
    while True:
        ma, mb = next(ia, None), next(ib, None)
        if ma is None and mb is None:
            return None
        if ma is None or mb is None:
            return f"message {k}: bag {'a' if ma is None else 'b'} ends first"
        if ma[:3] != mb[:3]:
            return f"message {k}: {ma[:3]} != {mb[:3]}"
        if ma[3] != mb[3]:
            return f"message {k} (t={ma[2]}): bytes differ ({len(ma[3])} / {len(mb[3])} bytes)"
        k += 1


def bag_digest(bag) -> tuple[int, str]:
    """(messages, sha256 of every message's topic, type, log time and bytes, in order)."""
    h = hashlib.sha256()
    n = 0
    for topic, typ, t, raw in bag_messages(bag):
        h.update(f"{topic}\0{typ}\0{t}\0{len(raw)}\0".encode())
        h.update(raw)
        n += 1
    return n, h.hexdigest()


def smooth_calibration(with_model: bool = True) -> Calibration:
    """The simulator's hand-eye, a traditional one 10 µm off, a smooth error model and its
    table (the fast path)."""
    from iabc_ros.sim import default_hand_eye

    he = default_hand_eye()
    info = None
    if with_model:
        info = ErrorModelInfo(kind="smooth", name="smooth",
                              trained_ranges={n: tuple(r) for n, r in
                                              zip(("x_s", "d_sz", "alpha", "beta"), RANGES)},
                              policy="clip", max_angle=0.7)
    cal = Calibration(hand_eye=he, traditional=HandEye(he.translation + 0.01, he.angles),
                      sphere_radius=10.0, error_model=info, model=Smooth() if with_model else None)
    if with_model:
        cal.model_table = tabulate_model(Smooth(), RANGES, (12, 8, 8, 8))
    return cal


def swap_profile_stamps(src, dst, pairs):
    """Copy a bag, swapping the header stamps (not the log times) of profiles k, k + 1."""
    with _open_reader(src) as reader:
        msgs = [(c.topic, c.msgtype, t, bytes(raw)) for c, t, raw in reader.messages()]
    prof = [i for i, m in enumerate(msgs) if m[0] == "/lds/profile"]
    for k in pairs:
        i, j = prof[k], prof[k + 1]
        a, b = msgs[i], msgs[j]
        msgs[i] = a[:3] + (a[3][:4] + b[3][4:12] + a[3][12:],)
        msgs[j] = b[:3] + (b[3][:4] + a[3][4:12] + b[3][12:],)
    with atomic_bag_writer(dst, "sqlite3", None, False) as w:
        conns = {}
        for topic, typ, t, raw in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=typestore())
            w.write(conns[topic], t, raw)
    return Path(dst)


def restamp(raw: bytes, stamp_ns: int) -> bytes:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return raw[:4] + struct.pack("<iI", sec, nsec) + raw[12:]


def repeat_bag(src, dst, reps: int, storage: str = "sqlite3"):
    """A bag of ``reps`` copies of a scan, each shifted by the scan's span + 1 ms (header
    stamps and log times; every other byte is the source's)."""
    with _open_reader(src) as reader:
        msgs = [(c.topic, c.msgtype, int(t), bytes(raw)) for c, t, raw in reader.messages()]
    stamps = [struct.unpack_from("<iI", m[3], 4) for m in msgs]
    stamps = [s * 1_000_000_000 + ns for s, ns in stamps]
    period = max(max(stamps), max(m[2] for m in msgs)) - min(min(stamps), min(m[2] for m in msgs))
    period += 1_000_000
    with atomic_bag_writer(dst, storage, None, False) as w:
        conns = {}
        for r in range(reps):
            for (topic, typ, t, raw), st in zip(msgs, stamps):
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, typ, typestore=typestore())
                w.write(conns[topic], t + r * period, restamp(raw, st + r * period))
    return Path(dst)


@pytest.fixture(scope="module")
def sim_bags(tmp_path_factory):
    """A 64-px verification scan (big sphere) as sqlite3 and mcap bags, and a 'messy' copy:
    an encoder gap (dropped profiles), header stamps swapped in pairs of profiles (log order
    != stamp order: the reader sorts), NaN pixels (partial profiles)."""
    from iabc_ros.sim.scenarios import verification_scenarios

    scen = verification_scenarios(seed=3, names=["big_sphere_pos1"], n_pixels=64)[0]
    scan, enc, _ = scen.run()
    d = tmp_path_factory.mktemp("replay_bags")
    out = {}
    for storage in ("sqlite3", "mcap"):
        out[storage] = write_cell_bag(d / f"scan_{storage}", scan, enc, storage=storage)
    keep = np.ones(len(enc), bool)
    keep[len(enc) // 2: len(enc) // 2 + 40] = False
    tmp = write_cell_bag(d / "messy_src", scan, EncoderTrack(enc.stamp_ns[keep],
                                                             enc.position[keep]))
    out["messy"] = swap_profile_stamps(tmp, d / "messy", range(10, 40, 2))
    return out
