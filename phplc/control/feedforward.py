"""The conductivity feedforward: the feed concentrations from the tank's two conductivity cells (Kohlrausch's law),
and the base share they call for, which ``control.strategy.Strategy`` works the outer loop around when
``strategy.feedforward.enabled``.

The share is H2SO4's stoichiometry from the two estimates, or, with a reference (a lab curve's share at the
setpoint and the cells' estimates when it held), the reference's base/acid volume ratio scaled by the estimates:
at a given pH the volume of base a volume of acid needs is proportional to the acid's strength and inversely to the
base's, whatever the chemistry, so ρ = s/(1 − s) = ρ_ref·(c1/c1_ref)/(c2/c2_ref). The cells need only read in
proportion to the feeds, not know their acid: on an acetic/HCl feed read through H2SO4's calibration the
stoichiometric formula moves the share by a third of what a feed step needs (its slope s(1 − s) is taken at its
own 0.09 instead of the plant's 0.52).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .inner import LeadLag

NAN = math.nan


@dataclass(frozen=True, slots=True)
class ConductivityCellParams:
    """Kohlrausch's law κ = c·(Λ0 − K·√c) (``phplc.strategy_config.ConductivityCell.to_params``)."""

    lambda0: float
    kohlrausch_k: float


@dataclass(frozen=True, slots=True)
class FeedforwardReference:
    """The share the plant needs at the setpoint, and the cells' estimates (mol/L) when it needs it."""

    share: float
    acid_mol_l: float
    base_mol_l: float

    def share_for(self, c1: float, c2: float) -> float:
        """The share for the estimates ``c1``, ``c2``: the reference's base/acid ratio scaled by them."""
        s = self.share
        rho = s / (1.0 - s) * (c1 / self.acid_mol_l) * (self.base_mol_l / c2)
        return rho / (1.0 + rho)


@dataclass(frozen=True, slots=True)
class FeedforwardParams:
    """``phplc.strategy_config.FeedforwardConfig.to_params``."""

    enabled: bool
    acid_cell: ConductivityCellParams
    base_cell: ConductivityCellParams
    filter_s: float
    step_threshold: float
    settle_s: float
    lead_s: float
    lag_s: float
    reference: FeedforwardReference | None = None  # None: H2SO4's stoichiometry


def kohlrausch_concentration(cell: ConductivityCellParams, kappa: float) -> float:
    """Invert κ = c·(Λ0 − K·√c) for c (mol/L) by Newton's method on √c; NaN if κ is not usable."""
    if not (math.isfinite(kappa) and kappa >= 0.0):
        return NAN
    if kappa == 0.0:  # water: Newton's derivative vanishes at s = 0, but the answer is known
        return 0.0
    l0, kk = cell.lambda0, cell.kohlrausch_k  # read once: the loop runs every scan for both cells
    if kk == 0.0:
        return kappa / l0
    s = math.sqrt(kappa / l0)  # √c from the dilute limit
    for _ in range(30):
        f = s * s * (l0 - kk * s) - kappa
        df = 2.0 * s * l0 - 3.0 * kk * s * s
        if df <= 0.0:
            return NAN
        step = f / df
        s -= step
        if abs(step) <= 1e-15 * (s if s >= 1e-300 else 1e-300):
            break
    return s * s


class Feedforward:
    """Estimates feed concentrations from the tank conductivities and the base share they call for (see the module).

    Each estimate is the cell's reading through Kohlrausch's law, low-passed by ``filter_s``. With
    ``step_threshold`` set, the share is computed from a held estimate instead: it jumps to the filtered one when
    that differs by more than the threshold (a new batch of reagent) and otherwise follows it through ``settle_s``,
    so the cells' noise reaches the valves only as slowly as ``settle_s`` lets it while a new batch still acts within
    the cell's damping and ``filter_s``.

    The share passes a lead–lag (``lead_s``/``lag_s``): a feed change enters the tank at once, but the cells see it
    through their damping and the flows follow through the flow loops, so a static feedforward is always late; the
    lead cancels the cells' damping (the instrument's figure), and the flows catch up sooner.
    """

    __slots__ = ("_dt", "_dynamics", "_filtered", "_held", "_k", "_ks", "cfg")

    def __init__(self, cfg: FeedforwardParams) -> None:
        self.cfg = cfg
        self._filtered = [NAN, NAN]  # acid, base: the filtered estimates
        self._held = [NAN, NAN]  # and the held ones the share is computed from (step_threshold > 0)
        self._dynamics = LeadLag(cfg.lead_s, cfg.lag_s)
        # The filters' gains for the last dt: the scan period rarely changes, so the exp()s are not redone.
        self._dt = NAN
        self._k = self._ks = 0.0

    @property
    def estimates(self) -> tuple[float, float]:
        """(acid, base) concentrations the share is computed from, mol/L (NaN: none yet)."""
        used = self._held if self.cfg.step_threshold > 0.0 else self._filtered
        return used[0], used[1]

    def _track(self, i: int, c: float, k: float, ks: float) -> None:
        """Cell ``i``'s concentration ``c`` into its filtered (and, gated, held) estimate."""
        f = self._filtered[i]
        f = self._filtered[i] = c if math.isnan(f) else f + k * (c - f)
        threshold = self.cfg.step_threshold
        if threshold > 0.0:
            h = self._held[i]
            jump = math.isnan(h) or abs(f - h) > threshold * abs(h)
            self._held[i] = f if jump else h + ks * (f - h)

    def step(self, acid_kappa: float, base_kappa: float, dt: float) -> tuple[float, float, float]:
        """(acid conc, base conc, stoichiometric base share); NaN share if either estimate is unavailable."""
        cfg = self.cfg
        if dt != self._dt:
            self._dt = dt
            self._k = 1.0 - math.exp(-dt / cfg.filter_s)
            self._ks = 1.0 - math.exp(-dt / cfg.settle_s) if cfg.step_threshold > 0.0 else 0.0
        k, ks = self._k, self._ks
        c = kohlrausch_concentration(cfg.acid_cell, acid_kappa)
        if math.isfinite(c):
            self._track(0, c, k, ks)
        c = kohlrausch_concentration(cfg.base_cell, base_kappa)
        if math.isfinite(c):
            self._track(1, c, k, ks)
        used = self._held if cfg.step_threshold > 0.0 else self._filtered
        c1, c2 = used[0], used[1]
        if not (math.isfinite(c1) and math.isfinite(c2)) or c1 + c2 <= 0.0 or 2.0 * c1 + c2 <= 0.0:
            return c1, c2, NAN
        ref = cfg.reference
        if ref is not None:
            if c2 <= 0.0:  # no base to scale by: no share (the strategy keeps the last)
                return c1, c2, NAN
            return c1, c2, self._dynamics.step(ref.share_for(c1, c2), dt)
        # H2SO4 is diprotic: stoichiometry F2·C2 = 2·F1·C1 with F1 + F2 fixed.
        return c1, c2, self._dynamics.step(2.0 * c1 / (2.0 * c1 + c2), dt)
