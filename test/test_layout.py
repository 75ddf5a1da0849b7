"""The package's layout (docs/ARCHITECTURE.md): subpackages in layers that import only
downwards, no import cycle between modules, rclpy only in nodes/, and small modules."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "iabc_ros"

#: lowest first; a subpackage may import only from the ones before it (and itself)
LAYERS = ["core", "io", "calibration", "compensation", "live", "app", "quality", "plan", "sim",
          "nodes", "cli"]
#: compiled kernels may be longer (one module per Numba cache)
LONG_OK = {"compensation/normals_jit.py"}
MAX_LINES = 800


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        rel = p.relative_to(PKG.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _imports(mod: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """Package modules imported anywhere in ``path`` (top level or inside functions)."""
    tree = ast.parse(path.read_text())
    is_pkg = path.name == "__init__.py"
    pkg = mod.split(".") if is_pkg else mod.split(".")[:-1]
    found = set()
    typing_only = set()  # ``if TYPE_CHECKING:`` imports are annotations, not dependencies
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            typing_only.update(id(n) for n in ast.walk(node))
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("iabc_ros"):
                continue
            for a in node.names:
                sub = f"{target}.{a.name}"
                found.add(sub if sub in modules else target)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("iabc_ros"))
    found.discard(mod)
    return {m for m in found if m in modules}


def _layer(mod: str) -> str | None:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else None


def test_every_subpackage_has_a_layer():
    subs = {p.name for p in PKG.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert subs == set(LAYERS)


def test_imports_go_only_downwards():
    modules = _modules()
    bad = []
    for mod, path in modules.items():
        a = _layer(mod)
        if a is None:
            continue
        for dep in _imports(mod, path, modules):
            b = _layer(dep)
            if b is not None and LAYERS.index(b) > LAYERS.index(a):
                bad.append(f"{mod} -> {dep}")
    assert not bad, "imports from a higher layer:\n" + "\n".join(bad)


def test_no_import_cycle():
    modules = _modules()
    graph = {m: _imports(m, p, modules) for m, p in modules.items()}
    # a package's __init__ re-exports its modules: an edge module -> its own package is fine
    for m in graph:
        graph[m] = {d for d in graph[m] if not m.startswith(d + ".")}
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def test_rclpy_only_in_nodes():
    for mod, path in _modules().items():
        if _layer(mod) == "nodes":
            continue
        tree = ast.parse(path.read_text())
        names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
                 for a in n.names}
        names |= {(n.module or "").split(".")[0] for n in ast.walk(tree)
                  if isinstance(n, ast.ImportFrom) and not n.level}
        ros = names & {"rclpy", "sensor_msgs", "std_msgs", "std_srvs", "diagnostic_msgs",
                       "visualization_msgs", "rcl_interfaces", "geometry_msgs", "tf2_ros",
                       "tf2_msgs", "builtin_interfaces"}
        assert not ros, f"{mod} imports {ros}"


@pytest.mark.parametrize("path", sorted(PKG.rglob("*.py")), ids=lambda p: str(p.relative_to(PKG)))
def test_modules_are_small(path):
    rel = str(path.relative_to(PKG))
    n = len(path.read_text().splitlines())
    if rel not in LONG_OK:
        assert n <= MAX_LINES, f"{rel} has {n} lines"
