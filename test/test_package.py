"""Packaging checks: package.xml (every third-party import declared, under a rosdep key),
setup.py / setup.cfg, the ament marker, the installed data files, pinned requirements.

Everything is read statically (xml.etree, ast, configparser) so these tests need neither an
installed package nor a ROS runtime.
"""
import ast
import configparser
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
PKG = "iabc_ros"

REQUIRED_ROS_DEPS = {"rclpy", "sensor_msgs", "std_msgs", "std_srvs", "diagnostic_msgs",
                     "visualization_msgs", "geometry_msgs", "rcl_interfaces",
                     "builtin_interfaces"}

#: top-level module of a third-party import -> its dependency in package.xml. A new import
#: fails test_every_import_is_declared until it is added here and to package.xml.
IMPORT_DEPS = {
    # ROS packages: the module is the package, except tf2_ros (the Python one is tf2_ros_py)
    **{m: m for m in ("rclpy", "builtin_interfaces", "rcl_interfaces", "sensor_msgs",
                      "std_msgs", "std_srvs", "diagnostic_msgs", "visualization_msgs",
                      "geometry_msgs", "tf2_msgs", "launch", "launch_ros",
                      "ament_index_python")},
    "tf2_ros": "tf2_ros_py",
    "numpy": "python3-numpy", "scipy": "python3-scipy", "sklearn": "python3-sklearn",
    "joblib": "python3-joblib", "yaml": "python3-yaml", "matplotlib": "python3-matplotlib",
    "numba": "python3-numba", "open3d": "python3-open3d-pip",
    "rosbags": "python3-rosbags-pip",
    # no rosdistro key: rosdep/iabc_ros.yaml (conditional in package.xml) + requirements.txt
    "threadpoolctl": "python3-threadpoolctl-pip", "skops": "python3-skops-pip",
    "dask": "python3-dask-pip", "distributed": "python3-distributed-pip",
}
#: rosdep keys of ros/rosdistro (rosdep/base.yaml, python.yaml; jazzy/distribution.yaml) as
#: of HEAD 8468e88 (2026-08-22), each resolved with rosdep 0.27 for ubuntu:noble: the ones
#: package.xml may use without rosdep/iabc_ros.yaml
ROSDISTRO_KEYS = {
    "python3-numpy", "python3-scipy", "python3-sklearn", "python3-joblib", "python3-yaml",
    "python3-matplotlib", "python3-numba", "python3-open3d-pip", "python3-rosbags-pip",
    "python3-pytest", "python3-hypothesis",
    "rclpy", "builtin_interfaces", "rcl_interfaces", "sensor_msgs", "std_msgs", "std_srvs",
    "diagnostic_msgs", "visualization_msgs", "geometry_msgs", "tf2_ros_py", "tf2_msgs",
    "launch", "launch_ros", "ament_index_python",
}
PIP_KEYS_CONDITION = "$IABC_ROSDEP_PIP_KEYS == 1"
#: ROS packages pinned as ros-jazzy-* wheels in requirements.txt (geometry_msgs,
#: rcl_interfaces and builtin_interfaces come with ros-jazzy-rclpy / -common-interfaces)
PINNED_ROS_WHEELS = {"rclpy", "sensor_msgs", "std_msgs", "std_srvs", "diagnostic_msgs",
                     "visualization_msgs"}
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


@pytest.mark.parametrize("name", ["requirements.txt", "requirements-dev.txt",
                                  "requirements-build.txt"])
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
    for dep in PINNED_ROS_WHEELS:
        wheel = "ros-jazzy-" + dep.replace("_", "-")
        assert wheel in names, f"requirements.txt lacks {wheel} for package.xml's {dep}"


# ------------------------------------------------------------------------------ rosdep


def _third_party_imports():
    """{top-level module: [files]} of the imports in iabc_ros/ and launch/ (anywhere in a
    file: top level or inside functions) that are neither stdlib nor iabc_ros."""
    found = {}
    files = sorted((ROOT / PKG).rglob("*.py")) + sorted((ROOT / "launch").glob("*.py"))
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top and top not in sys.stdlib_module_names and top != PKG:
                    found.setdefault(top, []).append(str(path.relative_to(ROOT)))
    return found


def _depends(manifest):
    """{name: condition or None} of the run dependencies."""
    out = {}
    for tag in ("exec_depend", "depend"):
        for el in manifest.findall(tag):
            out[el.text.strip()] = el.get("condition")
    return out


def test_every_import_is_declared(manifest):
    imports = _third_party_imports()
    unknown = {m: f[:3] for m, f in imports.items() if m not in IMPORT_DEPS}
    assert not unknown, (f"third-party imports without a known dependency: {unknown}; add "
                         "the module to IMPORT_DEPS and its rosdep key to package.xml")
    declared = _depends(manifest)
    missing = {m: IMPORT_DEPS[m] for m in imports if IMPORT_DEPS[m] not in declared}
    assert not missing, f"package.xml lacks these dependencies (module: key): {missing}"
    # the scan itself works: the main ones are found
    assert {"numpy", "rclpy", "tf2_msgs", "launch_ros", "skops"} <= set(imports)


def test_every_dependency_resolves_with_rosdep(manifest):
    """rosdistro keys unconditionally; the others only from rosdep/iabc_ros.yaml, behind the
    condition (so that a plain ``rosdep install --from-paths . -iy`` resolves everything)."""
    own = yaml.safe_load((ROOT / "rosdep" / "iabc_ros.yaml").read_text(encoding="utf-8"))
    tags = ("exec_depend", "depend", "build_depend", "test_depend", "buildtool_depend")
    for el in (e for t in tags for e in manifest.findall(t)):
        key, cond = el.text.strip(), el.get("condition")
        if key in ROSDISTRO_KEYS:
            assert cond is None, f"{key}: a rosdistro key needs no condition"
        else:
            assert key in own, f"{key}: neither a rosdistro key nor in rosdep/iabc_ros.yaml"
            assert cond == PIP_KEYS_CONDITION, f"{key}: condition must be {PIP_KEYS_CONDITION!r}"
    for key, rules in own.items():
        assert key not in ROSDISTRO_KEYS
        pips = {tuple(r["pip"]["packages"]) for r in rules.values()}
        assert len(pips) == 1 and key == f"python3-{pips.pop()[0]}-pip", key
    # every pip-only package is pinned in requirements.txt
    pinned = {re.split(r"[\[=]", line, 1)[0].lower()
              for line in _requirement_lines(ROOT / "requirements.txt")}
    for key in own:
        assert key[len("python3-"):-len("-pip")] in pinned, key


def test_conditional_keys_are_evaluated_by_catkin_pkg(monkeypatch):
    catkin_pkg = pytest.importorskip("catkin_pkg.package")
    pkg = catkin_pkg.parse_package(str(ROOT / "package.xml"))
    for env, present in (({}, False), ({"IABC_ROSDEP_PIP_KEYS": "1"}, True)):
        pkg.evaluate_conditions(env)
        names = {d.name for d in pkg.exec_depends if d.evaluated_condition}
        assert ("python3-skops-pip" in names) is present and "rclpy" in names


# ------------------------------------------------------------------------------ data files


def _data_files():
    """setup.py's data_files, computed by running its helpers (setup() itself stubbed)."""
    import runpy

    import setuptools

    captured = {}
    real = setuptools.setup
    setuptools.setup = lambda **kw: captured.update(kw)
    try:
        import os

        cwd = os.getcwd()
        os.chdir(ROOT)
        try:
            runpy.run_path(str(ROOT / "setup.py"))
        finally:
            os.chdir(cwd)
    finally:
        setuptools.setup = real
    return {dest: files for dest, files in captured["data_files"]}


def test_setup_py_installs_launch_config_rosdep_and_bags():
    df = _data_files()
    share = f"share/{PKG}"
    assert sorted(df[f"{share}/launch"]) == sorted(
        str(p.relative_to(ROOT)) for p in (ROOT / "launch").glob("*.launch.py"))
    assert sorted(df[f"{share}/config"]) == ["config/calibration.yaml", "config/compensation.yaml"]
    assert df[f"{share}/rosdep"] == ["rosdep/iabc_ros.yaml"]
    # every file of bags/, in the same folders under share/iabc_ros/bags (the demo's manifest
    # names its bags relative to demo.yaml)
    want = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "bags").rglob("*") if p.is_file())
    got = sorted(f for dest, files in df.items() if dest.startswith(f"{share}/bags")
                 for f in files)
    assert got == want and "bags/demo.yaml" in got
    for dest, files in df.items():
        for f in files:
            if dest.startswith(f"{share}/bags"):
                assert dest == f"{share}/{Path(f).parent}", (dest, f)
