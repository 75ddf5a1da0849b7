"""The nodes' ROS 2 parameter files (``config/calibration.yaml``, ``config/compensation.yaml``),
generated from the settings schema (:data:`iabc_ros.app.settings.OPTIONS`) so they cannot
drift from what the nodes declare: every parameter, with its default, its help text and
its type as the node declares it (a double is written ``1.0``, never ``1``: a params file
with ``1`` for a double parameter stops the node with a type error). A parameter whose
default is an empty list (``preview_hand_eye``) is written commented out: a params file
cannot hold an empty list (measured: the node gets the parameter unset, not ``[]``).

    python -m iabc_ros.nodes.paramfile config/        # rewrite both files
    python -m iabc_ros.nodes.paramfile --check config/  # exit 1 if they differ

``test/test_config.py`` fails when a committed file differs from :func:`params_yaml`. No
rclpy here.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
from pathlib import Path
from typing import Any

from ..app.settings import Option, node_options

__all__ = ["NODE_NAMES", "params_yaml", "yaml_value", "expressible", "write_config", "main"]

#: node kind -> the node's name (the params file's top-level key)
NODE_NAMES = {"calibration": "iabc_calibration", "compensation": "iabc_compensation"}
_EXECUTABLE = {"calibration": "calibration_node", "compensation": "compensation_node"}


def yaml_value(v: Any, type_: str | None = None) -> str:
    """A flow-style YAML scalar or list that both the ROS params-file parser and PyYAML read
    as the same typed value (floats always with a dot: ``1.0e-06``; NaN ``.nan``; strings
    quoted); ``type_`` ``double`` / ``double_array`` writes integers as doubles."""
    if type_ in ("double", "double_array") and not isinstance(v, (bool, str)):
        v = [float(x) for x in v] if isinstance(v, (list, tuple)) else float(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return ".nan"
        if math.isinf(v):
            return ".inf" if v > 0 else "-.inf"
        r = repr(v)
        if "e" in r and "." not in r.split("e")[0]:
            m, e = r.split("e")
            r = f"{m}.0e{e if e[0] in '+-' else '+' + e}"
        return r
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(yaml_value(x) for x in v) + "]"
    raise TypeError(f"no YAML form for {v!r}")


def expressible(o: Option) -> bool:
    """False for an empty-array default: a ROS params file cannot hold one (the parser has
    no element type; the node would get the parameter unset instead of [])."""
    return not (isinstance(o.default, (list, tuple)) and len(o.default) == 0)


def _comment(o: Option) -> list[str]:
    text = o.help
    extra = []
    if o.constraints:
        extra.append(o.constraints)
    if o.read_only:
        extra.append("read-only: read at start-up")
    if extra:
        text += f" [{'; '.join(extra)}]"
    return ["# " + line for line in textwrap.wrap(text, 86, break_on_hyphens=False)]


def params_yaml(node: str) -> str:
    """The params file of ``node`` (``"calibration"`` or ``"compensation"``)."""
    name, exe = NODE_NAMES[node], _EXECUTABLE[node]
    head = [
        f"# Parameters of /{name} (executable {exe}), every one with its default",
        "# (SI units: metres, radians, seconds). Installed to "
        f"share/iabc_ros/config/{node}.yaml,",
        f"# the default params_file of launch/{node}.launch.py; or",
        f"#   ros2 run iabc_ros {exe} --ros-args --params-file <this file>",
        "# Generated from iabc_ros/app/settings.py (python -m iabc_ros.nodes.paramfile config/);",
        "# test/test_config.py checks that it equals the schema. Copy it and edit the copy.",
        "# Input QoS the standard way (read-only, see docs/RELIABILITY.md), e.g.:",
        "#   qos_overrides:",
        "#     /lds/profile:",
        "#       subscription:",
        "#         depth: 20000",
        f"{name}:",
        "  ros__parameters:",
    ]
    body = []
    for o in node_options(node):
        body += ["    " + c for c in _comment(o)]
        line = f"{o.name}: {yaml_value(o.default, o.type_)}"
        if not expressible(o):
            line = f"# {line}  (default; a params file cannot hold an empty list)"
        body.append("    " + line)
    return "\n".join(head + body) + "\n"


def write_config(directory: Path, check: bool = False) -> list[str]:
    """Write (or with ``check`` compare) ``<directory>/<node>.yaml``; the files that differ."""
    differ = []
    for node in NODE_NAMES:
        path = Path(directory) / f"{node}.yaml"
        text = params_yaml(node)
        old = path.read_text(encoding="utf-8") if path.exists() else None
        if old != text:
            differ.append(str(path))
            if not check:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(text, encoding="utf-8")
    return differ


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("directory", type=Path)
    ap.add_argument("--check", action="store_true", help="only compare; exit 1 if different")
    a = ap.parse_args(argv)
    differ = write_config(a.directory, check=a.check)
    for p in differ:
        print(("differs: " if a.check else "wrote ") + p)
    return 1 if (a.check and differ) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
