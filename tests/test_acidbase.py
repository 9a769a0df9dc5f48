"""The general reaction-invariant solver: exact against 50-digit references, equal to eq. 10, robust everywhere."""

from __future__ import annotations

import math

import mpmath
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_emulator.chemistry import chemistry
from plant_emulator.chemistry.acidbase import SYSTEMS, AcidBase, WeakAcid
from plant_emulator.chemistry.reagents import REAGENTS, chemistry_for, recipe_state

from .test_chemistry import GRID, steep_points

mpmath.mp.dps = 50

SULFATE = AcidBase((SYSTEMS["sulfate"],))
PILOT = AcidBase((SYSTEMS["sulfate"], SYSTEMS["carbonate"]))
HENSON = AcidBase((WeakAcid.from_pka("carbonate", (6.35, 10.25)),))
EVERYTHING = AcidBase(tuple(SYSTEMS.values()))


def reference_ph(chem: AcidBase, state: tuple[float, ...]) -> float:
    """pH from the same charge balance, written out term by term in 50-digit arithmetic and bisected in ln h."""
    wa = mpmath.mpf(state[0])
    totals = [mpmath.mpf(c) for c in state[1:]]
    kw = mpmath.mpf(chem.kw)

    def f(x: mpmath.mpf) -> mpmath.mpf:
        h = mpmath.e**x
        total = h - kw / h - wa
        for c, system in zip(totals, chem.systems, strict=True):
            terms = [mpmath.mpf(1)]
            for ka in system.ka:
                terms.append(terms[-1] * mpmath.mpf(ka) / h)
            nbar = sum(k * t for k, t in enumerate(terms)) / sum(terms)
            total -= c * (nbar - system.charge)
        return total

    lo, hi = mpmath.mpf(-120), mpmath.mpf(20)
    for _ in range(200):
        mid = (lo + hi) / 2
        if f(mid) < 0:
            lo = mid
        else:
            hi = mid
    return float(-(lo + hi) / 2 / mpmath.log(10))


@pytest.mark.parametrize(("alpha", "beta"), GRID + steep_points())
def test_equals_the_papers_eq10_solver_at_every_point_of_its_tests(alpha: float, beta: float) -> None:
    assert SULFATE.ph((-beta, alpha)) == pytest.approx(chemistry.ph(alpha, beta), abs=1e-9)


PLANT_STATES = [
    (PILOT, (-0.0347, 0.0173, 0.0347 * 0.019)),  # pilot near neutral
    (PILOT, (-0.0346, 0.0173, 0.0346 * 0.019)),
    (PILOT, (-0.052, 0.0, 0.052 * 0.019)),  # pure base feed
    (PILOT, (0.0, 0.052, 0.0)),  # pure acid feed
    (HENSON, (-4.32e-4, 5.28e-4)),  # Henson–Seborg near pH 7
    (HENSON, (3e-3, 0.0)),  # its acid stream
    (HENSON, (-3.05e-3, 5e-5)),  # its base stream
    (HENSON, (-3e-2, 3e-2)),  # its buffer stream
    (EVERYTHING, (0.0, 0.01, 0.002, 0.003, 0.004, 0.005)),
    (EVERYTHING, (-0.05, 0.01, 0.002, 0.003, 0.004, 0.005)),
    (EVERYTHING, (0.02, 0.0, 0.0, 0.0, 0.0, 0.02)),  # NH4Cl
    (AcidBase(()), (0.0,)),  # pure water
    (AcidBase(()), (1e-3,)),
    (AcidBase(()), (-1e-3,)),
]


@pytest.mark.parametrize(("chem", "state"), PLANT_STATES)
def test_matches_a_50_digit_reference_within_1e_9_ph(chem: AcidBase, state: tuple[float, ...]) -> None:
    assert chem.ph(state) == pytest.approx(reference_ph(chem, state), abs=1e-9)


conc = st.floats(min_value=0.0, max_value=1.0, allow_nan=False)
strong = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(strong, st.lists(conc, min_size=5, max_size=5))
def test_random_compositions_match_the_reference(wa: float, totals: list[float]) -> None:
    state = (wa, *totals)
    value = EVERYTHING.ph(state)
    assert math.isfinite(value)
    assert value == pytest.approx(reference_ph(EVERYTHING, state), abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(strong, st.lists(conc, min_size=5, max_size=5), st.floats(min_value=0.0, max_value=1e-2))
def test_ph_rises_with_strong_base_and_stays_in_the_bracket(wa: float, totals: list[float], d: float) -> None:
    lower = EVERYTHING.ph((wa, *totals))
    higher = EVERYTHING.ph((wa - d, *totals))
    assert higher >= lower - 1e-12
    # within what water and 1 mol/L strengths allow: never a wrong root far outside 0..14
    assert -1.0 < lower < 15.0


@settings(max_examples=200, deadline=None)
@given(strong, st.lists(conc, min_size=2, max_size=2), st.floats(min_value=-5.0, max_value=20.0))
def test_any_starting_guess_gives_the_same_root(wa: float, totals: list[float], guess: float) -> None:
    state = (wa, *totals)
    assert PILOT.ph(state, guess) == pytest.approx(PILOT.ph(state), abs=1e-10)


def test_extreme_strengths_stay_finite() -> None:
    for state in [(1e6, 0.0, 0.0), (-1e6, 0.0, 0.0), (0.0, 1e6, 1e6), (-1e6, 1e6, 1e6), (0.0, 1e-300, 1e-300)]:
        assert math.isfinite(PILOT.ph(state))
    assert PILOT.ph((1e6, 0.0, 0.0)) == pytest.approx(-6.0, abs=1e-6)


def test_excess_base_inverts_the_solve() -> None:
    for chem, state in PLANT_STATES:
        value = chem.ph(state)
        shift = sum(c * s.charge for c, s in zip(state[1:], chem.systems, strict=True))
        assert chem.excess_base(value, state[1:]) == pytest.approx(-(state[0]), rel=1e-9, abs=1e-15 + 1e-12 * shift)


def test_bad_states_name_the_component() -> None:
    with pytest.raises(ValueError, match="3 components"):
        PILOT.ph((0.0, 0.01))
    with pytest.raises(ValueError, match="total carbonate"):
        PILOT.ph((0.0, 0.01, -1.0))
    with pytest.raises(ValueError, match="wa must be finite"):
        PILOT.ph((math.nan, 0.01, 0.0))
    with pytest.raises(ValueError, match="dissociation constants must not increase"):
        WeakAcid("odd", (1e-7, 1e-3))
    with pytest.raises(ValueError, match="distinct"):
        AcidBase((SYSTEMS["carbonate"], SYSTEMS["carbonate"]))


def test_recipes_give_henson_seborgs_stream_invariants() -> None:
    chem = chemistry_for([{"hno3": 1.0}, {"nahco3": 1.0}], kw=1e-14)
    assert recipe_state({"hno3": 3e-3}, chem) == pytest.approx((3e-3, 0.0))
    assert recipe_state({"nahco3": 3e-2}, chem) == pytest.approx((-3e-2, 3e-2))
    assert recipe_state({"naoh": 3e-3, "nahco3": 5e-5}, chem) == pytest.approx((-3.05e-3, 5e-5))
    # absorbed CO2 adds carbonate and no sodium; Na2CO3 is the same thing counted from the salt
    pilot = chemistry_for([{"h2so4": 1.0}, {"naoh": 1.0, "co2": 0.02}], kw=1e-14)
    assert recipe_state({"naoh": 0.05, "co2": 0.001}, pilot) == pytest.approx((-0.05, 0.0, 0.001))
    assert recipe_state({"naoh": 0.048, "na2co3": 0.001}, pilot) == pytest.approx((-0.05, 0.0, 0.001))
    assert set(REAGENTS) >= {"hcl", "hno3", "h2so4", "naoh", "co2", "nahco3", "na2co3", "h3po4", "ch3cooh", "nh3"}
