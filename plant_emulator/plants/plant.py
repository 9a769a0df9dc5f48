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
measured flow. The delivered flow
after the dead time is what enters the tank. All lags are updated exactly for inputs held over a sub-step.

Randomness: one ``numpy.random.Generator(PCG64(seed))`` per plant, drawn once per ``step`` in a fixed block
(see ``Plant.step``), so one seed and one command sequence reproduce a run bit for bit.

Over 500 lines on purpose: one model, the pilot plant (tank, two feed lines, instruments, faults applied), whose
parts share the integration step; each part's physics is in its own section, the chemistry in its own module.
"""

from __future__ import annotations

import math
import numbers
from collections import deque
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np

from ..chemistry.acidbase import AcidBase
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
from .instruments import (
    LIMITING_MOLAR_CONDUCTIVITY,
    TransmitterRange,
    lag_step_ramp,
)
from .params import LineParams, PlantParams, ValveParams, initial_tank_state

__all__ = [
    "FeedLine",
    "Line",
    "Plant",
    "PlantSnapshot",
    "Valve",
    "inverse_valve_characteristic",
    "mix_state",
    "mix_step",
    "settled_command",
    "steady_state_command",
    "valve_characteristic",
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


def valve_characteristic(position_pct: float, kind: str, rangeability: float) -> float:
    """Flow fraction (0–1) of full capacity at stem ``position_pct`` (0–100).

    ``linear``: f = x. ``equal_percentage``: f = (R^(x−1) − 1/R)/(1 − 1/R), the ideal R^(x−1) shifted and
    rescaled so the valve shuts at 0 % (a real valve seats) and passes full flow at 100 %; equal steps of
    travel still change the flow by nearly equal percentages above a few % open.
    """
    x = position_pct * 0.01
    if kind == "linear":
        return x
    inv_r = 1.0 / rangeability
    return (math.pow(rangeability, x - 1.0) - inv_r) / (1.0 - inv_r)


def inverse_valve_characteristic(fraction: float, kind: str, rangeability: float) -> float:
    """Stem position (%) giving flow ``fraction`` (0–1) of capacity; inverse of `valve_characteristic`."""
    f = min(max(fraction, 0.0), 1.0)
    if kind == "linear":
        return 100.0 * f
    inv_r = 1.0 / rangeability
    return 100.0 * (1.0 + math.log(f * (1.0 - inv_r) + inv_r) / math.log(rangeability))


class Valve:
    """Control valve CV200/CV210: backlash, stick-slip, then an actuator lag with separate opening/closing lags.

    The backlash is a play operator of width ``deadband_pct`` on the command stretched to [−b/2, 100 + b/2],
    so that despite the play 0 % still closes the valve and 100 % opens it fully. Stick-slip of
    ``resolution_pct`` sits after the play (friction holds the drive, not the linkage): the target moves only
    once the play's output has moved more than the resolution since the target last moved, then jumps to it,
    so a reversal needs b + r; an end of travel is always reached (a positioner's shut-off and full-open
    cut-offs). The actuator follows the target with an exact first-order lag (τ_open up, τ_close down), each
    sub-step's move capped at the stroke-rate limit (a cap on the exact lag move: exact where it does not bind).
    """

    __slots__ = (
        "_cap",
        "_dec_close",
        "_dec_open",
        "_h",
        "_half_b",
        "_held",
        "_play",
        "_rate",
        "_resolution",
        "_scale",
        "_tau_close",
        "_tau_open",
        "command_pct",
        "position_pct",
        "stuck",
    )

    def __init__(self, params: ValveParams, *, command_pct: float = 0.0, position_pct: float | None = None) -> None:
        """Settled at rest, the play centred on the command; ``position_pct`` instead puts the stem exactly there
        (inside the travel), the command being the one whose centred play holds it, ``settled_command``."""
        self._half_b = 0.5 * params.deadband_pct
        self._scale = (100.0 + params.deadband_pct) / 100.0
        self._resolution = params.resolution_pct
        self._tau_open = params.tau_open_s
        self._tau_close = params.tau_close_s
        self._rate = params.stroke_rate_limit_pct_s
        self._h = -1.0
        self._dec_open = self._dec_close = 1.0
        self._cap = math.inf
        if position_pct is not None and 0.0 < position_pct < 100.0:
            self.command_pct = settled_command(params, position_pct)
            self._play = position_pct
        else:
            if position_pct is not None:
                command_pct = 0.0 if position_pct <= 0.0 else 100.0
            self.command_pct = command_pct
            self._play = command_pct * self._scale - self._half_b
        self._held = self._play
        self.position_pct = self.target_pct
        self.stuck = False

    @property
    def target_pct(self) -> float:
        """Where the actuator is driving the stem (the backlash and stick-slip output), %."""
        p = self._held
        return 0.0 if p < 0.0 else 100.0 if p > 100.0 else p

    def set_command(self, command_pct: float) -> None:
        self.command_pct = command_pct
        u = command_pct * self._scale
        hb = self._half_b
        # Play: the output moves only when the (stretched) command pushes it from one side of the gap.
        if self._play < u - 2.0 * hb:
            self._play = u - 2.0 * hb
        elif self._play > u:
            self._play = u
        # (u − 2·hb … u) is the band [u_ext − b/2, u_ext + b/2] with u_ext = u − b/2.
        p = self._play
        if abs(p - self._held) > self._resolution or command_pct <= 0.0 or command_pct >= 100.0:
            self._held = p

    def _prepare(self, h: float) -> None:
        self._h = h
        self._dec_open = math.exp(-h / self._tau_open)
        self._dec_close = math.exp(-h / self._tau_close)
        self._cap = math.inf if self._rate is None else self._rate * h

    def advance(self, h: float) -> float:
        """Move the stem over one sub-step of ``h`` s; returns the new position (%)."""
        if self.stuck:
            return self.position_pct
        if h != self._h:
            self._prepare(h)
        y = self.position_pct
        target = self.target_pct
        if target > y:
            y_new = target + (y - target) * self._dec_open
            if y_new - y > self._cap:
                y_new = y + self._cap
        elif target < y:
            y_new = target + (y - target) * self._dec_close
            if y - y_new > self._cap:
                y_new = y - self._cap
        else:
            return y
        self.position_pct = y_new
        return y_new


def settled_command(valve: ValveParams, position_pct: float) -> float:
    """The command (%) whose play, centred, holds the stem at ``position_pct``: (p + b/2)·100/(100 + b).

    Commands from p·100/(100 + b) to (p + b)·100/(100 + b) leave such a stem where it is, so a controller
    restarting from the position readback (or, below 48.75 % travel at b = 2.5 %, readback + b/2) does not move it.
    """
    return (position_pct + 0.5 * valve.deadband_pct) * 100.0 / (100.0 + valve.deadband_pct)


def steady_state_command(params: LineParams, flow_fraction: float) -> float:
    """The valve command (%) whose settled flow is ``flow_fraction`` of pump capacity, play centred."""
    v = params.valve
    return settled_command(v, inverse_valve_characteristic(flow_fraction, v.characteristic, v.rangeability))


class FeedLine:
    """One feed line: pump, valve, dead time and flow transmitter (no noise here: callers pass the draw).

    ``initial_valve_pct`` puts the stem exactly there (settled, play centred); without it the line settles at
    ``initial_command_pct``. Drifts (pump wear, supply head) are linear in % of nominal per second until changed.
    """

    __slots__ = (
        "_buf",
        "_delay",
        "_ft_dec",
        "_ft_h",
        "_ft_tau",
        "_head_pct",
        "_head_rate",
        "_kind",
        "_max_flow",
        "_noise_a",
        "_noise_b",
        "_noise_damped",
        "_noise_h",
        "_noise_n",
        "_pump_pct",
        "_pump_rate",
        "_rangeability",
        "_t",
        "capacity_lpm",
        "delivered_lpm",
        "ft_lagged_lpm",
        "ft_noise_sd",
        "ft_range",
        "pump_tripped",
        "valve",
    )

    def __init__(
        self, params: LineParams, *, initial_command_pct: float = 0.0, initial_valve_pct: float | None = None
    ) -> None:
        self.valve = Valve(params.valve, command_pct=initial_command_pct, position_pct=initial_valve_pct)
        self._kind = params.valve.characteristic
        self._rangeability = params.valve.rangeability
        self._max_flow = params.pump.max_flow_lpm
        self.capacity_lpm = self._max_flow
        self._pump_pct = self._head_pct = 100.0
        self._pump_rate = self._head_rate = 0.0
        self._delay = params.transport_delay_s
        ft = params.flow_transmitter
        self._ft_tau = ft.tau_s
        self._ft_h = -1.0
        self._ft_dec = 1.0
        self.ft_noise_sd = ft.noise_sd_lpm
        self._noise_damped = ft.noise_model == "damped"
        self._noise_n = 0.0
        self._noise_h = -1.0
        self._noise_a = self._noise_b = 0.0
        self.ft_range = TransmitterRange(ft.range_low_lpm, ft.range_high_lpm)
        self.pump_tripped = False
        self._t = 0.0
        q0 = self.source_flow_lpm
        self.delivered_lpm = q0
        self.ft_lagged_lpm = q0
        # Dead-time history as (end time, flow) pieces, each flow held over the piece; the first stands for
        # the whole settled past.
        self._buf: deque[tuple[float, float]] = deque([(0.0, q0)])

    @property
    def source_flow_lpm(self) -> float:
        """Flow the pump and valve pass right now (before the dead time), L/min."""
        if self.pump_tripped:
            return 0.0
        return self.capacity_lpm * valve_characteristic(self.valve.position_pct, self._kind, self._rangeability)

    def set_drift(self, *, pump_pct_per_s: float | None = None, head_pct_per_s: float | None = None) -> None:
        """Start, change or stop (0) a drift; what has drifted so far stays."""
        if pump_pct_per_s is not None:
            self._pump_rate = pump_pct_per_s
        if head_pct_per_s is not None:
            self._head_rate = head_pct_per_s

    def reset_drift(self) -> None:
        """No drift, pump and supply head back to nominal."""
        self._pump_rate = self._head_rate = 0.0
        self._pump_pct = self._head_pct = 100.0
        self.capacity_lpm = self._max_flow

    def _drift(self, h: float) -> None:
        # Pump wear scales the delivered flow; at a fixed opening the flow goes as √(head) (Bernoulli).
        self._pump_pct = max(0.0, self._pump_pct + self._pump_rate * h)
        self._head_pct = max(0.0, self._head_pct + self._head_rate * h)
        self.capacity_lpm = self._max_flow * self._pump_pct * 0.01 * math.sqrt(self._head_pct * 0.01)

    def advance(self, h: float) -> float:
        """Advance ``h`` s: drifts, stem, flow, dead time, transmitter lag.

        Returns the flow delivered to the tank over this sub-step (L/min), held constant over it.
        """
        if self._pump_rate != 0.0 or self._head_rate != 0.0:
            self._drift(h)
        self.valve.advance(h)
        q = self.source_flow_lpm
        t_end = self._t + h
        if self._delay > 0.0:
            buf = self._buf
            buf.append((t_end, q))
            tq = self._t + 0.5 * h - self._delay
            while len(buf) > 1 and buf[0][0] <= tq:
                buf.popleft()
            q = buf[0][1]
        self._t = t_end
        self.delivered_lpm = q
        if h != self._ft_h:
            self._ft_h = h
            self._ft_dec = math.exp(-h / self._ft_tau)
        self.ft_lagged_lpm = q + (self.ft_lagged_lpm - q) * self._ft_dec
        return q

    def step(self, dt: float, max_substep_s: float) -> float:
        """Advance ``dt`` s in equal sub-steps ≤ ``max_substep_s`` (standalone use, e.g. loop tests)."""
        n = max(1, math.ceil(dt / max_substep_s - 1e-9))
        h = dt / n
        for _ in range(n):
            self.advance(h)
        return self.delivered_lpm

    def healthy_reading(self, z: float, dt: float) -> float:
        """The transmitter's reading ``dt`` s after the last one, for a standard-normal draw ``z``; before faults
        and saturation.

        White: lag + σ·z. Damped: the noise has passed the transmitter's own damping, an Ornstein–Uhlenbeck
        process of stationary sd σ and correlation time τ_FT, updated exactly, n ← a·n + σ·√(1 − a²)·z with
        a = exp(−dt/τ_FT), so any step length gives the same statistics. It starts at 0 (the settled,
        noise-free reading) and reaches its stationary sd within a few τ_FT.
        """
        if not self._noise_damped:
            return self.ft_lagged_lpm + self.ft_noise_sd * z
        if dt != self._noise_h:
            self._noise_h = dt
            self._noise_a = math.exp(-dt / self._ft_tau)
            self._noise_b = self.ft_noise_sd * math.sqrt(1.0 - self._noise_a * self._noise_a)
        self._noise_n = self._noise_a * self._noise_n + self._noise_b * z
        return self.ft_lagged_lpm + self._noise_n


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
        self._cond_l0 = (LIMITING_MOLAR_CONDUCTIVITY["h2so4"], LIMITING_MOLAR_CONDUCTIVITY["naoh"])
        self._cond_k = (am.kohlrausch_k, bm.kohlrausch_k)
        self._cond_tau = (am.tau_s, bm.tau_s)
        self._cond_sd = (am.noise_sd_mscm, bm.noise_sd_mscm)
        self._cond_h = -1.0
        self._cond_dec = (1.0, 1.0)
        self._cond_lag = [self._kappa(0, self._c1), self._kappa(1, self._c2)]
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
        return c * (self._cond_l0[i] - self._cond_k[i] * math.sqrt(c))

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
            k1 = self._kappa(0, c1)
            k2 = self._kappa(1, c2)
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
