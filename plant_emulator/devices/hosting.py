"""Which plant model a plant file builds, and the small interface ``server.EmulatorDevice`` hosts it through.

The pilot ``Plant`` is hosted directly (the device's own code knows its registers); any other model implements
``HostedPlant``: it owns some holding registers and input registers by name, and the device keeps the rest
(lockstep ``step``/``step_dt``, ``step_count``, ``status``, ``plant_time``, ``scenario_select``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

from ..plants.faults import Scenario
from ..plants.henson_seborg import HensonSeborgParams, HensonSeborgPlant
from ..plants.params import PlantParams
from ..plants.plant import Plant
from .config import EmulatorConfig
from .registers import DEFAULT_MAP, HS_MAP, RegisterMap

__all__ = ["HostedPlant", "make_plant", "register_map"]


class HostedPlant(Protocol):
    """A plant model the device hosts by register name."""

    @property
    def time_s(self) -> float: ...

    def step(self, dt: float) -> None: ...

    def holding_values(self) -> dict[str, float]:
        """Its holding registers as they read now."""
        ...

    def apply_holding(self, new: Mapping[str, float]) -> None:
        """Validated writes (by name) of any holding registers; it ignores names it does not own."""
        ...

    def input_values(self) -> dict[str, float]:
        """Its input registers by name."""
        ...

    def check_scenario(self, scenario: Scenario) -> None:
        """ValueError if the scenario has events this model cannot apply."""
        ...

    def start_scenario(self, scenario: Scenario) -> None: ...


def make_plant(config: EmulatorConfig, *, seed: int, scenario: Scenario | None = None) -> Plant | HostedPlant:
    """The plant model the config's ``model`` key names, with its parameters."""
    if isinstance(config.plant, HensonSeborgParams):
        return HensonSeborgPlant(config.plant, seed=seed, scenario=scenario)
    assert isinstance(config.plant, PlantParams)
    return Plant(config.plant, seed=seed, scenario=scenario)


def register_map(config: EmulatorConfig) -> RegisterMap:
    """The model's register map with the config's ``[modbus]`` encodings applied."""
    base = HS_MAP if isinstance(config.plant, HensonSeborgParams) else DEFAULT_MAP
    return RegisterMap.build(config.modbus, base=base)
