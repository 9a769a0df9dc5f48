"""The import graph of plant_emulator, walked from the source: no cycles, and the subpackages layered one way.

- no module imports one that imports it back, directly or through others (lazy imports inside functions count);
- the layers point down: cli → tools → devices → plants → chemistry, with errors.py and resources.py (shared by
  every layer) at the bottom; nothing below imports above;
- no module is over 650 lines.

The walk is tests/importgraph.py's, as for phplc (tests/test_imports.py); only imports under ``if TYPE_CHECKING:``
are left out, since they never run.
"""

from __future__ import annotations

import pytest

from .importgraph import Layers, find_cycle, graph, layer, oversized, package_files, upward_imports

#: The layers, lowest first: a module may import from its own layer and the ones below, never above.
LAYERS: Layers = (
    ("plant_emulator.errors", "plant_emulator.resources"),
    ("plant_emulator.chemistry",),
    ("plant_emulator.plants",),
    ("plant_emulator.devices",),
    ("plant_emulator.tools",),
    ("plant_emulator.cli",),
)

MAX_LINES = 650
FILES = package_files("plant_emulator")
# Every __init__ of plant_emulator is empty: a module's import of its own package runs nothing, so is no edge.
GRAPH = graph(FILES, parents=False)


def test_the_walk_sees_the_package() -> None:
    assert {"plant_emulator.plants.plant", "plant_emulator.chemistry.acidbase", "plant_emulator.devices.server"} <= set(
        GRAPH
    )
    assert "plant_emulator.plants.params" in GRAPH["plant_emulator.plants.plant"]  # a known edge: not vacuous
    assert "plant_emulator.chemistry.chemistry" in GRAPH["plant_emulator.plants.params"]  # ``from ..x import y``


def test_no_import_cycles() -> None:
    cycle = find_cycle(GRAPH)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_every_module_has_a_layer() -> None:
    assert [m for m in GRAPH if m != "plant_emulator" and layer(m, LAYERS) is None] == []


def test_layers_point_down() -> None:
    upward = upward_imports(GRAPH, LAYERS)
    assert not upward, "imports against the layering: " + ", ".join(upward)


@pytest.mark.parametrize("module", sorted(FILES))
def test_module_size(module: str) -> None:
    assert oversized(FILES[module], MAX_LINES) is None


def test_every_init_is_empty() -> None:
    """What makes ``parents=False`` right: an ``__init__`` that runs nothing is no dependency."""
    assert [m for m, p in FILES.items() if p.name == "__init__.py" and p.read_text(encoding="utf-8").strip()] == []
