"""The pH-neutralization pilot plant of Naseer & Khan (§3–5) as a deterministic, steppable model.

Mixer VE220 is a CSTR described by two reaction invariants (eqs. 1–2), α = total sulfate and β = [Na+]:

    V·dα/dt = F1·C1 − (F1 + F2)·α,    V·dβ/dt = F2·C2 − (F1 + F2)·β,

integrated in closed form over each sub-step (flows held): x(t + h) = x∞ + (x − x∞)·exp(−F·h/V) with
α∞ = F1·C1/F, β∞ = F2·C2/F, F = F1 + F2 (F = 0 leaves the tank unchanged). pH follows from α, β (eq. 10, via
``plant_emulator.chemistry``).

Each feed line (acid: P200, CV200, FT200; base: P210, CV210, FT210) is, in signal order: valve command (0–100
%) → backlash (dead band) → stick-slip (resolution) → actuator first-order lag, slower opening than closing, with
a stroke-rate limit → stem position (the position feedback) → inherent characteristic → flow = pump capacity ×
characteristic × pump running → dead time → flow transmitter (first-order lag + noise, damped or white) →
measured flow (``feedline.FeedLine``, its valve ``valves.Valve``). The delivered flow after the dead time is
what enters the tank. All lags are updated exactly for inputs held over a sub-step.

Randomness: one ``numpy.random.Generator(PCG64(seed))`` per plant, drawn once per ``step`` in a fixed block
(see ``Plant.step``), so one seed and one command sequence reproduce a run bit for bit.

One model, the pilot plant (tank, two feed lines, instruments, faults applied), whose parts share the
integration step: here the tank and the plant that steps them; the feed lines, the valves and the valve
characteristic are modules of their own (``feedline``, ``valves``, ``characteristic``), the chemistry its own package.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np

from ..chemistry.acidbase import AcidBase
from ..chemistry.conductivity import recipe_conductivity_mscm
from .faults import (
    LINES,
    SENSORS,
    SPIKE_RATE_PER_S,
    ClearFaultsEvent,
    FaultState,
    FeedConcentrationEvent,
    FeedStepPercentEvent,
    FlowEvent,
    PumpDriftEvent,
    PumpTripEvent,
    Scenario,
    ScenarioEvent,
    SensorFault,
    SensorFaultEvent,
    SensorFaultState,
    SupplyHeadDriftEvent,
    ValveStuckEvent,
    apply_sensor_fault,
    check_feed_concentration,
    check_sensor,
)
from .feedline import FeedLine
from .instruments import (
    LIMITING_MOLAR_CONDUCTIVITY,
    TransmitterRange,
    lag_step_ramp,
)
from .params import PlantParams, initial_tank_state

__all__ = [
    "Line",
    "Plant",
    "PlantSnapshot",
    "mix_state",
    "mix_step",
]

Line = Literal["acid", "base"]

_SECONDS_PER_MINUTE: Final = 60.0


def mix_step(
    alpha: float, beta: float, f1_lpm: float, f2_lpm: float, c1: float, c2: float, volume_l: float, h_s: float
) -> tuple[float, float]:
    """Exact solution of eqs. 1–2 over ``h_s`` seconds with the flows held: (α, β) at the end.

    The paper's two invariants; `mix_state` is the same for any number of them.
    """
    a, b = mix_state((alpha, beta), f1_lpm, f2_lpm, (c1, 0.0), (0.0, c2), volume_l, h_s)
    return a, b


def mix_state(
    state: tuple[float, ...],
    f1_lpm: float,
    f2_lpm: float,
    feed1: tuple[float, ...],
    feed2: tuple[float, ...],
    volume_l: float,
    h_s: float,
) -> tuple[float, ...]:
    """Exact CSTR mixing of reaction invariants over ``h_s`` seconds with the flows held.

    x(t + h) = x∞ + (x − x∞)·exp(−F·h/V), x∞ = (F1·x1 + F2·x2)/F, F = F1 + F2 (flows in L/min, so the rate is
    F/(60·V) per second): eqs. 1–2 of the paper for each invariant. No flow leaves the tank as it is. Exact
    for any h, so a step's length is free.
    """
    f = f1_lpm + f2_lpm
    if f <= 0.0:
        return state
    decay = math.exp(-f * h_s / (volume_l * _SECONDS_PER_MINUTE))
    w1 = f1_lpm / f
    w2 = f2_lpm / f
    out = []
    for x, a, b in zip(state, feed1, feed2, strict=True):
        x_inf = w1 * a + w2 * b
        out.append(x_inf + (x - x_inf) * decay)
    return tuple(out)


def _finite_rate(percent_per_hour: float) -> float:
    r = float(percent_per_hour)
    if not math.isfinite(r):
        raise ValueError(f"drift rate must be finite, got {percent_per_hour!r}")
    return r


@dataclass(frozen=True, slots=True)
class PlantSnapshot:
    """What the instruments show after the last step, plus true values for diagnostics (never for control)."""

    time_s: float
    ph: float
    acid_flow_lpm: float
    base_flow_lpm: float
    acid_conductivity_mscm: float
    base_conductivity_mscm: float
    acid_valve_position_pct: float
    base_valve_position_pct: float
    acid_pump_running: bool
    base_pump_running: bool
    fault_bits: int
    true_ph: float
    alpha: float  # total sulfate (0 without it): the paper's α
    beta: float  # strong base excess −wa: the paper's β = [Na⁺] when the only strong ion is Na⁺
    invariants: tuple[float, ...]  # the tank's (wa, C_1..C_m) in the layout of Plant.chemistry
    true_acid_flow_lpm: float
    true_base_flow_lpm: float
    acid_feed_mol_l: float
    base_feed_mol_l: float


class Plant:
    """The pilot plant: mixer tank, two feed lines, instruments, faults and an optional scenario.

    ``step(dt)`` advances plant time by ``dt`` s in sub-steps of at most ``simulation.max_substep_s``;
    commands and faults set between steps hold over the whole step. Noise block drawn per step, in this
    order: ``standard_normal(10)`` (base noise of the five sensors in ``SENSORS`` order, then NOISE-fault
    noise in the same order) and ``random(10)`` (SPIKE occurrence, then SPIKE sign, same order).
    """

    def __init__(self, params: PlantParams, *, seed: int, scenario: Scenario | None = None) -> None:
        params = params.resolved()
        self._params = params
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._chem = params.acidbase()
        self._sulfate = self._chem.index("sulfate") if "sulfate" in self._chem.names else -1
        self._volume = params.tank.volume_l
        self._max_substep = params.simulation.max_substep_s
        self._ph_interval = params.simulation.ph_update_interval_s
        self._lines: dict[Line, FeedLine] = {
            "acid": FeedLine(params.acid_line, initial_valve_pct=params.acid_line.initial_valve_pct),
            "base": FeedLine(params.base_line, initial_valve_pct=params.base_line.initial_valve_pct),
        }
        self._acid = self._lines["acid"]
        self._base = self._lines["base"]
        self._faults = FaultState(
            nominal_feed_mol_l={
                "acid": params.acid_line.feed_concentration_mol_l,
                "base": params.base_line.feed_concentration_mol_l,
            }
        )
        self._c1 = params.acid_line.feed_concentration_mol_l
        self._c2 = params.base_line.feed_concentration_mol_l

        self._feed_state = (params.feed_state("acid", self._c1), params.feed_state("base", self._c2))
        self._state = initial_tank_state(params)
        self._true_ph = self._chem.ph(self._state)
        self._t = 0.0

        pm = params.ph_meter
        self._ph_tau = pm.tau_s
        self._ph_sd = pm.noise_sd_ph
        self._electrode = self._true_ph
        am, bm = params.acid_conductivity_meter, params.base_conductivity_meter
        # A feed of H2SO4 or NaOH keeps the calibrated single-electrolyte law (instruments.conductivity_mscm, its
        # kohlrausch_k from the file: what the shipped plants and the controller's feedforward are built on);
        # any other recipe reads the ion model (chemistry.conductivity), kohlrausch_k unused. l0 = 0 marks it.
        calibrated: dict[str, float] = {str(k): v for k, v in LIMITING_MOLAR_CONDUCTIVITY.items()}
        self._cond_l0 = (calibrated.get(params.acid_line.reagent, 0.0), calibrated.get(params.base_line.reagent, 0.0))
        self._cond_k = (am.kohlrausch_k, bm.kohlrausch_k)
        self._cond_tau = (am.tau_s, bm.tau_s)
        self._cond_sd = (am.noise_sd_mscm, bm.noise_sd_mscm)
        self._cond_h = -1.0
        self._cond_dec = (1.0, 1.0)
        self._cond_lag = [self._kappa(0, self._c1), self._kappa(1, self._c2)]
        # (C1, C2, κ1, κ2): the feeds' conductivities for the feed strengths they were last computed for (these
        # change only on a feed event, the conductivity lags step every sub-step).
        self._kappas = (self._c1, self._c2, self._cond_lag[0], self._cond_lag[1])
        self._ranges: tuple[TransmitterRange, ...] = (
            TransmitterRange(pm.range_low_ph, pm.range_high_ph),
            self._acid.ft_range,
            self._base.ft_range,
            TransmitterRange(am.range_low_mscm, am.range_high_mscm),
            TransmitterRange(bm.range_low_mscm, bm.range_high_mscm),
        )
        healthy = (
            self._electrode,
            self._acid.ft_lagged_lpm,
            self._base.ft_lagged_lpm,
            self._cond_lag[0],
            self._cond_lag[1],
        )
        # Before the first step the instruments show their settled, noise-free values.
        self._readings = [r.clamp(v) for r, v in zip(self._ranges, healthy, strict=True)]
        self._snapshot: PlantSnapshot | None = None

        self._events: tuple[ScenarioEvent, ...] = ()
        self._next_event = 0
        if scenario is not None:
            self.start_scenario(scenario)

    # -- helpers ---------------------------------------------------------------------------------------------
    def _kappa(self, i: int, c: float) -> float:
        """The feed tank's true conductivity (mS/cm) at ``c`` mol/L of line ``i``'s reagent."""
        l0 = self._cond_l0[i]
        if l0 > 0.0:
            return c * (l0 - self._cond_k[i] * math.sqrt(c))
        return recipe_conductivity_mscm(self._params.line("acid" if i == 0 else "base").recipe(c), self._chem)

    def _line(self, line: str) -> FeedLine:
        return self._lines[self._line_name(line)]

    # -- read-only state -------------------------------------------------------------------------------------
    @property
    def params(self) -> PlantParams:
        return self._params

    @property
    def chemistry(self) -> AcidBase:
        """The tank's chemistry: which weak acid systems its invariants carry, and their constants."""
        return self._chem

    @property
    def time_s(self) -> float:
        return self._t

    @property
    def fault_bits(self) -> int:
        return self._faults.bits

    @property
    def scenario_pending(self) -> int:
        """Scenario events not yet applied."""
        return len(self._events) - self._next_event

    def feed_concentration(self, line: Line) -> float:
        """The feed tank's true concentration now (mol/L)."""
        return self._faults.feed_mol_l[self._line_name(line)]

    def valve_command(self, line: Line) -> float:
        return self._line(line).valve.command_pct

    def sensor_fault(self, sensor: str) -> SensorFaultState:
        """The active fault of ``sensor`` (a copy)."""
        f = self._faults.sensors[check_sensor(sensor)]
        return SensorFaultState(f.mode, f.value)

    @staticmethod
    def _line_name(line: str) -> Line:
        if line not in LINES:
            raise ValueError(f"line must be 'acid' or 'base', got {line!r}")
        return line

    # -- commands --------------------------------------------------------------------------------------------
    def command_valve(self, line: Line, percent: float) -> None:
        """Set a valve command (0–100 %); ValueError if non-finite or out of range (nothing changes then)."""
        v = self._line(line)
        if isinstance(percent, bool) or not isinstance(percent, numbers.Real):
            raise ValueError(f"valve command must be a number, got {percent!r}")
        p = float(percent)
        if not (0.0 <= p <= 100.0):
            raise ValueError(f"valve command must be within 0–100 %, got {percent!r}")
        v.valve.set_command(p)

    # -- faults ----------------------------------------------------------------------------------------------
    def set_sensor_fault(self, sensor: str, mode: SensorFault | int, value: float = 0.0) -> None:
        self._faults.set_sensor_fault(sensor, mode, value)
        self._snapshot = None

    def set_valve_stuck(self, line: Line, stuck: bool) -> None:
        self._faults.set_valve_stuck(line, stuck)
        self._line(line).valve.stuck = self._faults.valve_stuck[line]
        self._snapshot = None

    def set_pump_trip(self, line: Line, tripped: bool) -> None:
        self._faults.set_pump_trip(line, tripped)
        self._line(line).pump_tripped = self._faults.pump_tripped[line]
        self._snapshot = None

    def set_feed_concentration(self, line: Line, mol_l: float) -> None:
        self._faults.set_feed_concentration(line, mol_l)
        self._sync_feeds()

    def set_pump_drift(self, line: Line, percent_per_hour: float) -> None:
        """Pump wear from now on, % of nominal capacity per hour (0 stops it where it has got to)."""
        self._line(line).set_drift(pump_pct_per_s=_finite_rate(percent_per_hour) / 3600.0)

    def set_supply_head_drift(self, line: Line, percent_per_hour: float) -> None:
        """Supply head drift from now on, % of nominal head per hour (flow goes as √head; 0 stops it)."""
        self._line(line).set_drift(head_pct_per_s=_finite_rate(percent_per_hour) / 3600.0)

    def pump_capacity(self, line: Line) -> float:
        """The line's capacity now (L/min): pump capacity after pump and supply-head drifts."""
        return self._line(line).capacity_lpm

    def clear_faults(self) -> None:
        """Clear every fault: sensors healthy, valves free, pumps running, feeds nominal, no drift."""
        self._faults.clear()
        for fl in self._lines.values():
            fl.valve.stuck = False
            fl.pump_tripped = False
            fl.reset_drift()
        self._sync_feeds()

    def _sync_feeds(self) -> None:
        self._c1 = self._faults.feed_mol_l["acid"]
        self._c2 = self._faults.feed_mol_l["base"]
        p = self._params
        self._feed_state = (p.feed_state("acid", self._c1), p.feed_state("base", self._c2))
        self._snapshot = None

    # -- scenarios -------------------------------------------------------------------------------------------
    def start_scenario(self, scenario: Scenario) -> None:
        """Run ``scenario`` from now on (replacing any running one); event times are plant times.

        Feed steps are checked against this plant's nominal concentrations first, so a bad scenario is
        refused here (ValueError) rather than failing half-way through a step.
        """
        for ev in scenario.events:
            if isinstance(ev, FlowEvent):
                raise ValueError(f"scenario event {ev.action!r} at {ev.at_s} s is for the henson-seborg plant")
            if isinstance(ev, FeedStepPercentEvent):
                check_feed_concentration(self._faults.nominal_feed_mol_l[ev.line] * (1.0 + ev.percent / 100.0))
        self._events = scenario.events
        self._next_event = 0

    def _apply_event(self, ev: ScenarioEvent) -> None:
        if isinstance(ev, FeedConcentrationEvent):
            self.set_feed_concentration(ev.line, ev.mol_l)
        elif isinstance(ev, FeedStepPercentEvent):
            nominal = self._faults.nominal_feed_mol_l[ev.line]
            self.set_feed_concentration(ev.line, nominal * (1.0 + ev.percent / 100.0))
        elif isinstance(ev, SensorFaultEvent):
            self.set_sensor_fault(ev.sensor, ev.mode, ev.value)
        elif isinstance(ev, ValveStuckEvent):
            self.set_valve_stuck(ev.line, ev.stuck)
        elif isinstance(ev, PumpTripEvent):
            self.set_pump_trip(ev.line, ev.tripped)
        elif isinstance(ev, ClearFaultsEvent):
            self.clear_faults()
        elif isinstance(ev, PumpDriftEvent):
            self.set_pump_drift(ev.line, ev.percent_per_hour)
        elif isinstance(ev, SupplyHeadDriftEvent):
            self.set_supply_head_drift(ev.line, ev.percent_per_hour)

    # -- time ------------------------------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        """Advance plant time by ``dt`` s (> 0, finite)."""
        if not (0.0 < dt < math.inf):
            raise ValueError(f"step dt must be finite and > 0 s, got {dt!r}")
        n = max(1, math.ceil(dt / self._max_substep - 1e-9))
        h = dt / n
        per_ph = max(1, int(self._ph_interval / h + 1e-9))
        acid, base = self._acid, self._base
        volume = self._volume
        if h != self._cond_h:
            self._cond_h = h
            self._cond_dec = (math.exp(-h / self._cond_tau[0]), math.exp(-h / self._cond_tau[1]))
        cd0, cd1 = self._cond_dec
        state = self._state
        chem = self._chem
        t0 = self._t
        ph0 = self._true_ph
        electrode = self._electrode
        since_ph = 0
        events = self._events
        for i in range(n):
            t = t0 + i * h
            while self._next_event < len(events) and events[self._next_event].at_s < t + h:
                ev = events[self._next_event]
                self._next_event += 1
                self._apply_event(ev)
            c1, c2 = self._c1, self._c2
            q1 = acid.advance(h)
            q2 = base.advance(h)
            feed1, feed2 = self._feed_state
            state = mix_state(state, q1, q2, feed1, feed2, volume, h)
            lag = self._cond_lag
            kc1, kc2, k1, k2 = self._kappas
            if c1 != kc1 or c2 != kc2:
                k1 = self._kappa(0, c1)
                k2 = self._kappa(1, c2)
                self._kappas = (c1, c2, k1, k2)
            lag[0] = k1 + (lag[0] - k1) * cd0
            lag[1] = k2 + (lag[1] - k2) * cd1
            since_ph += 1
            if since_ph == per_ph or i == n - 1:
                ph1 = chem.ph(state, ph0)
                span = since_ph * h
                electrode = lag_step_ramp(electrode, ph0, ph1, span, self._ph_tau, math.exp(-span / self._ph_tau))
                ph0 = ph1
                since_ph = 0
        self._state = state
        self._true_ph = ph0
        self._electrode = electrode
        self._t = t0 + dt
        self._read_instruments(dt)

    def _read_instruments(self, dt: float) -> None:
        z = self._rng.standard_normal(10).tolist()
        u = self._rng.random(10).tolist()
        healthy = (
            self._electrode + self._ph_sd * z[0],
            self._acid.healthy_reading(z[1], dt),
            self._base.healthy_reading(z[2], dt),
            self._cond_lag[0] + self._cond_sd[0] * z[3],
            self._cond_lag[1] + self._cond_sd[1] * z[4],
        )
        p_spike = 1.0 - math.exp(-SPIKE_RATE_PER_S * dt)
        sensors = self._faults.sensors
        readings = self._readings
        ranges = self._ranges
        for k, s in enumerate(SENSORS):
            fault = sensors[s]
            if fault.mode == SensorFault.NONE:
                readings[k] = ranges[k].clamp(healthy[k])
            else:
                readings[k] = apply_sensor_fault(
                    healthy[k],
                    fault,
                    readings[k],
                    ranges[k],
                    z_extra=z[5 + k],
                    u_spike=u[k],
                    u_sign=u[5 + k],
                    spike_probability=p_spike,
                )
        self._snapshot = None

    def snapshot(self) -> PlantSnapshot:
        """The instruments' readings after the last step (cached until the next step or fault change)."""
        snap = self._snapshot
        if snap is None:
            r = self._readings
            acid, base = self._acid, self._base
            snap = PlantSnapshot(
                time_s=self._t,
                ph=r[0],
                acid_flow_lpm=r[1],
                base_flow_lpm=r[2],
                acid_conductivity_mscm=r[3],
                base_conductivity_mscm=r[4],
                acid_valve_position_pct=acid.valve.position_pct,
                base_valve_position_pct=base.valve.position_pct,
                acid_pump_running=not acid.pump_tripped,
                base_pump_running=not base.pump_tripped,
                fault_bits=self._faults.bits,
                true_ph=self._true_ph,
                alpha=self._state[self._sulfate] if self._sulfate > 0 else 0.0,
                beta=-self._state[0],
                invariants=self._state,
                true_acid_flow_lpm=acid.delivered_lpm,
                true_base_flow_lpm=base.delivered_lpm,
                acid_feed_mol_l=self._c1,
                base_feed_mol_l=self._c2,
            )
            self._snapshot = snap
        return snap
