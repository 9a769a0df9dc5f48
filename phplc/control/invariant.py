"""The ``model`` strategy's core: a reaction-invariant observer of the mixer tank and a control law in its space.

The tank's state is three reaction invariants (mol/L): x, the excess of strong base over strong acid equivalents
(β − 2α of the paper; linear in the mix, so the tank's mass balance is linear in it), α, total sulfate, and c, total
carbonate (the buffer a NaOH feed takes up from air). The pH is a static function of them (``excess_base``); only x
is controlled, α and c shape the titration curve (Wright & Kravaris 1991, strong-acid equivalents; Henson & Seborg
1994, the invariants of this plant's chemistry).

Each scan the observer

1. predicts the invariants from the measured flows and the feed compositions (the mass balance of a well-mixed tank
   of known volume, exact for flows held over the scan), plus an estimated disturbance rate d on x (what the model
   does not know: a feed concentration off its estimate, a valve passing more than its meter says, a buffer);
2. predicts the electrode's reading through its first-order lag;
3. corrects x and d from the innovation (measured − predicted reading), mapped to x by the titration curve's slope
   at the predicted reading: x within ``observer_time_s``, d within ``disturbance_time_s``.

The law then asks for the base share that makes the predicted x approach its setpoint value, excess_base(pH_sp), as
a first-order response of time constant ``closed_loop_time_s``: the mass balance solved for the share. It has no
integrator of its own: d is the integral action, and it is an estimate of the plant driven by the innovation, not by
the control error, so saturation or a safety override cannot wind it up. At steady state the innovation is zero, so
the pH is the setpoint whatever the carbonate belief: a wrong buffer belief costs dynamics, never offset.

With a lab titration curve (``CurveObserver``) the one invariant is the tank's base share s, the fraction of its
content that came from the base feed: linear in the mix like x (x = s·E − 2·C1 for feeds held at the lab's), its
pH the curve's at s, the sulfate and carbonate already in the curve. The observer and law are the same with s for
x; a feed off the lab's strength is a disturbance d, learned as above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .curve import TitrationCurve
from .titration import excess_base, titration_slope

__all__ = ["CurveObserver", "InvariantObserver", "ModelParams", "ph_at_excess"]


@dataclass(frozen=True, slots=True)
class ModelParams:
    """The ``model`` strategy (``phplc.strategy_config.ModelConfig.to_params``; fields documented there)."""

    tank_volume: float
    flow_time_unit_s: float
    electrode_tau_s: float
    observer_time_s: float
    disturbance_time_s: float
    closed_loop_time_s: float


def ph_at_excess(
    x: float, sulfate: float, carbonate: float, k1: float, k2: float, guess: float = 7.0, tol: float = 1e-10
) -> float:
    """The pH at which ``excess_base`` equals ``x``: safeguarded Newton on a bracket of 0–14 (it is increasing)."""
    lo, hi = 0.0, 14.0
    p = min(max(guess, lo), hi)
    for _ in range(80):
        f = excess_base(p, sulfate, k1, k2, carbonate) - x
        if f > 0.0:
            hi = p
        else:
            lo = p
        d = titration_slope(p, 1.0, sulfate, k1, k2, carbonate)
        q = p - f / d if d > 0.0 else math.nan
        if not lo < q < hi:  # Newton left the bracket (or the curve is flat there): bisect
            q = 0.5 * (lo + hi)
        if abs(q - p) <= tol:
            return q
        p = q
    return p


def _inflow(flows: tuple[float, float], dt: float, p: ModelParams) -> tuple[float, float, float, float] | None:
    """(acid, base, total flow, the tank's decay factor over ``dt``) for both observers' mixing; None when the
    mixing is unknown (a bad flow reading: hold) or nothing flows."""
    f1, f2 = flows
    if not (math.isfinite(f1) and math.isfinite(f2)):
        return None
    f1, f2 = max(f1, 0.0), max(f2, 0.0)
    total = f1 + f2
    if total <= 0.0:
        return None
    return f1, f2, total, math.exp(-total / p.flow_time_unit_s * dt / p.tank_volume)


class InvariantObserver:
    """The tank's invariants and the electrode's reading, predicted from flows and corrected from the pH.

    Flows are in the flow tags' units (``flow_time_unit_s`` seconds per their time unit, e.g. 60 for L/min) and the
    volume in the same volume unit; concentrations in mol/L.
    """

    __slots__ = ("alpha", "carbonate", "d", "k1", "k2", "model_ph", "p", "reading", "x")

    def __init__(self, p: ModelParams, k1: float, k2: float) -> None:
        self.p, self.k1, self.k2 = p, k1, k2
        self.x = self.alpha = self.carbonate = math.nan
        self.d = 0.0  # mol/L/s on x
        self.model_ph = self.reading = math.nan

    @property
    def started(self) -> bool:
        return math.isfinite(self.x)

    def start(self, ph: float, alpha: float, carbonate: float) -> None:
        """Start at the measured pH, taken as settled, with the tank's sulfate and carbonate as estimated."""
        self.alpha, self.carbonate = alpha, carbonate
        self.x = excess_base(ph, alpha, self.k1, self.k2, carbonate)
        self.model_ph = self.reading = ph
        self.d = 0.0

    def predict(self, flows: tuple[float, float], feeds: tuple[float, float, float], dt: float) -> None:
        """Mix the tank for ``dt`` with (acid, base) ``flows`` of feeds (C1 H2SO4, C2 NaOH, CO2 per NaOH)."""
        mix = _inflow(flows, dt, self.p)
        if mix is not None:
            f1, f2, total, k = mix
            c1, c2, co2 = feeds
            x_in = (f2 * c2 - 2.0 * f1 * c1) / total
            a_in = f1 * c1 / total
            c_in = f2 * c2 * co2 / total
            self.x = x_in + (self.x - x_in) * k
            self.alpha = a_in + (self.alpha - a_in) * k
            self.carbonate = c_in + (self.carbonate - c_in) * k
        self.x += self.d * dt
        self.model_ph = ph_at_excess(self.x, self.alpha, self.carbonate, self.k1, self.k2, self.model_ph)
        a = math.exp(-dt / self.p.electrode_tau_s)
        self.reading = self.model_ph + (self.reading - self.model_ph) * a

    def correct(self, ph: float, dt: float) -> None:
        """Move the estimate toward what the electrode reads."""
        p = self.p
        innovation = ph - self.reading
        slope = titration_slope(self.reading, 1.0, self.alpha, self.k1, self.k2, self.carbonate)  # mol/L per pH
        dx = innovation * slope
        g = min(dt / p.observer_time_s, 1.0)
        self.x += g * dx
        self.reading += g * innovation
        self.d += g * dx / p.disturbance_time_s

    def rebuffer(self, scale: float, flow: float, setpoint: float) -> None:
        """The feed's CO2 belief is scaled by ``scale``: scale the tank's carbonate with it and re-read x from the
        pH the model holds (so the predicted reading does not jump); then move d by what keeps the tank's balance at
        ``flow`` (the law's total flow) and the law's pull toward ``setpoint`` where they were, so this scan's share is
        unchanged: the change costs no bump, and the innovation takes it from there."""
        if not (self.started and math.isfinite(scale) and scale >= 0.0):
            return
        p = self.p
        x_sp = excess_base(setpoint, self.alpha, self.k1, self.k2, self.carbonate)
        self.carbonate *= scale
        x = excess_base(self.model_ph, self.alpha, self.k1, self.k2, self.carbonate)
        dx_sp = excess_base(setpoint, self.alpha, self.k1, self.k2, self.carbonate) - x_sp
        dx = x - self.x
        self.d += dx * flow / p.flow_time_unit_s / p.tank_volume + (dx_sp - dx) / p.closed_loop_time_s
        self.x = x

    def share_for(self, setpoint: float, total_flow: float, feeds: tuple[float, float, float]) -> float:
        """The base share of ``total_flow`` that moves x toward excess_base(setpoint) at the law's time constant."""
        p = self.p
        c1, c2, _ = feeds
        x_sp = excess_base(setpoint, self.alpha, self.k1, self.k2, self.carbonate)
        rate = (x_sp - self.x) / p.closed_loop_time_s - self.d  # what the inflow must do to x, mol/L/s
        per_s = total_flow / p.flow_time_unit_s / p.tank_volume  # 1/s
        x_acid, x_base = -2.0 * c1, c2
        # rate = per_s·((1 − s)·x_acid + s·x_base − x), solved for s
        return (rate / per_s + self.x - x_acid) / (x_base - x_acid)


class CurveObserver:
    """``InvariantObserver`` on a lab curve: the tank's base share s (its pH the curve's), the same observer and law.

    The feeds' concentrations do not enter (the curve holds them as the lab had them); their change is learned as the
    disturbance d (1/s on s). The same interface as ``InvariantObserver``, so ``ModelOuter`` runs either.
    """

    __slots__ = ("curve", "d", "model_ph", "p", "reading", "x")

    def __init__(self, p: ModelParams, curve: TitrationCurve) -> None:
        self.p, self.curve = p, curve
        self.x = math.nan  # the tank's base share
        self.d = 0.0
        self.model_ph = self.reading = math.nan

    @property
    def started(self) -> bool:
        return math.isfinite(self.x)

    def start(self, ph: float, alpha: float, carbonate: float) -> None:
        """Start at the measured pH, taken as settled (``alpha``, ``carbonate``: not used, the curve has them)."""
        self.x = self.curve.share_at(ph)
        self.model_ph = self.reading = ph
        self.d = 0.0

    def predict(self, flows: tuple[float, float], feeds: tuple[float, float, float], dt: float) -> None:
        """Mix the tank for ``dt`` with (acid, base) ``flows``: s moves toward the inflow's base share."""
        mix = _inflow(flows, dt, self.p)
        if mix is not None:
            _, f2, total, k = mix
            s_in = f2 / total
            self.x = s_in + (self.x - s_in) * k
        self.x += self.d * dt
        self.model_ph = self.curve.ph_at(self.x)
        a = math.exp(-dt / self.p.electrode_tau_s)
        self.reading = self.model_ph + (self.reading - self.model_ph) * a

    def correct(self, ph: float, dt: float) -> None:
        """Move the estimate toward what the electrode reads (the innovation mapped by the curve's slope)."""
        p = self.p
        innovation = ph - self.reading
        dx = innovation * self.curve.dshare_dph(self.reading)
        g = min(dt / p.observer_time_s, 1.0)
        self.x += g * dx
        self.reading += g * innovation
        self.d += g * dx / p.disturbance_time_s

    def rebuffer(self, scale: float, flow: float, setpoint: float) -> None:
        """No buffer belief to change: the curve holds the buffer (check-config refuses the online estimate)."""

    def recurve(self, curve: TitrationCurve, flow: float, setpoint: float) -> None:
        """The curve is replaced by ``curve`` (the adaptation's): re-read s from the pH the model holds, so the
        predicted reading does not jump, and move d by what keeps the law's share at ``flow`` and ``setpoint`` where
        it was (as ``InvariantObserver.rebuffer``): bumpless, and the innovation takes it from there."""
        if self.started:
            p = self.p
            x = curve.share_at(self.model_ph)
            dx, dx_sp = x - self.x, curve.share_at(setpoint) - self.curve.share_at(setpoint)
            self.d += dx * flow / p.flow_time_unit_s / p.tank_volume + (dx_sp - dx) / p.closed_loop_time_s
            self.x = x
        self.curve = curve

    def share_for(self, setpoint: float, total_flow: float, feeds: tuple[float, float, float]) -> float:
        """The base share of ``total_flow`` that moves s toward the curve's share at ``setpoint``."""
        p = self.p
        rate = (self.curve.share_at(setpoint) - self.x) / p.closed_loop_time_s - self.d
        per_s = total_flow / p.flow_time_unit_s / p.tank_volume
        # rate = per_s·(share − s), solved for the share
        return rate / per_s + self.x
