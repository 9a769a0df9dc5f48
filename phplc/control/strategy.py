"""Control strategies: how pH error becomes valve commands. Pure function blocks, one ``step`` per scan.

``hybrid`` (the paper): fuzzy on pH error → base share of the total flow (velocity form) → flow setpoints → two PID
flow loops → CV200/CV210. ``fuzzy``: the same share drives the valves directly (no flow loops; the paper's
experiment-3 baseline). ``pid``: one PID on pH sets the base share; the flow loops as in ``hybrid``.

Every strategy's valve commands pass through a backlash compensator (phplc/control/backlash.py) on their way to
safety.

A bad (NaN) input never enters a block: the strategy holds its state and outputs, and the safety block downstream
decides when holding becomes FAILSAFE. When safety overrode last scan's outputs, ``step`` is told what the valves
actually received, and the compensators and PIDs track it so that handing back is bumpless.

The kinds differ only in the outer loop, an ``OuterLoop`` (pH error → base share; phplc/control/outer.py):
``Strategy`` (the one object the engine builds) does the rest — feedforward (phplc/control/feedforward.py), inner
loop (phplc/control/inner.py), backlash, holding — the same for all. A new kind is one class satisfying
``OuterLoop`` (built from ``StrategyParams``; ``start_at`` for the bumpless start, ``step`` once per scan with a
valid pH, returning the share and its diagnostics in ``OuterOutput``), one parameter type on ``StrategyParams``
(built in phplc/strategy_config.py), and one entry in ``OUTER_LOOPS``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from .adapt import AdaptOutput, CurveAdapter
from .backlash import make_compensator
from .buffer import BufferEstimator
from .feedforward import Feedforward
from .inner import InnerOutput, ValveFeedforward, make_inner
from .outer import OUTER_LOOPS, OuterInputs, StrategyParams
from .pid import PidOutput
from .positioner import make_servo

NAN = math.nan
#: mol/L: below this the feed concentration estimates are too small to scale the share loop by.
MIN_EXCESS_PER_SHARE = 1e-9


@dataclass(slots=True)  # built every scan: a frozen dataclass costs 5× more to construct
class ProcessInputs:
    """Engineering values of the strategy's inputs; NaN marks a value with bad quality."""

    ph: float
    acid_flow: float
    base_flow: float
    acid_conductivity: float = NAN
    base_conductivity: float = NAN
    acid_valve_position: float = NAN
    base_valve_position: float = NAN


@dataclass(slots=True)  # built every scan: a frozen dataclass costs 5× more to construct
class StrategyOutput:
    acid_valve: float
    base_valve: float
    fuzzy_output: float
    base_share: float
    feedforward_share: float
    acid_flow_sp: float
    base_flow_sp: float
    acid_pid: PidOutput | None
    base_pid: PidOutput | None
    ph_pid: PidOutput | None
    acid_conc_est: float
    base_conc_est: float
    holding: bool  # an input the strategy needs was bad: outputs held
    co2_per_naoh: float  # the buffer belief in use while the estimator is on (NaN: off)
    adapt: AdaptOutput | None = None  # the curve's adaptation (None: off)


class Strategy:
    """The strategy the engine runs: the kind's outer loop (``OUTER_LOOPS``), then the inner structure
    ``flow_loops.structure`` names (``direct`` for an open-loop kind), then backlash compensation."""

    def __init__(self, params: StrategyParams) -> None:
        self.kind = params.kind
        self.hybrid = h = params.hybrid
        #: The lab curve's online correction (phplc/control/adapt.py), with a curve and adapt on; the loops start
        #: on its curve (the lab's, or the one learnt before, given in the config).
        self.adapt = CurveAdapter(params.adapt, params.curve) if params.adapt and params.curve else None
        self.outer = OUTER_LOOPS[params.kind](params if self.adapt is None else replace(params, curve=self.adapt.curve))
        self._open_loop = self.outer.open_loop
        #: Whether safety counts bad flow readings against the scan: every kind that has flow loops.
        self.uses_flow_meters = not self._open_loop
        loops = replace(params.flow_loops, structure="direct") if self._open_loop else params.flow_loops
        self.acid_range = loops.acid_range
        self.base_range = loops.base_range
        self._meets_setpoints = loops.structure != "direct"  # a structure that closes on the flow meters
        self._valve_params = params.valves
        s0 = h.initial_base_share
        f_tot = h.total_flow
        ff = ValveFeedforward(h.valve_open_acid_pct_per_flow, h.valve_open_base_pct_per_flow)
        self.inner = make_inner(
            loops, ff, 100.0 * (1 - s0) * f_tot / self.acid_range, 100.0 * s0 * f_tot / self.base_range
        )
        self.ff = Feedforward(params.feedforward) if params.feedforward.enabled else None
        #: CO2 per NaOH the characterizer is told: the configured belief until the estimator, if on, has one.
        self.co2_per_naoh = h.base_carbonate_per_naoh
        self.buffer = (
            BufferEstimator(params.buffer, h.base_carbonate_per_naoh, h.sulfate_k1, h.sulfate_k2)
            if params.buffer.enabled
            else None
        )
        self._share = s0
        self._ff_share = NAN
        self._started = False
        self._valves = self.inner.valves  # before backlash compensation
        self.acid_comp = make_compensator(params.valves.acid, self._valves[0])
        self.base_comp = make_compensator(params.valves.base, self._valves[1])
        self.acid_servo = make_servo(params.valves.acid)
        self.base_servo = make_servo(params.valves.base)

    @property
    def initial_valves(self) -> tuple[float, float]:
        """The valve commands the strategy starts from (what safety holds before the first scan)."""
        return self._valves

    def _start(self, x: ProcessInputs) -> None:
        """First scan: continue from the plant as it is, not from the configured operating point. The valves keep
        their stem readbacks, and the share starts at the measured one, so a plant already running stays put."""
        self._started = True
        if self.hybrid.bumpless_start and math.isfinite(x.acid_valve_position) and math.isfinite(x.base_valve_position):
            self._valves = (x.acid_valve_position, x.base_valve_position)
            self.inner.track(*self._valves)
            self.acid_comp = make_compensator(self._valve_params.acid, self._valves[0])
            self.base_comp = make_compensator(self._valve_params.base, self._valves[1])
        measured = self._measured_share(x)
        if self.hybrid.bumpless_start and math.isfinite(measured):
            self.outer.start_at(min(max(measured, self.hybrid.share_min), self.hybrid.share_max))

    def _measured_share(self, x: ProcessInputs) -> float:
        """The base share the flow meters read (NaN while they are bad or the flows too small to tell)."""
        total = x.acid_flow + x.base_flow
        return x.base_flow / total if math.isfinite(total) and total > 0.05 * self.hybrid.total_flow else NAN

    def _flow_setpoints(self, share: float, acid_flow: float) -> tuple[float, float]:
        """(acid, base) flow setpoints for ``share``: of the total flow, or, with a wild acid stream, in ratio to the
        measured acid flow (the nominal total while that reading is bad)."""
        h = self.hybrid
        if h.wild_acid and math.isfinite(acid_flow):
            return acid_flow, share / (1.0 - share) * max(acid_flow, 0.0)
        return (1.0 - share) * h.total_flow, share * h.total_flow

    def _flows_off_setpoint(self, x: ProcessInputs) -> bool:
        """Whether last scan's flow setpoints are not being met (so the outer loop must not integrate)."""
        if not self._meets_setpoints:
            return False
        h = self.hybrid
        tol = h.trim_hold_flow_error
        acid_sp, base_sp = self._flow_setpoints(self._share, x.acid_flow)
        base_ok = abs(x.base_flow - base_sp) <= tol * self.base_range
        return not (base_ok and (h.wild_acid or abs(x.acid_flow - acid_sp) <= tol * self.acid_range))

    def _estimate_buffer(self, ox: OuterInputs, x: ProcessInputs, naoh: float, dt: float) -> OuterInputs:
        """Feed the estimator this scan's settled-point data; on a new estimate, re-base the outer loop bumplessly
        and return ``ox`` with the new carbonate (``naoh``: the tank's NaOH from the base feed, mol/L)."""
        assert self.buffer is not None
        measured = NAN if ox.overridden else self._measured_share(x)
        c = self.buffer.step(ox.ph, ox.setpoint, measured, ox.excess_per_share, ox.acid_feed, dt)
        if c is None or c == self.co2_per_naoh:
            return ox
        self.co2_per_naoh = c
        self.outer.rebuffer(ox, c, naoh * c)
        return replace(ox, carbonate=naoh * c)

    def step(
        self,
        x: ProcessInputs,
        setpoint: float,
        dt: float,
        applied: tuple[float, float] | None = None,
        gain: float = 1.0,
    ) -> StrategyOutput:
        """One scan. ``applied``: the valve commands actually written last scan, if safety overrode them.
        ``gain``: the factor on the pH error the outer loop sees (the oscillation back-off,
        phplc/control/oscillation.py): applied to the error, so it scales every kind's loop gain alike, and at 1
        the loop sees the pH as measured."""
        h = self.hybrid
        if not self._started:
            self._start(x)
        if applied is not None:
            # What the loops must continue from is the command that, compensated, writes what was applied.
            acid, base = self.acid_comp.track(applied[0]), self.base_comp.track(applied[1])
            if self.acid_servo is not None:
                acid = self.acid_servo.track(acid, x.acid_valve_position)
            if self.base_servo is not None:
                base = self.base_servo.track(base, x.base_valve_position)
            self._valves = (acid, base)
            self.inner.track(*self._valves)
        c1 = c2 = NAN
        if self.ff is not None:
            c1, c2, ff_share = self.ff.step(x.acid_conductivity, x.base_conductivity, dt)
            if math.isfinite(ff_share):
                self._ff_share = min(max(ff_share, h.share_min), h.share_max)
        base = self._ff_share if math.isfinite(self._ff_share) else h.initial_base_share
        excess_per_share = h.excess_per_share
        # Floored: from (near-)water readings E is tiny, and the P path's 1/E would overflow to inf − inf = NaN.
        acid_conc = h.acid_feed_mol_l
        if self.ff is not None and math.isfinite(c1) and math.isfinite(c2) and c2 + 2.0 * c1 >= MIN_EXCESS_PER_SHARE:
            excess_per_share = c2 + 2.0 * c1
            acid_conc = c1
        # The tank's total sulfate near the operating point: the acid's share of the flow times its concentration.
        sulfate = (1.0 - base) * acid_conc
        # And its carbonate: the base's share times the base feed's strength (E − 2·C1) times its CO2 per NaOH.
        base_conc = max(excess_per_share - 2.0 * acid_conc, 0.0)
        carbonate = base * base_conc * self.co2_per_naoh

        u = NAN
        ph_out: PidOutput | None = None
        holding = not math.isfinite(x.ph)
        ph = min(max(x.ph, 0.0), 14.0)  # garbled but finite: the PID's and the characterizer's math must not overflow
        if not holding:
            # While safety overrides the valves the share reaches no valve: integrating it would wind up.
            off, overridden = self._flows_off_setpoint(x), applied is not None
            ox = OuterInputs(
                ph,
                setpoint,
                self._share,
                base,
                excess_per_share,
                sulfate,
                carbonate,
                overridden,
                off,
                x.acid_flow,
                x.base_flow,
                acid_conc,
                base_conc,
            )
            if self.buffer is not None:
                ox = self._estimate_buffer(ox, x, base * base_conc, dt)
            learnt = None
            if self.adapt is not None:  # from the pH as it is, like the buffer estimate
                # Both shares on the lab curve's axis (the feedforward's base moves the share off it)
                measured = NAN if overridden or off else self.outer.curve_share(ox, self._measured_share(x))
                learnt = self.adapt.step(ph, setpoint, measured, self.outer.curve_share(ox, self._share), dt)
            if gain != 1.0:  # after the buffer estimate, which must see the pH as it is
                ox.ph = setpoint - gain * (setpoint - ph)
            if learnt is not None:  # re-based on the pH the loop sees this scan: its share does not jump
                self.outer.recurve(ox, learnt)
            out = self.outer.step(ox, dt)
            self._share, u, ph_out = out.share, out.fuzzy_output, out.ph_pid
        elif self.adapt is not None:
            self.adapt.step(NAN, setpoint, NAN, self._share, dt)  # a bad pH ends the settled window
        share = self._share
        acid_sp, base_sp = self._flow_setpoints(share, x.acid_flow)

        if holding and self._open_loop:
            inner = InnerOutput(self._valves[0], self._valves[1], None, None, True)
        else:  # the flow loops keep following the held share's setpoints
            inner = self.inner.step(acid_sp, base_sp, x.acid_flow, x.base_flow, dt)
        self._valves = (inner.acid_valve, inner.base_valve)
        if self._open_loop:
            acid_sp = base_sp = NAN
        acid_valve, base_valve = inner.acid_valve, inner.base_valve
        if self.acid_servo is not None:
            acid_valve = self.acid_servo.step(acid_valve, x.acid_valve_position)
        if self.base_servo is not None:
            base_valve = self.base_servo.step(base_valve, x.base_valve_position)
        # Positional: keyword construction of a 14-field dataclass costs about 3× more, every scan.
        return StrategyOutput(
            self.acid_comp.step(acid_valve, dt),
            self.base_comp.step(base_valve, dt),
            u,  # fuzzy_output
            share,  # base_share
            self._ff_share,  # feedforward_share
            acid_sp,
            base_sp,
            inner.acid_pid,
            inner.base_pid,
            ph_out,
            c1,  # acid_conc_est
            c2,  # base_conc_est
            holding or inner.holding,
            self.co2_per_naoh if self.buffer is not None else NAN,
            None if self.adapt is None else self.adapt.output,
        )
