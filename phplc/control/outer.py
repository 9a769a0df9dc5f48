"""The outer loops: pH error → base share, one class per ``strategy.kind`` behind ``OuterLoop`` (``OUTER_LOOPS``).

``hybrid`` and ``fuzzy`` share ``ShareLoop`` (the characterized proportional path plus the fuzzy velocity trim),
``pid`` is one PID on pH, ``model`` the reaction-invariant observer and its law (phplc/control/invariant.py).
``control.strategy.Strategy`` runs the kind's loop inside what every kind has in common; the loops are built from
``StrategyParams``, everything the strategy reads, by config section.

The velocity form and its titration-gain schedule are explained in docs/strategy.md: the fuzzy output is a *rate*,
so the share stops moving only at zero error (the zero steady-state offset of the paper's Table 3 note), and that
rate is scaled by the local inverse slope of the sulfate titration curve so the loop gain stays about the same from
pH 3 to pH 11, where the process gain varies by four orders of magnitude.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import ClassVar, Protocol

from .adapt import AdaptParams
from .backlash import ValvesParams
from .buffer import BufferEstimationParams
from .curve import TitrationCurve
from .feedforward import FeedforwardParams
from .fuzzy import FuzzyParams
from .inner import FlowLoopsParams
from .invariant import CurveObserver, InvariantObserver, ModelParams
from .perscan import per_scan
from .pid import PidOutput, PidParams, make_pid
from .titration import excess_base, titration_slope

NAN = math.nan


@dataclass(frozen=True, slots=True)
class HybridParams:
    """The share loop and the operating point (``phplc.strategy_config.HybridConfig.to_params``, where each field is
    documented)."""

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
    curve: TitrationCurve | None = None  # the lab titration curve in place of the sulfate–carbonate formula
    adapt: AdaptParams | None = None  # its online correction (phplc/control/adapt.py); None: off


class ShareLoop:
    """pH error → base share: characterized proportional path plus the fuzzy velocity trim.

    share = base + trim + (K·(x_sp − x) + x_sp)/E, with x = excess_base(pH, α̂), E = excess base per unit share;
    with a lab curve (``curve``) x/E is the curve's share at the pH less initial_base_share (the stoichiometric share
    of the lab's feeds, which the feedforward's base replaces as measured) and E is 1, so at zero error the share is
    the curve's at the setpoint, moved by what the feedforward sees the feeds move;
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
        "curve",
        "trim",
    )

    def __init__(self, cfg: HybridParams, curve: TitrationCurve | None = None) -> None:
        self.cfg = cfg
        self.curve = curve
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
        if key != self._cache_key and self.curve is not None:
            c = self.curve  # in share (E = 1): the curve's share less the nominal stoichiometric one
            slope = c.dshare_dph(setpoint)
            factor = 1.0 if self.cfg.trim_slope_ph is None else min(1.0, c.dshare_dph(self.cfg.trim_slope_ph) / slope)
            self._cache_key, self._cache = key, (c.share_at(setpoint) - self.cfg.initial_base_share, slope, factor)
        elif key != self._cache_key:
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
        the characterized path at this pH and setpoint, so this scan's share is the same (bumpless). A lab curve has
        no carbonate term: nothing moves."""
        cfg = self.cfg
        if self.curve is not None:
            return
        ph = min(max(ph, 0.0), 14.0)

        def path(carbonate: float) -> float:
            x_sp = excess_base(setpoint, sulfate, cfg.sulfate_k1, cfg.sulfate_k2, carbonate)
            return self._path(
                x_sp, excess_base(ph, sulfate, cfg.sulfate_k1, cfg.sulfate_k2, carbonate), excess_per_share
            )

        self.trim += path(old) - path(new)

    def recurve(self, ph: float, setpoint: float, curve: TitrationCurve) -> None:
        """The lab curve is replaced by ``curve`` (the adaptation's): move the trim by what that moves the
        characterized path at this pH and setpoint, so this scan's share is the same (bumpless)."""
        if self.curve is None:
            return
        ph, ibs = min(max(ph, 0.0), 14.0), self.cfg.initial_base_share

        def path(c: TitrationCurve) -> float:
            return self._path(c.share_at(setpoint) - ibs, c.share_at(ph) - ibs, 1.0)

        self.trim += path(self.curve) - path(curve)
        self.curve = curve
        self._cache_key = (NAN, NAN, NAN, NAN)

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
        if self.curve is not None:  # the curve's share offset: x/E directly, the sulfate and carbonate in the curve
            excess_per_share = 1.0
            x_sp, slope_sp, g_factor = self._setpoint_terms(setpoint, 1.0, 0.0, 0.0)
            x = self.curve.share_at(ph) - cfg.initial_base_share
        else:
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

    def recurve(self, x: OuterInputs, curve: TitrationCurve) -> None:
        """The lab curve is replaced by ``curve`` (the adaptation learnt a point); continue bumplessly."""
        ...

    def curve_share(self, x: OuterInputs, measured: float) -> float:
        """The ``measured`` base share on the lab curve's axis (what the curve must give at this pH): NaN for a
        kind without a curve."""
        ...


class HybridOuter:
    """``hybrid``: the fuzzy block's output is the share loop's velocity trim (``ShareLoop``)."""

    __slots__ = ("fuzzy", "loop")
    open_loop: ClassVar[bool] = False

    def __init__(self, p: StrategyParams) -> None:
        self.fuzzy = p.fuzzy.block()
        self.loop = ShareLoop(p.hybrid, p.curve)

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

    def recurve(self, x: OuterInputs, curve: TitrationCurve) -> None:
        self.loop.recurve(x.ph, x.setpoint, curve)

    def curve_share(self, x: OuterInputs, measured: float) -> float:
        """The curve enters the share as an offset from initial_base_share added to the base (the feedforward's):
        what the curve must give is the measured share less what the base moved."""
        return measured - (x.base - self.loop.cfg.initial_base_share)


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

    def recurve(self, x: OuterInputs, curve: TitrationCurve) -> None:
        """No characterizer: nothing to re-base."""

    def curve_share(self, x: OuterInputs, measured: float) -> float:
        return NAN


class ModelOuter:
    """``model``: the reaction-invariant observer and its law (phplc/control/invariant.py); no fuzzy, no PID.

    It keeps no integrator of its own (the observer's disturbance estimate is its integral action, driven by the
    innovation), so an override or saturation needs no tracking: the observer follows the measured flows whatever
    the valves were given. With a lab curve the observer is ``CurveObserver`` (the tank's base share in place of the
    three invariants).
    """

    __slots__ = ("_limits", "_start_share", "co2_per_naoh", "observer", "total_flow")
    open_loop: ClassVar[bool] = False

    def __init__(self, p: StrategyParams) -> None:
        h = p.hybrid
        self.observer: InvariantObserver | CurveObserver = (
            InvariantObserver(p.model, h.sulfate_k1, h.sulfate_k2)
            if p.curve is None
            else CurveObserver(p.model, p.curve)
        )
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

    def recurve(self, x: OuterInputs, curve: TitrationCurve) -> None:
        if isinstance(self.observer, CurveObserver):
            self.observer.recurve(curve, self.total_flow, x.setpoint)

    def curve_share(self, x: OuterInputs, measured: float) -> float:
        """The observer's state is the tank's base share itself."""
        return measured


#: ``strategy.kind`` → its outer loop: the one list of kinds (phplc/strategy_config.py checks its own against it).
OUTER_LOOPS: Mapping[str, Callable[[StrategyParams], OuterLoop]] = {
    "hybrid": HybridOuter,
    "fuzzy": FuzzyOuter,
    "pid": PidOuter,
    "model": ModelOuter,
}
