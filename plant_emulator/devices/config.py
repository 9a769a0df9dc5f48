"""The emulator's config file: the plant parameters plus ``[server]`` and ``[modbus]`` sections.

One TOML file describes one emulated plant. Plant parameters are validated by ``PlantParams`` (each with its source
note); the server and register-encoding sections are validated here. Every error names its key path and the file.
"""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..errors import ConfigError as ConfigError
from ..errors import read_toml
from ..plants.faults import Scenario, load_scenario
from ..plants.henson_seborg import HensonSeborgParams
from ..plants.params import PlantParams
from ..resources import config_dir
from .registers import ModbusMapSettings

CONFIG_DIR = config_dir()
PLANTS_DIR = CONFIG_DIR / "plants"
"""Shipped plants, one file each: ``--plant NAME`` means ``PLANTS_DIR/NAME.toml``."""
DEFAULT_PLANT = "pilot"
DEFAULT_CONFIG = PLANTS_DIR / f"{DEFAULT_PLANT}.toml"


class ServerSettings(BaseModel):
    """How the device is served."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    host: str = Field("127.0.0.1", description="bind address; loopback unless told otherwise")
    port: int = Field(5020, ge=0, le=65535, description="TCP port (0: pick a free one)")
    unit_id: int = Field(1, ge=1, le=247, description="Modbus unit (device) id")
    lockstep: bool = Field(False, description="advance only when a client writes the step register")
    step_dt_s: float = Field(0.1, ge=0.001, le=60.0, description="lockstep step length; clients may rewrite it")
    speed: float = Field(1.0, gt=0, le=1000, description="real-time mode: plant seconds per wall second")
    realtime_tick_s: float = Field(0.05, gt=0, le=1.0, description="real-time mode: plant update period")
    seed: int = Field(1, ge=0, description="seed of the plant's noise generator")
    output_watchdog_s: float = Field(
        0.0,
        ge=0,
        le=60.0,
        description="close both valves when no valve command arrives for this long (plant time), like an I/O "
        "coupler's fault state on loss of master; 0: off; clients may rewrite it (register output_watchdog)",
    )
    scenarios: list[str] = Field(
        default_factory=list,
        description="scenario files, selectable by index over Modbus (relative to this file)",
    )


PLANT_MODELS = ("pilot", "henson-seborg")
"""Values of a plant file's top-level ``model`` key: which plant model class the file parameterizes."""


class EmulatorConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)
    model: str = "pilot"
    server: ServerSettings = ServerSettings()
    modbus: ModbusMapSettings = ModbusMapSettings()
    plant: PlantParams | HensonSeborgParams


def _problems(exc: ValidationError, prefix: str = "") -> list[str]:
    out = []
    for err in exc.errors():
        path = ".".join(str(p) for p in err["loc"])
        out.append(f"{prefix}{path}: {err['msg']}")
    return out


def parse_config(data: dict[str, Any], source: str) -> EmulatorConfig:
    """Validate a parsed TOML document; plant keys sit at top level beside ``[server]`` and ``[modbus]``."""
    data = dict(data)
    problems: list[str] = []
    model = data.pop("model", "pilot")
    if model not in PLANT_MODELS:
        problems.append(f"model: {model!r} is not a plant model; one of: {', '.join(PLANT_MODELS)}")
    server: ServerSettings | None = None
    modbus: ModbusMapSettings | None = None
    plant: PlantParams | HensonSeborgParams | None = None
    try:
        server = ServerSettings.model_validate(data.pop("server", {}))
    except ValidationError as exc:
        problems += _problems(exc, "server.")
    try:
        modbus = ModbusMapSettings.model_validate(data.pop("modbus", {}))
    except ValidationError as exc:
        problems += _problems(exc, "modbus.")
    try:
        plant = (HensonSeborgParams if model == "henson-seborg" else PlantParams).model_validate(data)
    except ValidationError as exc:
        problems += _problems(exc)
    if problems or server is None or modbus is None or plant is None:
        raise ConfigError(source, problems)
    return EmulatorConfig(model=model, server=server, modbus=modbus, plant=plant)


def apply_overrides(data: dict[str, Any], overrides: Sequence[str]) -> list[str]:
    """Apply ``key.path=value`` overrides (TOML values) in place; returns the problems found."""
    problems = []
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            problems.append(f"--set {item!r}: expected KEY=VALUE")
            continue
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()  # a bare word: a string
        node = data
        parts = key.strip().split(".")
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                problems.append(f"--set {key}: {part} is not a table")
                break
            node = child
        else:
            node[parts[-1]] = value
    return problems


def shipped_plants() -> list[str]:
    """Names of the plants shipped in ``config/plants/``."""
    return sorted(p.stem for p in PLANTS_DIR.glob("*.toml"))


def resolve_plant(spec: str | Path | None) -> Path:
    """The plant file for ``--plant NAME|FILE``: a shipped plant's name, or a path (anything with a slash or a
    ``.toml`` suffix, or an existing file); None is the default plant. ConfigError names the choices."""
    if spec is None:
        return DEFAULT_CONFIG
    text = str(spec)
    path = Path(text)
    if isinstance(spec, Path) or "/" in text or text.endswith(".toml") or path.is_file():
        return path
    candidate = PLANTS_DIR / f"{text}.toml"
    if candidate.is_file():
        return candidate
    raise ConfigError(text, [f"no such plant; shipped plants: {', '.join(shipped_plants())}, or give a file path"])


def load_config(path: Path | None = None, overrides: Sequence[str] = ()) -> EmulatorConfig:
    path = path or DEFAULT_CONFIG
    data = read_toml(path)
    problems = apply_overrides(data, overrides)
    if problems:
        raise ConfigError(str(path), problems)
    return parse_config(data, str(path))


def load_scenarios(config: EmulatorConfig, config_path: Path | None) -> list[Scenario]:
    base = (config_path or DEFAULT_CONFIG).resolve().parent
    return [load_scenario((base / p) if not Path(p).is_absolute() else Path(p)) for p in config.server.scenarios]
