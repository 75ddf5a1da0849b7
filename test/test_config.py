"""The installed parameter files (config/*.yaml) and launch files (launch/*.launch.py).

- config: each file equals what the settings schema generates (so it cannot drift), and
  every parameter in it is one the node declares, with the same ROS type (nodes created
  in this process; the DDS test that nodes take the files' values is
  test/nodes/test_nodes_params.py).
- launch: tested without the ``launch`` / ``launch_ros`` packages (not installable from
  this machine's package index): statically with ``ast`` (the executables are console
  scripts of setup.py, the node names, the arguments) and by running
  ``generate_launch_description()`` against small stand-ins for launch, launch_ros and
  ament_index_python, then the node action's ``OpaqueFunction`` with given arguments.
"""

from __future__ import annotations

import ast
import importlib.util
import math
import os
import sys
import types
from pathlib import Path

import pytest
import yaml

from iabc_ros.app.settings import node_options
from iabc_ros.nodes.paramfile import NODE_NAMES, expressible, params_yaml, yaml_value

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = {"calibration.launch.py": ("calibration", "calibration_node", "iabc_calibration"),
          "compensation.launch.py": ("compensation", "compensation_node", "iabc_compensation")}
#: the launch arguments the issue asks for (both files), and their node parameter
COMMON_ARGS = {"base_frame", "tool_frame", "sensor_frame", "workpiece_frame", "profile_topic",
               "encoder_topic", "calibration_dir", "use_sim_time", "params_file", "log_level"}
DIR_PARAM = {"calibration": "output_dir", "compensation": "calibration"}


def _config(node: str) -> dict:
    doc = yaml.safe_load((ROOT / "config" / f"{node}.yaml").read_text(encoding="utf-8"))
    assert list(doc) == [NODE_NAMES[node]] and list(doc[NODE_NAMES[node]]) == ["ros__parameters"]
    return doc[NODE_NAMES[node]]["ros__parameters"]


@pytest.mark.parametrize("node", sorted(NODE_NAMES))
def test_config_file_equals_the_schema(node):
    committed = (ROOT / "config" / f"{node}.yaml").read_text(encoding="utf-8")
    assert committed == params_yaml(node), (
        f"config/{node}.yaml differs from the settings schema: regenerate it with "
        "`python -m iabc_ros.nodes.paramfile config/`")
    values = _config(node)
    want = {o.name: o.default for o in node_options(node) if expressible(o)}
    assert list(values) == list(want)  # every parameter, in the schema's order
    for o in node_options(node):  # ... and the others as a comment with their default
        if not expressible(o):
            assert f"    # {o.name}: {yaml_value(o.default)}  (default;" in committed
    for name, v in values.items():
        d = want[name]
        if isinstance(d, float) and math.isnan(d):
            assert math.isnan(v), name
        else:
            assert v == d and type(v) is type(d), (name, v, d)


def test_yaml_values_keep_their_type():
    for v, text in ((1.0, "1.0"), (1e-6, "1.0e-06"), (2.5e20, "2.5e+20"), (0, "0"),
                    (True, "true"), ("1", '"1"'), ("", '""'), (["x", "y"], '["x", "y"]'),
                    ([0.0, 1.5], "[0.0, 1.5]"), ([], "[]")):
        assert yaml_value(v) == text
        back = yaml.safe_load(f"k: {text}")["k"]
        assert back == v and type(back) is type(v), (v, text, back)
    assert yaml_value(float("nan")) == ".nan" and math.isnan(yaml.safe_load("k: .nan")["k"])
    assert yaml_value(3, "double") == "3.0" and yaml_value([1, 2], "double_array") == "[1.0, 2.0]"


def _ros_type(value):
    from rcl_interfaces.msg import ParameterType as T

    if isinstance(value, bool):
        return T.PARAMETER_BOOL
    if isinstance(value, int):
        return T.PARAMETER_INTEGER
    if isinstance(value, float):
        return T.PARAMETER_DOUBLE
    if isinstance(value, str):
        return T.PARAMETER_STRING
    if value and all(isinstance(x, str) for x in value):
        return T.PARAMETER_STRING_ARRAY
    if value and all(isinstance(x, float) for x in value):
        return T.PARAMETER_DOUBLE_ARRAY
    return None  # [] : the type comes from the node (dynamic typing)


@pytest.mark.ros
@pytest.mark.parametrize("node", sorted(NODE_NAMES))
def test_config_parameters_are_declared_with_the_same_type(node, tmp_path):
    rclpy = pytest.importorskip("rclpy")
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    if node == "calibration":
        from iabc_ros.nodes.calibration_node import CalibrationNode as cls
        kw = {"output_dir": str(tmp_path), "spool": False}
    else:
        from iabc_ros.nodes.compensation_node import CompensationNode as cls
        kw = {}
    from rclpy.parameter import Parameter

    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        n = cls(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in kw.items()])
        try:
            values = _config(node)
            for name, v in values.items():
                assert n.has_parameter(name), f"config/{node}.yaml: {name} is not declared"
                desc = n.describe_parameter(name)
                want = _ros_type(v)
                if want is None:
                    assert desc.dynamic_typing, name
                else:
                    assert desc.type == want, (name, desc.type, want)
        finally:
            n.close()
            n.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


# ------------------------------------------------------------------------------ launch


def _console_scripts() -> set[str]:
    names = set()
    for node in ast.walk(ast.parse((ROOT / "setup.py").read_text(encoding="utf-8"))):
        if isinstance(node, ast.Dict):
            for k, v in zip(node.keys, node.values):
                if isinstance(k, ast.Constant) and k.value == "console_scripts":
                    names |= {ast.literal_eval(e).split("=")[0].strip() for e in v.elts}
    return names


def _calls(tree, name):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            if (isinstance(f, ast.Name) and f.id == name) or (
                    isinstance(f, ast.Attribute) and f.attr == name):
                yield node


def _constants(tree) -> dict:
    """Module-level NAME = <literal> (PACKAGE, EXECUTABLE, NODE_NAME)."""
    env = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 \
                and isinstance(node.targets[0], ast.Name):
            try:
                env[node.targets[0].id] = ast.literal_eval(node.value)
            except ValueError:
                pass
    return env


def _kw(call, key, env):
    for k in call.keywords:
        if k.arg == key:
            v = k.value
            if isinstance(v, ast.Constant):
                return v.value
            if isinstance(v, ast.Name) and v.id in env:
                return env[v.id]
            return ast.unparse(v)
    return None


def test_launch_files_exist():
    assert sorted(p.name for p in (ROOT / "launch").glob("*.launch.py")) == sorted(LAUNCH)


@pytest.mark.parametrize("fname", sorted(LAUNCH))
def test_launch_file_static(fname):
    path = ROOT / "launch" / fname
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    env = _constants(tree)
    kind, exe, name = LAUNCH[fname]
    assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description"
               for n in tree.body)
    nodes = list(_calls(tree, "Node"))
    assert len(nodes) == 1
    scripts = _console_scripts()
    for n in nodes:
        assert _kw(n, "package", env) == "iabc_ros"
        assert _kw(n, "executable", env) in scripts, (_kw(n, "executable", env), scripts)
        assert (_kw(n, "executable", env), _kw(n, "name", env)) == (exe, name)
    declared = {ast.literal_eval(c.args[0]) for c in _calls(tree, "DeclareLaunchArgument")
                if isinstance(c.args[0], ast.Constant)} | set(_param_args(tree))
    assert COMMON_ARGS <= declared, COMMON_ARGS - declared
    used = {ast.literal_eval(c.args[0]) for c in _calls(tree, "LaunchConfiguration")
            if isinstance(c.args[0], ast.Constant)}
    assert used <= declared, used - declared
    # every argument maps to a parameter the node declares (rclpy ignores unknown ones)
    params = {o.name for o in node_options(kind)}
    args = {arg: spec[0] for arg, spec in _param_args(tree).items()}
    assert set(args.values()) <= params, set(args.values()) - params
    assert args["calibration_dir"] == DIR_PARAM[kind]
    assert f"{kind}.yaml" in {c.value for c in ast.walk(tree) if isinstance(c, ast.Constant)}


def _param_args(tree) -> dict:
    for node in tree.body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "PARAM_ARGS":
            return {ast.literal_eval(k): (ast.literal_eval(v.elts[0]), v.elts[1].id)
                    for k, v in zip(node.value.keys, node.value.values)}
    raise AssertionError("no PARAM_ARGS")


class _Rec:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class _LaunchConfiguration(_Rec):
    def perform(self, context):
        return context[self.args[0]]


def _stand_ins(share: str) -> dict:
    mods = {n: types.ModuleType(n) for n in (
        "launch", "launch.actions", "launch.substitutions", "launch_ros", "launch_ros.actions",
        "ament_index_python", "ament_index_python.packages")}
    mods["launch"].LaunchDescription = lambda actions: list(actions)
    for a in ("DeclareLaunchArgument", "OpaqueFunction"):
        setattr(mods["launch.actions"], a, type(a, (_Rec,), {}))
    mods["launch.substitutions"].LaunchConfiguration = _LaunchConfiguration
    mods["launch_ros.actions"].Node = type("Node", (_Rec,), {})
    mods["ament_index_python.packages"].get_package_share_directory = (
        lambda pkg: os.path.join(share, pkg))
    return mods


def _load(fname, monkeypatch, share="/opt/ws/install/share"):
    for name, mod in _stand_ins(share).items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location(fname.replace(".", "_"),
                                                  ROOT / "launch" / fname)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.generate_launch_description()


def _run(actions, **given):
    ctx = {a.args[0]: a.kwargs.get("default_value") for a in actions
           if type(a).__name__ == "DeclareLaunchArgument"}
    unknown = set(given) - set(ctx)
    assert not unknown, unknown
    ctx.update(given)
    out = []
    for a in actions:
        if type(a).__name__ == "OpaqueFunction":
            out += a.kwargs["function"](ctx)
    return out


@pytest.mark.parametrize("fname", sorted(LAUNCH))
def test_launch_file_defaults_leave_the_params_file_alone(fname, monkeypatch):
    kind, exe, name = LAUNCH[fname]
    (node,) = _run(_load(fname, monkeypatch))
    k = node.kwargs
    assert (k["package"], k["executable"], k["name"]) == ("iabc_ros", exe, name)
    assert k["parameters"][0] == f"/opt/ws/install/share/iabc_ros/config/{kind}.yaml"
    assert k["parameters"][1] == {"use_sim_time": False}
    assert k["ros_arguments"] == ["--log-level", "info"]


@pytest.mark.parametrize("fname", sorted(LAUNCH))
def test_launch_file_arguments_override_parameters(fname, monkeypatch):
    kind, _, _ = LAUNCH[fname]
    given = dict(calibration_dir="/data/cell1/iabc", base_frame="cell_base",
                 tool_frame="tool0", sensor_frame="lj_v7060", workpiece_frame="part",
                 profile_topic="/cell/lds/profile", encoder_topic="/cell/joint_states",
                 use_sim_time="true", params_file="/tmp/p.yaml", log_level="debug")
    if kind == "calibration":
        given["sphere_radius"] = "0.0099969"
    else:
        given["output_topic"] = "/cell/points"
    (node,) = _run(_load(fname, monkeypatch), **given)
    k = node.kwargs
    p = k["parameters"][1]
    assert k["parameters"][0] == "/tmp/p.yaml" and k["ros_arguments"] == ["--log-level", "debug"]
    assert p.pop("use_sim_time") is True
    assert p.pop(DIR_PARAM[kind]) == "/data/cell1/iabc"
    if kind == "calibration":
        assert p.pop("sphere_radius") == 0.0099969  # a double, not the string
    else:
        assert p.pop("output_topic") == "/cell/points"
    assert p == {"base_frame": "cell_base", "tool_frame": "tool0", "sensor_frame": "lj_v7060",
                 "workpiece_frame": "part", "profile_topic": "/cell/lds/profile",
                 "encoder_topic": "/cell/joint_states"}
    # every value has the type the node declares
    opts = {o.name: o for o in node_options(kind)}
    for pname, v in k["parameters"][1].items():
        if pname in opts:
            assert type(v) is type(opts[pname].default), pname
