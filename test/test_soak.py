"""Short soak of the compensation node (issue #7): bench/soak.py for 20 s at 2 kHz,
800-pixel profiles, node in its own process (hand-eye only: the streaming machinery).

Always asserted: the node exits 0, no error, no refused message, every profile it
received is published or dropped with a count (nothing vanishes), and its RSS stays
under a hard cap (the input queues and the backlog limit bound it even when overloaded).
Asserted on an idle machine (1-minute load average below 1 before the run): RSS growth
after a 5 s warm-up <= 30 MB, and lost + dropped profiles <= 0.5 %. On a loaded machine
the figures are printed instead (docs/RELIABILITY.md has the measured soak).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

from test_nodes_support import ROOT, run

pytestmark = pytest.mark.ros

PY = sys.executable
RSS_CAP_MB = 700.0        # 2 x 10000 queued messages + 5000 backlog profiles, + the runtime
RSS_GROWTH_MB = 30.0
DROP_FRACTION = 0.005


def test_soak_2khz_20s(tmp_path):
    out = tmp_path / "soak.json"
    load_before = os.getloadavg()[0]
    r = run([PY, str(ROOT / "bench" / "soak.py"), "--duration", "20", "--rate", "2000",
             "--pixels", "800", "--warmup", "5", "--no-listener", "--json", str(out),
             "--max-rss-growth-mb", str(RSS_GROWTH_MB),
             "--max-drop-fraction", str(DROP_FRACTION),
             "--node-log", str(tmp_path / "node.log")], timeout=240, check=False)
    print("\n" + r.stdout[-3000:])
    res = json.loads(out.read_text())
    assert res["node_exit_code"] == 0, (tmp_path / "node.log").read_text()[-3000:]
    assert res["errors"] == 0 and res["rejected"]["messages"] == 0
    assert res["unaccounted"] == 0, res
    mem = res["memory"]
    assert mem["max_mb"] < RSS_CAP_MB, mem
    if load_before < 1.0:  # an idle machine (as in test_keeps_up_800px_1khz)
        assert mem["growth_after_warmup_mb"] <= RSS_GROWTH_MB, mem
        assert res["lost_or_dropped_fraction"] <= DROP_FRACTION, r.stdout
    else:
        print(f"machine loaded (load {load_before:.1f} on {os.cpu_count()} cores): "
              "RSS growth and drop limits not asserted")
