"""The titration characterizer: the excess strong base of a sulfate (and carbonate) solution as a function of pH.

The strategies work in this variable because the tank's mass balance is linear in it where the pH scale is not
(docs/strategy.md): the hybrid's characterized path and trim gain, and the ``model`` strategy's observer
(phplc/control/invariant.py), which also inverts it.
"""

from __future__ import annotations

import math

LN10 = math.log(10.0)


CARBONATE_K1 = 10.0**-6.35
"""First dissociation constant of carbonic acid, 25 °C (pK 6.35)."""
CARBONATE_K2 = 10.0**-10.33
"""Second dissociation constant of carbonic acid, 25 °C (pK 10.33)."""


def _carbonate_held(h: float, k1: float, k2: float) -> float:
    """n̄ of carbonate at [H⁺] = h: the protons it has given up, [HCO3⁻] + 2·[CO3²⁻] per unit total."""
    return (k1 * h + 2.0 * k1 * k2) / (h * h + k1 * h + k1 * k2)


def _carbonate_sensitivity(h: float, k1: float, k2: float) -> float:
    """h·dn̄/dh of carbonate: how fast that number moves with the pH (for the titration slope only)."""
    n = k1 * h + 2.0 * k1 * k2
    d = h * h + k1 * h + k1 * k2
    return h * (k1 * d - n * (2.0 * h + k1)) / (d * d)


def excess_base(
    ph: float,
    sulfate: float = 0.0,
    k1: float = 1e3,
    k2: float = 0.012,
    carbonate: float = 0.0,
    ck1: float = CARBONATE_K1,
    ck2: float = CARBONATE_K2,
) -> float:
    """The titration characterizer: excess strong base β − 2α (mol/L) of a sulfate solution at ``ph``.

    From the charge balance of the paper's model (eqs. 5–10): β − 2α = [OH⁻] − [H⁺] − [HSO4⁻] − 2[H2SO4]. It is
    linear in the reagent ratio, which makes the loop linear where the pH scale is not. Exact given the tank's total
    sulfate α (``sulfate``); the strategy estimates α from the acid share and concentration. With ``sulfate`` 0 it
    is the strong acid–strong base curve, which below pH 6 sees only ~40 % of the acid and puts sulfate's
    equivalence point at pH 7.25 instead of 7. ``carbonate``: the tank's total carbonate (the buffer a NaOH feed
    takes up from air), which holds back [HCO3⁻] + 2·[CO3²⁻] of the base.
    """
    h = 10.0 ** (-ph)
    x = 10.0 ** (ph - 14.0) - h
    if sulfate > 0.0:  # the acid sulfate holds back from the free [H⁺]: [HSO4⁻] + 2·[H2SO4]
        x -= sulfate * (k1 * h + 2.0 * h * h) / (h * h + k1 * h + k1 * k2)
    if carbonate > 0.0:
        x += carbonate * _carbonate_held(h, ck1, ck2)
    return float(x)


def titration_slope(
    ph: float,
    excess_per_share: float,
    sulfate: float = 0.0,
    k1: float = 1e3,
    k2: float = 0.012,
    carbonate: float = 0.0,
    ck1: float = CARBONATE_K1,
    ck2: float = CARBONATE_K2,
) -> float:
    """Base share change per pH unit at ``ph`` on the titration curve: d(share)/d(pH) = d(excess_base)/dpH / E."""
    h = 10.0 ** (-ph)
    slope = 10.0 ** (ph - 14.0) + h
    if sulfate > 0.0:
        # d/dpH of −α·(k1·h + 2h²)/(h² + k1·h + k1·k2), with dh/dpH = −ln10·h.
        n = k1 * h + 2.0 * h * h
        d = h * h + k1 * h + k1 * k2
        dn = k1 + 4.0 * h
        dd = 2.0 * h + k1
        slope += sulfate * h * (dn * d - n * dd) / (d * d)
    if carbonate > 0.0:  # d/dpH of C·n̄(h) = −ln10·C·h·dn̄/dh
        slope -= carbonate * _carbonate_sensitivity(h, ck1, ck2)
    return float(LN10 * slope / excess_per_share)
