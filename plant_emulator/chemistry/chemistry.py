"""Mixer-tank acid–base chemistry: [H+] and pH from the reaction invariants (paper §4, eqs. 3–10).

The tank holds H2SO4 (diprotic: K1 for H2SO4 ⇌ H+ + HSO4-, K2 for HSO4- ⇌ H+ + SO4²⁻) neutralized by
NaOH. Its state is two reaction invariants, α = [H2SO4] + [HSO4-] + [SO4²⁻] (total sulfate) and β = [Na+],
both mol/L. [H+] follows from the charge balance (eq. 5) with the equilibria (eqs. 6–8) substituted:

    f(h) = β + h − Kw/h − α·g(h) = 0,   g(h) = (K1·h + 2·K1·K2) / (h² + K1·h + K1·K2) ∈ (0, 2),   h = [H+],

which multiplied by h·(h² + K1·h + K1·K2) is the paper's quartic (eq. 10). g falls as h rises, so f is
strictly increasing and has exactly one positive root.

Why not just solve eq. 10: near equivalence (β ≈ 2α) pH moves ~2 units for a 0.05 % change of the Na:S
ratio, and the quartic's coefficients cancel there (a3 ∝ β − 2α is formed from terms ~1 while it is ~1e-6),
so a polynomial root finder loses digits exactly where the controller operates. Writing f as β − α·g(h) has
the same flaw in milder form (two ~0.1 terms balancing a ~1e-7 result). Instead, with g = 2 − q,

    f/2 = α·q/2 + (h − Kw/h)/2 − m,   m = α − β/2,   q/2 = h·(h + K1/2) / (h² + K1·h + K1·K2) ∈ [0, 1).

m is exact whenever β/2 is within a factor 2 of α (Sterbenz), and everything else is a sum of positive
quantities, so no two large numbers cancel: the terms that balance at neutrality are all ~1e-7. The
balance is split into its two positive sides, pos = α·q/2 + h/2 (+ |m| if m < 0) and neg = Kw/(2h)
(+ m if m > 0), and Newton runs on φ(x) = ln(pos/neg), x = ln h. φ has the same root as f and is also
strictly increasing, but it is nearly linear in x across the float range (each side is a sum of terms
∝ h^k, k ∈ {−1, 0, 1}), so Newton from the strong-acid guess converges in 1–5 steps. A bracket from
closed-form bounds catches the rest: whenever Newton would leave it or fails to halve its step, we bisect.
For h > √(K1·K2) (pH < −0.54, only for huge acid strengths) the sides are split as β/2 + h/2 against
α·g/2 + Kw/(2h) instead, the form free of cancellation there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final, NamedTuple, overload

import numpy as np
import numpy.typing as npt

__all__ = [
    "K1_DEFAULT",
    "K2_DEFAULT",
    "KW_DEFAULT",
    "AcidBaseConstants",
    "equivalence_ph",
    "hydrogen_ion",
    "ph",
    "stoichiometric_ratio",
    "titration_curve",
]

K1_DEFAULT: Final = 1.0e3
"""First dissociation constant of H2SO4 (paper §4)."""
K2_DEFAULT: Final = 1.2e-2
"""Second dissociation constant of H2SO4 (HSO4- ⇌ H+ + SO4²⁻) (paper §4)."""
KW_DEFAULT: Final = 1.0e-14
"""Ionic product of water; the paper prints 1.0 × 10^14, a typo for 1.0 × 10^-14."""

ArrayInput = npt.NDArray[Any] | Sequence[float]
FloatArray = npt.NDArray[np.float64]

_LN2: Final = math.log(2.0)
_LN10: Final = math.log(10.0)
# Newton on φ converges quadratically: after a step δ the error is ≈ |φ''/(2φ')|·δ², with |φ''| ≲ 3 and
# φ' ≳ 7e-3 at every root (the flattest is NaHSO4, β = α, at huge α). So stopping after a step |δ| ≤ 1e-7
# leaves ≲ 2e-12 in that worst case and ~1e-14 at plant concentrations, saving one more evaluation.
_NEWTON_TOL: Final = 1e-7
# Bisection only stops when the bracket itself is this narrow (relative to 1 + |x|): its midpoint has no
# quadratic error reduction to rely on.
_BISECT_TOL: Final = 1e-14
# Bisection alone shrinks a bracket of width < 1500 (the whole float range in ln h) below _BISECT_TOL in ~57
# steps, so this bound is never reached; it only turns a logic error into an exception instead of a hang.
_MAX_ITER: Final = 200
# Below this, the buffered starting guess cannot overflow; above it we start from the strong-acid bound.
_GUESS_LIMIT: Final = 1e100
# Beyond this |z|, asinh(z) = sign(z)·ln(2|z|) to double precision, and z itself may not be representable.
_ASINH_LARGE: Final = 1e150


@dataclass(frozen=True, slots=True)
class AcidBaseConstants:
    """Equilibrium constants of the mixer-tank chemistry, dimensionless in mol/L units.

    Defaults are those of Naseer & Khan §4: H2SO4 with K1 = 1e3 and K2 = 1.2e-2, water with Kw = 1e-14 (the
    paper's "1.0 × 10^14" is a typo). The solver functions take these as keyword arguments; this record is for
    callers that carry one set of constants around (plant parameters, config).
    """

    k1: float = K1_DEFAULT
    k2: float = K2_DEFAULT
    kw: float = KW_DEFAULT

    def __post_init__(self) -> None:
        _check_constants(self.k1, self.k2, self.kw)


class _Derived(NamedTuple):
    """Per-constants quantities the solver needs, computed once instead of on every call."""

    k1: float
    half_k1: float
    k1k2: float
    four_k2: float
    ln_k1_one_2k2: float  # ln(K1·(1 + 2·K2)), for the upper bound at huge α
    x_switch: float  # ln √(K1·K2): the switch between the two splits of the charge balance
    h_switch: float
    ln_kw: float
    ln_sqrt_kw: float
    sqrt_kw: float
    ln_half_kw: float
    k2: float
    kw: float


def _check_constants(k1: float, k2: float, kw: float) -> None:
    for name, value in (("k1", k1), ("k2", k2), ("kw", kw)):
        if not (0.0 < value < math.inf):
            raise ValueError(f"{name} must be a finite positive equilibrium constant, got {value!r}")


def _derive(k1: float, k2: float, kw: float) -> _Derived:
    _check_constants(k1, k2, kw)
    k1k2 = k1 * k2
    ln_kw = math.log(kw)
    return _Derived(
        k1=k1,
        half_k1=0.5 * k1,
        k1k2=k1k2,
        four_k2=4.0 * k2,
        ln_k1_one_2k2=math.log(k1) + math.log1p(2.0 * k2),
        x_switch=0.5 * math.log(k1k2),
        h_switch=math.sqrt(k1k2),
        ln_kw=ln_kw,
        ln_sqrt_kw=0.5 * ln_kw,
        sqrt_kw=math.sqrt(kw),
        ln_half_kw=ln_kw - _LN2,
        k2=k2,
        kw=kw,
    )


_DEFAULT_DERIVED: Final = _derive(K1_DEFAULT, K2_DEFAULT, KW_DEFAULT)


def _constants_for(k1: float, k2: float, kw: float) -> _Derived:
    if k1 == K1_DEFAULT and k2 == K2_DEFAULT and kw == KW_DEFAULT:
        return _DEFAULT_DERIVED
    return _derive(k1, k2, kw)


def _check_scalar(name: str, value: float) -> float:
    if not (0.0 <= value < math.inf):
        raise ValueError(f"{name} must be a finite concentration >= 0 mol/L, got {value!r}")
    return float(value)


def _check_array(name: str, value: float | ArrayInput) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    bad = ~(np.isfinite(arr) & (arr >= 0.0))
    n_bad = int(np.count_nonzero(bad))
    if n_bad:
        first = float(arr[bad].flat[0])
        raise ValueError(
            f"{name} must be finite concentrations >= 0 mol/L; {n_bad} of {arr.size} values are not "
            f"(first bad value: {first!r})"
        )
    return arr


def _log_water_root(s: float, sqrt_kw: float, ln_sqrt_kw: float) -> float:
    """ln of the h > 0 solving h − Kw/h = 2s, without cancellation for s < 0 or overflow for huge |s|.

    h = s + √(s² + Kw) = √Kw·exp(asinh(s/√Kw)); asinh is odd and accurate, so the strong-base side
    (s < 0, where the textbook formula subtracts two nearly equal numbers) is as exact as the acid side.
    """
    if abs(s) < _ASINH_LARGE * sqrt_kw:
        return ln_sqrt_kw + math.asinh(s / sqrt_kw)
    if s > 0.0:
        return _LN2 + math.log(s)
    return 2.0 * ln_sqrt_kw - _LN2 - math.log(-s)


def _log_hydrogen_scalar(alpha: float, beta: float, c: _Derived) -> float:
    """x = ln[H+] for one (α, β); pure Python floats because the plant model calls this every step."""
    k1, half_k1, k1k2, four_k2, ln_k1_one_2k2, x_switch, _, ln_kw, ln_sqrt_kw, sqrt_kw, ln_half_kw, k2, kw = c
    half_beta = 0.5 * beta
    m = alpha - half_beta
    # Bracket from 0 ≤ q/2 < 1: the root lies between the roots with all sulfate undissociated (q/2 = 1, so
    # h − Kw/h = −β) and all sulfate as SO4²⁻ (q/2 = 0, so h − Kw/h = 2m: the strong-acid estimate).
    if half_beta < _ASINH_LARGE * sqrt_kw and abs(m) < _ASINH_LARGE * sqrt_kw:  # inlined common case
        lo = ln_sqrt_kw - math.asinh(half_beta / sqrt_kw)
        hi = ln_sqrt_kw + math.asinh(m / sqrt_kw)
    else:
        lo = _log_water_root(-half_beta, sqrt_kw, ln_sqrt_kw)
        hi = _log_water_root(m, sqrt_kw, ln_sqrt_kw)
    if hi > 0.0 and alpha > 0.0:
        # For h ≥ 1, h ≤ α·g + Kw/h with g ≤ (K1 + 2K1K2/h)/h gives h² ≤ α·K1·(1 + 2K2) + Kw. Keeps the
        # bracket tight (and exp(x) finite) when α ≫ K1, where the strong-acid guess 2α is far too high.
        cap = 0.5 * (_LN2 + max(math.log(alpha) + ln_k1_one_2k2, ln_kw))
        hi = min(hi, max(0.0, cap))
    x = hi
    if alpha < _GUESS_LIMIT and beta < _GUESS_LIMIT:
        # Start from a guess that includes the HSO4-/SO4²⁻ buffer (saves ~1.5 Newton steps). With h ≪ K1,
        # q/2 ≈ h/(2(h + K2)); dropping Kw gives the textbook quadratic h² + (K2 + β − α)·h − 2m·K2 = 0
        # (good with acid in excess), linearizing q/2 ≈ h/(2K2) keeps Kw: c·h − Kw/h = 2m, c = 1 + α/K2
        # (good near and past equivalence). Each one's root is low where the other applies: take the larger.
        c_lin = 1.0 + alpha / k2
        disc = math.sqrt(m * m + c_lin * kw)
        h_guess = (m + disc) / c_lin if m >= 0.0 else kw / (disc - m)
        c0 = 2.0 * k2 * m
        if c0 > 0.0:
            b = k2 + beta - alpha
            disc = math.sqrt(b * b + 4.0 * c0)
            h_guess = max(h_guess, 2.0 * c0 / (b + disc) if b >= 0.0 else 0.5 * (disc - b))
        if 0.0 < h_guess < math.inf:  # always, unless the constants are extreme
            x = min(max(math.log(h_guess), lo), hi)
    step_old = hi - lo
    for _ in range(_MAX_ITER):
        h = math.exp(x)
        half_h = 0.5 * h
        half_w = math.exp(ln_half_kw - x)  # Kw/(2h), full precision even where h is subnormal
        # pos/neg: the two sides of the (halved) charge balance as sums of positive terms; dpos/dneg: the
        # magnitudes of their x-derivatives (pos rises with x, neg falls).
        if x < x_switch:
            d = h * (h + k1) + k1k2
            a_half_q = alpha * (h * (h + half_k1) / d)
            a_dhalf_q = alpha * (half_k1 * h * ((h * (h + four_k2) + k1k2) / d) / d)
            if m > 0.0:
                pos = a_half_q + half_h
                neg = half_w + m
            else:
                pos = a_half_q + half_h - m
                neg = half_w
            dpos = a_dhalf_q + half_h
            dneg = half_w
        else:
            u = k1k2 / h
            e = h + k1 + u
            pos = half_beta + half_h
            neg = alpha * ((half_k1 + u) / e) + half_w
            dpos = half_h
            dneg = alpha * (half_k1 * ((h + four_k2 + u) / e) / e) + half_w
        ratio = pos / neg
        if ratio == 1.0:
            return x
        r = math.log(ratio) if 0.0 < ratio < math.inf else math.log(pos) - math.log(neg)
        dr = dpos / pos + dneg / neg
        if r > 0.0:
            hi = x
        elif r < 0.0:
            lo = x
        else:
            return x
        step = r / dr
        x_new = x - step
        # Closed bracket test: a step below half an ulp of x leaves x_new == x == hi (or lo); that is
        # convergence, not a reason to bisect.
        if lo <= x_new <= hi and abs(step) <= 0.5 * abs(step_old):
            if abs(step) <= _NEWTON_TOL:
                return x_new
        else:
            x_new = 0.5 * (lo + hi)
            step = x - x_new
            if abs(step) <= _BISECT_TOL * (1.0 + abs(x_new)):
                return x_new
        step_old = step
        x = x_new
    raise ArithmeticError(f"[H+] solver did not converge for alpha={alpha!r}, beta={beta!r}")


def _log_hydrogen_array(alpha: FloatArray, beta: FloatArray, c: _Derived) -> FloatArray:
    """Vectorized twin of `_log_hydrogen_scalar` (same bounds, same safeguard, same stopping rules).

    Each iteration works on the still-unconverged elements only; converged ones are written out and dropped,
    so a few slow (extreme) points do not make the whole batch pay their iterations.
    """
    (
        k1,
        half_k1,
        k1k2,
        four_k2,
        ln_k1_one_2k2,
        x_switch,
        h_switch,
        ln_kw,
        ln_sqrt_kw,
        sqrt_kw,
        ln_half_kw,
        k2,
        kw,
    ) = c
    shape = alpha.shape
    a = alpha.ravel()
    half_beta = 0.5 * beta.ravel()
    m = a - half_beta
    lo = _log_water_root_array(-half_beta, sqrt_kw, ln_sqrt_kw)
    hi = _log_water_root_array(m, sqrt_kw, ln_sqrt_kw)
    capped = (hi > 0.0) & (a > 0.0)
    if np.any(capped):
        cap = 0.5 * (_LN2 + np.maximum(np.log(a[capped]) + ln_k1_one_2k2, ln_kw))
        hi[capped] = np.minimum(hi[capped], np.maximum(0.0, cap))

    guess = _log_buffered_guess_array(a, half_beta, m, k2, kw)
    usable = (a < _GUESS_LIMIT) & (half_beta < 0.5 * _GUESS_LIMIT) & np.isfinite(guess)
    x = np.where(usable, np.minimum(np.maximum(guess, lo), hi), hi)
    step_old = hi - lo
    out = np.empty(a.shape, dtype=np.float64)
    idx = np.arange(a.size)
    for _ in range(_MAX_ITER):
        if idx.size == 0:
            return out.reshape(shape)
        h = np.exp(x)
        half_h = 0.5 * h
        half_w = np.exp(ln_half_kw - x)
        small = x < x_switch
        # Each branch is evaluated on h clipped to its own side of the switch, so neither overflows on the
        # elements it does not serve (np.where evaluates both).
        hs = np.minimum(h, h_switch)
        d = hs * (hs + k1) + k1k2
        a_half_q = a * (hs * (hs + half_k1) / d)
        a_dhalf_q = a * (half_k1 * hs * ((hs * (hs + four_k2) + k1k2) / d) / d)
        hl = np.maximum(h, h_switch)
        u = k1k2 / hl
        e = hl + k1 + u
        a_half_g = a * ((half_k1 + u) / e)
        a_dhalf_g = a * (half_k1 * ((hl + four_k2 + u) / e) / e)
        acid_excess = m > 0.0
        pos = np.where(small, a_half_q + half_h - np.where(acid_excess, 0.0, m), half_beta + half_h)
        neg = np.where(small, half_w + np.where(acid_excess, m, 0.0), a_half_g + half_w)
        dpos = np.where(small, a_dhalf_q + half_h, half_h)
        dneg = np.where(small, half_w, a_dhalf_g + half_w)
        with np.errstate(over="ignore"):
            ratio = pos / neg
        ratio_ok = (ratio > 0.0) & (ratio < np.inf)
        r = np.where(ratio_ok, np.log(np.where(ratio_ok, ratio, 1.0)), np.log(pos) - np.log(neg))
        dr = dpos / pos + dneg / neg

        hi = np.where(r > 0.0, x, hi)
        lo = np.where(r < 0.0, x, lo)
        step = r / dr
        x_new = x - step
        newton = (lo <= x_new) & (x_new <= hi) & (np.abs(step) <= 0.5 * np.abs(step_old))
        mid = 0.5 * (lo + hi)
        x_new = np.where(newton, x_new, mid)
        step = np.where(newton, step, x - mid)
        tol = np.where(newton, _NEWTON_TOL, _BISECT_TOL * (1.0 + np.abs(x_new)))
        exact = ratio == 1.0
        done = exact | (np.abs(step) <= tol)
        if np.any(done):
            out[idx[done]] = np.where(exact, x, x_new)[done]
            keep = ~done
            idx, a, half_beta, m = idx[keep], a[keep], half_beta[keep], m[keep]
            x, lo, hi, step_old = x_new[keep], lo[keep], hi[keep], step[keep]
        else:
            x, step_old = x_new, step
    if idx.size == 0:
        return out.reshape(shape)
    raise ArithmeticError(f"[H+] solver did not converge for {idx.size} points")


def _log_buffered_guess_array(a: FloatArray, half_beta: FloatArray, m: FloatArray, k2: float, kw: float) -> FloatArray:
    """Array form of the scalar solver's buffered starting guess (same formulas, same rounding).

    Non-finite results (unused np.where branches, or extreme constants) are discarded by the caller.
    """
    with np.errstate(all="ignore"):
        beta = 2.0 * half_beta
        c_lin = 1.0 + a / k2
        disc = np.sqrt(m * m + c_lin * kw)
        h_guess = np.where(m >= 0.0, (m + disc) / c_lin, kw / (disc + np.abs(m)))
        c0 = 2.0 * k2 * m
        b = k2 + beta - a
        disc = np.sqrt(b * b + 4.0 * c0)
        h_quad = np.where(b >= 0.0, 2.0 * c0 / (b + disc), 0.5 * (disc - b))
        h_guess = np.where(c0 > 0.0, np.maximum(h_guess, h_quad), h_guess)
        return np.log(h_guess)


def _log_water_root_array(s: FloatArray, sqrt_kw: float, ln_sqrt_kw: float) -> FloatArray:
    """Array form of `_log_water_root`."""
    large = np.abs(s) >= _ASINH_LARGE * sqrt_kw
    result = ln_sqrt_kw + np.arcsinh(np.where(large, 0.0, s) / sqrt_kw)
    if np.any(large):
        sl = s[large]
        mag = np.log(np.abs(sl))
        result[large] = np.where(sl > 0.0, _LN2 + mag, 2.0 * ln_sqrt_kw - _LN2 - mag)
    return result


def _log_hydrogen(
    alpha: float | ArrayInput, beta: float | ArrayInput, k1: float, k2: float, kw: float
) -> float | FloatArray:
    c = _constants_for(k1, k2, kw)
    # A tuple, not int | float: isinstance on a union type costs ~0.1 µs more on this hot path.
    if isinstance(alpha, (int, float)) and isinstance(beta, (int, float)):
        if not (0.0 <= alpha < math.inf):
            raise ValueError(f"alpha must be a finite concentration >= 0 mol/L, got {alpha!r}")
        if not (0.0 <= beta < math.inf):
            raise ValueError(f"beta must be a finite concentration >= 0 mol/L, got {beta!r}")
        return _log_hydrogen_scalar(float(alpha), float(beta), c)
    a, b = np.broadcast_arrays(_check_array("alpha", alpha), _check_array("beta", beta))
    return _log_hydrogen_array(a, b, c)


@overload
def hydrogen_ion(alpha: float, beta: float, *, k1: float = ..., k2: float = ..., kw: float = ...) -> float: ...
@overload
def hydrogen_ion(
    alpha: ArrayInput, beta: float | ArrayInput, *, k1: float = ..., k2: float = ..., kw: float = ...
) -> FloatArray: ...
@overload
def hydrogen_ion(
    alpha: float, beta: ArrayInput, *, k1: float = ..., k2: float = ..., kw: float = ...
) -> FloatArray: ...
def hydrogen_ion(
    alpha: float | ArrayInput,
    beta: float | ArrayInput,
    *,
    k1: float = K1_DEFAULT,
    k2: float = K2_DEFAULT,
    kw: float = KW_DEFAULT,
) -> float | FloatArray:
    """[H+] in mol/L from total sulfate α and sodium β (mol/L).

    Relative error ~1e-15 at plant concentrations and ≤ ~1e-13 out to the ends of the float range (verified
    against 50-digit references).

    Python numbers give a float (pure-math path, a few µs); arrays or sequences broadcast and give an ndarray.
    Raises ValueError naming the argument if α or β is negative, NaN or infinite. For β ≳ 1e293 the result is
    a subnormal float and loses relative precision; `ph` stays exact there.
    """
    x = _log_hydrogen(alpha, beta, k1, k2, kw)
    if isinstance(x, float):
        return math.exp(x)
    return np.exp(x)


@overload
def ph(alpha: float, beta: float, *, k1: float = ..., k2: float = ..., kw: float = ...) -> float: ...
@overload
def ph(
    alpha: ArrayInput, beta: float | ArrayInput, *, k1: float = ..., k2: float = ..., kw: float = ...
) -> FloatArray: ...
@overload
def ph(alpha: float, beta: ArrayInput, *, k1: float = ..., k2: float = ..., kw: float = ...) -> FloatArray: ...
def ph(
    alpha: float | ArrayInput,
    beta: float | ArrayInput,
    *,
    k1: float = K1_DEFAULT,
    k2: float = K2_DEFAULT,
    kw: float = KW_DEFAULT,
) -> float | FloatArray:
    """pH = −log10[H+] (eq. 9) from α and β; same input rules as `hydrogen_ion`.

    Computed from ln[H+] directly, so it is exact even where [H+] itself would underflow.
    """
    return -_log_hydrogen(alpha, beta, k1, k2, kw) / _LN10


def stoichiometric_ratio(acid_conc: float, base_conc: float) -> float:
    """Base-to-acid volume ratio at equivalence, 2·C_acid/C_base (two protons per H2SO4)."""
    _check_scalar("acid_conc", acid_conc)
    if not (0.0 < base_conc < math.inf):
        raise ValueError(f"base_conc must be a finite concentration > 0 mol/L, got {base_conc!r}")
    return 2.0 * acid_conc / base_conc


def titration_curve(
    acid_conc: float,
    base_conc: float,
    ratios: float | ArrayInput,
    *,
    k1: float = K1_DEFAULT,
    k2: float = K2_DEFAULT,
    kw: float = KW_DEFAULT,
) -> FloatArray:
    """pH after mixing one volume of H2SO4 (acid_conc mol/L) with `ratio` volumes of NaOH (base_conc mol/L).

    Mixing dilutes both invariants: α = C_acid/(1 + r), β = C_base·r/(1 + r). The curve's steep step sits at
    `stoichiometric_ratio(acid_conc, base_conc)`.
    """
    a = _check_scalar("acid_conc", acid_conc)
    b = _check_scalar("base_conc", base_conc)
    r = _check_array("ratios", ratios)
    one_plus_r = 1.0 + r
    return ph(a / one_plus_r, b * (r / one_plus_r), k1=k1, k2=k2, kw=kw)


@overload
def equivalence_ph(alpha: float, *, k1: float = ..., k2: float = ..., kw: float = ...) -> float: ...
@overload
def equivalence_ph(alpha: ArrayInput, *, k1: float = ..., k2: float = ..., kw: float = ...) -> FloatArray: ...
def equivalence_ph(
    alpha: float | ArrayInput, *, k1: float = K1_DEFAULT, k2: float = K2_DEFAULT, kw: float = KW_DEFAULT
) -> float | FloatArray:
    """pH at the stoichiometric point β = 2α: above 7, because SO4²⁻ is a weak base (takes up H+ as HSO4-)."""
    if isinstance(alpha, int | float):
        a = _check_scalar("alpha", alpha)
        return ph(a, 2.0 * a, k1=k1, k2=k2, kw=kw)
    arr = _check_array("alpha", alpha)
    return ph(arr, 2.0 * arr, k1=k1, k2=k2, kw=kw)
