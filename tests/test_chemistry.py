"""Tests for plant_emulator.chemistry: [H+]/pH against 50-digit references, chemistry facts, properties."""

from __future__ import annotations

import math
from decimal import Decimal, localcontext
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from plant_emulator.chemistry.chemistry import (
    K1_DEFAULT,
    K2_DEFAULT,
    KW_DEFAULT,
    AcidBaseConstants,
    equivalence_ph,
    hydrogen_ion,
    ph,
    stoichiometric_ratio,
    titration_curve,
)

FLOAT_MAX = 1.7976931348623157e308
STEEP_OFFSETS = (1e-6, 1e-5, 1e-4, 5e-4, 1e-3, 1e-2)
STEEP_ALPHAS = (1e-4, 0.026, 0.052, 0.5)


@cache
def reference_log_h(
    alpha: float, beta: float, k1: float = K1_DEFAULT, k2: float = K2_DEFAULT, kw: float = KW_DEFAULT
) -> Decimal:
    """ln[H+] from the paper's quartic (eq. 10) in 50-digit decimal arithmetic, by geometric bisection.

    Uses the exact binary values of the float inputs, so it answers the same question the solver does;
    50 digits make the coefficient cancellation near equivalence (a3 ~ 1e-6 from terms ~1) irrelevant.
    The quartic is h·(h² + K1·h + K1·K2) times the charge balance, so its sign agrees for h > 0.
    """
    with localcontext() as ctx:
        ctx.prec = 50
        a, b, c1, c2, cw = (Decimal(v) for v in (alpha, beta, k1, k2, kw))
        a1 = c1 + b
        a2 = b * c1 + c1 * c2 - cw - c1 * a
        a3 = b * c1 * c2 - c1 * cw - 2 * c1 * c2 * a
        a4 = -c1 * c2 * cw
        # Any finite float input has its root inside: h ≥ Kw/(β + 1) > 1e-330, h ≤ √(α·K1·(1 + 2K2)) < 1e160.
        lo, hi = Decimal("1e-330"), Decimal("1e160")
        for _ in range(100):  # width ln(1e490)·2^-100 ≈ 1e-27 in ln h
            mid = (lo * hi).sqrt()
            if (((mid + a1) * mid + a2) * mid + a3) * mid + a4 > 0:
                hi = mid
            else:
                lo = mid
        return (lo * hi).sqrt().ln()


def reference_h(alpha: float, beta: float, **k: float) -> Decimal:
    with localcontext() as ctx:
        ctx.prec = 50
        return reference_log_h(alpha, beta, **k).exp()


def reference_ph(alpha: float, beta: float, **k: float) -> float:
    with localcontext() as ctx:
        ctx.prec = 50
        return float(-reference_log_h(alpha, beta, **k) / Decimal(10).ln())


def rel_err_h(h: float, alpha: float, beta: float, **k: float) -> float:
    ref = reference_h(alpha, beta, **k)
    with localcontext() as ctx:
        ctx.prec = 50
        return float(abs(Decimal(h) - ref) / ref)


def steep_points() -> list[tuple[float, float]]:
    return [(a, 2.0 * a * (1.0 + sign * d)) for a in STEEP_ALPHAS for d in STEEP_OFFSETS for sign in (1.0, -1.0)] + [
        (a, 2.0 * a) for a in STEEP_ALPHAS
    ]


GRID_VALUES = (0.0, 1e-300, 1e-12, 1e-9, 1e-7, 1e-5, 1e-3, 0.026, 0.052, 0.104, 0.5, 1.0, 10.0, 1e3, 1e6)
GRID = [(a, b) for a in GRID_VALUES for b in GRID_VALUES]


# --- against 50-digit references ------------------------------------------------------------------------


@pytest.mark.parametrize(("alpha", "beta"), GRID + steep_points())
def test_matches_decimal_quartic_within_1e9(alpha: float, beta: float) -> None:
    assert rel_err_h(hydrogen_ion(alpha, beta), alpha, beta) <= 1e-9
    assert ph(alpha, beta) == pytest.approx(reference_ph(alpha, beta), abs=1e-12)


def test_steep_region_is_exact_to_near_machine_precision() -> None:
    """The cancellation-free split keeps ~1e-15 where the naive balance β − α·g(h) degrades.

    Control: the same exact charge balance written naively and solved by brentq (in ln h, to xtol 1e-15) is
    off by ~1e-11 at equivalence, where two ~0.1 terms balance a ~1e-7 result. The 1e-13 bar below therefore
    distinguishes the two formulations; ours clears it with room to spare.
    """
    ours = [rel_err_h(hydrogen_ion(a, b), a, b) for a, b in steep_points()]
    assert max(ours) <= 1e-13

    def naive_h(alpha: float, beta: float) -> float:
        k1, k2, kw = K1_DEFAULT, K2_DEFAULT, KW_DEFAULT

        def balance(x: float) -> float:
            h = math.exp(x)
            return beta + h - kw / h - alpha * (k1 * h + 2 * k1 * k2) / (h * h + k1 * h + k1 * k2)

        return math.exp(brentq(balance, -80.0, 10.0, xtol=1e-15, rtol=8.9e-16, maxiter=500))

    naive = [rel_err_h(naive_h(a, b), a, b) for a, b in steep_points()]
    assert max(naive) > 1e-12  # the bar is not trivially met
    assert max(naive) <= 1e-9  # ...yet the naive solve is a valid independent check at the spec tolerance


@pytest.mark.parametrize(
    ("alpha", "beta"),
    [
        (1e300, 0.0),
        (0.0, 1e300),
        (FLOAT_MAX, 0.0),
        (0.0, FLOAT_MAX),
        (FLOAT_MAX, FLOAT_MAX),
        (1e300, 1e300),
        (1e300, 2e300),
        (5e-324, 0.0),
        (0.0, 5e-324),
        (1e100, 3e-7),
        (2.5e200, 4.9e200),
    ],
)
def test_extreme_inputs_match_reference_ph(alpha: float, beta: float) -> None:
    """Huge and subnormal inputs: pH (computed from ln h, never underflows) agrees with the reference."""
    ref = reference_ph(alpha, beta)
    assert ph(alpha, beta) == pytest.approx(ref, rel=1e-13, abs=1e-13)
    assert float(ph(np.array([alpha]), np.array([beta]))[0]) == pytest.approx(ref, rel=1e-13, abs=1e-13)


def test_custom_constants_match_reference() -> None:
    k = {"k1": 2.0e2, "k2": 1.0e-2, "kw": 10**-13.6}
    for alpha, beta in [(0.03, 0.0), (0.03, 0.06), (0.03, 0.06 * (1 + 1e-4)), (0.0, 0.01)]:
        assert rel_err_h(hydrogen_ion(alpha, beta, **k), alpha, beta, **k) <= 1e-13
    c = AcidBaseConstants(k1=2.0e2, k2=1.0e-2, kw=10**-13.6)
    assert ph(0.03, 0.06, k1=c.k1, k2=c.k2, kw=c.kw) == pytest.approx(reference_ph(0.03, 0.06, **k), abs=1e-12)


# --- chemistry facts --------------------------------------------------------------------------------------


def test_pure_water_is_neutral() -> None:
    assert ph(0.0, 0.0) == pytest.approx(7.0, abs=1e-12)
    assert hydrogen_ion(0.0, 0.0) == pytest.approx(1e-7, rel=1e-14)


def test_pure_acid_and_pure_base() -> None:
    acid = ph(0.052, 0.0)  # HSO4- is only partly dissociated: [H+] ≈ 0.0606, not 2·0.052
    assert 1.2 < acid < 1.3
    assert acid == pytest.approx(reference_ph(0.052, 0.0), abs=1e-12)
    base = ph(0.0, 0.104)
    assert base == pytest.approx(14.0 + math.log10(0.104), abs=1e-9)  # strong base: [OH-] = β
    assert base == pytest.approx(13.017, abs=1e-3)


def test_stoichiometric_point_is_slightly_basic() -> None:
    """β = 2α is Na2SO4 solution; SO4²⁻ takes up H+ (K2 = 0.012), so pH > 7."""
    value = equivalence_ph(0.026)
    assert value == pytest.approx(reference_ph(0.026, 0.052), abs=1e-12)
    # 50-digit reference value; also ≈ 7 + log10(√(1 + α/K2)) from the weak-base approximation.
    assert value == pytest.approx(7.2503004795, abs=1e-9)
    assert value == pytest.approx(7.0 + 0.5 * math.log10(1.0 + 0.026 / K2_DEFAULT), abs=1e-4)
    assert equivalence_ph(0.026) == ph(0.026, 0.052)


def test_half_permille_ratio_change_moves_ph_by_units() -> None:
    """A 0.05 % change of the Na:S ratio at equivalence moves pH by ~2 units: why the solver must be exact."""
    alpha = 0.026
    at = ph(alpha, 2.0 * alpha)
    above = ph(alpha, 2.0 * alpha * (1.0 + 5e-4))
    below = ph(alpha, 2.0 * alpha * (1.0 - 5e-4))
    assert above - at > 1.5
    assert at - below > 1.5


# --- API shape and vectorization -------------------------------------------------------------------------


def test_scalar_and_array_return_types() -> None:
    assert type(ph(0.01, 0.02)) is float
    assert type(hydrogen_ion(0, 0)) is float
    out = ph(np.array([0.01, 0.02]), 0.02)
    assert isinstance(out, np.ndarray)
    assert out.dtype == np.float64
    assert out.shape == (2,)
    assert isinstance(hydrogen_ion([0.01, 0.02], [0.0, 0.0]), np.ndarray)


def test_broadcasting_matches_scalar() -> None:
    alphas = np.array([[0.0], [0.026], [0.052]])
    betas = np.array([0.0, 0.052 * (1 - 1e-4), 0.052, 0.104])
    h = hydrogen_ion(alphas, betas)
    assert h.shape == (3, 4)
    for i, a in enumerate(alphas[:, 0]):
        for j, b in enumerate(betas):
            assert h[i, j] == pytest.approx(hydrogen_ion(float(a), float(b)), rel=1e-12)
    assert ph(0.026, betas) == pytest.approx([ph(0.026, float(b)) for b in betas], rel=1e-12)


def test_ph_is_minus_log10_of_hydrogen_ion() -> None:
    for a, b in GRID[::7] + steep_points()[::5]:
        assert ph(a, b) == pytest.approx(-math.log10(hydrogen_ion(a, b)), rel=1e-14, abs=1e-13)


def test_titration_curve() -> None:
    acid, base = 0.052, 0.104
    r_eq = stoichiometric_ratio(acid, base)
    assert r_eq == pytest.approx(1.0)
    ratios = np.array([0.0, 0.5, r_eq * (1 - 5e-4), r_eq, r_eq * (1 + 5e-4), 2.0, 1e6])
    curve = titration_curve(acid, base, ratios)
    assert curve.shape == ratios.shape
    assert curve[0] == ph(acid, 0.0)
    for r, value in zip(ratios, curve, strict=True):
        assert value == pytest.approx(ph(acid / (1 + r), base * r / (1 + r)), abs=1e-12)
    assert curve[3] == pytest.approx(equivalence_ph(acid / (1 + r_eq)), abs=1e-9)
    assert curve[4] - curve[2] > 3.0
    assert np.all(np.diff(curve) > 0)
    assert curve[-1] == pytest.approx(14.0 + math.log10(base), abs=1e-4)  # almost pure base
    # The paper's first experiment: 0.052 M acid against 0.052 M base, equivalence at two volumes of base.
    assert stoichiometric_ratio(0.052, 0.052) == 2.0


# --- properties -------------------------------------------------------------------------------------------

conc = st.floats(min_value=0.0, max_value=1.0, allow_nan=False, allow_infinity=False)
near_equivalence = st.floats(min_value=-1e-3, max_value=1e-3, allow_nan=False)
PH_NOISE = 1e-12  # solver accuracy ~1e-15 in ln h; monotonicity is checked up to this


@settings(max_examples=150, deadline=None)
@given(conc, conc, conc)
def test_ph_nondecreasing_in_beta(alpha: float, b1: float, b2: float) -> None:
    lo, hi = sorted((b1, b2))
    assert ph(alpha, lo) <= ph(alpha, hi) + PH_NOISE


@settings(max_examples=150, deadline=None)
@given(st.floats(min_value=1e-6, max_value=1.0), near_equivalence, near_equivalence)
def test_ph_nondecreasing_in_beta_near_equivalence(alpha: float, d1: float, d2: float) -> None:
    lo, hi = sorted((d1, d2))
    assert ph(alpha, 2 * alpha * (1 + lo)) <= ph(alpha, 2 * alpha * (1 + hi)) + PH_NOISE


@settings(max_examples=150, deadline=None)
@given(conc, conc, conc)
def test_ph_nonincreasing_in_alpha(beta: float, a1: float, a2: float) -> None:
    lo, hi = sorted((a1, a2))
    assert ph(lo, beta) >= ph(hi, beta) - PH_NOISE


@settings(max_examples=150, deadline=None)
@given(st.floats(min_value=1e-6, max_value=1.0), near_equivalence, near_equivalence)
def test_ph_nonincreasing_in_alpha_near_equivalence(beta: float, d1: float, d2: float) -> None:
    lo, hi = sorted((d1, d2))
    assert ph(beta / 2 * (1 + lo), beta) >= ph(beta / 2 * (1 + hi), beta) - PH_NOISE


@settings(max_examples=200, deadline=None)
@given(conc, conc)
def test_ph_range_for_unit_concentrations(alpha: float, beta: float) -> None:
    """For α, β ≤ 1 mol/L, pH ∈ [−log10 2, 14] (the solver's own bracket bounds, derived independently).

    h ≤ α + √(α² + Kw) ≤ 2 and h ≥ Kw/(β/2 + √(β²/4 + Kw)) ≥ Kw. pH does go below 0 in this range, e.g.
    −0.0046 at α = 1, β = 0 (1 M H2SO4 has [H+] ≈ 1.011 M), so [0, 15] would be the wrong claim.
    """
    value = ph(alpha, beta)
    assert -math.log10(2.0) - 1e-9 <= value <= 14.0 + 1e-9


pairs = st.lists(
    st.one_of(
        st.tuples(conc, conc),
        st.tuples(st.floats(min_value=1e-8, max_value=10.0), near_equivalence.map(lambda d: 2.0 * (1.0 + d))).map(
            lambda t: (t[0], t[0] * t[1])
        ),
        st.tuples(
            st.floats(min_value=0.0, max_value=1e308, allow_nan=False, allow_infinity=False),
            st.floats(min_value=0.0, max_value=1e308, allow_nan=False, allow_infinity=False),
        ),
    ),
    min_size=1,
    max_size=20,
)


@settings(max_examples=100, deadline=None)
@given(pairs)
def test_array_path_equals_scalar_path(points: list[tuple[float, float]]) -> None:
    alphas = np.array([p[0] for p in points])
    betas = np.array([p[1] for p in points])
    h_arr = hydrogen_ion(alphas, betas)
    ph_arr = ph(alphas, betas)
    for i, (a, b) in enumerate(points):
        assert ph_arr[i] == pytest.approx(ph(a, b), rel=1e-13, abs=1e-13)
        h = hydrogen_ion(a, b)
        if h > 1e-300:  # below, h is subnormal and only ph carries full precision
            assert h_arr[i] == pytest.approx(h, rel=1e-12)


# --- errors -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [-1e-9, -1.0, math.nan, math.inf, -math.inf])
def test_bad_scalar_inputs_raise_naming_the_argument(bad: float) -> None:
    with pytest.raises(ValueError, match=rf"alpha .*got {bad!r}"):
        ph(bad, 0.01)
    with pytest.raises(ValueError, match=rf"beta .*got {bad!r}"):
        hydrogen_ion(0.01, bad)
    with pytest.raises(ValueError, match="alpha"):
        equivalence_ph(bad)


def test_bad_array_inputs_report_how_many() -> None:
    with pytest.raises(ValueError, match=r"beta .*2 of 5 values"):
        ph(0.01, np.array([0.0, -1.0, 0.1, math.nan, 0.2]))
    with pytest.raises(ValueError, match=r"alpha .*1 of 3 values"):
        hydrogen_ion([0.1, math.inf, 0.2], 0.0)
    with pytest.raises(ValueError, match="ratios"):
        titration_curve(0.05, 0.1, [0.5, -0.1])


def test_bad_constants_and_concentrations_raise() -> None:
    with pytest.raises(ValueError, match="k1"):
        ph(0.01, 0.01, k1=0.0)
    with pytest.raises(ValueError, match="kw"):
        hydrogen_ion(np.array([0.01]), 0.01, kw=math.nan)
    with pytest.raises(ValueError, match="k2"):
        AcidBaseConstants(k2=-1.0)
    with pytest.raises(ValueError, match="base_conc"):
        stoichiometric_ratio(0.05, 0.0)
    with pytest.raises(ValueError, match="acid_conc"):
        titration_curve(-0.05, 0.1, [1.0])


def test_constants_record_defaults() -> None:
    c = AcidBaseConstants()
    assert (c.k1, c.k2, c.kw) == (1e3, 1.2e-2, 1e-14)
    with pytest.raises(AttributeError):
        c.k1 = 2.0  # type: ignore[misc]
