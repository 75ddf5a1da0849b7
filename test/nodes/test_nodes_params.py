"""The nodes started with ``--ros-args --params-file config/<node>.yaml`` over DDS take the
file's values: the installed files as they are, and copies with a value of every kind
changed (bool, integer, double, NaN, string, string and double arrays, read-only ones);
read back from each node's get_parameters service in another process."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
import yaml
from test_nodes_support import (
    ROOT,
    get_params,
    node_exe,
)

from iabc_ros.nodes.paramfile import NODE_NAMES, yaml_value

pytestmark = pytest.mark.ros

EDITS = {
    "calibration": {
        "sphere_radius": 0.0127075, "sphere_center": [0.001, -0.002, 0.5],
        "axis_names": ["X1", "Y1", "Z1"], "preset": "paper", "max_points": 5000,
        "estimate_time_offset": True, "profile_time_offset": 0.002, "tool_frame": "tool0",
        "sensor_frame": "lj_v7060", "capture_storage": "sqlite3", "qos_depth": 2000,
        "status_rate": 2.0, "preview_hand_eye": [0.001, 0.0, 0.13, 0.0, 0.0, 0.01],
        "dask_scheduler": "tcp://10.0.0.5:8786", "spool": False,
    },
    "compensation": {
        "workpiece_frame": "part", "base_frame": "cell_base", "use_error_model": False,
        "threads": 1, "normals": "organised-2d", "max_latency": 1.5, "max_age": 0.5,
        "context_profiles": 3, "qos_reliability": "best_effort",
        "output_topic": "/cell/points", "axis_names": ["a1", "a2", "a3"],
        "profile_time_offset": -0.001,
    },
}


def _values(path: Path, node: str) -> dict:
    return yaml.safe_load(path.read_text())[NODE_NAMES[node]]["ros__parameters"]


def _edited(node: str, out: Path, edits: dict) -> Path:
    text = (ROOT / "config" / f"{node}.yaml").read_text()
    for name, v in edits.items():
        text, n = re.subn(rf"^    (# )?{name}: .*$", f"    {name}: {yaml_value(v)}", text,
                          flags=re.M)
        assert n == 1, name
    out.write_text(text)
    return out


def _same(got, want) -> bool:
    if isinstance(want, float) and math.isnan(want):
        return got == "nan"
    if isinstance(want, list):
        return list(got) == want
    return got == want and type(got) is type(want)


def _start(procs, node: str, params_file: Path, extra: list[str] = ()):
    p = procs(node_exe(f"{node}_node") + ["--ros-args", "--params-file", str(params_file),
                                         *extra], f"{node}_node")
    p.wait_for("ready:", timeout=60)
    return p


def _check(node: str, params_file: Path, skip: tuple = ()) -> None:
    want = {k: v for k, v in _values(params_file, node).items() if k not in skip}
    got = get_params(f"/{NODE_NAMES[node]}", list(want))
    bad = {k: (got[k]["value"], v) for k, v in want.items() if not _same(got[k]["value"], v)}
    assert not bad, f"{params_file.name}: (node value, file value) {bad}"


def test_nodes_take_the_installed_and_edited_params_files(procs, tmp_path):
    files = {}
    for node in NODE_NAMES:
        edits = dict(EDITS[node])
        if node == "calibration":
            edits["output_dir"] = str(tmp_path / "out")
        files[node] = _edited(node, tmp_path / f"{node}.yaml", edits)
        assert _values(files[node], node) != _values(ROOT / "config" / f"{node}.yaml", node)
    running = [_start(procs, n, f) for n, f in files.items()]
    for node, f in files.items():
        _check(node, f)
    for p in running:
        assert p.sigint() == 0, p.output
    # the installed files themselves (the calibration node's output directory and spool
    # moved to this test's directory by -p after the file: later values win)
    keep_out = ["-p", f"output_dir:={tmp_path / 'out2'}", "-p", "spool:=false"]
    running = [_start(procs, n, ROOT / "config" / f"{n}.yaml",
                      keep_out if n == "calibration" else ()) for n in NODE_NAMES]
    for node in NODE_NAMES:
        _check(node, ROOT / "config" / f"{node}.yaml", skip=("output_dir", "spool"))
    for p in running:
        assert p.sigint() == 0, p.output
