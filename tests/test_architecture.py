"""The layers: core (stages, map, localisation, calibration) <- io <- app/cli; experiments and
simulate on top. No import cycle; every module imports alone; loading a config needs no numba."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "src" / "treeloc"

#: what each layer may import (at module level) of the package
LAYERS = {
    "core": set(),
    "io": {"core"},
    "app": {"core", "io"},
    "simulate": {"core", "io"},
    "experiments": {"core", "io", "app", "simulate"},
    "cli": {"core", "io", "app", "simulate", "experiments"},
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _layer(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1:
        return "core"
    top = parts[1]
    if top in ("io", "simulate", "experiments"):
        return top
    if top in ("app", "batch", "report", "viz"):
        return "app"
    if top in ("cli", "__main__"):
        return "cli"
    return "core"


def _top_level_imports(path: Path) -> set[str]:
    """treeloc modules imported at module level (not inside functions or TYPE_CHECKING)."""
    tree = ast.parse(path.read_text())
    found: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue
        for sub in ast.walk(node) if not isinstance(node, ast.FunctionDef | ast.ClassDef) else []:
            if isinstance(sub, ast.Import):
                found.update(a.name for a in sub.names if a.name.startswith("treeloc"))
            elif (
                isinstance(sub, ast.ImportFrom) and sub.module and sub.module.startswith("treeloc")
            ):
                found.add(sub.module)
    return found


def _graph() -> dict[str, set[str]]:
    mods = {_module_name(p): p for p in PKG.rglob("*.py")}
    graph = {}
    for name, path in mods.items():
        deps = set()
        for imp in _top_level_imports(path):
            while imp not in mods and "." in imp:
                imp = imp.rsplit(".", 1)[0]
            if imp in mods and imp != name and imp != "treeloc":
                deps.add(imp)
        graph[name] = deps
    return graph


def test_import_graph_has_no_cycle() -> None:
    graph = _graph()
    state: dict[str, int] = {}

    def visit(n: str, stack: list[str]) -> None:
        state[n] = 1
        for d in graph[n]:
            if state.get(d) == 1:
                pytest.fail("import cycle: " + " -> ".join([*stack[stack.index(d) :], n, d]))
            if d not in state:
                visit(d, [*stack, n])
        state[n] = 2

    for n in graph:
        if n not in state:
            visit(n, [])


def test_layers_import_only_below() -> None:
    bad = []
    for mod, deps in _graph().items():
        allowed = LAYERS[_layer(mod)] | {_layer(mod)}
        for d in deps:
            if _layer(d) not in allowed:
                bad.append(f"{mod} ({_layer(mod)}) imports {d} ({_layer(d)})")
    assert not bad, "\n".join(bad)


def test_every_module_imports_alone_and_config_is_a_leaf() -> None:
    names = sorted(m for m in _graph() if m != "treeloc.__main__")
    code = f"""
import importlib, sys
bad = []
for name in {names!r}:
    for k in [k for k in sys.modules if k == "treeloc" or k.startswith("treeloc.")]:
        del sys.modules[k]
    try:
        importlib.import_module(name)
    except Exception as exc:
        bad.append(f"{{name}}: {{type(exc).__name__}}: {{exc}}")
print("\\n".join(bad))
for k in [k for k in sys.modules if k.startswith(("treeloc", "numba"))]:
    del sys.modules[k]
import treeloc.config, treeloc as tl
tl.load_config(None)
print("NUMBA" if "numba" in sys.modules else "LEAF")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    lines = out.stdout.strip().splitlines()
    assert lines[-1] == "LEAF", out.stdout
    assert lines[:-1] in ([], [""]), "\n".join(lines[:-1])
