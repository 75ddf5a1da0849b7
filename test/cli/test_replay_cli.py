"""``iabc compensate / verify`` in windows (iabc_ros.app.replay) from the command line: the
outputs of every window size and worker count are the same bag; a truncated input bag gives
one line and no output; an interrupted run (SIGINT, SIGTERM; one or two workers) leaves no
output bag, no temporary directory and no process."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fixtures_replay import bag_diff, repeat_bag, sim_bags, smooth_calibration  # noqa: F401

from iabc_ros.app.replay import DEFAULT_WINDOW_POINTS
from iabc_ros.calibration.calibfile import save_calibration
from iabc_ros.cli.parser import build_parser, main

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cal_dirs(tmp_path_factory):
    """A calibration with an error model (a polynomial ridge fitted to the smooth field) and
    its table — the fast path — and a hand-eye only one."""
    import numpy as np
    from fixtures_models import RANGES
    from sklearn.linear_model import Ridge
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import PolynomialFeatures, StandardScaler

    from iabc_ros.calibration.modeltable import tabulate_model

    d = tmp_path_factory.mktemp("cals")
    cal = smooth_calibration()
    X = np.random.default_rng(0).uniform(RANGES[:, 0], RANGES[:, 1], (4000, 4))
    model = Pipeline([("scale", StandardScaler()), ("poly", PolynomialFeatures(3)),
                      ("ridge", Ridge(alpha=1e-3))])
    model.fit(X, cal.model.predict(X))
    cal.model = model
    cal.model_table = tabulate_model(model, RANGES, (12, 8, 8, 8))
    return {"table": save_calibration(d / "table", cal),
            "none": save_calibration(d / "none", smooth_calibration(False))}


def _cli(*args, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "iabc_ros.cli", *map(str, args)], env=env,
                          capture_output=True, text=True, **kw)


@pytest.mark.parametrize("which", ["table", "none"])
def test_window_sizes_and_workers_give_the_same_bag(sim_bags, cal_dirs, tmp_path, capsys, which):  # noqa: F811
    bag, cal = sim_bags["messy"], cal_dirs[which]
    outs = []
    for k, extra in enumerate([["--window-points", "0"], [], ["--window-points", "500"],
                               ["--window-points", "700", "--workers", "2"]]):
        out = tmp_path / f"o{k}"
        assert main(["-q", "compensate", str(bag), "--calibration", str(cal), "--out", str(out),
                     "--storage", "sqlite3", *extra]) == 0
        outs.append(out)
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4 and all("clouds on /iabc/points" in ln for ln in lines)
    assert len({ln.split(":", 1)[1] for ln in lines}) == 1
    for o in outs[1:]:
        assert bag_diff(outs[0], o) is None


def test_several_bags_each_into_its_own_output(sim_bags, cal_dirs, tmp_path, capsys):  # noqa: F811
    cal = cal_dirs["none"]
    bags = [sim_bags["sqlite3"], sim_bags["messy"]]
    assert main(["-q", "compensate", *map(str, bags), "--calibration", str(cal), "--out",
                 str(tmp_path / "many"), "--window-points", "900"]) == 0
    for b in bags:
        one = tmp_path / f"one_{b.name}"
        assert main(["-q", "compensate", str(b), "--calibration", str(cal), "--out",
                     str(one)]) == 0
        assert bag_diff(one, tmp_path / "many" / b.name) is None
    assert "many/scan_sqlite3: " in capsys.readouterr().out


def test_verify_in_windows_prints_what_the_whole_scan_gives(sim_bags, cal_dirs, tmp_path):  # noqa: F811
    bag, cal = sim_bags["sqlite3"], cal_dirs["table"]
    docs = []
    for k, extra in enumerate([["--window-points", "0"], ["--window-points", "800"],
                               ["--window-points", "1500", "--workers", "2"]]):
        js = tmp_path / f"v{k}.json"
        p = _cli("-q", "verify", bag, "--calibration", cal, "--artifact", "sphere:0.0127075",
                 "--json", js, *extra)
        assert p.returncode == 0, p.stderr
        docs.append((p.stdout, json.loads(js.read_text())))
    assert docs[0] == docs[1] == docs[2]


def test_the_progress_line_has_an_eta(sim_bags, cal_dirs, tmp_path):  # noqa: F811
    p = _cli("compensate", sim_bags["sqlite3"], "--calibration", cal_dirs["table"], "--out",
             tmp_path / "o", "--window-points", "3000")
    assert p.returncode == 0, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if " compensate " in ln]
    assert lines and all(" profiles, " in ln and " M points/s, ETA " in ln for ln in lines)
    assert "100.0 %" in lines[-1]


def test_window_points_help_names_the_default():
    ap = build_parser()
    sub = next(a for a in ap._actions if a.dest == "command")
    text = sub.choices["compensate"].format_help()
    assert f"{DEFAULT_WINDOW_POINTS}" in text.replace("\n", " ").replace(" ", "")


@pytest.mark.parametrize("storage, suffix", [("sqlite3", ".db3"), ("mcap", ".mcap")])
@pytest.mark.parametrize("extra", [[], ["--window-points", "300"]])
def test_truncated_input_bag_one_line_error_and_no_output(sim_bags, cal_dirs, tmp_path, storage,  # noqa: F811
                                                          suffix, extra):
    bag = tmp_path / f"trunc_{storage}"
    shutil.copytree(sim_bags[storage], bag)
    f = next(bag.glob(f"*{suffix}"))
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    out = tmp_path / "out"
    p = _cli("-q", "compensate", bag, "--calibration", cal_dirs["none"], "--out", out, *extra)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and lines[0].startswith("iabc: error:"), p.stderr
    assert not out.exists()
    assert sorted(q.name for q in tmp_path.iterdir()) == [bag.name]


@pytest.fixture(scope="module")
def long_bag(sim_bags, tmp_path_factory):  # noqa: F811
    """100 copies of the 64-px scan (~2.2 M points): a run long enough to be interrupted
    even when the test process is slow to send the signal (a busy machine)."""
    return repeat_bag(sim_bags["sqlite3"], tmp_path_factory.mktemp("long") / "long", 100)


def _default_sigint() -> None:
    """The child's SIGINT as a terminal gives it: a test run started in the background by a
    non-interactive shell inherits SIGINT ignored, and Python then keeps ignoring it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("sig, workers", [(signal.SIGINT, 1), (signal.SIGTERM, 1),
                                          (signal.SIGTERM, 2), (signal.SIGINT, 2)])
def test_interrupted_run_leaves_no_output(long_bag, cal_dirs, tmp_path, sig, workers):
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "iabc_ros.cli", "compensate", str(long_bag),
                          "--calibration", str(cal_dirs["none"]), "--out", str(out),
                          "--window-points", "2000", "--workers", str(workers)],
                         env=env, stderr=subprocess.PIPE, text=True,
                         preexec_fn=_default_sigint)
    deadline = time.monotonic() + 120
    for line in p.stderr:                  # the first progress line of the compensation
        if "compensate" in line or time.monotonic() > deadline:
            break
    p.send_signal(sig)
    rc = p.wait(60)
    p.stderr.close()
    assert rc == 130, rc
    time.sleep(0.5)                        # the workers (children of the CLI) are gone too
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout
    assert not left.strip(), left
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []
