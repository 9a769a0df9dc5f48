"""An experiment's scenario file (``config/experiments/<name>.toml``, or a user's): its format, its disturbance events
(a file, inline ``[[events]]``, seeded random feed steps) as the emulator's scenario file, and the check that its
plant overrides and events fit the plant it runs on, in process, before any emulator starts.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from plant_emulator.devices.config import load_config as load_plant_config
from plant_emulator.devices.config import resolve_plant
from plant_emulator.devices.hosting import make_plant
from plant_emulator.plants.faults import Scenario as EventScenario
from plant_emulator.resources import config_path

from ..errors import ConfigError

EXPERIMENTS = config_path("experiments")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Variant(_Model):
    name: str
    controller: dict[str, Any] = Field(default_factory=dict, description="controller config overrides (merged)")


class Target(_Model):
    """A bound on one metric: ``metric`` is a path into metrics.json (``<variant>.<key>...`` or ``ratios.<key>``)."""

    metric: str
    op: str = Field(pattern=r"^(<=|>=|<|>)$")
    value: float
    label: str
    paper: str = ""
    why: str = Field("", description="when it is missed, why: the measurement that shows it, and the command for it")


class FeedSteps(_Model):
    """Seeded random feed concentration steps (a new batch of reagent): one every ``every_s`` (uniform), on the acid
    or the base line (even odds), uniform within ±``percent`` of nominal (not cumulative)."""

    seed: int = Field(ge=0)
    every_s: tuple[float, float] = Field((120.0, 300.0), description="least and most time between steps, s")
    percent: float = Field(10.0, gt=0, le=100.0)


class Scenario(_Model):
    name: str
    description: str
    plant: str = Field("pilot", description="the plant it is written for: a shipped plant's name or a plant file")
    duration_s: float = Field(gt=0)
    short_duration_s: float | None = Field(None, gt=0, description="the CI version's length")
    seed: int = 1
    plant_overrides: dict[str, Any] = Field(default_factory=dict, description="emulator overrides: key.path = value")
    disturbances: str | None = Field(None, description="emulator scenario file (relative to this file)")
    events: list[dict[str, Any]] = Field(default_factory=list, description="emulator scenario events, inline")
    feed_steps: FeedSteps | None = Field(None, description="seeded random feed concentration steps")
    settle_band_ph: float = Field(0.2, gt=0, description="a setpoint step has settled once within ±this for good")
    recovery_band_ph: float | None = Field(
        None, gt=0, description="a disturbance is recovered once back within ±this for good (default: settle band)"
    )
    window_s: tuple[float, float] | None = Field(
        None, description="plant-time window of the time-in-band fractions and the mean (default: the whole run)"
    )
    holds_s: list[tuple[float, float]] = Field(
        default_factory=list, description="plant-time windows [from, to) each scored for time within ±settle band"
    )
    hold_band_ph: float = Field(0.3, gt=0, description="a setpoint plateau's hold: within ±this over its end")
    hold_last_s: float = Field(200.0, gt=0, description="a setpoint plateau's hold: its last this many seconds")
    controller: dict[str, Any] = Field(default_factory=dict, description="controller config overrides (merged)")
    variants: list[Variant] = Field(default_factory=lambda: [Variant(name="hybrid")], min_length=1)
    targets: list[Target] = Field(default_factory=list)
    paper: list[str] = Field(default_factory=list, description="what the paper reports, for the report")

    @model_validator(mode="before")
    @classmethod
    def _plant_is_a_name(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and isinstance(data.get("plant"), Mapping):
            raise ValueError("plant = NAME names the plant; its overrides go in [plant_overrides]")
        return data

    @property
    def recovery_band(self) -> float:
        return self.settle_band_ph if self.recovery_band_ph is None else self.recovery_band_ph


def load_scenario(name_or_path: str) -> tuple[Scenario, Path]:
    path = Path(name_or_path)
    if not path.suffix:
        path = EXPERIMENTS / f"{name_or_path}.toml"
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
        return Scenario.model_validate(data), path
    except OSError as exc:
        raise ConfigError(str(path), [f"cannot read: {exc.strerror}"]) from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), [f"TOML syntax: {exc}"]) from exc
    except ValidationError as exc:
        raise ConfigError(
            str(path), [f"{'.'.join(str(p) for p in e['loc']) or '(top)'}: {e['msg']}" for e in exc.errors()]
        ) from exc


def scenario_names() -> list[str]:
    """The shipped scenarios, by name."""
    return sorted(p.stem for p in EXPERIMENTS.glob("*.toml"))


# -- disturbance events -----------------------------------------------------------------------------------------------
FeedStep = tuple[float, str, float]
"""(plant time s, line, percent of nominal)"""


def feed_steps(
    rng: np.random.Generator, duration_s: float, *, every_s: tuple[float, float] = (120.0, 300.0), percent: float = 10.0
) -> list[FeedStep]:
    """A feed concentration step every ``every_s`` (uniform) on a random line, uniform in ±``percent`` of nominal."""
    events: list[FeedStep] = []
    t = 0.0
    while (t := t + float(rng.uniform(*every_s))) < duration_s:
        events.append((round(t, 1), "acid" if rng.random() < 0.5 else "base", round(rng.uniform(-1, 1) * percent, 2)))
    return events


def feed_step_event(step: FeedStep) -> dict[str, Any]:
    """One feed step as the emulator's scenario event."""
    t, line, percent = step
    return {"at_s": t, "action": "feed_step_percent", "line": line, "percent": percent}


def events_toml(name: str, description: str, events: Iterable[Mapping[str, Any]]) -> str:
    """An emulator scenario file (``[[event]]`` tables of scalar values) for ``plant-emulator serve --scenario``."""
    lines = [f"name = {json.dumps(name)}", f"description = {json.dumps(description)}"]
    for ev in events:
        lines += ["", "[[event]]"] + [f"{k} = {json.dumps(v)}" for k, v in ev.items()]
    return "\n".join(lines) + "\n"


def scenario_events(scenario: Scenario, path: Path) -> list[dict[str, Any]]:
    """Every disturbance event of the scenario over its full length: its file's, its inline ones, its feed steps."""
    events: list[dict[str, Any]] = []
    if scenario.disturbances:
        events += tomllib.loads((path.parent / scenario.disturbances).read_text(encoding="utf-8")).get("event", [])
    events += scenario.events
    if (fs := scenario.feed_steps) is not None:
        steps = feed_steps(np.random.default_rng(fs.seed), scenario.duration_s, every_s=fs.every_s, percent=fs.percent)
        events += [feed_step_event(s) for s in steps]
    return sorted(events, key=lambda e: float(e["at_s"]))


def plant_sets(scenario: Scenario) -> list[str]:
    """The scenario's plant overrides as the emulator's ``--set KEY=VALUE`` items."""
    return [f"{key}={json.dumps(value)}" for key, value in scenario.plant_overrides.items()]


def check_plant(scenario: Scenario, path: Path, plant: str, events: Sequence[Mapping[str, Any]]) -> None:
    """ConfigError (naming the scenario file) unless its overrides and events fit ``plant``: checked here, in
    process, before any emulator starts."""
    source = f"{path} (on plant {plant!r})"
    try:
        cfg = load_plant_config(resolve_plant(plant), plant_sets(scenario))
    except ConfigError as exc:
        raise ConfigError(source, [f"plant_overrides do not fit this plant: {p}" for p in exc.problems]) from exc
    try:
        sc = EventScenario.model_validate({"name": scenario.name, "event": list(events)})
    except ValidationError as exc:
        problems = [f"events.{'.'.join(str(p) for p in e['loc'][1:])}: {e['msg']}" for e in exc.errors()]
        raise ConfigError(source, problems) from exc
    try:
        make_plant(cfg, seed=scenario.seed, scenario=sc)
    except ValueError as exc:
        raise ConfigError(source, [f"events: {exc}"]) from exc
