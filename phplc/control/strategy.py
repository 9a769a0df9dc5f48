"""Control strategies: how pH error becomes valve commands. Pure function blocks, one ``step`` per scan.

``hybrid`` (the paper): fuzzy on pH error → base share of the total flow (velocity form) → flow setpoints → two PID
flow loops → CV200/CV210. ``fuzzy``: the same share drives the valves directly (no flow loops; the paper's
experiment-3 baseline). ``pid``: one PID on pH sets the base share; the flow loops as in ``hybrid``.

The velocity form and its titration-gain schedule are explained in docs/strategy.md: the fuzzy output is a *rate*,
so the share stops moving only at zero error (the zero steady-state offset of the paper's Table 3 note), and that
rate is scaled by the local inverse slope of the sulfate titration curve so the loop gain stays about the same from
pH 3 to pH 11, where the process gain varies by four orders of magnitude. Every strategy's valve commands pass
through a backlash compensator (phplc/control/backlash.py) on their way to safety.

A bad (NaN) input never enters a block: the strategy holds its state and outputs, and the safety block downstream
decides when holding becomes FAILSAFE. When safety overrode last scan's outputs, ``step`` is told what the valves
actually received, and the compensators and PIDs track it so that handing back is bumpless.

The kinds differ only in the outer loop, an ``OuterLoop`` (pH error → base share): ``Strategy`` (the one object the
engine builds) does the rest — feedforward, inner loop (phplc/control/inner.py), backlash, holding — the same for
all. A new kind is one class satisfying ``OuterLoop`` (built from ``StrategyParams``; ``start_at`` for the bumpless
start, ``step`` once per scan with a valid pH, returning the share and its diagnostics in ``OuterOutput``), one
parameter type on ``StrategyParams`` (built in phplc/config.py), and one entry in ``OUTER_LOOPS``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import ClassVar, Protocol

from .backlash import ValvesParams, make_compensator
from .buffer import BufferEstimationParams, BufferEstimator
from .fuzzy import FuzzyParams
from .inner import FlowLoopsParams, InnerOutput, LeadLag, ValveFeedforward, make_inner
from .invariant import InvariantObserver, ModelParams
from .perscan import per_scan
from .pid import PidOutput, PidParams, make_pid
from .positioner import make_servo
from .titration import excess_base, titration_slope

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


@dataclass(frozen=True, slots=True)
class HybridParams:
    """The share loop and the operating point (``phplc.config.HybridConfig.to_params``; fields documented there)."""

    total_flow: float
    initial_base_share: float
    share_min: float
    share_max: float
    excess_per_share: float
    acid_feed_mol_l: float
    base_carbonate_per_naoh: float
    sulfate_k1: float
    sulfate_k2: float
    proportional_gain: float
    trim_rate: float
    trim_fast_rate: float | None
    trim_fast_error: float
    trim_band: float
    trim_slope_ph: float | None
    trim_arm_s: float
    bumpless_start: bool
    wild_acid: bool
    trim_hold_flow_error: float
    valve_open_acid_pct_per_flow: float
    valve_open_base_pct_per_flow: float


@dataclass(frozen=True, slots=True)
class ConductivityCellParams:
    """Kohlrausch's law κ = c·(Λ0 − K·√c) (``phplc.config.ConductivityCell.to_params``)."""

    lambda0: float
    kohlrausch_k: float


@dataclass(frozen=True, slots=True)
class FeedforwardParams:
    """``phplc.config.FeedforwardConfig.to_params``."""

    enabled: bool
    acid_cell: ConductivityCellParams
    base_cell: ConductivityCellParams
    filter_s: float
    step_threshold: float
    settle_s: float
    lead_s: float
    lag_s: float


@dataclass(frozen=True, slots=True)
class StrategyParams:
    """Everything the strategy reads, by config section (``phplc.config.Config.strategy_params`` builds it)."""

    kind: str  # a key of OUTER_LOOPS
    hybrid: HybridParams
    ph_pid: PidParams
    feedforward: FeedforwardParams
    fuzzy: FuzzyParams
    flow_loops: FlowLoopsParams
    valves: ValvesParams
    model: ModelParams
    buffer: BufferEstimationParams


def kohlrausch_concentration(cell: ConductivityCellParams, kappa: float) -> float:
    """Invert κ = c·(Λ0 − K·√c) for c (mol/L) by Newton's method on √c; NaN if κ is not usable."""
    if not (math.isfinite(kappa) and kappa >= 0.0):
        return NAN
    if kappa == 0.0:  # water: Newton's derivative vanishes at s = 0, but the answer is known
        return 0.0
    if cell.kohlrausch_k == 0.0:
        return kappa / cell.lambda0
    s = math.sqrt(kappa / cell.lambda0)  # √c from the dilute limit
    for _ in range(30):
        f = s * s * (cell.lambda0 - cell.kohlrausch_k * s) - kappa
        df = 2.0 * s * cell.lambda0 - 3.0 * cell.kohlrausch_k * s * s
        if df <= 0.0:
            return NAN
        step = f / df
        s -= step
        if abs(step) <= 1e-15 * max(s, 1e-300):
            break
    return s * s


class Feedforward:
    """Estimates feed concentrations from the tank conductivities and the stoichiometric base share.

    Each estimate is the cell's reading through Kohlrausch's law, low-passed by ``filter_s``. With
    ``step_threshold`` set, the share is computed from a held estimate instead: it jumps to the filtered one when
    that differs by more than the threshold (a new batch of reagent) and otherwise follows it through ``settle_s``,
    so the cells' noise reaches the valves only as slowly as ``settle_s`` lets it while a new batch still acts within
    the cell's damping and ``filter_s``.

    The share passes a lead–lag (``lead_s``/``lag_s``): a feed change enters the tank at once, but the cells see it
    through their damping and the flows follow through the flow loops, so a static feedforward is always late; the
    lead cancels the cells' damping (the instrument's figure), and the flows catch up sooner.
    """

    __slots__ = ("_dynamics", "_filtered", "_held", "cfg")

    def __init__(self, cfg: FeedforwardParams) -> None:
        self.cfg = cfg
        self._filtered = [NAN, NAN]  # acid, base: the filtered estimates
        self._held = [NAN, NAN]  # and the held ones the share is computed from (step_threshold > 0)
        self._dynamics = LeadLag(cfg.lead_s, cfg.lag_s)

    @property
    def estimates(self) -> tuple[float, float]:
        """(acid, base) concentrations the share is computed from, mol/L (NaN: none yet)."""
        used = self._held if self.cfg.step_threshold > 0.0 else self._filtered
        return used[0], used[1]

    def step(self, acid_kappa: float, base_kappa: float, dt: float) -> tuple[float, float, float]:
        """(acid conc, base conc, stoichiometric base share); NaN share if either estimate is unavailable."""
        cfg = self.cfg
        k = 1.0 - math.exp(-dt / cfg.filter_s)
        gated = cfg.step_threshold > 0.0
        ks = 1.0 - math.exp(-dt / cfg.settle_s) if gated else 0.0
        for i, (cell, kappa) in enumerate(((cfg.acid_cell, acid_kappa), (cfg.base_cell, base_kappa))):
            c = kohlrausch_concentration(cell, kappa)
            if not math.isfinite(c):
                continue
            f = self._filtered[i]
            f = self._filtered[i] = c if math.isnan(f) else f + k * (c - f)
            if gated:
                h = self._held[i]
                jump = math.isnan(h) or abs(f - h) > cfg.step_threshold * abs(h)
                self._held[i] = f if jump else h + ks * (f - h)
        c1, c2 = self.estimates
        if not (math.isfinite(c1) and math.isfinite(c2)) or c1 + c2 <= 0.0 or 2.0 * c1 + c2 <= 0.0:
            return c1, c2, NAN
        # H2SO4 is diprotic: stoichiometry F2·C2 = 2·F1·C1 with F1 + F2 fixed.
        return c1, c2, self._dynamics.step(2.0 * c1 / (2.0 * c1 + c2), dt)


class ShareLoop:
    """pH error → base share: characterized proportional path plus the fuzzy velocity trim.

    share = base + trim + (K·(x_sp − x) + x_sp)/E, with x = excess_base(pH, α̂), E = excess base per unit share;
    d(trim)/dt = r·(u/100)·g, u the fuzzy output on the pH error e and g the titration curve's secant
    slope between pH and setpoint, (x_sp − x)/(E·e) — the local slope at the setpoint when e → 0. The secant
    makes the trim an integral action on the excess-base error whose gain the fuzzy sets shape. r is trim_rate,
    or trim_fast_rate while |e| > trim_fast_error once e has stayed inside it for trim_arm_s since the last
    setpoint change (settled): a load change is integrated away fast, while near the setpoint, where the error is
    mostly noise, a fast integral would carry that noise into the next setpoint change, and on an approach it would
    overshoot. At setpoints where
    the curve is flatter than at ``trim_slope_ph`` the gain is scaled down by the ratio of the two slopes: a share
    bias learned there is too coarse for neutral, where it would be carried after the next setpoint change.
    """

    __slots__ = (
        "_armed",
        "_cache",
        "_cache_key",
        "_calm_s",
        "_fast_ok",
        "_setpoint",
        "_settled_s",
        "_start_share",
        "cfg",
        "trim",
    )

    def __init__(self, cfg: HybridParams) -> None:
        self.cfg = cfg
        self.trim = 0.0
        self._armed = False  # the error has been inside trim_band since start-up / the last setpoint change
        self._fast_ok = False  # since then the error has stayed inside trim_fast_error for trim_arm_s: settled,
        self._calm_s = 0.0  # so a departure is a load change; _calm_s: how long it has stayed inside
        self._settled_s = 0.0  # how long the error has stayed inside trim_band, while not armed
        self._start_share = NAN  # bumpless start: the share the first scan must produce
        self._setpoint = NAN
        # (x_sp, slope at the setpoint, gain factor) for the last (setpoint, E, sulfate): they change only with
        # those, not every scan.
        self._cache_key = (NAN, NAN, NAN, NAN)
        self._cache = (NAN, NAN, 1.0)

    def _setpoint_terms(
        self, setpoint: float, excess_per_share: float, sulfate: float, carbonate: float
    ) -> tuple[float, float, float]:
        """(x_sp, the titration slope at the setpoint, the trim's gain factor); see ``HybridParams.trim_slope_ph``."""
        key = (setpoint, excess_per_share, sulfate, carbonate)
        if key != self._cache_key:
            cfg = self.cfg
            k1, k2 = cfg.sulfate_k1, cfg.sulfate_k2
            x_sp = excess_base(setpoint, sulfate, k1, k2, carbonate)
            slope = titration_slope(setpoint, excess_per_share, sulfate, k1, k2, carbonate)
            factor = 1.0
            if cfg.trim_slope_ph is not None:
                ref = titration_slope(cfg.trim_slope_ph, excess_per_share, sulfate, k1, k2, carbonate)
                factor = min(1.0, ref / slope)
            self._cache_key, self._cache = key, (x_sp, slope, factor)
        return self._cache

    def start_at(self, share: float) -> None:
        """Make the next scan's share ``share`` (bumpless start from the measured flows)."""
        self._start_share = share

    def _path(self, x_sp: float, x: float, excess_per_share: float) -> float:
        """The characterized proportional path's share, (K·(x_sp − x) + x_sp)/E."""
        return (self.cfg.proportional_gain * (x_sp - x) + x_sp) / excess_per_share

    def rebase(
        self, ph: float, setpoint: float, excess_per_share: float, sulfate: float, old: float, new: float
    ) -> None:
        """The tank's believed carbonate changes from ``old`` to ``new`` (mol/L): move the trim by what that moves
        the characterized path at this pH and setpoint, so this scan's share is the same (bumpless)."""
        cfg = self.cfg
        ph = min(max(ph, 0.0), 14.0)

        def path(carbonate: float) -> float:
            x_sp = excess_base(setpoint, sulfate, cfg.sulfate_k1, cfg.sulfate_k2, carbonate)
            return self._path(
                x_sp, excess_base(ph, sulfate, cfg.sulfate_k1, cfg.sulfate_k2, carbonate), excess_per_share
            )

        self.trim += path(old) - path(new)

    def step(
        self,
        u: float,
        ph: float,
        setpoint: float,
        base: float,
        excess_per_share: float,
        dt: float,
        hold: bool,
        sulfate: float = 0.0,
        carbonate: float = 0.0,
    ) -> float:
        """``sulfate``: the tank's estimated total sulfate α (mol/L) for the characterizer (0: strong acid–base);
        ``carbonate``: its estimated total carbonate (the base feed's buffer).
        ``hold``: the flows do not follow their setpoints (start-up, saturation, override): do not integrate.
        After start-up or a setpoint change the trim waits until the error first comes inside ``trim_band``: during
        that approach the characterized path does the work (once the tank is neutral its history does not matter,
        the invariants are linear), so integrating would only wind up. Once armed it integrates everywhere, so a
        load change that the proportional path cannot remove is removed."""
        cfg = self.cfg
        # The characterizer lives on the aqueous pH scale; a garbled but finite reading must not overflow 10**pH.
        ph = min(max(ph, 0.0), 14.0)
        k1, k2 = cfg.sulfate_k1, cfg.sulfate_k2
        x_sp, slope_sp, g_factor = self._setpoint_terms(setpoint, excess_per_share, sulfate, carbonate)
        x = excess_base(ph, sulfate, k1, k2, carbonate)
        p = self._path(x_sp, x, excess_per_share)
        e = setpoint - ph
        g = ((x_sp - x) / (excess_per_share * e) if abs(e) > 1e-06 else slope_sp) * g_factor
        if setpoint != self._setpoint:
            self._setpoint = setpoint
            self._armed = False
            self._fast_ok = False
            self._calm_s = 0.0
            self._settled_s = 0.0
        if not self._armed:
            inside = abs(e) < cfg.trim_band
            self._settled_s = self._settled_s + dt if inside else 0.0
            self._armed = inside and self._settled_s >= cfg.trim_arm_s
        if math.isfinite(self._start_share):
            # Bumpless start: the trim takes what makes this scan's share the measured one.
            self.trim = self._start_share - base - p
            self._start_share = NAN
            hold = True
        hold = hold or not self._armed
        old = self.trim
        rate = cfg.trim_rate
        if cfg.trim_fast_rate is not None:
            if abs(e) <= cfg.trim_fast_error:
                self._calm_s += dt
                self._fast_ok = self._fast_ok or self._calm_s >= cfg.trim_arm_s
            else:
                self._calm_s = 0.0
                if self._fast_ok:
                    rate = cfg.trim_fast_rate
        trim = old if hold else old + rate * (u / 100.0) * g * dt
        # Anti-windup: integrating may not push the share beyond its limits, but the clamp never moves the trim to
        # cancel a saturated proportional path (after a visit to pH 12.7 that left a trim holding the share at its
        # limit back at the setpoint, for the hours the slow integral needs to unwind it).
        trim = min(max(trim, min(cfg.share_min - base - p, old)), max(cfg.share_max - base - p, old))
        # Nor may the trim alone ask for a share beyond the limits at zero error.
        p0 = x_sp / excess_per_share
        trim = min(max(trim, cfg.share_min - base - p0), cfg.share_max - base - p0)
        self.trim = trim
        return min(max(base + trim + p, cfg.share_min), cfg.share_max)


# --- the outer loops: pH error → base share, one class per kind ------------------------------------------------


@per_scan
class OuterInputs:
    """What an outer loop is given on a scan with a usable pH."""

    ph: float  # clamped to 0–14
    setpoint: float
    share: float  # last scan's share
    base: float  # the share the loop works around: the feedforward's, or hybrid.initial_base_share
    excess_per_share: float  # E, mol/L per unit share (measured with feedforward on)
    sulfate: float  # the tank's estimated total sulfate α, mol/L
    carbonate: float  # and its total carbonate
    overridden: bool  # safety overrode last scan's outputs: the share reached no valve, so do not integrate
    flows_off: bool  # last scan's flow setpoints are not being met (the cascade's reset windup)
    acid_flow: float  # the measured flows (NaN: bad), for a kind with a model of the tank
    base_flow: float
    acid_feed: float  # C1, mol/L of H2SO4 (measured with feedforward on)
    base_feed: float  # C2, mol/L of NaOH: E − 2·C1


@per_scan
class OuterOutput:
    share: float
    fuzzy_output: float  # NaN for a kind without a fuzzy block
    ph_pid: PidOutput | None  # the pH PID's components, for a kind that has one


class OuterLoop(Protocol):
    """pH error → base share, with a bumpless start and tracking of overrides (see the module docstring)."""

    #: Valves straight from the share through the valve characteristic: no flow loops, no flow setpoints, valves
    #: held while the pH is bad (the paper's fuzzy-only baseline); chosen at construction.
    open_loop: ClassVar[bool]

    @property
    def share_limits(self) -> tuple[float, float]:
        """The shares ``step`` can return."""
        ...

    def start_at(self, share: float) -> None:
        """Make the first scan's share ``share`` (the measured one: bumpless start)."""
        ...

    def step(self, x: OuterInputs, dt: float) -> OuterOutput: ...

    def rebuffer(self, x: OuterInputs, co2_per_naoh: float, carbonate: float) -> None:
        """The buffer belief changed to ``co2_per_naoh``: the tank's carbonate is now ``carbonate`` (``x`` has the
        old one); continue from this scan's share bumplessly."""
        ...


class HybridOuter:
    """``hybrid``: the fuzzy block's output is the share loop's velocity trim (``ShareLoop``)."""

    __slots__ = ("fuzzy", "loop")
    open_loop: ClassVar[bool] = False

    def __init__(self, p: StrategyParams) -> None:
        self.fuzzy = p.fuzzy.block()
        self.loop = ShareLoop(p.hybrid)

    @property
    def share_limits(self) -> tuple[float, float]:
        return self.loop.cfg.share_min, self.loop.cfg.share_max

    def start_at(self, share: float) -> None:
        self.loop.start_at(share)

    def step(self, x: OuterInputs, dt: float) -> OuterOutput:
        u = self.fuzzy.step(x.setpoint - x.ph).output
        hold = x.overridden or x.flows_off
        share = self.loop.step(u, x.ph, x.setpoint, x.base, x.excess_per_share, dt, hold, x.sulfate, x.carbonate)
        return OuterOutput(share, u, None)

    def rebuffer(self, x: OuterInputs, co2_per_naoh: float, carbonate: float) -> None:
        self.loop.rebase(x.ph, x.setpoint, x.excess_per_share, x.sulfate, x.carbonate, carbonate)


class FuzzyOuter(HybridOuter):
    """``fuzzy``: the hybrid's share, driving the valves open loop (the paper's experiment-3 baseline)."""

    __slots__ = ()
    open_loop: ClassVar[bool] = True


class PidOuter:
    """``pid``: one PID on pH whose output is the share (the classic baseline)."""

    __slots__ = ("ph_pid",)
    open_loop: ClassVar[bool] = False

    def __init__(self, p: StrategyParams) -> None:
        self.ph_pid = make_pid(p.ph_pid, p.hybrid.initial_base_share)
        self.ph_pid.track(self.ph_pid.last_output)

    @property
    def share_limits(self) -> tuple[float, float]:
        return self.ph_pid.output_limits

    def start_at(self, share: float) -> None:
        self.ph_pid.track(share)

    def step(self, x: OuterInputs, dt: float) -> OuterOutput:
        if x.overridden:
            self.ph_pid.track(x.share)  # hold the share, re-seed the integral for a bumpless return
        out = self.ph_pid.step(x.setpoint, x.ph, dt)
        return OuterOutput(out.output, NAN, out)

    def rebuffer(self, x: OuterInputs, co2_per_naoh: float, carbonate: float) -> None:
        """No characterizer: nothing to re-base."""


class ModelOuter:
    """``model``: the reaction-invariant observer and its law (phplc/control/invariant.py); no fuzzy, no PID.

    It keeps no integrator of its own (the observer's disturbance estimate is its integral action, driven by the
    innovation), so an override or saturation needs no tracking: the observer follows the measured flows whatever
    the valves were given.
    """

    __slots__ = ("_limits", "_start_share", "co2_per_naoh", "observer", "total_flow")
    open_loop: ClassVar[bool] = False

    def __init__(self, p: StrategyParams) -> None:
        h = p.hybrid
        self.observer = InvariantObserver(p.model, h.sulfate_k1, h.sulfate_k2)
        self._limits = (h.share_min, h.share_max)
        self.total_flow = h.total_flow
        self.co2_per_naoh = h.base_carbonate_per_naoh
        self._start_share = NAN

    @property
    def share_limits(self) -> tuple[float, float]:
        return self._limits

    def start_at(self, share: float) -> None:
        self._start_share = share

    def step(self, x: OuterInputs, dt: float) -> OuterOutput:
        feeds = (x.acid_feed, x.base_feed, self.co2_per_naoh)
        obs = self.observer
        if not obs.started:
            # The tank taken as settled at the measured pH and the share it runs at (or starts from).
            bumpless = math.isfinite(self._start_share)
            s = self._start_share if bumpless else x.share
            obs.start(x.ph, (1.0 - s) * feeds[0], s * feeds[1] * feeds[2])
            if bumpless:
                return OuterOutput(s, NAN, None)
        else:
            obs.predict((x.acid_flow, x.base_flow), feeds, dt)
            obs.correct(x.ph, dt)
        share = obs.share_for(x.setpoint, self.total_flow, feeds)
        return OuterOutput(min(max(share, self._limits[0]), self._limits[1]), NAN, None)

    def rebuffer(self, x: OuterInputs, co2_per_naoh: float, carbonate: float) -> None:
        if self.co2_per_naoh > 0.0:
            self.observer.rebuffer(co2_per_naoh / self.co2_per_naoh, self.total_flow, x.setpoint)  # the law's flow
            self.co2_per_naoh = co2_per_naoh


#: ``strategy.kind`` → its outer loop: the one list of kinds (phplc/config.py checks its own against it).
OUTER_LOOPS: Mapping[str, Callable[[StrategyParams], OuterLoop]] = {
    "hybrid": HybridOuter,
    "fuzzy": FuzzyOuter,
    "pid": PidOuter,
    "model": ModelOuter,
}


class Strategy:
    """The strategy the engine runs: the kind's outer loop (``OUTER_LOOPS``), then the inner structure
    ``flow_loops.structure`` names (``direct`` for an open-loop kind), then backlash compensation."""

    def __init__(self, params: StrategyParams) -> None:
        self.kind = params.kind
        self.hybrid = h = params.hybrid
        self.outer = OUTER_LOOPS[params.kind](params)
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
        tol = self.hybrid.trim_hold_flow_error
        acid_sp, base_sp = self._flow_setpoints(self._share, x.acid_flow)
        base_ok = abs(x.base_flow - base_sp) <= tol * self.base_range
        return not (base_ok and (self.hybrid.wild_acid or abs(x.acid_flow - acid_sp) <= tol * self.acid_range))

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
        self, x: ProcessInputs, setpoint: float, dt: float, applied: tuple[float, float] | None = None
    ) -> StrategyOutput:
        """One scan. ``applied``: the valve commands actually written last scan, if safety overrode them."""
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
            out = self.outer.step(ox, dt)
            self._share, u, ph_out = out.share, out.fuzzy_output, out.ph_pid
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
        return StrategyOutput(
            acid_valve=self.acid_comp.step(acid_valve, dt),
            base_valve=self.base_comp.step(base_valve, dt),
            fuzzy_output=u,
            base_share=share,
            feedforward_share=self._ff_share,
            acid_flow_sp=acid_sp,
            base_flow_sp=base_sp,
            acid_pid=inner.acid_pid,
            base_pid=inner.base_pid,
            ph_pid=ph_out,
            acid_conc_est=c1,
            base_conc_est=c2,
            holding=holding or inner.holding,
            co2_per_naoh=self.co2_per_naoh if self.buffer is not None else NAN,
        )
