"""Faults and disturbances of the emulated plant, set at run time or scripted by scenario files.

Run time: ``Plant.set_sensor_fault``, ``set_valve_stuck``, ``set_pump_trip``, ``set_feed_concentration`` and
``clear_faults`` (the Modbus layer calls these) edit a ``FaultState``. Scripted: a scenario TOML file is a
list of ``[[event]]`` tables, each with ``at_s`` (plant time, s) and an ``action``; the plant applies each
event exactly once, at the start of the sub-step whose interval [t, t + h) contains ``at_s`` (an event already
past when the
scenario starts applies at the next sub-step). Example::

    [[event]]
    at_s = 300.0
    action = "feed_step_percent"
    line = "acid"
    percent = 20.0          # +20 % of the nominal (configured) concentration

    [[event]]
    at_s = 600.0
    action = "sensor_fault"
    sensor = "ph"
    mode = "bias"           # a SensorFault name (any case) or its number
    value = 0.5

    [[event]]
    at_s = 900.0
    action = "pump_drift"   # slow drifts (also "supply_head_drift"): linear until the line's next drift event
    line = "base"
    percent_per_hour = -2.0

Each active fault sets one bit of ``fault_bits`` (table ``FAULT_BITS``), which goes on a Modbus register.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Annotated, Any, Final, Literal, Self, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ..errors import ConfigError, read_toml
from .instruments import TransmitterRange
from .params import MAX_FEED_CONCENTRATION_MOL_L, format_validation_error

__all__ = [
    "FAULT_BITS",
    "LINES",
    "SENSORS",
    "SPIKE_RATE_PER_S",
    "ClearFaultsEvent",
    "FaultState",
    "FeedConcentrationEvent",
    "FeedStepPercentEvent",
    "FlowEvent",
    "Line",
    "PumpDriftEvent",
    "PumpTripEvent",
    "Scenario",
    "ScenarioError",
    "ScenarioEvent",
    "Sensor",
    "SensorFault",
    "SensorFaultEvent",
    "SensorFaultState",
    "SupplyHeadDriftEvent",
    "ValveStuckEvent",
    "apply_sensor_fault",
    "check_feed_concentration",
    "check_sensor",
    "fault_bit",
    "load_scenario",
]

Line = Literal["acid", "base"]
Sensor = Literal["ph", "acid_flow", "base_flow", "acid_conductivity", "base_conductivity"]
LINES: Final[tuple[Line, ...]] = get_args(Line)
SENSORS: Final[tuple[Sensor, ...]] = get_args(Sensor)
"""The faultable sensors, in the fixed order noise is drawn and bits are assigned."""

SPIKE_RATE_PER_S: Final = 0.1
"""Mean rate of SPIKE-fault spikes, 1/s: 'occasional', about one reading in 100 at a 0.1 s step."""


class SensorFault(IntEnum):
    """What a faulted transmitter reports (the value is read from the Modbus fault registers as this
    number)."""

    NONE = 0
    BIAS = 1  # reading + value
    NOISE = 2  # extra Gaussian noise of standard deviation value
    FREEZE = 3  # holds the last reading
    NAN = 4  # reads NaN
    DEAD = 5  # dead 4–20 mA loop: the 0 mA value, range low − 25 % of span
    SPIKE = 6  # occasional spikes of ±value (SPIKE_RATE_PER_S), seeded


FAULT_BITS: Final[tuple[tuple[int, str, str], ...]] = (
    (0, "ph_sensor", "pH meter reading faulted (any SensorFault but NONE)"),
    (1, "acid_flow_sensor", "FT200 acid flow reading faulted"),
    (2, "base_flow_sensor", "FT210 base flow reading faulted"),
    (3, "acid_conductivity_sensor", "acid tank VE200 conductivity reading faulted"),
    (4, "base_conductivity_sensor", "base tank VE210 conductivity reading faulted"),
    (5, "acid_valve_stuck", "CV200 stem stuck where it was"),
    (6, "base_valve_stuck", "CV210 stem stuck where it was"),
    (7, "acid_pump_trip", "P200 tripped (no acid flow)"),
    (8, "base_pump_trip", "P210 tripped (no base flow)"),
    (9, "acid_feed_off_nominal", "acid feed concentration differs from the configured value"),
    (10, "base_feed_off_nominal", "base feed concentration differs from the configured value"),
)
"""Bit layout of ``fault_bits`` (bit number, name, meaning); bits 11–15 are always 0."""

_BIT_BY_NAME: Final = {name: bit for bit, name, _ in FAULT_BITS}


def fault_bit(name: str) -> int:
    """The mask of the fault bit called ``name`` in `FAULT_BITS`."""
    return 1 << _BIT_BY_NAME[name]


def _check_line(line: str) -> Line:
    if line not in LINES:
        raise ValueError(f"line must be 'acid' or 'base', got {line!r}")
    return line


def check_sensor(sensor: str) -> Sensor:
    if sensor not in SENSORS:
        raise ValueError(f"sensor must be one of {', '.join(SENSORS)}; got {sensor!r}")
    return sensor


def _check_mode_value(mode: SensorFault, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"fault value must be finite, got {value!r}")
    if mode in (SensorFault.NOISE, SensorFault.SPIKE) and value < 0.0:
        raise ValueError(f"{mode.name} fault value is a size and must be >= 0, got {value!r}")


def check_feed_concentration(mol_l: float) -> float:
    """A feed concentration the model accepts (finite, 0 … MAX_FEED_CONCENTRATION_MOL_L), else ValueError."""
    if not (0.0 <= mol_l <= MAX_FEED_CONCENTRATION_MOL_L):
        raise ValueError(f"feed concentration must be within 0–{MAX_FEED_CONCENTRATION_MOL_L} mol/L, got {mol_l!r}")
    return float(mol_l)


@dataclass(slots=True)
class SensorFaultState:
    mode: SensorFault = SensorFault.NONE
    value: float = 0.0


@dataclass(slots=True)
class FaultState:
    """The active faults and disturbances; plain mutable state owned by one ``Plant``."""

    nominal_feed_mol_l: dict[Line, float]
    feed_mol_l: dict[Line, float] = field(default_factory=dict)
    sensors: dict[Sensor, SensorFaultState] = field(default_factory=dict)
    valve_stuck: dict[Line, bool] = field(default_factory=dict)
    pump_tripped: dict[Line, bool] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        """No fault at all: sensors healthy, valves free, pumps running, feeds at their nominal values."""
        self.feed_mol_l = dict(self.nominal_feed_mol_l)
        self.sensors = {s: SensorFaultState() for s in SENSORS}
        self.valve_stuck = dict.fromkeys(LINES, False)
        self.pump_tripped = dict.fromkeys(LINES, False)

    def set_sensor_fault(self, sensor: str, mode: SensorFault | int, value: float = 0.0) -> None:
        s = check_sensor(sensor)
        m = SensorFault(mode)
        v = float(value)
        _check_mode_value(m, v)
        self.sensors[s] = SensorFaultState(m, v)

    def set_valve_stuck(self, line: str, stuck: bool) -> None:
        self.valve_stuck[_check_line(line)] = bool(stuck)

    def set_pump_trip(self, line: str, tripped: bool) -> None:
        self.pump_tripped[_check_line(line)] = bool(tripped)

    def set_feed_concentration(self, line: str, mol_l: float) -> None:
        self.feed_mol_l[_check_line(line)] = check_feed_concentration(mol_l)

    @property
    def bits(self) -> int:
        bits = 0
        for k, s in enumerate(SENSORS):
            if self.sensors[s].mode != SensorFault.NONE:
                bits |= 1 << k
        for k, line in enumerate(LINES):
            if self.valve_stuck[line]:
                bits |= 1 << (5 + k)
            if self.pump_tripped[line]:
                bits |= 1 << (7 + k)
            if self.feed_mol_l[line] != self.nominal_feed_mol_l[line]:
                bits |= 1 << (9 + k)
        return bits


def apply_sensor_fault(
    healthy: float,
    fault: SensorFaultState,
    last_reading: float,
    rng_range: TransmitterRange,
    *,
    z_extra: float,
    u_spike: float,
    u_sign: float,
    spike_probability: float,
) -> float:
    """The reading a transmitter reports given its healthy reading (lag + noise) and its fault.

    ``z_extra`` (standard normal) and ``u_spike``, ``u_sign`` (uniform on [0, 1)) are drawn by the plant every
    step whether or not a fault uses them, so faults never shift the noise of other sensors. BIAS, NOISE and
    SPIKE act inside the transmitter and saturate like a live reading; FREEZE repeats ``last_reading``.
    """
    mode = fault.mode
    if mode == SensorFault.NONE:
        return rng_range.clamp(healthy)
    if mode == SensorFault.BIAS:
        return rng_range.clamp(healthy + fault.value)
    if mode == SensorFault.NOISE:
        return rng_range.clamp(healthy + fault.value * z_extra)
    if mode == SensorFault.FREEZE:
        return last_reading
    if mode == SensorFault.NAN:
        return math.nan
    if mode == SensorFault.DEAD:
        return rng_range.dead_value
    # SPIKE
    if u_spike < spike_probability:
        return rng_range.clamp(healthy + (fault.value if u_sign < 0.5 else -fault.value))
    return rng_range.clamp(healthy)


# -- scenario files ----------------------------------------------------------------------------------------


class _Event(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    at_s: float = Field(ge=0.0, allow_inf_nan=False, description="plant time at which the event applies, s")


class FeedConcentrationEvent(_Event):
    """Set a feed tank's concentration (a new batch of reagent)."""

    action: Literal["feed_concentration"]
    line: Line
    mol_l: float = Field(ge=0.0, le=MAX_FEED_CONCENTRATION_MOL_L, description="new concentration, mol/L")


class FeedStepPercentEvent(_Event):
    """Set a feed concentration to (1 + percent/100) × its nominal (configured) value; not cumulative."""

    action: Literal["feed_step_percent"]
    line: Line
    percent: float = Field(ge=-100.0, le=1000.0, description="change relative to the nominal concentration, %")


class SensorFaultEvent(_Event):
    action: Literal["sensor_fault"]
    sensor: Sensor
    mode: SensorFault
    value: float = Field(0.0, allow_inf_nan=False, description="bias, noise sd or spike size (sensor units)")

    @field_validator("mode", mode="before")
    @classmethod
    def _mode_by_name(cls, v: Any) -> Any:
        if isinstance(v, str):
            try:
                return SensorFault[v.strip().upper()]
            except KeyError:
                raise ValueError(
                    f"unknown sensor fault {v!r}; expected one of {', '.join(m.name.lower() for m in SensorFault)}"
                ) from None
        return v

    @model_validator(mode="after")
    def _value_fits_mode(self) -> Self:
        _check_mode_value(self.mode, self.value)
        return self


class ValveStuckEvent(_Event):
    action: Literal["valve_stuck"]
    line: Line
    stuck: bool = True


class PumpTripEvent(_Event):
    action: Literal["pump_trip"]
    line: Line
    tripped: bool = True


class FlowEvent(_Event):
    """Set an inlet stream's flow (the henson-seborg plant's disturbance inputs; the pilot plant refuses it)."""

    action: Literal["flow"]
    stream: Literal["acid", "buffer"]
    ml_s: float = Field(ge=0.0, le=100.0, allow_inf_nan=False, description="new flow, ml/s")


class ClearFaultsEvent(_Event):
    """Clear every fault, including feed concentrations and drifts (back to nominal)."""

    action: Literal["clear_faults"]


class PumpDriftEvent(_Event):
    """Pump wear: the pump's capacity changes linearly from now on, until the next drift event of the line."""

    action: Literal["pump_drift"]
    line: Line
    percent_per_hour: float = Field(
        ge=-100.0, le=100.0, allow_inf_nan=False, description="% of nominal capacity per hour; 0 stops it"
    )


class SupplyHeadDriftEvent(_Event):
    """The supply head (feed tank level) changes linearly from now on; at a fixed opening flow goes as √head."""

    action: Literal["supply_head_drift"]
    line: Line
    percent_per_hour: float = Field(
        ge=-100.0, le=100.0, allow_inf_nan=False, description="% of nominal head per hour; 0 stops it"
    )


ScenarioEvent = Annotated[
    FeedConcentrationEvent
    | FeedStepPercentEvent
    | SensorFaultEvent
    | ValveStuckEvent
    | PumpTripEvent
    | ClearFaultsEvent
    | PumpDriftEvent
    | SupplyHeadDriftEvent
    | FlowEvent,
    Field(discriminator="action"),
]


class Scenario(BaseModel):
    """A scripted run: events in plant time (kept sorted by ``at_s``, ties in file order)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field("", description="short name for logs")
    description: str = Field("", description="what the scenario exercises")
    event: tuple[ScenarioEvent, ...] = Field((), description="the [[event]] tables")

    @field_validator("event", mode="after")
    @classmethod
    def _sorted(cls, v: tuple[_Event, ...]) -> tuple[_Event, ...]:
        return tuple(sorted(v, key=lambda e: e.at_s))

    @property
    def events(self) -> tuple[ScenarioEvent, ...]:
        return self.event


class ScenarioError(ConfigError, ValueError):
    """An invalid scenario file; the message lists each problem with its key path and the file name."""

    kind = "scenario"


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file (``[[event]]`` tables); raises ``ScenarioError``."""
    p = Path(path)
    data = read_toml(p, ScenarioError)
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(str(p), format_validation_error(exc)) from exc
