"""Packaging checks: package.xml, setup.py / setup.cfg, the ament marker, pinned requirements.

Everything is read statically (xml.etree, ast, configparser) so these tests need neither an
installed package nor a ROS runtime.
"""
import ast
import configparser
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = "iabc_ros"

REQUIRED_ROS_DEPS = {"rclpy", "sensor_msgs", "std_msgs", "std_srvs", "diagnostic_msgs"}
# DESIGN.md section 2: "Executables (console scripts ...): calibration_node, compensation_node, iabc"
DESIGN_SCRIPTS = {
    "iabc": "iabc_ros.cli.parser:main",
    "calibration_node": "iabc_ros.nodes.calibration_node:main",
    "compensation_node": "iabc_ros.nodes.compensation_node:main",
}


@pytest.fixture(scope="module")
def manifest():
    return ET.parse(ROOT / "package.xml").getroot()


def _texts(root, tag):
    return [el.text.strip() for el in root.findall(tag) if el.text]


def _package_version():
    tree = ast.parse((ROOT / PKG / "__init__.py").read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "__version__" for t in node.targets
        ):
            return ast.literal_eval(node.value)
    raise AssertionError("iabc_ros/__init__.py defines no __version__")


def _setup_call():
    tree = ast.parse((ROOT / "setup.py").read_text(encoding="utf-8"))
    calls = [
        n for n in ast.walk(tree)
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "setup"
    ]
    assert len(calls) == 1, "setup.py must call setup() exactly once"
    return {kw.arg: kw.value for kw in calls[0].keywords if kw.arg}


def _console_scripts():
    entry_points = ast.literal_eval(_setup_call()["entry_points"])
    scripts = {}
    for spec in entry_points["console_scripts"]:
        name, _, target = (part.strip() for part in spec.partition("="))
        assert name not in scripts, f"console script {name!r} declared twice"
        scripts[name] = target
    return scripts


def test_package_xml_is_format_3_ament_python(manifest):
    assert manifest.tag == "package"
    assert manifest.get("format") == "3"
    assert manifest.findtext("name") == PKG
    assert _texts(manifest, "export/build_type") == ["ament_python"]
    assert manifest.findtext("license") == "Apache-2.0"
    assert manifest.find("maintainer") is not None and manifest.find("maintainer").get("email")


def test_package_xml_version_matches_python_package(manifest):
    assert manifest.findtext("version") == _package_version()
    assert re.fullmatch(r"\d+\.\d+\.\d+", manifest.findtext("version"))


def test_package_xml_declares_ros_dependencies(manifest):
    run_deps = set(_texts(manifest, "exec_depend")) | set(_texts(manifest, "depend"))
    missing = REQUIRED_ROS_DEPS - run_deps
    assert not missing, f"package.xml lacks exec_depend on {sorted(missing)}"
    for key in ("python3-numpy", "python3-scipy", "python3-sklearn", "python3-yaml"):
        assert key in run_deps, key
    test_deps = set(_texts(manifest, "test_depend"))
    assert {"python3-pytest", "python3-hypothesis"} <= test_deps
    # No dependency is declared twice or with an empty name.
    all_deps = [el.text for el in manifest if el.tag.endswith("depend")]
    assert all(d and d.strip() == d for d in all_deps)
    assert len(all_deps) == len(set(all_deps)), "duplicate dependency in package.xml"


def test_package_xml_is_valid_for_catkin_pkg():
    catkin_pkg = pytest.importorskip("catkin_pkg.package")  # installed with colcon
    pkg = catkin_pkg.parse_package(str(ROOT / "package.xml"))
    pkg.validate()
    assert pkg.get_build_type() == "ament_python"


def test_console_scripts_match_design():
    assert _console_scripts() == DESIGN_SCRIPTS


@pytest.mark.parametrize("name", sorted(DESIGN_SCRIPTS))
def test_console_script_targets_exist(name):
    """The module of each entry point exists and defines a top-level main()."""
    module, _, func = DESIGN_SCRIPTS[name].partition(":")
    path = ROOT.joinpath(*module.split(".")).with_suffix(".py")
    assert path.is_file(), f"{name}: {path.relative_to(ROOT)} does not exist"
    for parent in path.relative_to(ROOT).parents:
        if parent != Path("."):
            assert (ROOT / parent / "__init__.py").is_file(), f"{parent} is not a package"
    tree = ast.parse(path.read_text(encoding="utf-8"))
    defined = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
    defined |= {
        t.id for n in tree.body if isinstance(n, ast.Assign) for t in n.targets
        if isinstance(t, ast.Name)
    }
    defined |= {
        (a.asname or a.name) for n in tree.body if isinstance(n, ast.ImportFrom) for a in n.names
    }
    assert func in defined, f"{name}: {module} defines no top-level {func}()"


def test_setup_py_installs_ament_marker_and_manifest():
    kwargs = _setup_call()
    name = kwargs["name"]
    if isinstance(name, ast.Name):  # setup(name=package_name, ...) as in the ROS template
        tree = ast.parse((ROOT / "setup.py").read_text(encoding="utf-8"))
        consts = {
            t.id: n.value for n in tree.body if isinstance(n, ast.Assign)
            for t in n.targets if isinstance(t, ast.Name)
        }
        name = consts[name.id]
    assert ast.literal_eval(name) == PKG
    src = (ROOT / "setup.py").read_text(encoding="utf-8")
    assert "share/ament_index/resource_index/packages" in src
    assert "'package.xml'" in src or '"package.xml"' in src
    marker = ROOT / "resource" / PKG
    assert marker.is_file(), "resource/iabc_ros (ament index marker) is missing"


def test_setup_cfg_puts_scripts_where_ros2_run_looks():
    cfg = configparser.ConfigParser(interpolation=None)
    cfg.read(ROOT / "setup.cfg", encoding="utf-8")
    assert cfg.get("develop", "script_dir") == f"$base/lib/{PKG}"
    assert cfg.get("install", "install_scripts") == f"$base/lib/{PKG}"
    markers = cfg.get("tool:pytest", "markers")
    registered = {line.split(":")[0].strip() for line in markers.splitlines() if line.strip()}
    assert {"slow", "ros"} <= registered


def _requirement_lines(path):
    lines = []
    for raw in path.read_text(encoding="utf-8").splitlines():
        line = raw.split("#", 1)[0].strip()
        if line:
            lines.append(line)
    return lines


@pytest.mark.parametrize("name", ["requirements.txt", "requirements-dev.txt"])
def test_requirements_are_pinned(name):
    path = ROOT / name
    if name != "requirements.txt" and not path.exists():
        pytest.skip(f"{name} absent")
    lines = _requirement_lines(path)
    assert lines, f"{name} is empty"
    pin = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*(\[[A-Za-z0-9._,-]+\])?==[A-Za-z0-9.+!_-]+$")
    unpinned = [line for line in lines if not pin.match(line)]
    assert not unpinned, f"{name}: not pinned with '==': {unpinned}"
    names = [re.split(r"[\[=]", line, 1)[0].lower().replace("_", "-") for line in lines]
    assert len(names) == len(set(names)), f"{name}: a package is listed twice"
    # ROS 2 comes from the distro-prefixed wheels only; the unprefixed ros-* wheels are
    # their dependencies and must never be pinned directly.
    bare_ros = [n for n in names if n.startswith("ros-") and not n.startswith("ros-jazzy-")]
    assert not bare_ros, f"{name}: unprefixed ROS wheels {bare_ros}"


def test_runtime_requirements_cover_ros_dependencies():
    names = {re.split(r"[\[=]", line, 1)[0] for line in _requirement_lines(ROOT / "requirements.txt")}
    for dep in REQUIRED_ROS_DEPS:
        wheel = "ros-jazzy-" + dep.replace("_", "-")
        assert wheel in names, f"requirements.txt lacks {wheel} for package.xml's {dep}"
