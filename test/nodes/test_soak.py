"""Short soak of the compensation node (issue #7): bench/soak.py for 20 s at 2 kHz,
800-pixel profiles, the node in its own process (hand-eye only: the streaming machinery),
input queues of 1000 messages and limits of 1000 profiles waiting for compensation and
2000 waiting for a pose, so that an overloaded node reaches its memory plateau early
(usually within the 5 s warm-up).

Always asserted (loaded machine or not): the node exits 0, no error, no refused message;
every profile it received is published or dropped with a count (nothing vanishes); RSS
below a hard cap (400 MB; a leak of whole profiles passes it within the run). The drop fraction is a speed
target and lives in bench/soak.py (it is printed here, not asserted): on this 2-core
machine the node does not sustain 2 kHz even when it receives every profile — a CI run
at load 1.3 took all 40 000 and dropped 19 % as overload, every one counted
(docs/RELIABILITY.md has the measured figures).
"""

from __future__ import annotations

import json
import sys

import pytest

from test_nodes_support import ROOT, run

pytestmark = pytest.mark.ros

PY = sys.executable
RSS_CAP_MB = 400.0
RSS_GROWTH_MB = 40.0
DROP_FRACTION = 0.005


def test_soak_2khz_20s(tmp_path):
    out = tmp_path / "soak.json"
    r = run([PY, str(ROOT / "bench" / "soak.py"), "--duration", "20", "--rate", "2000",
             "--pixels", "800", "--warmup", "5", "--no-listener", "--qos-depth", "1000",
             "--max-backlog", "1000", "--max-pending", "2000", "--json", str(out),
             "--max-rss-growth-mb", str(RSS_GROWTH_MB),
             "--max-drop-fraction", str(DROP_FRACTION),
             "--node-log", str(tmp_path / "node.log")], timeout=240, check=False)
    print("\n" + r.stdout[-3000:])
    res = json.loads(out.read_text())
    assert res["node_exit_code"] == 0, (tmp_path / "node.log").read_text()[-3000:]
    assert res["errors"] == 0 and res["rejected"]["messages"] == 0
    assert res["unaccounted"] == 0, res
    mem = res["memory"]
    # bounded by the configured queues and limits: a leak of whole profiles (2 kHz x 12.8 kB
    # = 25 MB/s) would pass the cap within the run. The plateau itself comes when the
    # queues are full, which depends on the machine (CI runs: 194 MB flat from 5 s; 151 MB at
    # 5 s rising to 192-199 MB at 20 s), so growth is printed, not bounded here.
    assert mem["max_mb"] < RSS_CAP_MB, mem
    print(f"RSS growth after the warm-up {mem['growth_after_warmup_mb']:+.1f} MB, max {mem['max_mb']:.0f} MB")
    print(f"lost or dropped {res['lost_or_dropped_fraction']:.2%} "
          f"(bench target <= {DROP_FRACTION:.1%}; load {res['machine']['load'][0]:.1f}); "
          f"{res['dds_lost_in']} profiles never taken")
