"""iabc_ros.core.memory: with keep_freed_memory, a process that frees and allocates the same
arrays again (a replay's windows) reuses the memory instead of faulting it in again."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

_ROUNDS = r"""
import resource, sys
import numpy as np
sys.path.insert(0, sys.argv[2])
if sys.argv[1] == "keep":
    from iabc_ros.core.memory import keep_freed_memory
    assert keep_freed_memory()
faults = []
for _ in range(4):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    arrays = [np.ones(20 << 17) for _ in range(10)]      # a window: 10 x 20 MB, written
    del arrays
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
print(*faults)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_windows_are_reused_not_faulted_in_again():
    def faults(mode):
        r = subprocess.run([sys.executable, "-c", _ROUNDS, mode, str(ROOT)], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        return [int(v) for v in r.stdout.split()]

    default, keep = faults("default"), faults("keep")
    assert min(default[1:]) > 1000, default          # glibc's default gives the memory back
    assert max(keep[1:]) < 0.05 * min(default[1:]), (keep, default)
