#!/usr/bin/env python3
"""Regenerate the bundled bags in bags/ deterministically (fixed seed).

    .venv/bin/python scripts/make_bags.py            # writes bags/ (replacing what is there)
    .venv/bin/python scripts/make_bags.py --out DIR  # somewhere else

Writes bags/calibration (sqlite3, 5 × 5 arcs + 5 × 5 sweeps along the laser line), six verification bags and three flat plates
(mcap) and bags/truth.yaml via ``iabc_ros.sim.scenarios.write_simulation(...)`` of
``bundled_scenarios(SEED)`` and ``iabc_ros.sim.freeform.bundled_plate_scenarios(SEED)``,
then the demo manifest bags/demo.yaml (the plates' true planes copied from the
simulator's scenes), and checks the total size against the repository budget and every
file against the per-file limit.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from iabc_ros.sim import CALIBRATION_SPHERE_RADIUS, freeform, scenarios, scene  # noqa: E402

SEED = 20230  # the bundled bags' seed (documented in bags/README.md)
BUDGET_BYTES = 20_000_000
FILE_LIMIT_BYTES = 8 * 1024 * 1024  # the repository's per-file limit (8 MiB)


MANIFEST_HEADER = """\
# Manifest of `iabc demo`: what a cell operator knows without any simulator truth —
# which bag is the calibration scan, the certified sizes of the artifacts (SI units), and
# for the flat plates the plane they were certified at (a point and the unit normal,
# workpiece frame, metres), against which `iabc demo` measures the offset along the normal.
# Written by scripts/make_bags.py.
"""


def _num(v: float) -> str:
    return repr(float(f"{float(v):.15g}"))


def manifest_text(seed: int) -> str:
    """bags/demo.yaml: the calibration scan, the six verification scans, the plates."""
    m = 1e-3  # mm -> m
    lines = [MANIFEST_HEADER.rstrip("\n"), "calibration:", "  bags: [calibration]",
             f"  sphere_radius_m: {_num(CALIBRATION_SPHERE_RADIUS * m)}",
             "  sphere_center_m: [0.0, 0.0, 0.0]", "  emitter_z_m: 0.080", "verification:"]
    sizes = {"big_sphere": f"sphere:{_num(scene.BIG_SPHERE_RADIUS * m)}",
             "pin_gauge": f"cylinder:{_num(scene.PIN_GAUGE_DIAMETER * m)}",
             "step_gauge": f"step:{scene.STEP_HEIGHT * m:.3f}"}
    for key in ("big_sphere", "pin_gauge", "step_gauge"):
        for pos in (1, 2):
            name = f"{key}_pos{pos}"
            lines.append(f'  - {{name: {name}, bag: {name}, artifact: "{sizes[key]}"}}')
    for scen, truth in freeform.bundled_plate_scenarios(seed):
        point, normal, _ = truth.faces["plate"]
        plane = [v * m for v in point] + list(normal)
        lines.append(f"  - {{name: {scen.name}, bag: {scen.name}, artifact: plane, "
                     f"plane_m: [{', '.join(_num(v) for v in plane)}]}}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "bags", help="output directory (default bags/)")
    ap.add_argument("--seed", type=int, default=SEED, help=f"seed (default {SEED})")
    args = ap.parse_args(argv)
    scen = (scenarios.bundled_scenarios(args.seed)
            + [s for s, _ in freeform.bundled_plate_scenarios(args.seed)])
    scenarios.write_simulation(args.out, scen, seed=args.seed, overwrite=True,
                               progress=lambda s: print(s, flush=True))
    (args.out / "demo.yaml").write_text(manifest_text(args.seed), encoding="utf-8")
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
