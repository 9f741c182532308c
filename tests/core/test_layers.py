"""The package graph of genie4d_core, read from the source (lazy imports inside functions included): no import
circle between modules, no upward import — the base packages import no stage, no stage imports the benchmark or
the CLI, nothing imports genie4d_ros — and no import of a module that does not exist."""
from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

CORE = Path(__file__).resolve().parents[2] / "genie4d_core"
BASE = {"<root>", "types", "errors", "envinfo", "blas", "lr_schedule", "compute", "geometry", "config", "io", "eval"}
TOP = {"benchmark": {"cli"}, "cli": set()}
"""Package -> the packages allowed to import it (besides itself)."""


def _module_name(path: Path) -> str:
    parts = path.relative_to(CORE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[str]]:
    modules = {_module_name(p) for p in CORE.rglob("*.py")}
    graph: dict[str, set[str]] = defaultdict(set)
    for path in CORE.rglob("*.py"):
        src = _module_name(path)
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [f"{node.module}.{a.name}" for a in node.names]
                graph[src] |= {n if n in modules else node.module for n in names}
            elif isinstance(node, ast.Import):
                graph[src] |= {a.name for a in node.names}
    return {m: {t for t in ts if t.split(".")[0] in ("genie4d_core", "genie4d_ros")} for m, ts in graph.items()}


def _package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "<root>"


def test_no_import_circle_between_modules() -> None:
    graph = _imports()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in list(graph):
        if v not in index:
            visit(v)
    assert not circles, circles


def test_no_upward_import() -> None:
    wrong = []
    for src, targets in _imports().items():
        a = _package(src)
        for t in targets:
            if t.startswith("genie4d_ros"):
                wrong.append(f"{src} -> {t} (the core imports no ROS layer)")
                continue
            b = _package(t)
            if a == b:
                continue
            if a in BASE and b not in BASE:
                wrong.append(f"{src} -> {t} (a base package imports a stage)")
            if b in TOP and a not in TOP[b]:
                wrong.append(f"{src} -> {t} (only {sorted(TOP[b]) or 'nothing'} may import {b})")
    assert not wrong, "\n".join(sorted(wrong))


def test_every_import_names_a_module_that_exists() -> None:
    """Lazy imports inside functions run only on their path: a moved module must not leave one behind."""
    modules = {_module_name(p) for p in CORE.rglob("*.py")}
    missing = sorted(f"{src} -> {t}" for src, ts in _imports().items() for t in ts
                     if t.startswith("genie4d_core") and t not in modules)
    assert not missing, missing


def test_no_core_test_uses_the_ros_layer() -> None:
    """tests/core runs without ROS: it imports no genie4d_ros module and runs the ROS-free commands through
    ``python -m genie4d_core.cli``."""
    tests = Path(__file__).resolve().parent
    users = sorted(str(p.relative_to(tests)) for p in tests.rglob("*.py")
                   if p.name not in ("test_layers.py", "test_no_ros_imports.py") and "genie4d_ros" in p.read_text())
    assert not users, users


def test_the_graph_is_read() -> None:  # the two checks above see the real imports
    graph = _imports()
    assert "genie4d_core.slam.dense_ba" in graph["genie4d_core.slam.mapping"]
    assert "genie4d_core.benchmark.table" in graph["genie4d_core.benchmark.suite"]
