"""The shape of the package: largest class and functions, module-level settings, import cycles.

``python bench/house.py`` prints them (and ``--json`` a machine-readable form); ruff's C90
checks complexity, this reports the sizes a reader meets.
"""

from __future__ import annotations

import ast
import json
import sys
from pathlib import Path

import networkx as nx

PKG = Path(__file__).resolve().parent.parent / "voltzone"


def _module(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _sizes(tree: ast.Module, name: str) -> tuple[list, list]:
    classes, funcs = [], []
    for node in ast.walk(tree):
        lines = getattr(node, "end_lineno", 0) - getattr(node, "lineno", 0) + 1
        if isinstance(node, ast.ClassDef):
            classes.append((lines, f"{name}.{node.name}"))
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            funcs.append((lines, f"{name}.{node.name}"))
    return classes, funcs


def _settings(tree: ast.Module, name: str) -> list[str]:
    """Module-level UPPER_CASE numbers, and module-level names rebound by ``global``."""
    out = []
    for node in tree.body:
        if isinstance(node, ast.Assign | ast.AnnAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            value = node.value
            if isinstance(value, ast.Constant) and isinstance(value.value, int | float) \
                    and not isinstance(value.value, bool):
                out += [f"{name}.{t.id}" for t in targets if isinstance(t, ast.Name) and t.id.isupper()]
    out += [f"{name}.{g}" for node in ast.walk(tree) if isinstance(node, ast.Global) for g in node.names]
    return out


def _type_only(tree: ast.Module) -> set[int]:
    """ids of the nodes under ``if TYPE_CHECKING:`` (imports for annotations only, never run)."""
    out: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            out |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    return out


def _imports(tree: ast.Module, name: str, modules: set[str]) -> set[str]:
    deps = set()
    skip = _type_only(tree)
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            base = node.module
            for alias in node.names:
                full = f"{base}.{alias.name}"
                deps.add(full if full in modules else base)
        elif isinstance(node, ast.Import):
            deps.update(a.name for a in node.names)
    return {d for d in deps if d in modules and d != name and not name.startswith(d + ".")}


def shape() -> dict:
    files = {_module(p): p for p in PKG.rglob("*.py")}
    trees = {m: ast.parse(p.read_text()) for m, p in files.items()}
    classes, funcs, settings, graph = [], [], [], nx.DiGraph()
    for m, tree in trees.items():
        c, f = _sizes(tree, m)
        classes += c
        funcs += f
        settings += _settings(tree, m)
        graph.add_node(m)
        graph.add_edges_from((m, d) for d in _imports(tree, m, set(files)))
    cycles = [sorted(c) for c in nx.simple_cycles(graph) if len(c) > 1]
    return {"largest_class": max(classes), "largest_functions": sorted(funcs, reverse=True)[:10],
            "functions_over_80_lines": sum(1 for n, _ in funcs if n > 80),
            "module_settings": sorted(settings), "import_cycles": sorted(cycles)}


if __name__ == "__main__":
    s = shape()
    if "--json" in sys.argv:
        print(json.dumps(s, indent=1))
        sys.exit(0)
    print(f"largest class: {s['largest_class'][1]} ({s['largest_class'][0]} lines)")
    print(f"functions over 80 lines: {s['functions_over_80_lines']}")
    for n, f in s["largest_functions"]:
        print(f"  {n:4d}  {f}")
    print(f"module-level numeric settings: {len(s['module_settings'])}")
    for name in s["module_settings"]:
        print(f"  {name}")
    print(f"import cycles: {len(s['import_cycles'])}")
    for c in s["import_cycles"]:
        print("  " + " -> ".join(c))
