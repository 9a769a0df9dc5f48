"""The strategy's sections of phplc's config file: ``[strategy]`` (the kind, and its ``hybrid``, ``ph_pid``,
``feedforward``, ``model``, ``buffer_estimation`` and ``characterizer`` tables),
``[fuzzy]``, ``[flow_loops]`` and ``[valves]``.

Every block the strategy wires, each section with its keys, defaults, bounds and cross-checks, and the parameter
object it builds for its block (``to_params``). ``phplc.config.Config`` holds them beside the controller's own
sections (devices, tags, bindings, scan, setpoint, safety, recording, the interfaces); ``Model`` is the base of
every section of both modules.
"""

from __future__ import annotations

import math
from itertools import pairwise
from pathlib import Path
from typing import Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, model_validator

from .adapt_config import AdaptConfig
from .control.backlash import ValveCompensationParams, ValvesParams
from .control.buffer import BufferEstimationParams
from .control.curve import TitrationCurve, titration_curve
from .control.feedforward import ConductivityCellParams, FeedforwardParams, FeedforwardReference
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
from .control.outer import OUTER_LOOPS, HybridParams
from .control.pid import PidParams

StrategyKind = Literal["hybrid", "fuzzy", "pid", "model"]  # the keys of control.outer.OUTER_LOOPS (checked below)


class Model(BaseModel):
    """The base of every config section: unknown keys are errors, and a loaded config is frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True)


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
    anti_windup: Literal["back_calculation", "reset_feedback"] = Field(
        "back_calculation",
        description="while the output is limited: back_calculation pulls the integral until the output is at the "
        "limit (time tracking_time_s); reset_feedback lets it follow the limited output (time Ti), so a large P "
        "does not wind it the other way (phplc/control/pid.py)",
    )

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
    reference_share: float | None = Field(
        None,
        gt=0,
        lt=1,
        description="the share the plant needs at the setpoint while the cells read reference_acid_mol_l and "
        "reference_base_mol_l (a lab curve's, at commissioning): the share then follows the cells as the base/acid "
        "ratio does for any acid, s/(1 − s) ∝ c1/c2; None: H2SO4's stoichiometry 2·c1/(2·c1 + c2)",
    )
    reference_acid_mol_l: float | None = Field(None, gt=0, description="the acid cell's estimate at the reference")
    reference_base_mol_l: float | None = Field(None, gt=0, description="the base cell's estimate at the reference")

    @model_validator(mode="after")
    def _reference_complete(self) -> FeedforwardConfig:
        refs = (self.reference_share, self.reference_acid_mol_l, self.reference_base_mol_l)
        if None in refs and any(r is not None for r in refs):
            raise ValueError("reference_share, reference_acid_mol_l and reference_base_mol_l go together")
        return self

    def to_params(self) -> FeedforwardParams:
        ref = None
        if self.reference_share is not None and self.reference_acid_mol_l and self.reference_base_mol_l:
            ref = FeedforwardReference(self.reference_share, self.reference_acid_mol_l, self.reference_base_mol_l)
        return FeedforwardParams(
            self.enabled,
            self.acid_cell.to_params(),
            self.base_cell.to_params(),
            self.filter_s,
            self.step_threshold,
            self.settle_s,
            self.lead_s,
            self.lag_s,
            ref,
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


MIN_CURVE_POINTS = 10
"""Fewer lab points cannot place the jump and both flanks of a pH curve (the interpolation is only as good)."""

CURVE_HEADER = ("base_ml", "ph")


def read_titration_csv(path: Path) -> tuple[list[tuple[float, float]], list[str]]:
    """A lab titration CSV's (base_ml, pH) points and its problems, each ``FILE:LINE: reason``.

    The format: lines starting with ``#`` (and blank ones) are comments, then the header ``base_ml,ph``, then one
    point a line. base_ml must rise strictly (one addition after another) and so must the pH: a repeated reading is
    a flat stretch with no unique share for the controller to invert to (average the readings, or drop one).
    """
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        return [], [f"{path}: cannot read: {exc.strerror or exc}"]
    points: list[tuple[float, float]] = []
    problems: list[str] = []
    header = False
    last = (math.nan, math.nan, 0)  # the last good point's base_ml, pH and line
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f.strip() for f in line.split(",")]
        where = f"{path}:{no}"
        if not header:
            header = True
            if tuple(f.lower() for f in fields) != CURVE_HEADER:
                problems.append(f"{where}: the header must be 'base_ml,ph', got {line!r}")
            continue
        if len(fields) != 2:
            problems.append(f"{where}: need two numbers base_ml,ph, got {line!r}")
            continue
        try:
            ml, ph = float(fields[0]), float(fields[1])
        except ValueError:
            problems.append(f"{where}: not a number in {line!r}")
            continue
        if not (math.isfinite(ml) and ml >= 0.0):
            problems.append(f"{where}: base_ml must be a finite volume >= 0, got {fields[0]}")
            continue
        if not (math.isfinite(ph) and 0.0 <= ph <= 14.0):
            problems.append(f"{where}: pH must be within 0–14, got {fields[1]}")
            continue
        if points and ml <= last[0]:
            problems.append(f"{where}: base_ml {ml:g} does not rise above {last[0]:g} of line {last[2]}")
        elif points and ph <= last[1]:
            problems.append(
                f"{where}: pH {ph:g} does not rise above {last[1]:g} of line {last[2]} (pH must rise strictly with "
                "base_ml: a flat stretch has no unique share)"
            )
        else:
            points.append((ml, ph))
            last = (ml, ph, no)
    if not header:
        problems.append(f"{path}: no header 'base_ml,ph' and no points")
    elif not problems and len(points) < MIN_CURVE_POINTS:
        problems.append(f"{path}: {len(points)} points; a curve needs at least {MIN_CURVE_POINTS}")
    return points, problems


class CharacterizerConfig(Model):
    """The characterizer from a lab titration curve (phplc/control/curve.py) in place of the sulfate–carbonate
    formula (docs/strategy.md, "The characterizer from a lab curve"); without ``titration``, the formula."""

    titration: str | None = Field(
        None,
        description="CSV of the lab titration (header base_ml,ph; # comments), relative to the config file's "
        "directory: a sample of the effluent (the acid feed) titrated with the plant's base reagent",
    )
    sample_ml: float | None = Field(None, gt=0, description="the sample's volume the curve was taken on, ml")
    points: list[tuple[float, float]] | None = Field(
        None,
        description="the curve's (base_ml, pH) points as read from titration (filled on loading, so a recorded "
        "config carries its curve and re-runs without the file)",
    )
    adapt: AdaptConfig = AdaptConfig()

    @model_validator(mode="before")
    @classmethod
    def _read(cls, data: Any, info: ValidationInfo) -> Any:
        """Read the file into ``points`` (unless a recorded config already carries them)."""
        if not isinstance(data, dict) or data.get("titration") is None or data.get("points") is not None:
            return data
        if not isinstance(data["titration"], str):
            return data  # the field's own type error
        base = (info.context or {}).get("config_dir")
        path = Path(data["titration"])
        if base is not None and not path.is_absolute():
            path = Path(base) / path
        points, problems = read_titration_csv(path)
        if problems:
            raise ValueError("\n".join(f".titration: {p}" for p in problems))
        return {**data, "points": points}

    @model_validator(mode="after")
    def _valid(self) -> CharacterizerConfig:
        if self.titration is None and self.points is None:
            if self.adapt.enabled:
                raise ValueError(".adapt.enabled: needs a titration curve to correct")
            return self
        problems = []
        if self.sample_ml is None:
            problems.append(".sample_ml: required with a titration curve (the sample volume it was taken on, ml)")
        pts = self.points or []
        if len(pts) < MIN_CURVE_POINTS:
            problems.append(f".points: {len(pts)} points; a curve needs at least {MIN_CURVE_POINTS}")
        for i, (a, b) in enumerate(pairwise(pts), start=1):
            if not (b[0] > a[0] and b[1] > a[1]):
                problems.append(f".points.{i}: base_ml and pH must both rise strictly, {a} then {b}")
        if problems:
            raise ValueError("\n".join(problems))
        return self

    def to_params(self) -> TitrationCurve | None:
        """The curve on the base-share axis, base_ml / (sample_ml + base_ml); None: the formula characterizer."""
        if self.points is None or self.sample_ml is None:
            return None
        v = self.sample_ml
        return titration_curve([ml / (v + ml) for ml, _ in self.points], [ph for _, ph in self.points])

    def setpoint_problems(self, low: float, high: float) -> list[str]:
        """The setpoint limits ``low``–``high`` outside the curve's pH: the controller would work off the lab data."""
        if not self.points:
            return []
        lo, hi = self.points[0][1], self.points[-1][1]
        if lo <= low and high <= hi:
            return []
        return [
            f"strategy.characterizer.titration: {self.titration or 'points'}: the curve's pH {lo:g}–{hi:g} does not "
            f"cover the setpoint limits setpoint.min–max {low:g}–{high:g} (titrate further, or narrow the limits)"
        ]


class StrategyConfig(Model):
    kind: StrategyKind = "hybrid"
    hybrid: HybridConfig = HybridConfig()
    ph_pid: PhPidConfig = PhPidConfig()
    feedforward: FeedforwardConfig = FeedforwardConfig()
    model: ModelConfig = ModelConfig()
    buffer_estimation: BufferEstimationConfig = BufferEstimationConfig()
    characterizer: CharacterizerConfig = CharacterizerConfig()

    @model_validator(mode="after")
    def _curve_excludes_buffer(self) -> StrategyConfig:
        # The online estimate learns the CO2 figure of the formula's carbonate term; a lab curve already holds the
        # effluent's and the reagent's buffers, and has no such figure to correct.
        if self.characterizer.points is not None and self.buffer_estimation.enabled:
            raise ValueError(
                ".buffer_estimation.enabled: not with strategy.characterizer.titration (the lab curve already "
                "holds the buffer the estimate would learn)"
            )
        if self.characterizer.adapt.enabled and self.kind == "pid":
            raise ValueError(".characterizer.adapt.enabled: the pid kind has no characterizer to adapt")
        return self


if set(get_args(StrategyKind)) != set(OUTER_LOOPS):  # pragma: no cover - a programming error, caught at import
    raise TypeError("phplc.strategy_config.StrategyKind is out of step with phplc.control.outer.OUTER_LOOPS")
