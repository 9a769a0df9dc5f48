"""phplc's configuration: one TOML file, validated by pydantic, with errors that name the key path.

The file is data: devices, tags (where each value lives and how it is encoded and scaled), the bindings of tags to
the strategy's roles, the control blocks' parameters (fuzzy sets and rules of the paper's Tables 3–5 as data, the
PID tunings of Table 2), scan timing, safety, setpoint and recording. ``load_config`` returns a frozen model; the
effective config is recorded in every MCAP log so a log describes itself and can be re-run bit for bit.

Over 500 lines on purpose: it is the one owner of the config file's format (every key, default, bound and
cross-check in one model tree, and the parameter objects the blocks take built from it); split, the format
would have several owners.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .control.backlash import ValveCompensationParams, ValvesParams
from .control.buffer import BufferEstimationParams
from .control.fuzzy import (
    PAPER_INPUT,
    PAPER_OUTPUT,
    PAPER_RULES,
    FuzzyParams,
    FuzzyRule,
    FuzzyVariable,
    MamdaniSISO,
    MembershipFunction,
)
from .control.inner import FlowLoopsParams, InnerStructure
from .control.invariant import ModelParams
from .control.pid import PidParams
from .control.safety import SafetyParams
from .control.setpoint import SetpointParams
from .control.setpoint import SetpointStep as SetpointStepParams
from .control.setpoint import SquareWave as SquareWaveParams
from .control.signals import INPUT_ROLES, OUTPUT_ROLES, REQUIRED_ROLES
from .control.strategy import (
    OUTER_LOOPS,
    ConductivityCellParams,
    FeedforwardParams,
    HybridParams,
    StrategyParams,
)
from .errors import ConfigError as ConfigError
from .errors import read_toml

DType = Literal["int16", "uint16", "int32", "uint32", "float32"]
WordOrder = Literal["big", "little"]
TableName = Literal["input", "holding"]
StrategyKind = Literal["hybrid", "fuzzy", "pid", "model"]  # the keys of control.strategy.OUTER_LOOPS (checked below)
ClockKind = Literal["realtime", "lockstep"]


class Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PlantInfo(Model):
    name: str = Field("pilot", min_length=1, description="plant name: log file prefix and log context")


class Device(Model):
    name: str = Field(min_length=1)
    host: str = "127.0.0.1"
    port: int = Field(502, ge=1, le=65535)
    unit_id: int = Field(1, ge=0, le=255)
    timeout_s: float = Field(0.25, gt=0, le=10, description="per-request timeout; no retries inside a scan")
    reconnect_min_s: float = Field(0.5, gt=0, description="first reconnect back-off")
    reconnect_max_s: float = Field(10.0, gt=0, description="longest reconnect back-off")
    max_gap: int = Field(0, ge=0, le=16, description="unmapped registers a coalesced read may bridge")


class Tag(Model):
    """One process value: where it lives, how it is encoded and how raw becomes engineering units."""

    name: str = Field(min_length=1)
    device: str
    table: TableName
    address: int = Field(ge=0, le=65535)
    type: DType = "float32"
    word_order: WordOrder = "big"
    scale: float = Field(
        1.0,
        description="engineering = raw × scale + offset (float32 too, when not 1 and 0: e.g. a valve output in % "
        "onto a flow command in ml/s)",
    )
    offset: float = 0.0
    units: str = ""
    valid_min: float | None = Field(None, description="below this the value has bad quality (out of range)")
    valid_max: float | None = None
    stale_scans: int = Field(0, ge=0, description="bad (stale) after this many scans of a bit-identical value; 0 off")

    @property
    def count(self) -> int:
        return 2 if self.type in ("int32", "uint32", "float32") else 1

    @field_validator("scale")
    @classmethod
    def _scale_nonzero(cls, v: float) -> float:
        if v == 0 or not math.isfinite(v):
            raise ValueError("scale must be finite and non-zero")
        return v

    @model_validator(mode="after")
    def _range(self) -> Tag:
        if self.valid_min is not None and self.valid_max is not None and self.valid_min >= self.valid_max:
            raise ValueError(f"valid_min {self.valid_min} must be below valid_max {self.valid_max}")
        if self.address + self.count > 65536:
            raise ValueError(f"a {self.type} at address {self.address} runs past the last register 65535")
        return self


class Bindings(Model):
    """Which tag plays which role in the strategy."""

    ph: str
    acid_flow: str
    base_flow: str
    acid_valve: str | None = Field(None, description="unbound: the acid output is computed but not written")
    base_valve: str
    acid_conductivity: str | None = None
    base_conductivity: str | None = None
    acid_valve_position: str | None = None
    base_valve_position: str | None = None

    def inputs(self) -> dict[str, str]:
        """The bound input roles and their tags, in ``INPUT_ROLES`` order (what the engine reads and records)."""
        return {r: tag for r in INPUT_ROLES if (tag := getattr(self, r)) is not None}

    def output_values(self, acid: float, base: float) -> dict[str, float]:
        """The valve outputs keyed by their bound tags (an unbound output is left out, so never written)."""
        out = {self.base_valve: base}
        if self.acid_valve is not None:
            out[self.acid_valve] = acid
        return out


# The file format spells the roles out (typed, documented keys); they must be exactly the controller's.
if set(Bindings.model_fields) != {*INPUT_ROLES, *OUTPUT_ROLES} or not all(
    Bindings.model_fields[r].is_required() for r in REQUIRED_ROLES
):  # pragma: no cover - a programming error, caught at import
    raise TypeError("phplc.config.Bindings is out of step with phplc.control.signals' role table")


class LockstepSettings(Model):
    """Lockstep: the scan advances the emulator through its step register (one period per scan)."""

    device: str = Field(description="the emulator device")
    step_tag: str = "step"
    step_dt_tag: str = "step_dt"
    set_step_dt: bool = Field(True, description="write our period into the emulator at start, then verify it")


class ScanSettings(Model):
    period_s: float = Field(0.1, ge=0.001, le=60, description="scan period")
    clock: ClockKind = "realtime"
    stats_interval_s: float = Field(10.0, gt=0, description="how often scan statistics are logged")
    lockstep: LockstepSettings | None = None

    @model_validator(mode="after")
    def _lockstep_needs_settings(self) -> ScanSettings:
        if self.clock == "lockstep" and self.lockstep is None:
            raise ValueError("clock = 'lockstep' needs a [scan.lockstep] section naming the emulator device")
        return self


class MembershipConfig(Model):
    name: str
    kind: Literal["triangle", "trapezoid"]
    params: list[float]


class FuzzyVariableConfig(Model):
    universe: tuple[float, float]
    sets: list[MembershipConfig] = Field(min_length=1)


def _variable_config(v: FuzzyVariable) -> FuzzyVariableConfig:
    return FuzzyVariableConfig(
        universe=v.universe,
        sets=[MembershipConfig(name=s.name, kind=s.kind, params=list(s.params)) for s in v.sets],
    )


class FuzzyConfig(Model):
    """Mamdani SISO on pH error; defaults are the paper's Tables 3–5."""

    input: FuzzyVariableConfig = Field(default_factory=lambda: _variable_config(PAPER_INPUT))
    output: FuzzyVariableConfig = Field(default_factory=lambda: _variable_config(PAPER_OUTPUT))
    rules: list[tuple[str, str]] = Field(default_factory=lambda: [(r.if_set, r.then_set) for r in PAPER_RULES])
    table_points: int = Field(2001, ge=11, le=200001, description="points of the precomputed lookup table")

    def to_params(self) -> FuzzyParams:
        return FuzzyParams(self.build(), self.table_points)

    def build(self) -> MamdaniSISO:
        def var(name: str, c: FuzzyVariableConfig) -> FuzzyVariable:
            sets = tuple(MembershipFunction(m.name, m.kind, tuple(m.params)) for m in c.sets)
            return FuzzyVariable(name, c.universe, sets)

        return MamdaniSISO(
            var("ph_error", self.input),
            var("output", self.output),
            tuple(FuzzyRule(a, b) for a, b in self.rules),
        )

    @model_validator(mode="after")
    def _valid(self) -> FuzzyConfig:
        try:
            self.build()
        except ValueError as exc:
            raise ValueError(f"fuzzy sets/rules: {exc}") from exc
        return self


class PidConfig(Model):
    """Parallel PID; defaults are the paper's Ziegler–Nichols flow-loop tuning (Ku 18, Pu 33 s)."""

    kp: float = Field(10.8, ge=0)
    ki: float = Field(0.65, ge=0, description="1/s")
    kd: float = Field(44.5, ge=0, description="s")
    derivative_filter_n: float = Field(10.0, gt=0, description="derivative filter: time constant Td/N")
    tracking_time_s: float | None = Field(None, gt=0, description="back-calculation Tt; default sqrt(Ti·Td)")
    setpoint_weight_p: float = Field(1.0, ge=0, le=1)
    setpoint_weight_d: float = Field(0.0, ge=0, le=1)
    out_min: float = 0.0
    out_max: float = 100.0
    rate_limit_per_s: float | None = Field(None, gt=0, description="output rate limit, units/s")

    def to_params(self) -> PidParams:
        return PidParams(**self.model_dump())

    @model_validator(mode="after")
    def _limits(self) -> PidConfig:
        if self.out_min >= self.out_max:
            raise ValueError(f"out_min {self.out_min} must be below out_max {self.out_max}")
        return self


class FlowLoopsConfig(Model):
    """The inner loops (CV200/FT200 acid, CV210/FT210 base); PV and SP in % of the flow range."""

    structure: InnerStructure = Field(
        "pid",
        description="pid: the paper's PID flow loops; trim: valves from the flow setpoints through the valve "
        "characteristic plus a slow integral flow trim; direct: the characteristic alone (phplc/control/inner.py)",
    )
    trim_ti_s: float = Field(
        300.0, gt=0, description="trim: integral time of the flow trim, s (slow, so meter noise stays out)"
    )
    trim_span_pct: float = Field(
        100.0,
        gt=0,
        le=100,
        description="trim: most the trim may add or take, % valve (the whole stroke: a hand-back from the safe "
        "positions must be representable, or it is not bumpless)",
    )
    valve_lead_s: float = Field(
        0.0,
        ge=0,
        description="trim: lead on the valve feedforward, s: the actuator's lag (autotune or a stroke test) to "
        "cancel it (0: none)",
    )
    valve_lead_lag_s: float = Field(5.0, gt=0, description="trim: the residual lag that keeps the lead quiet, s")
    trim_meter_lag_s: float = Field(
        0.0,
        ge=0,
        description="trim: compare each meter with its setpoint passed through this lag, s: the meter's damping plus "
        "the line's dead time, so the trim integrates what the valve characteristic gets wrong and not the "
        "transient of every move (0: with the setpoint itself)",
    )
    acid: PidConfig = PidConfig()
    base: PidConfig = PidConfig()
    acid_range: float = Field(1.0, gt=0, description="flow that is 100 % for the acid loop (tag units)")
    base_range: float = Field(1.0, gt=0, description="flow that is 100 % for the base loop (tag units)")

    def to_params(self) -> FlowLoopsParams:
        return FlowLoopsParams(**{**self.model_dump(), "acid": self.acid.to_params(), "base": self.base.to_params()})


class ValveCompensation(Model):
    """What the controller knows about one control valve: its play, its resolution and its actuator (see
    phplc/control/backlash.py and phplc/control/positioner.py)."""

    backlash_pct: float = Field(
        0.0,
        ge=0,
        lt=50,
        description="play between command and stem, % of stroke (0: no compensation); measure it by reversing a "
        "small step and noting how far the command must travel back before the flow moves",
    )
    min_reversal_pct: float = Field(
        0.0, ge=0, description="reversals of the command smaller than this are left to the play (anti-chatter)"
    )
    min_step_pct: float = Field(
        0.0,
        ge=0,
        description="the command is held until the loop's output has moved at least this far from what was last "
        "written (the valve's resolution: smaller moves do not move a stick-slip stem, they only wear the "
        "actuator); 0 and 100 % always pass",
    )
    small_reversal_pct: float = Field(
        0.0,
        ge=0,
        description="a reversal from this size up to min_reversal_pct is compensated once the command has stayed on "
        "its far side for small_reversal_s; smaller ones (the command's own noise) stay in the play",
    )
    small_reversal_s: float = Field(
        0.0,
        ge=0,
        description="how long a small reversal must last to be compensated, s (0: never): noise reverses a command "
        "for a scan or two, a correction for good",
    )
    spans_stroke: bool = Field(
        False,
        description="the command's 0–100 % spans the stem's travel plus the play (command 0 closes the valve, 100 "
        "opens it fully: rising, stem = (1 + b/100)·command − b; falling, (1 + b/100)·command), as the emulator's "
        "valves are built; the compensation then inverts that exactly (false: the play is centred on the command)",
    )
    servo_s: float = Field(
        0.0,
        ge=0,
        description="stem servo (phplc/control/positioner.py): move the stem to the wanted position as a "
        "first-order response of this time constant, s, from the stem position readback (0: off); needs "
        "actuator_open_s",
    )
    servo_deadband_pct: float = Field(
        0.0,
        ge=0,
        description="stem errors up to this, % of stroke, are left to the compensation alone (the servo's gain would "
        "only cycle the stem across the play)",
    )
    actuator_open_s: float = Field(
        0.0, ge=0, description="the actuator's first-order lag opening, s (a step test on the stem readback)"
    )
    actuator_close_s: float | None = Field(None, gt=0, description="and closing, s (None: the same as opening)")

    @model_validator(mode="after")
    def _servo_needs_lags(self) -> ValveCompensation:
        if self.servo_s > 0.0 and self.actuator_open_s <= 0.0:
            raise ValueError("servo_s needs actuator_open_s (the actuator's lag the servo cancels)")
        return self

    def to_params(self) -> ValveCompensationParams:
        close_s = self.actuator_open_s if self.actuator_close_s is None else self.actuator_close_s
        return ValveCompensationParams(**{**self.model_dump(), "actuator_close_s": close_s})


class ValvesConfig(Model):
    """CV200 (acid) and CV210 (base): backlash compensation applied to every strategy's valve commands."""

    acid: ValveCompensation = ValveCompensation()
    base: ValveCompensation = ValveCompensation()

    def to_params(self) -> ValvesParams:
        return ValvesParams(self.acid.to_params(), self.base.to_params())


class HybridConfig(Model):
    """How pH error becomes the base share of the total flow (see docs/strategy.md)."""

    total_flow: float = Field(0.75, gt=0, description="acid + base flow setpoint sum (tag units, e.g. L/min)")
    initial_base_share: float = Field(
        2 / 3,
        gt=0,
        lt=1,
        description="base share at start and without feedforward: stoichiometric for C1 = C2",
    )
    share_min: float = Field(0.05, ge=0, lt=1)
    share_max: float = Field(0.95, gt=0, le=1)
    excess_per_share: float = Field(
        0.156,
        gt=0,
        description="mol/L of excess base in the feed mix per unit of base share: C2 + 2·C1 (0.156 for 0.052 M)",
    )
    acid_feed_mol_l: float = Field(
        0.052,
        ge=0,
        description="H2SO4 feed concentration C1 for the characterizer's bisulfate term (0: strong acid–base "
        "characterizer); with feedforward on, the conductivity estimate replaces it",
    )
    base_carbonate_per_naoh: float = Field(
        0.0,
        ge=0,
        le=0.5,
        description="the controller's estimate of the CO2 the NaOH feed carries, mol per mol NaOH (a lab titration "
        "of the feed); the characterizer then includes the carbonate buffer (0: none)",
    )
    sulfate_k1: float = Field(1e3, gt=0, description="first dissociation constant of H2SO4 (paper §4)")
    sulfate_k2: float = Field(0.012, gt=0, description="second dissociation constant of H2SO4 (paper §4)")
    proportional_gain: float = Field(
        4.0, ge=0, description="characterized proportional path: loop gain on the excess-base error (0: off)"
    )
    trim_rate: float = Field(
        0.05, ge=0, description="fuzzy velocity trim: pH/s of correction demanded at a fuzzy output of 100"
    )
    trim_fast_rate: float | None = Field(
        None,
        ge=0,
        description="the trim's rate on a load change: while |pH error| is beyond trim_fast_error, once it has "
        "stayed inside for trim_arm_s since the last setpoint change (None: trim_rate everywhere); near the "
        "setpoint a fast integral would only integrate noise, and on an approach it would overshoot",
    )
    trim_fast_error: float = Field(0.2, gt=0, description="pH error beyond which trim_fast_rate applies")
    trim_band: float = Field(
        1.0,
        gt=0,
        description="the trim is armed once |pH error| has come inside this band (Table 3's mid sets, −1…1) after "
        "start-up or a setpoint change; before that the characterized path alone acts, so an approach does not wind "
        "the trim up, and once armed it integrates everywhere, so a load change is removed",
    )
    trim_slope_ph: float | None = Field(
        7.0,
        ge=0,
        le=14,
        description="at setpoints where the titration curve is flatter than at this pH the trim's gain is scaled "
        "down by the ratio of the slopes (None: never): there pH says little about the share, and a bias learned at "
        "full speed is too coarse by orders of magnitude for neutral, where it is carried after a setpoint change; "
        "near this pH the trim keeps its full speed, so a load change is still removed from far off",
    )
    trim_arm_s: float = Field(
        0.0,
        ge=0,
        description="the trim is armed once the error has stayed inside trim_band this long (0: at once): an "
        "excursion that passes through the band does not arm it on the way",
    )
    bumpless_start: bool = Field(
        False,
        description="start from the plant as it is: valves at their stem readbacks, the share at the measured one "
        "(false: from initial_base_share, the behaviour of logs recorded before this option)",
    )
    wild_acid: bool = Field(
        False,
        description="the acid stream is a disturbance, not a manipulated input (no acid output written: the "
        "Henson–Seborg benchmark): the acid flow setpoint is the measured acid flow and the base flow setpoint "
        "share/(1 − share) times it (ratio control), and only the base flow is checked against its setpoint",
    )
    trim_hold_flow_error: float = Field(
        0.05,
        gt=0,
        description="hold the trim while a flow misses its setpoint by more than this share of its range "
        "(the cascade's reset windup protection; hybrid and pid only)",
    )
    valve_open_acid_pct_per_flow: float = Field(
        100.0, gt=0, description="fuzzy strategy: valve % per unit acid flow (nominal valve characteristic)"
    )
    valve_open_base_pct_per_flow: float = Field(100.0, gt=0, description="fuzzy strategy: same for base")

    def to_params(self) -> HybridParams:
        return HybridParams(**self.model_dump())

    @model_validator(mode="after")
    def _shares(self) -> HybridConfig:
        if not self.share_min < self.initial_base_share < self.share_max:
            raise ValueError("need share_min < initial_base_share < share_max")
        return self


class ConductivityCell(Model):
    """Conductivity → concentration calibration: Kohlrausch's law κ = c·(Λ0 − K·√c), κ in mS/cm, c in mol/L."""

    lambda0: float = Field(gt=0, description="limiting molar conductivity, S·cm²/mol (= mS/cm per mol/L)")
    kohlrausch_k: float = Field(0.0, ge=0, description="Kohlrausch coefficient, S·cm²/mol per sqrt(mol/L)")

    def to_params(self) -> ConductivityCellParams:
        return ConductivityCellParams(**self.model_dump())


class FeedforwardConfig(Model):
    """Preset the base share at the stoichiometric ratio from measured feed concentrations; fuzzy trims it."""

    enabled: bool = False
    # Defaults: limiting molar conductivities of 2 H+ + SO4²⁻ and Na+ + OH⁻ at 25 °C, Kohlrausch coefficients from
    # the Debye–Hückel–Onsager limiting law; calibrate against the real cells' readings of known standards.
    acid_cell: ConductivityCell = ConductivityCell(lambda0=859.6, kohlrausch_k=448.7)
    base_cell: ConductivityCell = ConductivityCell(lambda0=248.7, kohlrausch_k=117.2)
    filter_s: float = Field(
        20.0, gt=0, description="low-pass time constant of the concentration estimates (filters the cells' noise)"
    )
    step_threshold: float = Field(
        0.0,
        ge=0,
        lt=1,
        description="a change of a filtered estimate by more than this fraction of the held one is a new batch: the "
        "held estimate the share is computed from jumps to it; smaller changes are followed through settle_s "
        "(0: the share from the filtered estimates)",
    )
    settle_s: float = Field(
        20.0, gt=0, description="time constant the held estimates follow changes below step_threshold with, s"
    )
    lead_s: float = Field(
        0.0,
        ge=0,
        description="dynamic compensation: lead on the feedforward share, s: the conductivity cells' damping, to "
        "cancel it (0: a static feedforward)",
    )
    lag_s: float = Field(1.0, gt=0, description="dynamic compensation: the residual lag that keeps the lead quiet, s")

    def to_params(self) -> FeedforwardParams:
        return FeedforwardParams(
            self.enabled,
            self.acid_cell.to_params(),
            self.base_cell.to_params(),
            self.filter_s,
            self.step_threshold,
            self.settle_s,
            self.lead_s,
            self.lag_s,
        )


class PhPidConfig(PidConfig):
    """The `pid` strategy's single pH PID: its output is the base share (0–1)."""

    kp: float = Field(0.002, ge=0)
    ki: float = Field(0.0001, ge=0)
    kd: float = Field(0.0, ge=0)
    out_min: float = 0.05
    out_max: float = 0.95


class ModelConfig(Model):
    """The ``model`` strategy (phplc/control/invariant.py): what it knows of the tank, and its three time constants.

    The feeds are the hybrid section's (``acid_feed_mol_l``, ``excess_per_share``, ``base_carbonate_per_naoh``, or
    the conductivity estimates with feedforward on), so one config describes the plant once for every kind.
    """

    tank_volume: float = Field(2.5, gt=0, description="liquid volume of the mixer, in the flow tags' volume unit")
    flow_time_unit_s: float = Field(
        60.0, gt=0, description="seconds per the flow tags' time unit (60 for L/min, 1 for ml/s)"
    )
    electrode_tau_s: float = Field(5.0, gt=0, description="pH electrode and transmitter lag, s (its data sheet)")
    observer_time_s: float = Field(
        10.0, gt=0, description="the observer pulls its tank estimate onto the measured pH within this, s"
    )
    disturbance_time_s: float = Field(
        50.0,
        gt=0,
        description="and learns a steady disturbance (a feed off its estimate, an unknown buffer) within this, s: "
        "the strategy's integral action",
    )
    closed_loop_time_s: float = Field(
        20.0,
        gt=0,
        description="the law's time constant for the tank's excess base, s: above the flow loops' and valves' lag",
    )

    def to_params(self) -> ModelParams:
        return ModelParams(**self.model_dump())


class BufferEstimationConfig(Model):
    """Online estimate of the base feed's CO2 per NaOH from two settled operating points (phplc/control/buffer.py):
    it replaces ``strategy.hybrid.base_carbonate_per_naoh`` in the characterizer once it has one."""

    enabled: bool = False
    band_ph: float = Field(0.2, gt=0, description="a point counts while the pH is within this of the setpoint")
    settle_s: float = Field(60.0, ge=0, description="after it has stayed there this long, s")
    window_s: float = Field(120.0, gt=0, description="averaged over this, s (the flow meters' noise)")
    min_sensitivity: float = Field(
        0.2,
        gt=0,
        description="the least difference in the carbonate's protons per mol between the two points (7 → 10: "
        "0.49; 7 → 8.5: 0.17): closer points cannot tell the buffer from the meters' noise",
    )
    low: float = Field(0.25, ge=0, description="the estimate is kept within [low, high] × the configured belief")
    high: float = Field(4.0, gt=0)

    def to_params(self) -> BufferEstimationParams:
        return BufferEstimationParams(**self.model_dump())

    @model_validator(mode="after")
    def _limits(self) -> BufferEstimationConfig:
        if not self.low <= 1.0 <= self.high:
            raise ValueError("need low <= 1 <= high")
        return self


class StrategyConfig(Model):
    kind: StrategyKind = "hybrid"
    hybrid: HybridConfig = HybridConfig()
    ph_pid: PhPidConfig = PhPidConfig()
    feedforward: FeedforwardConfig = FeedforwardConfig()
    model: ModelConfig = ModelConfig()
    buffer_estimation: BufferEstimationConfig = BufferEstimationConfig()


if set(get_args(StrategyKind)) != set(OUTER_LOOPS):  # pragma: no cover - a programming error, caught at import
    raise TypeError("phplc.config.StrategyKind is out of step with phplc.control.strategy.OUTER_LOOPS")


class SetpointStep(Model):
    at_s: float = Field(ge=0)
    ph: float


class SquareWave(Model):
    low: float
    high: float
    period_s: float = Field(gt=0)
    start_s: float = Field(0.0, ge=0)


class SetpointConfig(Model):
    value: float = 7.0
    min: float = Field(2.0, ge=0, le=14)
    max: float = Field(12.0, ge=0, le=14)
    rate_limit_per_s: float | None = Field(None, gt=0, description="pH units per second; None: steps")
    schedule: list[SetpointStep] = Field(default_factory=list, description="(time, pH) steps from start")
    square: SquareWave | None = None

    def to_params(self) -> SetpointParams:
        square = None if self.square is None else SquareWaveParams(**self.square.model_dump())
        return SetpointParams(
            value=self.value,
            min=self.min,
            max=self.max,
            rate_limit_per_s=self.rate_limit_per_s,
            schedule=tuple(SetpointStepParams(s.at_s, s.ph) for s in self.schedule),
            square=square,
        )

    @model_validator(mode="after")
    def _limits(self) -> SetpointConfig:
        if self.min >= self.max:
            raise ValueError(f"min {self.min} must be below max {self.max}")
        if not math.isfinite(self.value):  # a NaN setpoint would reach the fuzzy block and stop the scan
            raise ValueError(f"value must be finite, got {self.value}")
        return self


class SafetyConfig(Model):
    comm_loss_scans: int = Field(5, ge=1, description="consecutive bad scans before FAILSAFE")
    recover_scans: int = Field(10, ge=1, description="consecutive good scans before returning to AUTO")
    safe_acid_valve: float = Field(0.0, ge=0, le=100, description="% valve in FAILSAFE")
    safe_base_valve: float = Field(0.0, ge=0, le=100)
    ph_high_alarm: float = Field(9.0, ge=0, le=14)
    ph_low_alarm: float = Field(5.0, ge=0, le=14)
    alarm_deadband: float = Field(0.2, ge=0, le=2)
    valve_discrepancy_pct: float = Field(10.0, gt=0, description="command vs position feedback alarm threshold")
    valve_discrepancy_s: float = Field(
        120.0, gt=0, description="... sustained this long (longer than a full stroke of the slowest valve)"
    )

    def to_params(self) -> SafetyParams:
        return SafetyParams(**self.model_dump())

    @model_validator(mode="after")
    def _alarms(self) -> SafetyConfig:
        if self.ph_low_alarm >= self.ph_high_alarm:
            raise ValueError(f"ph_low_alarm {self.ph_low_alarm} must be below ph_high_alarm {self.ph_high_alarm}")
        return self


class RecordConfig(Model):
    directory: str = "logs"
    enabled: bool = True
    required: bool = Field(
        False,
        description="refuse to start when the first log file cannot be written (full or read-only disk); false: "
        "start without a log, alarmed. A failure during a run never stops control: it raises recording_failed",
    )
    flush_interval_s: float = Field(1.0, gt=0, le=60)
    rotate_mb: float = Field(256.0, gt=0)
    rotate_hours: float = Field(1.0, gt=0)


class LoggingConfig(Model):
    level: Literal["debug", "info", "warning", "error"] = "info"


class OperatorConfig(Model):
    """The operator interface: a Modbus TCP server for an HMI (status; setpoint, mode, manual valves). Off by default.

    It binds loopback unless told otherwise: anyone who can reach it can move the valves in MANUAL.
    """

    enabled: bool = False
    host: str = Field("127.0.0.1", description="bind address (loopback unless an HMI on another host needs it)")
    port: int = Field(5021, ge=0, le=65535, description="TCP port (0: any free port)")
    unit_id: int = Field(1, ge=0, le=255, description="Modbus unit id answered (0: any)")


class MetricsConfig(Model):
    """Prometheus metrics over HTTP (``/metrics``). Off by default."""

    enabled: bool = False
    host: str = Field("127.0.0.1", description="bind address")
    port: int = Field(9712, ge=0, le=65535, description="TCP port (0: any free port)")


class Config(Model):
    plant: PlantInfo = PlantInfo()
    devices: Annotated[list[Device], Field(min_length=1)]
    tags: Annotated[list[Tag], Field(min_length=1)]
    bindings: Bindings
    scan: ScanSettings = ScanSettings()
    strategy: StrategyConfig = StrategyConfig()
    fuzzy: FuzzyConfig = FuzzyConfig()
    flow_loops: FlowLoopsConfig = FlowLoopsConfig()
    valves: ValvesConfig = ValvesConfig()
    setpoint: SetpointConfig = SetpointConfig()
    safety: SafetyConfig = SafetyConfig()
    record: RecordConfig = RecordConfig()
    logging: LoggingConfig = LoggingConfig()
    operator: OperatorConfig = OperatorConfig()
    metrics: MetricsConfig = MetricsConfig()

    @model_validator(mode="after")
    def _cross_checks(self) -> Config:
        problems: list[str] = []
        op, me = self.operator, self.metrics
        if op.enabled and me.enabled and op.port == me.port != 0 and op.host == me.host:
            problems.append(f"metrics.port: {me.port} is also the operator interface's port")
        devices = [d.name for d in self.devices]
        if len(set(devices)) != len(devices):
            problems.append("devices: duplicate device names")
        names = [t.name for t in self.tags]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            problems.append(f"tags: duplicate tag names {dup}")
        for i, tag in enumerate(self.tags):
            if tag.device not in devices:
                problems.append(f"tags.{i}.device: unknown device {tag.device!r} (known: {devices})")
        problems += _overlaps(self.tags)
        by_name = {t.name: t for t in self.tags}
        for role in (*INPUT_ROLES, *OUTPUT_ROLES):
            tag_name = getattr(self.bindings, role)
            if tag_name is None:
                continue
            if tag_name not in by_name:
                problems.append(f"bindings.{role}: unknown tag {tag_name!r}")
            elif role in OUTPUT_ROLES and by_name[tag_name].table != "holding":
                problems.append(f"bindings.{role}: tag {tag_name!r} is in the input table; outputs need holding")
        if self.strategy.feedforward.enabled and (
            self.bindings.acid_conductivity is None or self.bindings.base_conductivity is None
        ):
            problems.append("strategy.feedforward.enabled: needs bindings.acid_conductivity and base_conductivity")
        ls = self.scan.lockstep
        if ls is not None:
            if ls.device not in devices:
                problems.append(f"scan.lockstep.device: unknown device {ls.device!r}")
            for key in ("step_tag", "step_dt_tag"):
                tname = getattr(ls, key)
                if tname not in by_name:
                    problems.append(f"scan.lockstep.{key}: unknown tag {tname!r}")
                elif by_name[tname].table != "holding" or by_name[tname].device != ls.device:
                    problems.append(f"scan.lockstep.{key}: {tname!r} must be a holding register on {ls.device!r}")
        sp = self.setpoint
        for i, step in enumerate(sp.schedule):
            if not sp.min <= step.ph <= sp.max:
                problems.append(f"setpoint.schedule.{i}.ph: {step.ph} outside setpoint limits {sp.min}–{sp.max}")
        if sp.square is not None:
            for key in ("low", "high"):
                v = getattr(sp.square, key)
                if not sp.min <= v <= sp.max:
                    problems.append(f"setpoint.square.{key}: {v} outside setpoint limits {sp.min}–{sp.max}")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def strategy_params(self) -> StrategyParams:
        """What ``control.strategy.Strategy`` is built from: the strategy section and the blocks it wires."""
        st = self.strategy
        return StrategyParams(
            kind=st.kind,
            hybrid=st.hybrid.to_params(),
            ph_pid=st.ph_pid.to_params(),
            feedforward=st.feedforward.to_params(),
            fuzzy=self.fuzzy.to_params(),
            flow_loops=self.flow_loops.to_params(),
            valves=self.valves.to_params(),
            model=st.model.to_params(),
            buffer=st.buffer_estimation.to_params(),
        )

    def tag(self, name: str) -> Tag:
        for t in self.tags:
            if t.name == name:
                return t
        raise KeyError(name)

    def device(self, name: str) -> Device:
        for d in self.devices:
            if d.name == name:
                return d
        raise KeyError(name)

    def canonical_json(self) -> str:
        """The effective config as canonical JSON: recorded in logs and hashed."""
        return json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))

    def sha256(self) -> str:
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()


def _overlaps(tags: list[Tag]) -> list[str]:
    owner: dict[tuple[str, str, int], str] = {}
    problems = []
    for i, tag in enumerate(tags):
        for a in range(tag.address, tag.address + tag.count):
            key = (tag.device, tag.table, a)
            if key in owner:
                problems.append(
                    f"tags.{i}.address: {tag.name!r} overlaps {owner[key]!r} at {tag.device}/{tag.table}/{a}"
                )
                break
            owner[key] = tag.name
    return problems


def _format(exc: ValidationError) -> list[str]:
    out = []
    for err in exc.errors():
        path = ".".join(str(p) for p in err["loc"])
        msg = str(err["msg"]).removeprefix("Value error, ")
        if not path:  # model-level cross checks: one line per problem, each carrying its own path
            out += [m.strip() for m in msg.split("; ")]
        else:
            out.append(f"{path}: {msg}")
    return out


def merge_patch(into: dict[str, Any], patch: Mapping[str, Any]) -> dict[str, Any]:
    """Apply ``patch`` to config data in place: its tables merge into ``into``'s tables, its other values replace.

    How experiments, tests and studies derive a config from a shipped one; returns ``into``."""
    for k, v in patch.items():
        if isinstance(v, Mapping) and isinstance(into.get(k), dict):
            merge_patch(into[k], v)
        else:
            into[k] = v
    return into


def parse_config(data: dict[str, Any], source: str = "<config>") -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(source, _format(exc)) from exc


def load_config(path: Path | str) -> Config:
    path = Path(path)
    return parse_config(read_toml(path), str(path))
