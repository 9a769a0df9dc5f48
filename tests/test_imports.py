"""The import graph of phplc, walked from the source: dependencies point one way.

- nothing in ``phplc.control`` imports pydantic or the config layer (the config builds the blocks' parameter
  objects; the blocks never see a pydantic model);
- no module imports one that imports it back, directly or through others (no cycles);
- the layers point down: cli → tools/ops/replay → engine → control/io/log, and nothing below imports above.

Every import counts, including those inside functions (lazy imports are still dependencies); only those under
``if TYPE_CHECKING:`` are left out, since they never run.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "phplc"

#: The layers, lowest first: a module may import from its own layer and the ones below, never above. ``phplc.config``
#: and the helpers at the top of the package (the config-error type, the version) sit between control and the engine.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("phplc.control",),
    (
        "phplc.config",
        "phplc.strategy_config",
        "phplc.errors",
        "phplc.version",
        "phplc.progress",
        "phplc.io",
        "phplc.log",
    ),
    ("phplc.engine",),
    ("phplc.ops", "phplc.replay", "phplc.tools"),
    ("phplc.cli", "phplc.demo"),
)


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


def _graph() -> dict[str, set[str]]:
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        # Only edges to modules of this package that exist (``from .x import y`` names y too: kept if y is one).
        graph[name] = {m for m in _imports(path, name) if m in files and m != name}
    return graph


GRAPH = _graph()


def _external(name: str) -> set[str]:
    path = next(p for p in PACKAGE.rglob("*.py") if _module_name(p) == name)
    return {m.split(".")[0] for m in _imports(path, name)}


def test_the_walk_sees_the_package() -> None:
    assert {"phplc.config", "phplc.engine.scan", "phplc.control.pid", "phplc.log.scanrecord"} <= set(GRAPH)
    assert "phplc.config" in GRAPH["phplc.engine.controller"]  # a known edge, so the walk is not vacuous


@pytest.mark.parametrize("module", sorted(m for m in GRAPH if m.startswith("phplc.control")))
def test_control_imports_neither_pydantic_nor_the_config(module: str) -> None:
    assert "pydantic" not in _external(module)
    bad = {m for m in GRAPH[module] if not m.startswith("phplc.control")}
    assert not bad, f"{module} imports {sorted(bad)}: control blocks depend on nothing outside control/"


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
    assert [m for m in GRAPH if m != "phplc" and _layer(m) is None] == []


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


def test_readme_layout_lists_every_module() -> None:
    """The README's layout names every module, each under its folder's line (so a new module is placed there)."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    layout = text[text.index("## Layout") : text.index("## The plants")]
    missing = []
    for package in ("phplc", "plant_emulator"):
        for path in sorted((ROOT / package).rglob("*.py")):
            if path.name == "__init__.py":
                continue
            folder = path.parent.relative_to(ROOT / package)
            if path.name not in layout or (str(folder) != "." and f"{folder}/" not in layout):
                missing.append(str(path.relative_to(ROOT)))
    assert not missing, f"modules missing from the README's layout: {missing}"
