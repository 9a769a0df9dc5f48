"""General acid–base chemistry in reaction invariants: pH of any mix of strong and weak acids and bases.

The reaction-invariant formulation (Gustafsson & Waller 1983; McAvoy 1972; Henson & Seborg 1994): a solution
is described by quantities that neutralization does not change,

- ``wa``: the strong-acid equivalent, strong anion charge minus strong cation charge (mol/L); for HNO3 it is
  +c, for NaOH −c, for NaHCO3 −c (its Na⁺), and it is Henson & Seborg's Wa;
- one total concentration per weak acid system (mol/L), e.g. total carbonate [H2CO3] + [HCO3⁻] + [CO3²⁻]
  (their Wb), or total sulfate (the paper's α).

Both mix linearly, so a CSTR integrates them like any conserved species. [H⁺] follows from the charge
balance with every system at equilibrium:

    f(h) = h − Kw/h − wa − Σj Cj·(n̄j(h) − zj) = 0,

where n̄j(h) = Σk k·tk / Σk tk, tk = K1·…·Kk / h^k, is the mean number of protons system j has given up and zj
the charge of its fully protonated form (0 for H2SO4, H2CO3, H3PO4, acetic acid; +1 for NH4⁺). n̄ falls as h
rises, so f is strictly increasing and has exactly one root. The paper's eq. 10 is the special case of one
system, sulfate (K1 = 1e3, K2 = 1.2e-2), with wa = −β; ``plant_emulator.chemistry`` keeps its dedicated solver
and the tests show the two agree.

The solver runs Newton on φ(x) = ln(pos/neg), x = ln h, with the balance split into its two positive sides
(pos = h + strong base, neg = Kw/h + strong acid + Σ Cj·n̄j): φ is increasing and nearly linear in x between
buffer regions, so Newton converges in a few steps, and a bracket from closed-form bounds (all systems fully
protonated, fully dissociated) makes it safe: a step that leaves the bracket or fails to halve bisects
instead. The terms that balance near neutrality are rounded relative to their own size (~1e-18 mol/L at plant
strengths), which keeps the pH exact to ~1e-11 even where the titration curve is steepest.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Final

import numpy as np
import numpy.typing as npt

__all__ = [
    "KW_25C",
    "MAX_CONCENTRATION_MOL_L",
    "SYSTEMS",
    "AcidBase",
    "WeakAcid",
]

KW_25C: Final = 1.0e-14
"""Ionic product of water at 25 °C."""
MAX_CONCENTRATION_MOL_L: Final = 1.0e6
"""Largest invariant magnitude accepted: keeps every tk = K1…Kk/h^k inside the float range (no overflow)."""

_LN10: Final = math.log(10.0)
_NEWTON_TOL: Final = 3e-6  # a last step this small leaves ~|φ''/2φ'|·step² ≲ 1e-11 in ln h
_BISECT_TOL: Final = 1e-14
_MAX_ITER: Final = 200


@dataclass(frozen=True, slots=True)
class WeakAcid:
    """One weak acid system: its stepwise dissociation constants, strongest first, and the charge of its most
    protonated form (0 for H2CO3, +1 for NH4⁺)."""

    name: str
    ka: tuple[float, ...]
    charge: int = 0

    def __post_init__(self) -> None:
        if not self.ka or len(self.ka) > 6:
            raise ValueError(f"weak acid {self.name!r}: needs 1 to 6 dissociation constants, got {len(self.ka)}")
        for i, k in enumerate(self.ka):
            if not (1e-30 <= k <= 1e10):
                raise ValueError(f"weak acid {self.name!r}: ka[{i}] = {k!r} is outside 1e-30..1e10 (pKa −10..30)")
        if any(b > a for a, b in zip(self.ka, self.ka[1:], strict=False)):
            raise ValueError(f"weak acid {self.name!r}: dissociation constants must not increase: {self.ka}")
        if not (-6 <= self.charge <= 6):
            raise ValueError(f"weak acid {self.name!r}: charge {self.charge} is outside −6..6")

    @classmethod
    def from_pka(cls, name: str, pka: Sequence[float], charge: int = 0) -> WeakAcid:
        return cls(name, tuple(10.0 ** (-p) for p in pka), charge)

    @property
    def pka(self) -> tuple[float, ...]:
        return tuple(-math.log10(k) for k in self.ka)

    @property
    def protons(self) -> int:
        return len(self.ka)


SYSTEMS: Final[Mapping[str, WeakAcid]] = {
    # Naseer & Khan §4: K1 = 1e3, K2 = 1.2e-2.
    "sulfate": WeakAcid("sulfate", (1.0e3, 1.2e-2)),
    # Carbonic acid (CO2 + H2CO3), 25 °C: pK 6.35, 10.33 (Harned & Davis 1943; Harned & Scholes 1941).
    "carbonate": WeakAcid.from_pka("carbonate", (6.35, 10.33)),
    # Phosphoric acid, 25 °C: pK 2.15, 7.20, 12.35 (CRC Handbook).
    "phosphate": WeakAcid.from_pka("phosphate", (2.15, 7.20, 12.35)),
    # Acetic acid, 25 °C: pK 4.76 (CRC Handbook).
    "acetate": WeakAcid.from_pka("acetate", (4.76,)),
    # Ammonium, 25 °C: pK 9.25 (CRC Handbook); its acid form NH4⁺ carries +1.
    "ammonium": WeakAcid.from_pka("ammonium", (9.25,), charge=1),
}
"""Weak acid systems with textbook constants; a plant file may override any pKa."""


@dataclass(frozen=True)
class AcidBase:
    """The chemistry of one plant: which weak acid systems its solutions carry, and water's Kw.

    A solution's state is ``(wa, C_1, …, C_m)``: the strong-acid equivalent and one total per system, in the
    order of ``systems``. ``ph(state)`` solves the charge balance; ``log_h`` is the same in ln[H⁺], and both
    take an optional starting point (a plant stepping a slowly moving tank passes its last solution, which
    saves half the Newton steps).
    """

    systems: tuple[WeakAcid, ...]
    kw: float = KW_25C
    _cum: tuple[tuple[float, ...], ...] = field(init=False, repr=False, compare=False)
    _shift: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _lnk: dict[tuple[float, ...], tuple[float, ...]] = field(init=False, repr=False, compare=False)
    # Per configuration, not per solve: the names (for messages), √Kw and ½·ln Kw of the bracket.
    _names: tuple[str, ...] = field(init=False, repr=False, compare=False)
    _sk: float = field(init=False, repr=False, compare=False)
    _half_ln_kw: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (1e-20 <= self.kw <= 1e-8):
            raise ValueError(f"kw = {self.kw!r} is outside 1e-20..1e-8")
        names = [s.name for s in self.systems]
        if len(set(names)) != len(names):
            raise ValueError(f"weak acid systems must be distinct, got {names}")
        object.__setattr__(self, "_cum", tuple(tuple(s.ka) for s in self.systems))
        object.__setattr__(self, "_shift", tuple(float(s.charge) for s in self.systems))
        object.__setattr__(self, "_lnk", {s.ka: tuple(math.log(k) for k in s.ka) for s in self.systems})
        object.__setattr__(self, "_names", tuple(names))
        object.__setattr__(self, "_sk", math.sqrt(self.kw))
        object.__setattr__(self, "_half_ln_kw", 0.5 * math.log(self.kw))

    @property
    def names(self) -> tuple[str, ...]:
        return self._names

    @property
    def size(self) -> int:
        """Length of a state vector: wa plus one total per system."""
        return 1 + len(self.systems)

    def index(self, system: str) -> int:
        """Position of ``system``'s total in a state vector."""
        for i, s in enumerate(self.systems):
            if s.name == system:
                return 1 + i
        raise KeyError(system)

    # -- the solve ---------------------------------------------------------------------------------------------
    def check_state(self, state: Sequence[float]) -> None:
        """ValueError naming the component unless ``state`` is a valid (wa, C_1..C_m)."""
        if len(state) != self.size:
            raise ValueError(f"state must have {self.size} components (wa, {', '.join(self.names)}), got {len(state)}")
        wa = state[0]
        if not (-MAX_CONCENTRATION_MOL_L <= wa <= MAX_CONCENTRATION_MOL_L):
            raise ValueError(f"wa must be finite, within ±{MAX_CONCENTRATION_MOL_L:g} mol/L, got {wa!r}")
        for i in range(1, len(state)):  # every solve passes here: the name is looked up only for the message
            c = state[i]
            if not (0.0 <= c <= MAX_CONCENTRATION_MOL_L):
                name = self._names[i - 1]
                raise ValueError(f"total {name} must be within 0..{MAX_CONCENTRATION_MOL_L:g} mol/L, got {c!r}")

    def log_h(self, state: Sequence[float], x0: float | None = None) -> float:
        """ln[H⁺] of the solution ``state``; ``x0`` is an optional starting ln[H⁺] (any value is safe)."""
        self.check_state(state)
        return self._log_h(state, x0)

    def ph(self, state: Sequence[float], guess_ph: float | None = None) -> float:
        """pH = −log10[H⁺] of ``state`` (mol/L), exact to ~1e-11; ``guess_ph`` only speeds it up."""
        self.check_state(state)
        x0 = None if guess_ph is None or not math.isfinite(guess_ph) else -guess_ph * _LN10
        return -self._log_h(state, x0) / _LN10

    def ph_array(self, states: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """pH of each row of an (n, size) array of states (a loop over `ph`, warm-started along the rows)."""
        arr = np.asarray(states, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != self.size:
            raise ValueError(f"states must be an (n, {self.size}) array, got shape {arr.shape}")
        out = np.empty(arr.shape[0])
        guess: float | None = None
        for i, row in enumerate(arr.tolist()):
            guess = out[i] = self.ph(row, guess)
        return out

    def _log_h(self, state: Sequence[float], x0: float | None) -> float:
        kw = self.kw
        wa_eff = state[0]
        top = 0.0
        active: list[tuple[float, tuple[float, ...]]] = []
        # The Newton loop's view of the same systems, in the same order (the sums must add up alike): the
        # diprotic ones' constants unpacked once per solve, not read from the tuple every iteration.
        terms: list[tuple[float, tuple[float, ...], float, float, bool]] = []
        for c, z, ks in zip(state[1:], self._shift, self._cum, strict=True):
            if c > 0.0:
                wa_eff -= c * z  # a system's charge offset is strong-ion charge in all but name
                top += c * len(ks)
                active.append((c, ks))
                two = len(ks) == 2
                terms.append((c, ks, ks[0], ks[1] if two else 0.0, two))
        # Bracket: all systems protonated (n̄ = 0) and all fully dissociated (n̄ = n): h − Kw/h = wa_eff (+ top).
        sk = self._sk
        half_ln_kw = self._half_ln_kw
        lo = half_ln_kw + math.asinh(0.5 * wa_eff / sk)
        hi = half_ln_kw + math.asinh(0.5 * (wa_eff + top) / sk)
        if x0 is None or not lo < x0 < hi:
            x0 = self._plateau_guess(wa_eff, active, lo, hi)
        x = x0
        step_old = hi - lo
        for _ in range(_MAX_ITER):
            h = math.exp(x)
            r = 1.0 / h
            w = kw * r
            # Each system's n̄ is split around its nearest integer m: c·m joins the strong charge (exactly, so
            # the big terms that balance at neutrality cancel in one rounding), and the proton surplus and
            # deficit about m join the two sides. Every remaining term is then ~h^k locally, so φ is nearly
            # linear in x and Newton takes a few steps. Any split gives φ the sign of f: the bracket holds.
            strong = wa_eff
            pos = h
            neg = w
            dpos = h
            dneg = w
            for c, ks, k1, k2, two in terms:
                if two:  # the common case (sulfate, carbonate), unrolled: ~2x faster
                    t1 = k1 * r
                    t2 = t1 * k2 * r
                    cs = c / (1.0 + t1 + t2)
                    given = t1 + 2.0 * t2
                    nbar = given * cs / c
                    if nbar < 0.5:
                        neg += cs * given
                        dneg += cs * (t1 * (1.0 - nbar) + 2.0 * t2 * (2.0 - nbar))
                    elif nbar < 1.5:
                        strong += c
                        pos += cs
                        dpos += cs * nbar
                        neg += cs * t2
                        dneg += cs * t2 * (2.0 - nbar)
                    else:
                        strong += 2.0 * c
                        pos += cs * (2.0 + t1)
                        dpos += cs * (2.0 * nbar - (1.0 - nbar) * t1)
                    continue
                ts = [1.0]
                t = 1.0
                s0 = 1.0
                s1 = 0.0
                for k, ka in enumerate(ks, 1):
                    t *= ka * r
                    ts.append(t)
                    s0 += t
                    s1 += k * t
                nbar = s1 / s0
                m = int(nbar + 0.5)
                strong += c * m
                cs = c / s0
                for j, tj in enumerate(ts):
                    d = j - m
                    if d > 0:
                        neg += cs * d * tj
                        dneg += cs * d * (j - nbar) * tj
                    elif d < 0:
                        pos -= cs * d * tj
                        dpos += cs * d * (j - nbar) * tj
            if strong > 0.0:
                neg += strong
            else:
                pos -= strong
            phi = math.log(pos / neg)
            if phi > 0.0:
                hi = x
            elif phi < 0.0:
                lo = x
            else:
                return x
            dphi = dpos / pos + dneg / neg
            step = phi / dphi if dphi > 0.0 else math.inf
            x_new = x - step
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
        raise ArithmeticError(f"[H+] solver did not converge for state {tuple(state)!r}")  # pragma: no cover

    def _plateau_guess(
        self, wa_eff: float, active: list[tuple[float, tuple[float, ...]]], lo: float, hi: float
    ) -> float:
        """A start on the right buffer plateau, then inside the right buffer.

        Each system is first taken as having given up exactly the protons whose pKa lies below the pH (a step
        function), iterated from pH 7; then the dissociation step nearest that pH is made continuous
        (Henderson–Hasselbalch: n̄ = m + 1/(1 + h/K)) and solved with the rest held, which lands a buffered
        plant's root within a few per cent in h. Only a starting point: any value is safe for the Newton loop.
        """
        sk = self._sk
        half_ln_kw = self._half_ln_kw
        x = half_ln_kw
        lnks = [self._lnk[ks] for _, ks in active]
        counts = [0] * len(active)
        strong = wa_eff
        for _ in range(4):
            strong = wa_eff
            for i, (c, _) in enumerate(active):
                n = 0
                for lnk in lnks[i]:
                    if lnk > x:
                        n += 1
                counts[i] = n
                strong += c * n
            x_next = half_ln_kw + math.asinh(0.5 * strong / sk)
            if x_next == x:
                break
            x = x_next
        best = math.inf
        guess = x
        for i, (c, _) in enumerate(active):
            for j, lnk in enumerate(lnks[i]):
                d = abs(lnk - x)
                if d >= best or d > 2.5:
                    continue
                # This step continuous, the rest at the plateau: strong_rest + c·(j + φ) = 0 with φ = K/(K + h).
                rest = strong - c * counts[i]
                phi = -(rest + c * j) / c
                if 0.0 < phi < 1.0:
                    best = d
                    guess = lnk + math.log1p(-phi) - math.log(phi)
        return min(max(guess, lo), hi)

    # -- what a titration needs --------------------------------------------------------------------------------
    def excess_base(self, ph: float, totals: Sequence[float]) -> float:
        """−wa that puts a solution with these system totals at ``ph``: the charge balance solved for wa.

        Strong base minus strong acid (mol/L) as a function of pH is the titration curve read sideways, and
        monotone in pH; controllers that linearize a pH loop work in this space.
        """
        h = 10.0 ** (-ph)
        total = h - self.kw / h
        for c, z, ks in zip(totals, self._shift, self._cum, strict=True):
            t = 1.0
            s0 = 1.0
            s1 = 0.0
            for k, ka in enumerate(ks, 1):
                t *= ka / h
                s0 += t
                s1 += k * t
            total -= c * (s1 / s0 - z)
        return float(-total)
