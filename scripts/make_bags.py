#!/usr/bin/env python3
"""Regenerate the bundled bags in bags/ deterministically (fixed seed).

    .venv/bin/python scripts/make_bags.py            # writes bags/ (replacing what is there)
    .venv/bin/python scripts/make_bags.py --out DIR  # somewhere else

Writes bags/calibration (sqlite3), six verification bags (mcap) and bags/truth.yaml via
``iabc_ros.simulate.write_simulation(..., bundled_scenarios(SEED))``, then checks the
total size against the repository budget.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from iabc_ros.simulate import bundled_scenarios, write_simulation  # noqa: E402

SEED = 20230  # the bundled bags' seed (documented in bags/README.md)
BUDGET_BYTES = 20_000_000


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "bags", help="output directory (default bags/)")
    ap.add_argument("--seed", type=int, default=SEED, help=f"seed (default {SEED})")
    args = ap.parse_args(argv)
    write_simulation(args.out, bundled_scenarios(args.seed), seed=args.seed, overwrite=True,
                     progress=lambda s: print(s, flush=True))
    total = sum(f.stat().st_size for f in args.out.rglob("*") if f.is_file())
    print(f"total {total / 1e6:.2f} MB in {args.out} (budget {BUDGET_BYTES / 1e6:.0f} MB)")
    if total > BUDGET_BYTES:
        print("error: bundled bags exceed the size budget", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
