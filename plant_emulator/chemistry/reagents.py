"""Feed recipes: what a stream holds, as reagents, turned into reaction invariants for ``acidbase``.

A recipe is a mapping of reagent name to mol/L (``{"naoh": 0.052, "co2": 0.00052}``). Each reagent
contributes strong-acid equivalents (``wa``: +1 per HNO3, −1 per NaOH, −1 per NaHCO3 for its Na⁺) and totals of
weak acid systems (1 carbonate per NaHCO3). The invariants mix linearly, so a stream's state is the sum of
its reagents' contributions, and a tank's state is the flow-weighted mean of its feeds.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Final

from .acidbase import SYSTEMS, AcidBase, WeakAcid

__all__ = ["REAGENTS", "Reagent", "Recipe", "check_recipe", "chemistry_for", "recipe_state", "recipe_systems"]

Recipe = Mapping[str, float]


@dataclass(frozen=True, slots=True)
class Reagent:
    """One mole of a reagent: its strong-acid equivalents and the weak acid systems it brings."""

    wa: float
    systems: Mapping[str, float]


REAGENTS: Final[Mapping[str, Reagent]] = {
    # strong acids and bases
    "hcl": Reagent(1.0, {}),
    "hno3": Reagent(1.0, {}),
    "naoh": Reagent(-1.0, {}),
    "koh": Reagent(-1.0, {}),
    # sulfate (H2SO4 is the paper's acid: its K1 = 1e3 makes it weak in this model's bookkeeping)
    "h2so4": Reagent(0.0, {"sulfate": 1.0}),
    "nahso4": Reagent(-1.0, {"sulfate": 1.0}),
    "na2so4": Reagent(-2.0, {"sulfate": 1.0}),
    # carbonate: CO2 absorbed from air by a NaOH solution (2 NaOH + CO2 → Na2CO3 + H2O) adds carbonate, no Na
    "co2": Reagent(0.0, {"carbonate": 1.0}),
    "nahco3": Reagent(-1.0, {"carbonate": 1.0}),
    "na2co3": Reagent(-2.0, {"carbonate": 1.0}),
    # phosphate
    "h3po4": Reagent(0.0, {"phosphate": 1.0}),
    "nah2po4": Reagent(-1.0, {"phosphate": 1.0}),
    "na2hpo4": Reagent(-2.0, {"phosphate": 1.0}),
    "na3po4": Reagent(-3.0, {"phosphate": 1.0}),
    # acetate
    "ch3cooh": Reagent(0.0, {"acetate": 1.0}),
    "ch3coona": Reagent(-1.0, {"acetate": 1.0}),
    # ammonia (NH4⁺ is the acid form, charge +1, accounted by the system)
    "nh3": Reagent(0.0, {"ammonium": 1.0}),
    "nh4cl": Reagent(1.0, {"ammonium": 1.0}),
}
"""Reagents a recipe may name (lower-case formulas)."""


def check_recipe(recipe: Recipe) -> list[str]:
    """Problems with a recipe, one ``reagent: reason`` line each (empty when valid)."""
    problems = []
    for name, c in recipe.items():
        if name not in REAGENTS:
            problems.append(f"{name}: unknown reagent; known: {', '.join(sorted(REAGENTS))}")
        elif not (0.0 <= c <= 100.0):
            problems.append(f"{name}: concentration {c!r} mol/L is outside 0..100")
    return problems


def recipe_systems(recipes: Iterable[Recipe]) -> tuple[str, ...]:
    """The weak acid systems the recipes carry, in ``SYSTEMS`` order (a plant's state layout)."""
    used = {s for r in recipes for name in r for s in REAGENTS[name].systems}
    return tuple(name for name in SYSTEMS if name in used)


def chemistry_for(recipes: Iterable[Recipe], *, kw: float, overrides: Mapping[str, WeakAcid] | None = None) -> AcidBase:
    """The `AcidBase` that covers these recipes, with ``overrides`` replacing textbook systems by name."""
    names = recipe_systems(recipes)
    table = {**SYSTEMS, **(overrides or {})}
    return AcidBase(tuple(table[n] for n in names), kw=kw)


def recipe_state(recipe: Recipe, chemistry: AcidBase, scale: float = 1.0) -> tuple[float, ...]:
    """The recipe's invariants ``(wa, C_1..C_m)`` in ``chemistry``'s layout, all concentrations × ``scale``."""
    state = [0.0] * chemistry.size
    for name, c in recipe.items():
        r = REAGENTS[name]
        state[0] += r.wa * c * scale
        for system, n in r.systems.items():
            state[chemistry.index(system)] += n * c * scale
    return tuple(state)
