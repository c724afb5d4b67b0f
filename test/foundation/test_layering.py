"""The import graph's shape: layers import only downwards, and the rooms of airloop_ros form no cycle.

Layers, lowest first: ``airloop_core`` (the method), then ``bags_tools`` and ``airloop_bench`` (on the
core only), then ``airloop_ros``, then ``bench`` (which nothing in the product imports). Inside
``airloop_ros`` each sub-package is a room (``loop_node``, ``pipeline``, ``backend``, ...); a cycle
between rooms would mean two rooms that cannot be read apart. Read from the source (every ``import``
and absolute ``from ... import`` statement, those inside functions included), so a lazy import
cannot hide an edge.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("airloop_core", "bags_tools", "airloop_bench", "airloop_ros", "bench")
# What each top-level package may import from the others.
ALLOWED = {
    "airloop_core": set(),
    "bags_tools": {"airloop_core"},
    "airloop_bench": {"airloop_core", "bags_tools"},
    "airloop_ros": {"airloop_core", "bags_tools"},
    "bench": {"airloop_core", "bags_tools", "airloop_bench", "airloop_ros"},
}


def module_imports() -> dict[str, set[str]]:
    """module name -> the project modules it imports (absolute names)."""
    out: dict[str, set[str]] = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            name = ".".join(path.relative_to(REPO).with_suffix("").parts).removesuffix(".__init__")
            found = set()
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    found |= {a.name for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    found.add(node.module)
                elif isinstance(node, ast.ImportFrom):  # relative: resolve against this module's package
                    base = name.split(".")[: -node.level] if not path.name == "__init__.py" else \
                        name.split(".")[: len(name.split(".")) - node.level + 1]
                    found.add(".".join(base + ([node.module] if node.module else [])))
            out[name] = {m for m in found if m.split(".")[0] in PACKAGES}
    return out


def room(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "airloop_ros" and len(parts) >= 2 else parts[0]


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    state, stack, found = {}, [], []

    def visit(u):
        state[u] = 1
        stack.append(u)
        for v in sorted(edges.get(u, ())):
            if state.get(v) == 1:
                found.append(stack[stack.index(v):] + [v])
            elif v not in state:
                visit(v)
        stack.pop()
        state[u] = 2

    for u in sorted(edges):
        if u not in state:
            visit(u)
    return found


@pytest.fixture(scope="module")
def imports():
    got = module_imports()
    assert len(got) > 150, "the walk found too few modules: wrong repository root?"
    return got


def test_layers_import_only_downwards(imports):
    wrong = sorted(f"{m} imports {t}" for m, targets in imports.items() for t in targets
                   if t.split(".")[0] != m.split(".")[0] and t.split(".")[0] not in ALLOWED[m.split(".")[0]])
    assert wrong == []


def test_the_rooms_of_airloop_ros_form_no_cycle(imports):
    edges = defaultdict(set)
    for m, targets in imports.items():
        for t in targets:
            if m.startswith("airloop_ros.") and t.startswith("airloop_ros.") and room(m) != room(t):
                edges[room(m)].add(room(t))
    assert {"airloop_ros.loop_node", "airloop_ros.pipeline", "airloop_ros.backend"} <= set(edges)
    assert cycles(edges) == []


def test_the_cycle_finder_finds_a_cycle():
    # The check above must be able to fail: a two-room loop and a three-room loop are both found.
    assert cycles({"a": {"b"}, "b": {"a"}}) == [["a", "b", "a"]]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert cycles({"a": {"b"}, "b": {"c"}}) == []
