"""bench/run_all.py --quick runs to the end and prints every section (issue #5)."""

from __future__ import annotations

import os
import subprocess
import sys


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SECTIONS = ("== kernel1 ==", "== iabc ==", "== compensate ==", "== memory ==")


# ~21-32 s on 2 busy cores (load 5-6): simulation, a small IABC, both normal paths
def test_run_all_quick(tmp_path):
    out_json = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "bench", "run_all.py"), "--quick",
                        "--json", str(out_json)],
                       capture_output=True, text=True, timeout=120, cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.startswith("machine: ")
    for h in SECTIONS:
        assert h in r.stdout, f"missing section {h!r}:\n{r.stdout}"
    assert "B/point" in r.stdout and "M pts/s" in r.stdout
    assert out_json.is_file()
