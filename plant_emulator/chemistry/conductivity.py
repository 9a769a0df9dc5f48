"""Conductivity of any feed recipe from the ions it holds (Kohlrausch's law of independent migration).

A feed tank's meter reads κ = Σᵢ |zᵢ|·cᵢ·λᵢ over the ions present. The ion concentrations are the speciation
the pH solve gives: [H⁺] from the feed's own pH, [OH⁻] = Kw/[H⁺], each weak system's total split over its
protonation states by the dissociation fractions at that pH, and the strong ions (Na⁺, K⁺, Cl⁻, NO₃⁻) straight
from the recipe. With c in mol/L and λ in S·cm²/mol, c·λ is in mS/cm.

λ°, the limiting (infinite-dilution) ionic conductivities at 25 °C, are from the CRC Handbook of Chemistry and
Physics, "Ionic conductivity and diffusion at infinite dilution" (the table accompanying "Equivalent
conductivity of electrolytes in aqueous solution"); HSO₄⁻ has no entry there and 52 is the usual approximate
value. They are stored per equivalent (λ°/|z|: ½SO₄²⁻ 80.0, ⅓PO₄³⁻ 69.0).

Concentration correction: the Debye–Hückel–Onsager limiting law for a 1:1 electrolyte at 25 °C (Onsager 1927;
A = 60.20 S·cm²/mol per √(mol/L), B = 0.229 per √(mol/L), water at 25 °C, as tabulated e.g. by Robinson &
Stokes, *Electrolyte Solutions*), applied per equivalent and split per ion: the electrophoretic term A is
shared equally by the two ions of a pair, the relaxation term is proportional to each ion's own λ°, so

    λ_eq,i = max(λ°_eq,i − (A/2 + B·λ°_eq,i)·√c_eq, 0),    c_eq = ½·Σᵢ |zᵢ|·cᵢ  (the equivalent concentration).

For a single 1:1 salt this is exactly Λ = Λ° − (A + B·Λ°)·√c; for fully dissociated H2SO4 it is exactly the
per-equivalent law the shipped pilot meters use (``plant_emulator.plants.instruments``), so the two models
differ only by the speciation (HSO₄⁻, carbonate) and λ° rounding. A limiting law: good to a few per cent below
~0.05 mol/L, reading low above ~0.1 mol/L; the floor at 0 only keeps a very concentrated weak-ion term from
turning negative.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final

from .acidbase import AcidBase
from .reagents import REAGENTS, Recipe, recipe_state

__all__ = [
    "IONS",
    "ONSAGER_A",
    "ONSAGER_B",
    "STRONG_IONS",
    "SYSTEM_SPECIES",
    "Ion",
    "ion_concentrations",
    "ion_conductivity_mscm",
    "recipe_conductivity_mscm",
]

ONSAGER_A: Final = 60.20
"""Debye–Hückel–Onsager electrophoretic term, 1:1 electrolyte in water at 25 °C, S·cm²/mol per √(mol/L)."""
ONSAGER_B: Final = 0.229
"""Debye–Hückel–Onsager relaxation coefficient, 1:1 electrolyte in water at 25 °C, per √(mol/L)."""


@dataclass(frozen=True, slots=True)
class Ion:
    """One ion: its charge and its limiting conductivity per equivalent at 25 °C (S·cm²/mol)."""

    charge: int
    lambda0_eq: float

    @property
    def lambda0_mol(self) -> float:
        """λ° per mole of the ion, |z|·λ°_eq."""
        return abs(self.charge) * self.lambda0_eq


IONS: Final[Mapping[str, Ion]] = {
    # CRC Handbook, ionic conductivity at infinite dilution, 25 °C (per equivalent); HSO4⁻ approximate.
    "H+": Ion(1, 349.6),
    "OH-": Ion(-1, 198.0),
    "Na+": Ion(1, 50.1),
    "K+": Ion(1, 73.5),
    "NH4+": Ion(1, 73.5),
    "Cl-": Ion(-1, 76.3),
    "NO3-": Ion(-1, 71.4),
    "HSO4-": Ion(-1, 52.0),
    "SO4--": Ion(-2, 80.0),
    "CH3COO-": Ion(-1, 40.9),
    "H2PO4-": Ion(-1, 36.0),
    "HPO4--": Ion(-2, 57.0),
    "PO4---": Ion(-3, 69.0),
    "HCO3-": Ion(-1, 44.5),
    "CO3--": Ion(-2, 69.3),
}
"""The ions a feed recipe can hold, by name."""

SYSTEM_SPECIES: Final[Mapping[str, tuple[str | None, ...]]] = {
    "sulfate": (None, "HSO4-", "SO4--"),
    "carbonate": (None, "HCO3-", "CO3--"),
    "phosphate": (None, "H2PO4-", "HPO4--", "PO4---"),
    "acetate": (None, "CH3COO-"),
    "ammonium": ("NH4+", None),
}
"""Each weak system's species by protons given up (0, 1, …): its ion, or None for the neutral molecule."""

STRONG_IONS: Final[Mapping[str, Mapping[str, float]]] = {
    "hcl": {"Cl-": 1.0},
    "hno3": {"NO3-": 1.0},
    "naoh": {"Na+": 1.0},
    "koh": {"K+": 1.0},
    "h2so4": {},
    "nahso4": {"Na+": 1.0},
    "na2so4": {"Na+": 2.0},
    "co2": {},
    "nahco3": {"Na+": 1.0},
    "na2co3": {"Na+": 2.0},
    "h3po4": {},
    "nah2po4": {"Na+": 1.0},
    "na2hpo4": {"Na+": 2.0},
    "na3po4": {"Na+": 3.0},
    "ch3cooh": {},
    "ch3coona": {"Na+": 1.0},
    "nh3": {},
    "nh4cl": {"Cl-": 1.0},
}
"""The strong (non-protolysing) ions per mole of each reagent of ``reagents.REAGENTS``: their net anion charge is
the reagent's ``wa`` (a test keeps the two tables consistent)."""


def ion_concentrations(recipe: Recipe, chemistry: AcidBase) -> dict[str, float]:
    """The ions (mol/L) of the solution ``recipe`` at its own equilibrium pH in ``chemistry``.

    ``chemistry`` must carry every weak system the recipe names (a plant's `AcidBase` carries those of all its
    feeds, with the plant's constants).
    """
    state = recipe_state(recipe, chemistry)
    h = 10.0 ** (-chemistry.ph(state))
    out: dict[str, float] = {"H+": h, "OH-": chemistry.kw / h}
    for name, c in recipe.items():
        if name not in REAGENTS:
            raise ValueError(f"{name}: unknown reagent")
        for ion, n in STRONG_IONS[name].items():
            out[ion] = out.get(ion, 0.0) + n * c
    for system, total in zip(chemistry.systems, state[1:], strict=True):
        if total <= 0.0:
            continue
        try:
            species = SYSTEM_SPECIES[system.name]
        except KeyError:
            raise ValueError(f"weak system {system.name!r} has no ion table for the conductivity model") from None
        t = [1.0]
        for ka in system.ka:
            t.append(t[-1] * ka / h)
        s = math.fsum(t)
        for form, tk in zip(species, t, strict=True):
            if form is not None:
                out[form] = out.get(form, 0.0) + total * tk / s
    return out


def ion_conductivity_mscm(ions: Mapping[str, float], *, onsager: Sequence[float] = (ONSAGER_A, ONSAGER_B)) -> float:
    """κ in mS/cm of a solution of these ions (mol/L): Kohlrausch's independent migration, each ion's λ corrected
    for concentration by the per-ion Onsager limiting law (module docstring); ``onsager=(0, 0)`` gives the
    infinite-dilution sum Σ|z|·c·λ°_eq."""
    a, b = onsager
    table = [(IONS[name], c) for name, c in ions.items() if c > 0.0]
    root = math.sqrt(0.5 * math.fsum(abs(ion.charge) * c for ion, c in table))
    return math.fsum(
        abs(ion.charge) * c * max(ion.lambda0_eq - (0.5 * a + b * ion.lambda0_eq) * root, 0.0) for ion, c in table
    )


def recipe_conductivity_mscm(recipe: Recipe, chemistry: AcidBase) -> float:
    """κ in mS/cm of a feed of this recipe at 25 °C: its ions at its own pH, summed by `ion_conductivity_mscm`."""
    return ion_conductivity_mscm(ion_concentrations(recipe, chemistry))
