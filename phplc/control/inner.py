"""Inner loops: how the pH loop's flow setpoints become valve commands. Pure function blocks, one call per scan.

Three structures, chosen once from the config (``flow_loops.structure``, by ``make_inner``):

- ``pid`` — the paper's cascade: a PID flow loop per stream closes on its flow meter (Ziegler–Nichols, §5). It
  makes the true flow follow the meter within the loop's bandwidth, noise included: right when the meters are
  quieter than the share the pH needs, or the valves are too nonlinear to command open loop.
- ``trim`` — each valve goes straight to the opening its flow setpoint needs (the valve characteristic, as a
  feedforward), and a slow integral trim on the flow error (time constant ``trim_ti_s``, minutes) removes what the
  characteristic gets wrong. The meters' noise never reaches the valves faster than that: right when the valves
  are repeatable and the meters noisy compared with the pH band (an unbuffered neutralization).
- ``direct`` — the feedforward alone, no flow meters in the loop (the paper's fuzzy-only baseline): the pH loop's
  integral action is the only correction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

from .pid import Pid, PidOutput, PidParams, make_pid

__all__ = [
    "CascadeInner",
    "DirectInner",
    "FlowLoopsParams",
    "InnerLoop",
    "InnerOutput",
    "InnerStructure",
    "LeadLag",
    "TrimInner",
    "ValveFeedforward",
    "make_inner",
]

InnerStructure = Literal["pid", "trim", "direct"]


@dataclass(frozen=True, slots=True)
class FlowLoopsParams:
    """The inner loops' settings (``phplc.strategy_config.FlowLoopsConfig.to_params``; each field documented there)."""

    structure: InnerStructure
    trim_ti_s: float
    trim_span_pct: float
    valve_lead_s: float
    valve_lead_lag_s: float
    trim_meter_lag_s: float
    acid: PidParams
    base: PidParams
    acid_range: float
    base_range: float


@dataclass(slots=True)  # built every scan: a frozen dataclass costs 5× more to construct
class InnerOutput:
    acid_valve: float
    base_valve: float
    acid_pid: PidOutput | None
    base_pid: PidOutput | None
    holding: bool  # a flow reading it needed was bad: that valve held


class LeadLag:
    """(T_lead·s + 1)/(T_lag·s + 1) on one signal, exact for a signal held over each scan.

    Ahead of a valve whose actuator is a first-order lag T_lead, it makes the stem follow the command's intent
    T_lead sooner: the valve's own lag cancelled, up to a residual lag T_lag that keeps the meter-free command quiet.
    """

    __slots__ = ("_a", "_dt", "_ratio", "_z", "lag", "lead")

    def __init__(self, lead: float, lag: float) -> None:
        self.lead, self.lag = lead, lag
        self._z = math.nan
        self._ratio = lead / lag if lag != 0.0 else math.inf  # a zero lag still fails in step, as ever
        self._dt = math.nan  # exp(−dt/lag) for the last dt, which rarely changes
        self._a = 0.0

    def reset(self, value: float) -> None:
        self._z = value

    def step(self, u: float, dt: float) -> float:
        if self.lead <= 0.0:
            return u
        if math.isnan(self._z):
            self._z = u
        if dt != self._dt:
            self._dt = dt
            self._a = math.exp(-dt / self.lag)
        z = u + (self._z - u) * self._a
        self._z = z
        return z + self._ratio * (u - z)


@dataclass(frozen=True, slots=True)
class ValveFeedforward:
    """Valve opening per unit of flow setpoint, per stream: the inverse of a linear valve's characteristic."""

    acid_pct_per_flow: float
    base_pct_per_flow: float

    def valves(self, acid_sp: float, base_sp: float) -> tuple[float, float]:
        return (
            min(max(acid_sp * self.acid_pct_per_flow, 0.0), 100.0),
            min(max(base_sp * self.base_pct_per_flow, 0.0), 100.0),
        )


def flow_loop(pid: Pid, sp: float, flow: float, span: float, dt: float) -> PidOutput | None:
    """One flow loop's scan on % of its range; None (the loop holds) when the flow reading is bad."""
    if not math.isfinite(flow):
        return None
    return pid.step(100.0 * sp / span, 100.0 * flow / span, dt)


class InnerLoop(Protocol):
    """Flow setpoints and flow readings in, valve commands out (before backlash compensation)."""

    def step(self, acid_sp: float, base_sp: float, acid_flow: float, base_flow: float, dt: float) -> InnerOutput: ...

    def track(self, acid_valve: float, base_valve: float) -> None:
        """Continue from these valve commands (safety overrode the outputs): bumpless hand-back."""
        ...

    @property
    def valves(self) -> tuple[float, float]:
        """The last valve commands."""
        ...


class CascadeInner:
    """``pid``: a PID per stream on % of its flow range."""

    __slots__ = ("_valves", "acid_pid", "acid_range", "base_pid", "base_range")

    def __init__(self, acid_pid: Pid, base_pid: Pid, acid_range: float, base_range: float) -> None:
        self.acid_pid, self.base_pid = acid_pid, base_pid
        self.acid_range, self.base_range = acid_range, base_range
        self._valves = (acid_pid.last_output, base_pid.last_output)

    @property
    def valves(self) -> tuple[float, float]:
        return self._valves

    def track(self, acid_valve: float, base_valve: float) -> None:
        self.acid_pid.track(acid_valve)
        self.base_pid.track(base_valve)
        self._valves = (acid_valve, base_valve)

    def step(self, acid_sp: float, base_sp: float, acid_flow: float, base_flow: float, dt: float) -> InnerOutput:
        acid_out = flow_loop(self.acid_pid, acid_sp, acid_flow, self.acid_range, dt)
        base_out = flow_loop(self.base_pid, base_sp, base_flow, self.base_range, dt)
        self._valves = (
            self._valves[0] if acid_out is None else acid_out.output,
            self._valves[1] if base_out is None else base_out.output,
        )
        holding = acid_out is None or base_out is None
        return InnerOutput(self._valves[0], self._valves[1], acid_out, base_out, holding)


class TrimInner:
    """``trim``: valve = feedforward(setpoint) + slow integral of the flow error (PIDs with only an I term)."""

    __slots__ = (
        "_expected",
        "_pending",
        "_valves",
        "acid_range",
        "acid_trim",
        "base_range",
        "base_trim",
        "ff",
        "leads",
        "meter_lag_s",
    )

    def __init__(
        self,
        ff: ValveFeedforward,
        acid_trim: Pid,
        base_trim: Pid,
        acid_range: float,
        base_range: float,
        leads: tuple[LeadLag, LeadLag] | None = None,
        meter_lag_s: float = 0.0,
    ) -> None:
        self.ff = ff
        self.meter_lag_s = meter_lag_s
        self._expected = (math.nan, math.nan)
        self.leads = leads or (LeadLag(0.0, 1.0), LeadLag(0.0, 1.0))
        self.acid_trim, self.base_trim = acid_trim, base_trim
        self.acid_range, self.base_range = acid_range, base_range
        self._valves = (math.nan, math.nan)
        self._pending: tuple[float, float] | None = None

    @property
    def valves(self) -> tuple[float, float]:
        return self._valves

    def track(self, acid_valve: float, base_valve: float) -> None:
        # The trim becomes what these commands hold beyond the feedforward of the next scan's setpoints.
        self._pending = (acid_valve, base_valve)
        self._valves = (acid_valve, base_valve)

    def step(self, acid_sp: float, base_sp: float, acid_flow: float, base_flow: float, dt: float) -> InnerOutput:
        fa, fb = self.ff.valves(acid_sp, base_sp)
        if self._pending is not None:
            self.leads[0].reset(fa)
            self.leads[1].reset(fb)
            self.acid_trim.track(self._pending[0] - fa)
            self.base_trim.track(self._pending[1] - fb)
            self._pending = None
            self._expected = (acid_sp, base_sp)
        if self.meter_lag_s > 0.0:
            # What the meters should read now: the setpoints through the meters' damping and the line's dead time.
            # The trim integrates only what the characteristic gets wrong, not the transient of every move.
            a = math.exp(-dt / self.meter_lag_s)
            ea, eb = self._expected
            ea = acid_sp if math.isnan(ea) else acid_sp + (ea - acid_sp) * a
            eb = base_sp if math.isnan(eb) else base_sp + (eb - base_sp) * a
            self._expected = (ea, eb)
            acid_sp, base_sp = ea, eb
        acid_out = flow_loop(self.acid_trim, acid_sp, acid_flow, self.acid_range, dt)
        base_out = flow_loop(self.base_trim, base_sp, base_flow, self.base_range, dt)
        ta = self.acid_trim.last_output if acid_out is None else acid_out.output
        tb = self.base_trim.last_output if base_out is None else base_out.output
        holding = acid_out is None or base_out is None
        fa, fb = self.leads[0].step(fa, dt), self.leads[1].step(fb, dt)
        self._valves = (min(max(fa + ta, 0.0), 100.0), min(max(fb + tb, 0.0), 100.0))
        return InnerOutput(self._valves[0], self._valves[1], acid_out, base_out, holding)


class DirectInner:
    """``direct``: the feedforward alone; the flow readings are not used."""

    __slots__ = ("_valves", "ff")

    def __init__(self, ff: ValveFeedforward) -> None:
        self.ff = ff
        self._valves = (math.nan, math.nan)

    @property
    def valves(self) -> tuple[float, float]:
        return self._valves

    def track(self, acid_valve: float, base_valve: float) -> None:
        self._valves = (acid_valve, base_valve)

    def step(self, acid_sp: float, base_sp: float, acid_flow: float, base_flow: float, dt: float) -> InnerOutput:
        self._valves = self.ff.valves(acid_sp, base_sp)
        return InnerOutput(self._valves[0], self._valves[1], None, None, False)


def make_inner(p: FlowLoopsParams, ff: ValveFeedforward, acid_valve: float, base_valve: float) -> InnerLoop:
    """The structure ``p.structure`` names, starting from these valve commands."""
    if p.structure == "direct":
        inner: InnerLoop = DirectInner(ff)
    elif p.structure == "trim":
        span = p.trim_span_pct
        trims = [
            Pid(0.0, 1.0 / p.trim_ti_s, 0.0, output_limits=(-span, span), tracking_time=p.trim_ti_s) for _ in range(2)
        ]
        leads = tuple(LeadLag(p.valve_lead_s, p.valve_lead_lag_s) for _ in range(2))
        inner = TrimInner(ff, trims[0], trims[1], p.acid_range, p.base_range, (leads[0], leads[1]), p.trim_meter_lag_s)
    else:
        acid = make_pid(p.acid, acid_valve)
        base = make_pid(p.base, base_valve)
        for pid in (acid, base):
            pid.track(pid.last_output)  # the first scan starts bumplessly from the initial outputs
        inner = CascadeInner(acid, base, p.acid_range, p.base_range)
    inner.track(acid_valve, base_valve)
    return inner
