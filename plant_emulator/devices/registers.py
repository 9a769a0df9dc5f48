"""The emulator's Modbus register map: the single source of truth for where every tag lives.

Every tag owns a fixed two-register slot, so changing a tag's encoding (float32 ↔ scaled int16, as real I/O modules
allow) never moves another tag. The map is printed by ``plant-emulator registers --json``; phplc's shipped
``config/emulator.toml`` is checked against that output by a test.

Encoding is done with pymodbus's own converters, deliberately independent of phplc's decoder, so that a test over TCP
cross-checks two implementations.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Any, Final, Literal

from pydantic import BaseModel, ConfigDict, Field
from pymodbus.client import ModbusTcpClient

WordOrder = Literal["big", "little"]


class Table(StrEnum):
    """Modbus tables used by the emulator (function codes 4 and 3/6/16)."""

    INPUT = "input"
    HOLDING = "holding"


class DType(StrEnum):
    """Register encodings a PLC I/O module typically offers."""

    FLOAT32 = "float32"
    INT16 = "int16"
    UINT16 = "uint16"
    INT32 = "int32"
    UINT32 = "uint32"

    @property
    def registers(self) -> int:
        """Registers occupied by one value."""
        return 2 if self in (DType.FLOAT32, DType.INT32, DType.UINT32) else 1

    @property
    def raw_range(self) -> tuple[int, int]:
        """Smallest and largest raw integer (integer types only)."""
        return _RAW_RANGE[self]


_RAW_RANGE = {
    DType.INT16: (-(2**15), 2**15 - 1),
    DType.UINT16: (0, 2**16 - 1),
    DType.INT32: (-(2**31), 2**31 - 1),
    DType.UINT32: (0, 2**32 - 1),
    DType.FLOAT32: (0, 0),
}
_PYMODBUS_TYPE = {
    DType.FLOAT32: ModbusTcpClient.DATATYPE.FLOAT32,
    DType.INT16: ModbusTcpClient.DATATYPE.INT16,
    DType.UINT16: ModbusTcpClient.DATATYPE.UINT16,
    DType.INT32: ModbusTcpClient.DATATYPE.INT32,
    DType.UINT32: ModbusTcpClient.DATATYPE.UINT32,
}


@dataclass(frozen=True)
class RegisterSpec:
    """One tag: where it is, how it is encoded, and what may be written to it.

    Engineering value = raw × scale + offset for integer encodings; float32 carries the engineering value itself.
    An integer-encoded input that is NaN or beyond the raw range saturates; NaN reads as the raw minimum, the
    "invalid" marker most analog input modules use.
    """

    name: str
    table: Table
    address: int
    dtype: DType
    units: str
    description: str
    scale: float = 1.0
    offset: float = 0.0
    minimum: float | None = None
    maximum: float | None = None
    word_order: WordOrder = "big"
    slot: int = 0  # registers reserved for the tag (0: its own count); an int16 override keeps a float's slot
    mirror_of: str | None = None  # a read-only holding copy of this input register (FC 23 reads holding only)

    @property
    def count(self) -> int:
        return self.dtype.registers

    @property
    def slot_count(self) -> int:
        return max(self.slot, self.count)

    @property
    def writable(self) -> bool:
        return self.table is Table.HOLDING and self.mirror_of is None

    def raw(self, value: float) -> float | int:
        """Engineering value → what pymodbus's converter packs: the float itself, or the saturated raw integer."""
        if self.dtype is DType.FLOAT32:
            return float(value)
        lo, hi = self.dtype.raw_range
        if math.isnan(value):
            return lo
        scaled = (value - self.offset) / self.scale
        return lo if scaled <= lo else hi if scaled >= hi else round(scaled)

    def encode(self, value: float) -> list[int]:
        """Engineering value → registers."""
        return ModbusTcpClient.convert_to_registers(
            self.raw(value), _PYMODBUS_TYPE[self.dtype], word_order=self.word_order
        )

    def decode(self, registers: Sequence[int]) -> float:
        """Registers → engineering value."""
        raw = ModbusTcpClient.convert_from_registers(
            list(registers), _PYMODBUS_TYPE[self.dtype], word_order=self.word_order
        )
        assert isinstance(raw, int | float)
        if self.dtype is DType.FLOAT32:
            return float(raw)
        return raw * self.scale + self.offset

    def check_write(self, value: float) -> str | None:
        """Why ``value`` may not be written here, or None if it may."""
        if not math.isfinite(value):
            return f"{self.name}: value {value} is not finite"
        if self.minimum is not None and value < self.minimum:
            return f"{self.name}: {value} {self.units} below minimum {self.minimum}"
        if self.maximum is not None and value > self.maximum:
            return f"{self.name}: {value} {self.units} above maximum {self.maximum}"
        return None

    def as_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "table": self.table.value,
            "address": self.address,
            "count": self.count,
            "type": self.dtype.value,
            "word_order": self.word_order,
            "scale": self.scale,
            "offset": self.offset,
            "units": self.units,
            "access": "rw" if self.writable else "r",
            "min": self.minimum,
            "max": self.maximum,
            "mirror_of": self.mirror_of,
            "description": self.description,
        }


@dataclass(frozen=True)
class _EncodeGroup:
    """Specs of one table sharing an encoding: one ``convert_to_registers`` call packs all their values."""

    datatype: Any  # ModbusTcpClient.DATATYPE member
    word_order: WordOrder
    count: int  # registers per value
    specs: tuple[RegisterSpec, ...]


def _encode_plan(specs: Iterable[RegisterSpec]) -> tuple[_EncodeGroup, ...]:
    groups: dict[tuple[DType, WordOrder], list[RegisterSpec]] = {}
    for spec in specs:
        groups.setdefault((spec.dtype, spec.word_order), []).append(spec)
    return tuple(
        _EncodeGroup(_PYMODBUS_TYPE[dtype], order, dtype.registers, tuple(members))
        for (dtype, order), members in groups.items()
    )


def input_register(
    name: str, address: int, dtype: DType, units: str, description: str, scale: float = 1.0
) -> RegisterSpec:
    """A read-only input register of a plant's map."""
    return RegisterSpec(name, Table.INPUT, address, dtype, units, description, scale=scale)


def holding_register(
    name: str, address: int, dtype: DType, units: str, description: str, lo: float, hi: float
) -> RegisterSpec:
    """A writable holding register of a plant's map, with the range a write must respect."""
    return RegisterSpec(name, Table.HOLDING, address, dtype, units, description, minimum=lo, maximum=hi)


_inp, _hold = input_register, holding_register

#: Holding address of the read-only mirror of input register 0, in every map. Modbus function 23 (read/write
#: multiple registers) reads holding registers only: the mirror lets one transaction carry the valve commands and
#: the lockstep step and return the inputs after the step. Each mirror register is its input's name + ``_mirror``.
INPUT_MIRROR_BASE = 100
MIRROR_SUFFIX = "_mirror"


def mirror_register(spec: RegisterSpec) -> RegisterSpec:
    """The read-only holding copy of input register ``spec``, same encoding, at ``INPUT_MIRROR_BASE`` + address."""
    return replace(
        spec,
        name=spec.name + MIRROR_SUFFIX,
        table=Table.HOLDING,
        address=INPUT_MIRROR_BASE + spec.address,
        description=f"read-only mirror of input register {spec.name} (for FC 23)",
        mirror_of=spec.name,
    )


F32, U16, U32 = DType.FLOAT32, DType.UINT16, DType.UINT32

#: Sensors that can be faulted, in register order.
FAULTABLE_SENSORS = ("ph", "acid_flow", "base_flow", "acid_conductivity", "base_conductivity")

# Status register bits (input register ``status``).
STATUS_LOCKSTEP = 1 << 0
STATUS_ACID_PUMP = 1 << 1
STATUS_BASE_PUMP = 1 << 2
STATUS_FAULT_ACTIVE = 1 << 3
STATUS_SCENARIO = 1 << 4
STATUS_WATCHDOG = 1 << 5

DEFAULT_MAP: tuple[RegisterSpec, ...] = (
    _inp("ph", 0, F32, "pH", "AT220 pH meter on mixer tank VE220"),
    _inp("acid_flow", 2, F32, "L/min", "FT200 acid stream flow"),
    _inp("base_flow", 4, F32, "L/min", "FT210 base stream flow"),
    _inp("acid_conductivity", 6, F32, "mS/cm", "conductivity meter on acid tank VE200"),
    _inp("base_conductivity", 8, F32, "mS/cm", "conductivity meter on base tank VE210"),
    _inp("acid_valve_position", 10, F32, "%", "CV200 stem position feedback"),
    _inp("base_valve_position", 12, F32, "%", "CV210 stem position feedback"),
    _inp("plant_time", 14, U32, "s", "emulator plant time", scale=0.001),
    _inp("step_count", 16, U32, "1", "lockstep steps taken since start"),
    _inp(
        "status",
        18,
        U16,
        "bits",
        "bit0 lockstep, bit1 acid pump on, bit2 base pump on, bit3 fault, bit4 scenario, bit5 watchdog tripped",
    ),
    _inp("fault_bits", 19, U16, "bits", "active faults, one bit each (see plant_emulator.faults)"),
    _inp("true_ph", 20, F32, "pH", "diagnostic: noise-free pH of the tank (not an instrument)"),
    _hold("acid_valve_cmd", 0, F32, "%", "CV200 valve command", 0.0, 100.0),
    _hold("base_valve_cmd", 2, F32, "%", "CV210 valve command", 0.0, 100.0),
    _hold("step", 4, U16, "1", "lockstep counter: writing n+k advances the plant k steps of step_dt", 0, 65535),
    _hold("step_dt", 5, U16, "ms", "lockstep step length", 1, 60000),
    _hold("acid_feed_conc", 10, F32, "mol/L", "test control: acid feed concentration C1", 0.0, 2.0),
    _hold("base_feed_conc", 12, F32, "mol/L", "test control: base feed concentration C2", 0.0, 2.0),
    *(
        spec
        for k, sensor in enumerate(FAULTABLE_SENSORS)
        for spec in (
            _hold(f"{sensor}_fault_mode", 20 + 3 * k, U16, "enum", f"test control: {sensor} fault mode", 0, 6),
            _hold(
                f"{sensor}_fault_value",
                21 + 3 * k,
                F32,
                "eng",
                f"test control: {sensor} fault value",
                -1e6,
                1e6,
            ),
        )
    ),
    _hold("acid_valve_stuck", 40, U16, "bool", "test control: CV200 stem stuck", 0, 1),
    _hold("base_valve_stuck", 41, U16, "bool", "test control: CV210 stem stuck", 0, 1),
    _hold("acid_pump_trip", 42, U16, "bool", "test control: P200 tripped", 0, 1),
    _hold("base_pump_trip", 43, U16, "bool", "test control: P210 tripped", 0, 1),
    _hold(
        "scenario_select",
        44,
        U16,
        "index",
        "test control: 0 none, k starts the k-th configured scenario",
        0,
        64,
    ),
    _hold("clear_faults", 45, U16, "bool", "test control: write 1 to clear every fault (reads back 0)", 0, 1),
    _hold(
        "output_watchdog",
        46,
        U16,
        "ms",
        "output watchdog: both valves close when no valve command is written for this long (plant time); 0 off",
        0,
        60000,
    ),
)


# -- the henson-seborg plant's map (plants/henson_seborg.py) ---------------------------------------------------
_F32, _U16, _U32 = DType.FLOAT32, DType.UINT16, DType.UINT32

HS_MAP: Final[tuple[RegisterSpec, ...]] = (
    _inp("ph", 0, _F32, "pH", "effluent pH meter (electrode lag + noise)"),
    _inp("acid_flow", 2, _F32, "ml/s", "HNO3 stream flow q1 (transmitter)"),
    _inp("base_flow", 4, _F32, "ml/s", "NaOH stream flow q3 (transmitter)"),
    _inp("buffer_flow", 6, _F32, "ml/s", "NaHCO3 stream flow q2 (transmitter)"),
    _inp("level", 8, _F32, "cm", "tank level h (transmitter)"),
    _inp("plant_time", 14, _U32, "s", "emulator plant time", scale=0.001),
    _inp("step_count", 16, _U32, "1", "lockstep steps taken since start"),
    _inp("status", 18, _U16, "bits", "bit0 lockstep, bit4 scenario"),
    _inp("true_ph", 20, _F32, "pH", "diagnostic: noise-free effluent pH (not an instrument)"),
    _inp("true_level", 22, _F32, "cm", "diagnostic: noise-free level h (not an instrument)"),
    _hold("base_flow_cmd", 2, _F32, "ml/s", "manipulated input: NaOH flow q3, delivered as written", 0.0, 100.0),
    _hold("step", 4, _U16, "1", "lockstep counter: writing n+k advances the plant k steps of step_dt", 0, 65535),
    _hold("step_dt", 5, _U16, "ms", "lockstep step length", 1, 60000),
    _hold("acid_flow_cmd", 10, _F32, "ml/s", "disturbance: HNO3 flow q1 (reads back the flow in effect)", 0.0, 100.0),
    _hold(
        "buffer_flow_cmd", 12, _F32, "ml/s", "disturbance: NaHCO3 flow q2 (reads back the flow in effect)", 0.0, 100.0
    ),
    _hold("scenario_select", 44, _U16, "index", "test control: 0 none, k starts the k-th configured scenario", 0, 64),
)
"""The henson-seborg register map: the pilot's names, addresses and lockstep registers where the meaning is the
same (``ph``, ``acid_flow``, ``base_flow``, ``plant_time``, ``step``, ``step_dt`` …), flows in ml/s."""


class TagEncoding(BaseModel):
    """A per-tag override of the encoding, as configured on a real I/O module."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    type: DType = Field(description="register encoding")
    scale: float = Field(1.0, description="engineering = raw × scale + offset (integer types)")
    offset: float = Field(0.0, description="engineering offset (integer types)")


class ModbusMapSettings(BaseModel):
    """The ``[modbus]`` part of the emulator config: how the map is encoded."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    word_order: WordOrder = Field("big", description="order of the two words of 32-bit values")
    encodings: dict[str, TagEncoding] = Field(default_factory=dict, description="per-tag encoding overrides")


class RegisterMap:
    """Lookup structure over the specs of one table pair."""

    def __init__(self, specs: Iterable[RegisterSpec]) -> None:
        self.specs: tuple[RegisterSpec, ...] = tuple(specs)
        self.by_name: dict[str, RegisterSpec] = {s.name: s for s in self.specs}
        if len(self.by_name) != len(self.specs):
            raise ValueError("duplicate tag names in register map")
        self._owner: dict[tuple[Table, int], RegisterSpec] = {}
        for spec in self.specs:
            for a in range(spec.address, spec.address + spec.count):
                if (spec.table, a) in self._owner:
                    raise ValueError(f"{spec.name} overlaps {self._owner[(spec.table, a)].name} at {a}")
                self._owner[(spec.table, a)] = spec
        # Per table, computed once: the specs, the image length, and the encode plan (``encode_image``).
        self._tables = {t: tuple(s for s in self.specs if s.table is t) for t in Table}
        self._extent = {t: max((s.address + s.slot_count for s in ss), default=0) for t, ss in self._tables.items()}
        self._plans = {t: _encode_plan(specs) for t, specs in self._tables.items()}

    @classmethod
    def build(
        cls, settings: ModbusMapSettings | None = None, base: Sequence[RegisterSpec] = DEFAULT_MAP
    ) -> RegisterMap:
        """The ``base`` map (default: the pilot's) with the configured word order and encoding overrides applied,
        and the input registers' holding mirror (``mirror_register``) after it."""
        settings = settings or ModbusMapSettings()
        unknown = sorted(set(settings.encodings) - {s.name for s in base})
        if unknown:
            raise ValueError(f"modbus.encodings: unknown tag(s) {', '.join(unknown)}")
        specs = []
        for spec in base:
            spec = replace(spec, word_order=settings.word_order, slot=spec.count)
            enc = settings.encodings.get(spec.name)
            if enc is not None:
                spec = replace(spec, dtype=enc.type, scale=enc.scale, offset=enc.offset)
            specs.append(spec)
        specs += [mirror_register(s) for s in specs if s.table is Table.INPUT]
        return cls(specs)

    def owner(self, table: Table, address: int) -> RegisterSpec | None:
        return self._owner.get((table, address))

    def table(self, table: Table) -> list[RegisterSpec]:
        return list(self._tables[table])

    def mirror(self) -> tuple[int, int]:
        """(address, count) of the input registers' holding mirror: the input image, copied."""
        return INPUT_MIRROR_BASE, self.extent(Table.INPUT)

    def extent(self, table: Table) -> int:
        """Number of registers from address 0 up to the end of the table's last tag."""
        if not self._tables[table]:
            raise ValueError(f"no {table.value} registers in the map")
        return self._extent[table]

    def encode_image(self, table: Table, values: Mapping[str, float]) -> list[int]:
        """A full register image of ``table`` from engineering values (unmapped addresses read 0): each spec's
        ``encode``, but one pymodbus conversion per encoding group (the emulator re-encodes its inputs every step)."""
        image = [0] * self._extent[table]
        for group in self._plans[table]:
            specs = [s for s in group.specs if s.name in values]
            if not specs:
                continue
            raws = [s.raw(values[s.name]) for s in specs]
            regs = ModbusTcpClient.convert_to_registers(raws, group.datatype, word_order=group.word_order)
            n = group.count
            for k, spec in enumerate(specs):
                image[spec.address : spec.address + n] = regs[k * n : (k + 1) * n]
        return image

    def as_json(self) -> list[dict[str, Any]]:
        return [s.as_json() for s in self.specs]
