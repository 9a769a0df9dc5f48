"""The import graph of a package, walked from the source: the one walker behind tests/test_imports.py (phplc) and
tests/test_emulator_imports.py (plant_emulator).

Every import counts, including those inside functions (lazy imports are still dependencies); only those under
``if TYPE_CHECKING:`` are left out unless asked for, since they never run.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: Layers, lowest first: each a tuple of module-name prefixes.
Layers = tuple[tuple[str, ...], ...]


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_files(package: str) -> dict[str, Path]:
    """Every module of ``package`` (a top-level folder of the repository) by its dotted name."""
    return {module_name(p): p for p in (ROOT / package).rglob("*.py")}


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


@dataclass(frozen=True)
class Import:
    """One imported name: ``target`` (absolute), where, and whether it runs only inside a function (``lazy``) and
    there inside an ``if`` (``branch``)."""

    target: str
    line: int
    lazy: bool
    branch: bool


def located_imports(path: Path, name: str, *, type_checking: bool = False) -> list[Import]:
    """Every module (or package attribute) ``path`` imports, with where; ``type_checking``: also those under
    ``if TYPE_CHECKING:`` (which never run, so the graph leaves them out)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_package = path.name == "__init__.py"
    out: list[Import] = []

    def visit(node: ast.AST, lazy: bool, branch: bool) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node) and not type_checking:
            for stmt in node.orelse:
                visit(stmt, lazy, branch)
            return
        if isinstance(node, ast.Import):
            out.extend(Import(a.name, node.lineno, lazy, branch) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            out.append(Import(module, node.lineno, lazy, branch))
            out.extend(Import(f"{module}.{a.name}", node.lineno, lazy, branch) for a in node.names)
        inner = lazy or isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
        for child in ast.iter_child_nodes(node):
            visit(child, inner, branch or (lazy and isinstance(node, ast.If)))

    visit(tree, False, False)
    return out


def imports(path: Path, name: str) -> set[str]:
    """Absolute names of every module (or package attribute) ``path`` imports at run time."""
    return {i.target for i in located_imports(path, name)}


def graph(files: dict[str, Path], *, parents: bool = True) -> dict[str, set[str]]:
    """Edges to modules of the package that exist (``from .x import y`` names y too: kept if y is one).
    ``parents=False`` drops a module's edges to its own enclosing packages (``a.b.x -> a.b``): right where every
    ``__init__`` is empty, so that importing one runs nothing."""
    return {
        name: {m for m in imports(path, name) if m in files and m != name and (parents or not name.startswith(m + "."))}
        for name, path in files.items()
    }


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """Depth-first search for a back edge; the first cycle found, whole, or None."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges[node]):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)) is not None:
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(edges):
        if node not in state and (cycle := visit(node)) is not None:
            return cycle
    return None


def layer(module: str, layers: Layers) -> int | None:
    for i, prefixes in enumerate(layers):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return i
    return None


def upward_imports(edges: dict[str, set[str]], layers: Layers) -> list[str]:
    """``a -> b`` for every import of a module from a layer above the importer's."""
    upward = []
    for module, deps in edges.items():
        mine = layer(module, layers)
        if mine is None:
            continue
        for dep in deps:
            theirs = layer(dep, layers)
            if theirs is not None and theirs > mine:
                upward.append(f"{module} -> {dep}")
    return sorted(upward)


def oversized(path: Path, max_lines: int) -> str | None:
    n = len(path.read_text(encoding="utf-8").splitlines())
    return f"{module_name(path)} is {n} lines (> {max_lines}): split it by role" if n > max_lines else None
