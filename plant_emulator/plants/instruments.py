"""The plant's instruments (paper Table 1): 4–20 mA transmitter ranges, the electrode lag, conductivity.

Everything here is deterministic: noise enters as standard-normal draws passed in by the caller, which owns
the one random generator and draws in a fixed order, so a seed reproduces a run bit for bit.

Conductivity of a feed tank (Kohlrausch's law, dilute strong electrolytes at 25 °C)::

    κ [mS/cm] = c [mol/L] · (Λ0 − K·√c)        (Λ in S·cm²/mol; c·Λ/1000 gives S/cm, i.e. c·Λ mS/cm)

with Λ0 from the limiting ionic conductivities of standard tables (H+ 349.8, Na+ 50.1, OH− 198.6, ½SO4²⁻ 80.0
S·cm²/mol). H2SO4 is treated, to first order, as fully dissociated into 2 H+ + SO4²⁻, so Λ0 = 2·349.8 + 2·80.0
= 859.6; NaOH gives Λ0 = 50.1 + 198.6 = 248.7. K defaults to the Debye–Hückel–Onsager limiting slope (A + B·Λ0
with A = 60.20, B = 0.229 for water at 25 °C; for H2SO4 applied per equivalent). The approximation ignores
HSO4⁻ association (K2 = 1.2e-2), which lowers real sulfuric acid's conductivity markedly at 0.05 M, so the
model reads high; the meter and its inverse use the same model, so a feedforward built on the inverse still
recovers the concentration the emulator uses. This calibrated law serves feeds of H2SO4 or NaOH (the shipped
plants); any other recipe's meter reads the ion model of ``plant_emulator.chemistry.conductivity`` (Kohlrausch's
independent migration over the feed's speciation), which gives the same readings as this law under its
assumptions (fully dissociated H2SO4, pure NaOH) to 0.3 %.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Final, Literal

__all__ = [
    "LAMBDA0_H",
    "LAMBDA0_HALF_SO4",
    "LAMBDA0_NA",
    "LAMBDA0_OH",
    "LIMITING_MOLAR_CONDUCTIVITY",
    "ONSAGER_A",
    "ONSAGER_B",
    "Electrolyte",
    "TransmitterRange",
    "concentration_from_conductivity",
    "conductivity_mscm",
    "default_kohlrausch_k",
    "lag_step_ramp",
    "max_invertible_concentration",
]

LAMBDA0_H: Final = 349.8
"""Limiting ionic molar conductivity of H+ at 25 °C, S·cm²/mol (standard tables)."""
LAMBDA0_NA: Final = 50.1
"""Limiting ionic molar conductivity of Na+ at 25 °C, S·cm²/mol."""
LAMBDA0_OH: Final = 198.6
"""Limiting ionic molar conductivity of OH− at 25 °C, S·cm²/mol."""
LAMBDA0_HALF_SO4: Final = 80.0
"""Limiting ionic conductivity of ½SO4²⁻ (per equivalent) at 25 °C, S·cm²/mol."""
ONSAGER_A: Final = 60.20
"""Debye–Hückel–Onsager electrophoretic term, 1:1 electrolyte in water at 25 °C, S·cm²/mol per √(mol/L)."""
ONSAGER_B: Final = 0.229
"""Debye–Hückel–Onsager relaxation coefficient for a 1:1 electrolyte in water at 25 °C, per √(mol/L)."""

Electrolyte = Literal["h2so4", "naoh"]

LIMITING_MOLAR_CONDUCTIVITY: Final[dict[Electrolyte, float]] = {
    "h2so4": 2.0 * LAMBDA0_H + 2.0 * LAMBDA0_HALF_SO4,
    "naoh": LAMBDA0_NA + LAMBDA0_OH,
}
"""Λ0 per mole of solute, S·cm²/mol (H2SO4 as 2 H+ + SO4²⁻)."""


def default_kohlrausch_k(electrolyte: Electrolyte) -> float:
    """The Onsager limiting slope K for ``electrolyte``, per mole and √(mol/L).

    NaOH is 1:1: K = A + B·Λ0. H2SO4 is treated per equivalent as a 1:1 electrolyte of concentration 2c with
    Λ0_eq = Λ0/2; rewriting 2c·(Λ0_eq − K_eq·√(2c)) per mole gives K = 2√2·K_eq. Rounded to 0.1 in the config.
    """
    if electrolyte == "naoh":
        return ONSAGER_A + ONSAGER_B * LIMITING_MOLAR_CONDUCTIVITY["naoh"]
    k_eq = ONSAGER_A + ONSAGER_B * LIMITING_MOLAR_CONDUCTIVITY["h2so4"] / 2.0
    return 2.0 * math.sqrt(2.0) * k_eq


def _lambda0_and_k(electrolyte: Electrolyte, kohlrausch_k: float | None) -> tuple[float, float]:
    try:
        lambda0 = LIMITING_MOLAR_CONDUCTIVITY[electrolyte]
    except KeyError:
        raise ValueError(f"unknown electrolyte {electrolyte!r}; expected 'h2so4' or 'naoh'") from None
    k = default_kohlrausch_k(electrolyte) if kohlrausch_k is None else kohlrausch_k
    if not (0.0 < k < math.inf):
        raise ValueError(f"kohlrausch_k must be finite and > 0, got {k!r}")
    return lambda0, k


def max_invertible_concentration(electrolyte: Electrolyte, *, kohlrausch_k: float | None = None) -> float:
    """Concentration (mol/L) where Kohlrausch's κ(c) peaks, (2Λ0/3K)²; the model is monotone below it."""
    lambda0, k = _lambda0_and_k(electrolyte, kohlrausch_k)
    return (2.0 * lambda0 / (3.0 * k)) ** 2


def conductivity_mscm(
    concentration_mol_l: float, electrolyte: Electrolyte, *, kohlrausch_k: float | None = None
) -> float:
    """κ in mS/cm of ``electrolyte`` at ``concentration_mol_l`` (Kohlrausch; see the module docstring)."""
    if not (0.0 <= concentration_mol_l < math.inf):
        raise ValueError(f"concentration must be finite and >= 0 mol/L, got {concentration_mol_l!r}")
    lambda0, k = _lambda0_and_k(electrolyte, kohlrausch_k)
    c = concentration_mol_l
    return c * (lambda0 - k * math.sqrt(c))


def concentration_from_conductivity(
    conductivity_mscm_: float, electrolyte: Electrolyte, *, kohlrausch_k: float | None = None
) -> float:
    """Inverse of `conductivity_mscm`: the concentration (mol/L) a tank's meter reading stands for.

    For the controller's feedforward. Readings ≤ 0 (noise at an empty tank) give 0; readings at or above the
    model's peak give the peak concentration (`max_invertible_concentration`); NaN gives NaN. In between, the
    cubic Λ0·s² − K·s³ = κ in s = √c is solved by Newton from the ideal-solution guess, safeguarded by
    bisection (κ is increasing in s on [0, s_peak]), to full double precision.
    """
    lambda0, k = _lambda0_and_k(electrolyte, kohlrausch_k)
    kappa = conductivity_mscm_
    if math.isnan(kappa):
        return math.nan
    s_peak = 2.0 * lambda0 / (3.0 * k)
    kappa_peak = s_peak * s_peak * (lambda0 - k * s_peak)
    if kappa <= 0.0:
        return 0.0
    if kappa >= kappa_peak:
        return s_peak * s_peak
    lo, hi = 0.0, s_peak
    s = min(math.sqrt(kappa / lambda0), s_peak)
    for _ in range(100):
        r = s * s * (lambda0 - k * s) - kappa
        if r > 0.0:
            hi = s
        else:
            lo = s
        dr = s * (2.0 * lambda0 - 3.0 * k * s)
        s_new = s - r / dr if dr > 0.0 else 0.5 * (lo + hi)
        if not lo < s_new < hi:
            s_new = 0.5 * (lo + hi)
        if abs(s_new - s) <= 1e-15 * s_new:
            s = s_new
            break
        s = s_new
    return s * s


def lag_step_ramp(y: float, u0: float, u1: float, h: float, tau: float, decay: float) -> float:
    """First-order lag over a step where u moves linearly from u0 to u1 (first-order hold), exact.

    y(h) = u1 − s·τ·(1 − e) + (y − u0)·e with slope s = (u1 − u0)/h and e = exp(−h/τ).
    """
    return u1 - (u1 - u0) * (tau / h) * (1.0 - decay) + (y - u0) * decay


@dataclass(frozen=True, slots=True)
class TransmitterRange:
    """A 4–20 mA transmitter's calibrated range, in engineering units.

    Readings saturate where a NAMUR NE 43 transmitter does (3.8 mA and 20.5 mA, i.e. −1.25 % and +103.125 % of
    span); a dead loop (0 mA) reads low − 25 % of span, which a receiver can tell from any live value.
    """

    low: float
    high: float
    # The saturation limits, fixed by the range: computed once, since every reading is clamped to them.
    _sat_low: float = field(init=False, repr=False, compare=False)
    _sat_high: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_sat_low", self.low - 0.0125 * self.span)
        object.__setattr__(self, "_sat_high", self.high + 0.03125 * self.span)

    @property
    def span(self) -> float:
        return self.high - self.low

    @property
    def saturation_low(self) -> float:
        return self.low - 0.0125 * self.span

    @property
    def saturation_high(self) -> float:
        return self.high + 0.03125 * self.span

    @property
    def dead_value(self) -> float:
        return self.low - 0.25 * self.span

    def clamp(self, value: float) -> float:
        lo = self._sat_low
        hi = self._sat_high
        return lo if value < lo else hi if value > hi else value

    def percent(self, value: float) -> float:
        """``value`` in % of the calibrated range."""
        return 100.0 * (value - self.low) / self.span
