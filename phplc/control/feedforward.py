"""The conductivity feedforward: the feed concentrations from the tank's two conductivity cells (Kohlrausch's law),
and the stoichiometric base share they call for, which ``control.strategy.Strategy`` works the outer loop around
when ``strategy.feedforward.enabled``.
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
