"""The example's modules import at the top, without cycles, and every one of them imports.

The graph is read from the source (``ast``), so a cycle hidden in a function body counts
too: every import of another ``examples.vad_like`` module must be at module level, and
the graph of those imports must be acyclic. The world registry
(:func:`examples.vad_like.worlds.get_world`) imports a world by name at run time; that is
a lookup, not an import statement, and the worlds are leaves of the graph.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = "examples.vad_like"
_NEEDS = {  # optional packages of a module's world
    f"{PACKAGE}.worlds.highway": "highway_env",
    f"{PACKAGE}.worlds.carla": "torchdrivesim",
}


def _modules() -> dict[str, Path]:
    base = ROOT / Path(*PACKAGE.split("."))
    out = {}
    for path in sorted(base.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(module: str, is_package: bool, target: str | None, level: int) -> str:
    if level == 0:
        return target or ""
    parts = module.split(".")
    if not is_package:
        parts = parts[:-1]
    parts = parts[: len(parts) - (level - 1)]
    return ".".join(parts + ([target] if target else []))


def imports_of(module: str, source: str, is_package: bool) -> list[tuple[str, bool]]:
    """(imported project module, at module level) for every import statement."""
    tree = ast.parse(source)
    top = set(map(id, tree.body))
    for node in tree.body:  # `if TYPE_CHECKING:` / `try:` blocks are module level too
        if isinstance(node, (ast.If, ast.Try)):
            top |= {id(n) for n in ast.walk(node)}
    out = []
    for node in ast.walk(tree):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, is_package, node.module, node.level)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                targets.append(sub if sub in MODULES else base)
        for t in targets:
            if t in MODULES:
                out.append((t, id(node) in top))
    return out


def graph() -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {m: set() for m in MODULES}
    for m, path in MODULES.items():
        for target, _ in imports_of(m, path.read_text(), path.name == "__init__.py"):
            if target != m:
                edges[m].add(target)
    return edges


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``edges`` as a path that ends where it starts, or None."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(edges):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_package_has_no_import_cycle() -> None:
    assert len(MODULES) > 20
    cycle = find_cycle(graph())
    assert cycle is None, " -> ".join(cycle or [])


def test_project_imports_are_at_module_level() -> None:
    inner = [
        f"{m} imports {t} inside a function"
        for m, path in MODULES.items()
        for t, top in imports_of(m, path.read_text(), path.name == "__init__.py")
        if not top
    ]
    assert not inner, inner


def test_the_planner_side_does_not_import_a_world() -> None:
    # Only a world's own package imports it; the rest reaches worlds through the registry.
    edges = graph()
    for m, targets in edges.items():
        for world in (f"{PACKAGE}.worlds.highway", f"{PACKAGE}.worlds.carla"):
            if m.startswith(world):
                continue
            assert not any(t == world or t.startswith(world + ".") for t in targets), (m, world)


def test_the_cycle_finder_finds_cycles() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None
    src = "def f():\n    from . import model\n"
    assert imports_of(f"{PACKAGE}.train", src, False) == [(f"{PACKAGE}.model", False)]
    src = "from .worlds import get_world\nfrom .worlds.highway import sim\n"
    assert imports_of(f"{PACKAGE}.data", src, False) == [
        (f"{PACKAGE}.worlds", True),
        (f"{PACKAGE}.worlds.highway.sim", True),
    ]


@pytest.mark.parametrize("module", sorted(m for m in MODULES if not m.endswith("__main__")))
def test_every_module_imports(module: str) -> None:
    for prefix, needs in _NEEDS.items():
        if module.startswith(prefix) and importlib.util.find_spec(needs) is None:
            pytest.skip(f"{module} needs {needs}")
    importlib.import_module(module)
