"""The import graph of plant_emulator, walked from the source: no cycles, and the subpackages layered one way.

- no module imports one that imports it back, directly or through others (lazy imports inside functions count);
- the layers point down: cli → tools → devices → plants → chemistry, with errors.py and resources.py (shared by
  every layer) at the bottom; nothing below imports above;
- no module is over 650 lines.

The walk is tests/test_imports.py's (the phplc graph), pointed at plant_emulator; only imports under
``if TYPE_CHECKING:`` are left out, since they never run.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "plant_emulator"

#: The layers, lowest first: a module may import from its own layer and the ones below, never above.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("plant_emulator.errors", "plant_emulator.resources"),
    ("plant_emulator.chemistry",),
    ("plant_emulator.plants",),
    ("plant_emulator.devices",),
    ("plant_emulator.tools",),
    ("plant_emulator.cli",),
)

MAX_LINES = 650


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(path: Path, name: str) -> set[str]:
    """Absolute names of every module (or package attribute) ``path`` imports at run time."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_package = path.name == "__init__.py"
    out: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            out.add(module)
            out.update(f"{module}.{a.name}" for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return out


FILES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for name, path in FILES.items():
        # Only edges to modules of this package that exist (``from .x import y`` names y too: kept if y is one).
        # A package's own __init__ is no edge: importing plant_emulator.plants.x runs it, but it imports nothing.
        graph[name] = {m for m in _imports(path, name) if m in FILES and m != name and not name.startswith(m + ".")}
    return graph


GRAPH = _graph()


def test_the_walk_sees_the_package() -> None:
    assert {"plant_emulator.plants.plant", "plant_emulator.chemistry.acidbase", "plant_emulator.devices.server"} <= set(
        GRAPH
    )
    assert "plant_emulator.plants.params" in GRAPH["plant_emulator.plants.plant"]  # a known edge: not vacuous
    assert "plant_emulator.chemistry.chemistry" in GRAPH["plant_emulator.plants.params"]  # ``from ..x import y``


def test_no_import_cycles() -> None:
    """Depth-first search for a back edge; the first cycle found is reported whole."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(GRAPH[node]):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)) is not None:
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(GRAPH):
        if node not in state:
            cycle = visit(node)
            assert cycle is None, "import cycle: " + " -> ".join(cycle)


def _layer(module: str) -> int | None:
    for i, prefixes in enumerate(LAYERS):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return i
    return None


def test_every_module_has_a_layer() -> None:
    assert [m for m in GRAPH if m != "plant_emulator" and _layer(m) is None] == []


def test_layers_point_down() -> None:
    upward = []
    for module, deps in GRAPH.items():
        mine = _layer(module)
        if mine is None:
            continue
        for dep in deps:
            theirs = _layer(dep)
            if theirs is not None and theirs > mine:
                upward.append(f"{module} -> {dep}")
    assert not upward, "imports against the layering: " + ", ".join(sorted(upward))


@pytest.mark.parametrize("module", sorted(FILES))
def test_module_size(module: str) -> None:
    n = len(FILES[module].read_text(encoding="utf-8").splitlines())
    assert n <= MAX_LINES, f"{module} is {n} lines (> {MAX_LINES}): split it by role"
