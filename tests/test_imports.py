"""The import graph of phplc, walked from the source: dependencies point one way.

- nothing in ``phplc.control`` imports pydantic or the config layer (the config builds the blocks' parameter
  objects; the blocks never see a pydantic model);
- no module imports one that imports it back, directly or through others (no cycles);
- the layers point down: cli → tools/ops/replay → engine → control/io/log, and nothing below imports above;
- the controller runs without the emulator: only the emulator-driving tools (``EMULATOR_TOOLS``) import
  ``plant_emulator``, nothing else imports them but the CLI dispatcher, inside the subcommand's branch, and
  ``phplc check-config``/``--help``/``replay`` work in a process where ``import plant_emulator`` fails;
- pymodbus is used through its public API only (``PYMODBUS_PUBLIC``), in phplc/, plant_emulator/, tests/ and bench/.

Every import counts, including those inside functions (lazy imports are still dependencies); only those under
``if TYPE_CHECKING:`` are left out, since they never run.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from .importgraph import (
    ROOT,
    Import,
    Layers,
    find_cycle,
    graph,
    imports,
    layer,
    located_imports,
    oversized,
    package_files,
    upward_imports,
)

FILES = package_files("phplc")

#: The layers, lowest first: a module may import from its own layer and the ones below, never above. ``phplc.config``
#: and the helpers at the top of the package (the config-error type, the version) sit between control and the engine.
LAYERS: Layers = (
    ("phplc.control",),
    (
        "phplc.config",
        "phplc.strategy_config",
        "phplc.adapt_config",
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


GRAPH = graph(package_files("phplc"))


def _external(name: str) -> set[str]:
    return {m.split(".")[0] for m in imports(FILES[name], name)}


def test_the_walk_sees_the_package() -> None:
    assert {"phplc.config", "phplc.engine.scan", "phplc.control.pid", "phplc.log.scanrecord"} <= set(GRAPH)
    assert "phplc.config" in GRAPH["phplc.engine.controller"]  # a known edge, so the walk is not vacuous


@pytest.mark.parametrize("module", sorted(m for m in GRAPH if m.startswith("phplc.control")))
def test_control_imports_neither_pydantic_nor_the_config(module: str) -> None:
    assert "pydantic" not in _external(module)
    bad = {m for m in GRAPH[module] if not m.startswith("phplc.control")}
    assert not bad, f"{module} imports {sorted(bad)}: control blocks depend on nothing outside control/"


def test_no_import_cycles() -> None:
    cycle = find_cycle(GRAPH)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_every_module_has_a_layer() -> None:
    assert [m for m in GRAPH if m != "phplc" and layer(m, LAYERS) is None] == []


def test_layers_point_down() -> None:
    upward = upward_imports(GRAPH, LAYERS)
    assert not upward, "imports against the layering: " + ", ".join(upward)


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


# --- the controller without the emulator -------------------------------------------------------------------------

#: The phplc modules that drive an emulator, the only ones that may import ``plant_emulator`` (directly, or through
#: one another): the experiments (runner, scenario file, their subcommand) and the desk demo. Exact: each must reach
#: the emulator, and every module that does must be here.
EMULATOR_TOOLS = frozenset(
    {"phplc.cli.experiment", "phplc.tools.experiment", "phplc.tools.scenario", "phplc.tools.demo", "phplc.demo"}
)
#: The one module outside them that may import them: inside the subcommand's branch of a function, so ``phplc run``,
#: ``check-config`` and ``replay`` never execute that import.
DISPATCHER = "phplc.cli.main"
LOCATED = {name: located_imports(path, name) for name, path in FILES.items()}


def _is_emulator(target: str) -> bool:
    return target == "plant_emulator" or target.startswith("plant_emulator.")


def _dispatched(module: str, imp: Import) -> bool:
    """An import the rule lets through: the dispatcher's, of an emulator tool, in a function and under an ``if``."""
    return module == DISPATCHER and imp.target in EMULATOR_TOOLS and imp.lazy and imp.branch


def _emulator_side() -> dict[str, str]:
    """Every phplc module that imports the emulator, directly or through another phplc module, with why (the first
    such import); the dispatcher's lazy imports of the tools are the one edge not followed."""
    why = {m: f"line {i.line}: {i.target}" for m, imps in LOCATED.items() for i in imps if _is_emulator(i.target)}
    why = {m: why[m] for m in sorted(why)}
    grew = True
    while grew:
        grew = False
        for module, imps in sorted(LOCATED.items()):
            if module in why:
                continue
            via = next((i for i in imps if i.target in why and not _dispatched(module, i)), None)
            if via is not None:
                why[module] = f"line {via.line}: {via.target}, which does"
                grew = True
    return why


def test_only_the_emulator_tools_import_the_emulator() -> None:
    """Every phplc module that reaches plant_emulator, directly or through other phplc modules, is an emulator tool."""
    side = _emulator_side()
    assert set(side) & EMULATOR_TOOLS, "the walk found no import of plant_emulator at all"  # not vacuous
    offenders = [f"{m} ({FILES[m].relative_to(ROOT)} {why})" for m, why in side.items() if m not in EMULATOR_TOOLS]
    assert not offenders, "controller-side modules import plant_emulator: " + "; ".join(offenders)


def test_every_emulator_tool_is_one() -> None:
    """The allowlist stays exact: a module that no longer reaches the emulator leaves it."""
    side = _emulator_side()
    assert set(FILES) >= EMULATOR_TOOLS, f"allowlisted modules that do not exist: {sorted(EMULATOR_TOOLS - set(FILES))}"
    assert not EMULATOR_TOOLS - set(side), f"allowlisted but import no emulator: {sorted(EMULATOR_TOOLS - set(side))}"


def test_only_the_dispatcher_imports_the_tools_and_lazily() -> None:
    into = [(m, i) for m, imps in LOCATED.items() if m not in EMULATOR_TOOLS for i in imps]
    into = [(m, i) for m, i in into if i.target in EMULATOR_TOOLS]
    bad = [f"{m} line {i.line}: {i.target}" for m, i in into if not _dispatched(m, i)]
    assert not bad, "imports of the emulator tools outside the dispatcher's subcommand branch: " + ", ".join(bad)
    assert {i.target for m, i in into} == {"phplc.cli.experiment"}  # the subcommand is reached, and only so


#: Imports ``plant_emulator`` and every ``plant_emulator.x`` fail; runs phplc's CLI on argv; reports what it loaded.
WITHOUT_EMULATOR = """
import sys
sys.modules["plant_emulator"] = None  # every import of it, or of a module in it, raises ImportError
from phplc.cli.main import main
try:
    status = main(sys.argv[1:])
except SystemExit as exc:
    status = exc.code
loaded = sorted(m for m, mod in sys.modules.items() if m.startswith("plant_emulator") and mod is not None)
print("LOADED", loaded, file=sys.stderr)
sys.exit(status)
"""


def _without_emulator(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", WITHOUT_EMULATOR, *argv], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


@pytest.mark.parametrize(
    ("argv", "status", "out"),
    [
        (["check-config", "config/emulator.toml"], 0, "plant 'pilot': strategy"),
        (["--help"], 0, "experiment"),
        (["run", "--help"], 0, "--duration"),
        (["replay", "--help"], 0, "--verify"),
        (["replay", "--summary", "absent.mcap"], 2, "no such file"),
    ],
)
def test_the_controller_commands_run_without_the_emulator(argv: list[str], status: int, out: str) -> None:
    """The controller's own commands, with ``import plant_emulator`` made to fail: they run, and load none of it."""
    proc = _without_emulator(*argv)
    assert proc.returncode == status, proc.stderr[-2000:]
    assert out in proc.stdout + proc.stderr and "LOADED []" in proc.stderr, proc.stderr[-2000:]


def test_the_blocker_blocks() -> None:
    """The subprocess really has no emulator: the subcommand that drives one cannot start (so the test above is
    not vacuous)."""
    proc = _without_emulator("experiment", "--help")
    assert proc.returncode != 0 and "plant_emulator" in proc.stderr, proc.stderr[-2000:]


# --- pymodbus: the public API only ---------------------------------------------------------------------------------

#: The modules pymodbus documents as its API; a name is public if it is in the module's ``__all__`` (constants has
#: none: every public name it defines). Internals (``pymodbus.transaction``, ``.framer``, ``.transport``,
#: ``.server.requesthandler``, ``.client.mixin``, …) change without notice between releases.
PYMODBUS_PUBLIC = (
    "pymodbus",
    "pymodbus.client",
    "pymodbus.server",
    "pymodbus.pdu",
    "pymodbus.simulator",
    "pymodbus.exceptions",
    "pymodbus.constants",
)
WALKED = ("phplc", "plant_emulator", "tests", "bench")


def _public_names(module: str) -> frozenset[str]:
    mod = importlib.import_module(module)
    if hasattr(mod, "__all__"):
        names = set(mod.__all__)
    else:  # the names its own source defines at the top level, not those it imports
        tree = ast.parse(Path(str(mod.__file__)).read_text(encoding="utf-8"))
        names = set()
        for node in tree.body:
            if isinstance(node, ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
                names.add(node.name)
            elif isinstance(node, ast.Assign | ast.AnnAssign):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                names.update(n.id for n in targets if isinstance(n, ast.Name))
    submodules = {m.rsplit(".", 1)[1] for m in PYMODBUS_PUBLIC if m.startswith(module + ".") and m.count(".") == 1}
    return frozenset(n for n in names | submodules if not n.startswith("_") or n.startswith("__version"))


PUBLIC_NAMES = {m: _public_names(m) for m in PYMODBUS_PUBLIC}


def _pymodbus_uses() -> list[tuple[str, int, str, str | None]]:
    """(file, line, module, name) of every pymodbus import in the walked trees, TYPE_CHECKING ones included."""
    out: list[tuple[str, int, str, str | None]] = []
    for top in WALKED:
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = str(path.relative_to(ROOT))
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), rel)):
                if isinstance(node, ast.Import):
                    out += [(rel, node.lineno, a.name, None) for a in node.names if a.name.split(".")[0] == "pymodbus"]
                elif isinstance(node, ast.ImportFrom) and not node.level and (node.module or "").startswith("pymodbus"):
                    out += [(rel, node.lineno, str(node.module), a.name) for a in node.names]
    return out


def test_pymodbus_public_api_is_known() -> None:
    assert all(PUBLIC_NAMES[m] for m in PYMODBUS_PUBLIC)
    assert {
        "ModbusTcpClient",
        "ModbusTcpServer",
        "ModbusPDU",
        "SimDevice",
        "ExcCodes",
        "ModbusException",
    } <= set().union(*PUBLIC_NAMES.values())


def test_only_the_public_pymodbus_api_is_imported() -> None:
    """Only names pymodbus lists as public: its internals change in patch releases (3.16.3 changed the request
    handler an earlier server of ours subclassed, and every server timed out)."""
    uses = _pymodbus_uses()
    assert any(f == "phplc/io/modbus.py" for f, *_ in uses), "the walk found no pymodbus import"  # not vacuous
    bad = []
    for file, line, module, name in uses:
        if module not in PUBLIC_NAMES:
            bad.append(f"{file}:{line}: {module} is not a public pymodbus module")
        elif name is not None and name != "*" and name not in PUBLIC_NAMES[module]:
            bad.append(f"{file}:{line}: {module}.{name} is not in its public names")
    assert not bad, "pymodbus internals imported:\n" + "\n".join(bad)


#: A module does one job; past this many lines it is doing several (the same bound as tests/test_emulator_imports.py).
MAX_LINES = 650


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_no_module_is_over_650_lines(module: str) -> None:
    assert oversized(FILES[module], MAX_LINES) is None
