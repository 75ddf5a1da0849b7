#!/usr/bin/env python3
"""A cell bag of N points made by repeating a scan with shifted stamps (bounded memory).

    python bench/make_big_bag.py SRC_BAG OUT_BAG --points 50e6 [--storage sqlite3|mcap]
    python bench/make_big_bag.py --simulate OUT_BAG --points 0.8e6   # the 800-px big sphere

The source's /lds/profile and /axes/joint_states messages (raw CDR, any storage) are read
once into memory (a source is one scan: a few MB); the output is written repetition by
repetition, each repetition's header stamps and log times shifted by one period = the
source's stamp span + one median encoder interval, so the encoder record has no gap at the
seams (the positions jump back to the start of the sweep: the normals see a sweep jump there,
as at any sweep's end). Only the 8 stamp bytes after the 4-byte CDR encapsulation header are
rewritten: every other byte of every message is the source's. Written with
:func:`iabc_ros.io.bagwrite.atomic_bag_writer` and batched inserts: the memory stays at the
source's size whatever N is. Repetitions stop at the first that reaches ``--points`` valid
points. ``--simulate`` takes as source the simulator's big-sphere verification scan with
800-pixel profiles (``verification_scenarios(seed=1, names=['big_sphere_pos1'],
n_pixels=800)``, 280 539 points).
"""

from __future__ import annotations

import argparse
import struct
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from iabc_ros.io.bag import _bag_sources, _open_reader, read_cell_bag, write_cell_bag  # noqa: E402
from iabc_ros.io.bagwrite import atomic_bag_writer, write_many  # noqa: E402
from iabc_ros.io.rostypes import JOINTSTATE, POINTCLOUD2, typestore  # noqa: E402

_STAMP = struct.Struct("<iI")


def simulated_source(directory: Path, n_pixels: int = 800, seed: int = 1) -> Path:
    """The big-sphere verification scan with ``n_pixels`` pixels per profile, as a bag."""
    from iabc_ros.sim.scenarios import verification_scenarios

    scen = verification_scenarios(seed=seed, names=["big_sphere_pos1"], n_pixels=n_pixels)[0]
    scan, enc, _ = scen.run()
    return write_cell_bag(directory / "big_sphere_pos1", scan, enc, storage="sqlite3")


def load_source(src: Path, profile_topic: str, encoder_topic: str):
    """[(topic, log_time, stamp_ns, raw bytes)] in log-time order, the valid points and the
    median encoder interval."""
    msgs = []
    for s in _bag_sources(src):
        with _open_reader(s) as reader:
            conns = [c for c in reader.connections if c.topic in (profile_topic, encoder_topic)]
            for c, t, raw in reader.messages(connections=conns):
                raw = bytes(raw)
                if raw[1] != 1:
                    raise SystemExit("only little-endian CDR sources are supported")
                sec, nsec = _STAMP.unpack_from(raw, 4)
                msgs.append((c.topic, int(t), sec * 1_000_000_000 + nsec, raw))
    msgs.sort(key=lambda m: m[1])
    scan, enc, _ = read_cell_bag(src, profile_topic=profile_topic, encoder_topic=encoder_topic)
    step = int(np.median(np.diff(enc.stamp_ns))) if len(enc) > 1 else 1_000_000
    return msgs, scan.n_points, step


def restamp(raw: bytes, stamp_ns: int) -> bytes:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return raw[:4] + _STAMP.pack(sec, nsec) + raw[12:]


def make_big_bag(src: Path, out: Path, points: float, *, storage: str = "sqlite3",
                 profile_topic: str = "/lds/profile", encoder_topic: str = "/axes/joint_states",
                 overwrite: bool = False, quiet: bool = False) -> dict:
    t0 = time.perf_counter()
    msgs, n_src, enc_step = load_source(src, profile_topic, encoder_topic)
    stamps = [m[2] for m in msgs]
    logs = [m[1] for m in msgs]
    period = (max(max(stamps), max(logs)) - min(min(stamps), min(logs))) + enc_step
    reps = max(1, -(-int(points) // max(n_src, 1)))
    types = {profile_topic: POINTCLOUD2, encoder_topic: JOINTSTATE}
    with atomic_bag_writer(out, storage, None, overwrite) as writer:
        conns = {t: writer.add_connection(t, types[t], typestore=typestore()) for t in types}
        for r in range(reps):
            shift = r * period
            run_topic, run_t, run_b = None, [], []      # one batch per run of one topic
            for topic, t, stamp, raw in msgs:
                if topic != run_topic and run_t:
                    write_many(writer, conns[run_topic], run_t, run_b)
                    run_t, run_b = [], []
                run_topic = topic
                run_t.append(t + shift)
                run_b.append(restamp(raw, stamp + shift))
            if run_t:
                write_many(writer, conns[run_topic], run_t, run_b)
            if not quiet and ((r + 1) % 10 == 0 or r + 1 == reps):
                print(f"{r + 1}/{reps} repetitions, {(r + 1) * n_src / 1e6:.1f} M points, "
                      f"{time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    return {"bag": str(out), "repetitions": reps, "points": reps * n_src,
            "messages": reps * len(msgs), "profiles": reps * sum(m[0] == profile_topic for m in msgs),
            "seconds": time.perf_counter() - t0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", type=Path, nargs="?", help="source bag (or --simulate)")
    ap.add_argument("out", type=Path)
    ap.add_argument("--simulate", action="store_true",
                    help="source: the simulated 800-px big-sphere scan")
    ap.add_argument("--points", type=float, required=True, help="valid points wanted (e.g. 50e6)")
    ap.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3")
    ap.add_argument("--profile-topic", default="/lds/profile")
    ap.add_argument("--encoder-topic", default="/axes/joint_states")
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="iabc_bigbag_") as tmp:
        src = simulated_source(Path(tmp)) if args.simulate else args.src
        if src is None:
            ap.error("give SRC_BAG or --simulate")
        r = make_big_bag(src, args.out, args.points, storage=args.storage,
                         profile_topic=args.profile_topic, encoder_topic=args.encoder_topic,
                         overwrite=args.overwrite)
    print(f"{r['bag']}: {r['repetitions']} repetitions, {r['points']} points, {r['profiles']} "
          f"profiles, {r['messages']} messages ({args.storage}), {r['seconds']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
