#!/usr/bin/env python3
"""Regenerate the bundled bags in bags/ deterministically (fixed seed).

    .venv/bin/python scripts/make_bags.py            # writes bags/ (replacing what is there)
    .venv/bin/python scripts/make_bags.py --out DIR  # somewhere else

Writes bags/calibration (sqlite3), six verification bags (mcap) and bags/truth.yaml via
``iabc_ros.sim.scenarios.write_simulation(..., bundled_scenarios(SEED))``, then checks the
total size against the repository budget and every file against the per-file limit.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from iabc_ros.sim.scenarios import bundled_scenarios, write_simulation  # noqa: E402

SEED = 20230  # the bundled bags' seed (documented in bags/README.md)
BUDGET_BYTES = 20_000_000
FILE_LIMIT_BYTES = 8 * 1024 * 1024  # the repository's per-file limit (8 MiB)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "bags", help="output directory (default bags/)")
    ap.add_argument("--seed", type=int, default=SEED, help=f"seed (default {SEED})")
    args = ap.parse_args(argv)
    write_simulation(args.out, bundled_scenarios(args.seed), seed=args.seed, overwrite=True,
                     progress=lambda s: print(s, flush=True))
    files = [f for f in args.out.rglob("*") if f.is_file()]
    total = sum(f.stat().st_size for f in files)
    largest = max(files, key=lambda f: f.stat().st_size)
    print(f"total {total / 1e6:.2f} MB in {args.out} (budget {BUDGET_BYTES / 1e6:.0f} MB); "
          f"largest file {largest.relative_to(args.out)} {largest.stat().st_size / 1e6:.2f} MB "
          f"(limit {FILE_LIMIT_BYTES / 2**20:.0f} MiB)")
    status = 0
    if total > BUDGET_BYTES:
        print("error: bundled bags exceed the size budget", file=sys.stderr)
        status = 1
    for f in files:
        if f.stat().st_size > FILE_LIMIT_BYTES:
            print(f"error: {f} is larger than {FILE_LIMIT_BYTES / 2**20:.0f} MiB", file=sys.stderr)
            status = 1
    return status


if __name__ == "__main__":
    raise SystemExit(main())
