"""Cost of one scalar pH solve, against solving the paper's quartic (eq. 10) with numpy.roots, and of the general
reaction-invariant solver on each shipped plant's tank states (the ≤ 10 µs target of the plants issue).

The plant model solves pH once per integration step, so the scalar path is the one that matters. Both
solvers get the same points: a plant-like mix of α ≤ 0.052 M and β ≤ 0.104 M plus a third of points in the
steep region β/(2α) = 1 ± [1e-6, 1e-2]. The two are timed in alternating repeats so machine load hits both
alike; each figure is the median over repeats of the mean µs per call.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from collections.abc import Callable

import numpy as np

from plant_emulator.chemistry.acidbase import AcidBase, WeakAcid
from plant_emulator.chemistry.chemistry import K1_DEFAULT, K2_DEFAULT, KW_DEFAULT, ph
from plant_emulator.devices.config import load_config, resolve_plant

# Henson & Seborg 1994: acid (HNO3), buffer (NaHCO3) and base (NaOH + trace NaHCO3) streams as (Wa, Wb).
HENSON_SEBORG = (
    AcidBase((WeakAcid.from_pka("carbonate", (6.35, 10.25)),)),
    ((3e-3, 0.0), (-3e-2, 3e-2), (-3.05e-3, 5e-5)),
    (16.6, 0.55),  # nominal acid and buffer flows, ml/s; the base flow varies
)


def _points(n: int, rng: np.random.Generator) -> list[tuple[float, float]]:
    n_steep = n // 3
    n_mix = n - n_steep
    alpha = rng.uniform(0.0, 0.052, n_mix)
    beta = rng.uniform(0.0, 0.104, n_mix)
    pts = [(float(a), float(b)) for a, b in zip(alpha, beta, strict=True)]
    alpha_s = rng.uniform(0.02, 0.052, n_steep)
    offset = rng.choice([-1.0, 1.0], n_steep) * 10.0 ** rng.uniform(-6.0, -2.0, n_steep)
    pts += [(float(a), float(2.0 * a * (1.0 + d))) for a, d in zip(alpha_s, offset, strict=True)]
    order = rng.permutation(len(pts))
    return [pts[i] for i in order]


def ph_numpy_roots(alpha: float, beta: float) -> float:
    """Baseline: eq. 10's coefficients, numpy.roots (companion-matrix eigenvalues), the positive real root."""
    k1, k2, kw = K1_DEFAULT, K2_DEFAULT, KW_DEFAULT
    coeffs = [
        1.0,
        k1 + beta,
        beta * k1 + k1 * k2 - kw - k1 * alpha,
        beta * k1 * k2 - k1 * kw - 2.0 * k1 * k2 * alpha,
        -k1 * k2 * kw,
    ]
    roots = np.roots(coeffs)
    real = roots[np.abs(roots.imag) <= 1e-9 * np.abs(roots)].real
    positive = real[real > 0.0]
    return -math.log10(float(positive.max()))


def _mean_us(solve: Callable[[float, float], float], pts: list[tuple[float, float]]) -> float:
    start = time.perf_counter()
    for a, b in pts:
        solve(a, b)
    return (time.perf_counter() - start) / len(pts) * 1e6


def _plant_states(name: str, n: int, rng: np.random.Generator) -> tuple[AcidBase, list[tuple[float, ...]]]:
    """Tank states a plant visits: mixes of its feeds at base shares spread over pH 3..11, half near pH 7."""
    if name == "henson-seborg":
        chem, (acid, buffer, base), (q1, q2) = HENSON_SEBORG
        q3 = np.concatenate([rng.uniform(5.0, 30.0, n - n // 2), rng.uniform(15.0, 16.2, n // 2)])
        states = [
            tuple((q1 * a + q2 * b + q * c) / (q1 + q2 + q) for a, b, c in zip(acid, buffer, base, strict=True))
            for q in q3
        ]
        return chem, states
    params = load_config(resolve_plant(name)).plant
    chem = params.acidbase()
    acid, base = params.feed_state("acid"), params.feed_state("base")
    shares = np.concatenate([rng.uniform(0.6, 0.72, n - n // 2), rng.uniform(0.6665, 0.672, n // 2)])
    return chem, [tuple(a + s * (b - a) for a, b in zip(acid, base, strict=True)) for s in shares]


def _general_us(chem: AcidBase, states: list[tuple[float, ...]], guesses: list[float | None]) -> float:
    start = time.perf_counter()
    for x, g in zip(states, guesses, strict=True):
        chem.ph(x, g)
    return (time.perf_counter() - start) / len(states) * 1e6


def run(quick: bool) -> dict[str, float]:
    """Median µs per scalar pH solve: eq. 10's solver (`ph_solve_us`), the numpy.roots baseline, and the general
    reaction-invariant solver per shipped plant, cold and warm-started 0.01 pH off (as a stepping plant does)."""
    rng = np.random.default_rng(20240601)
    pts = _points(300 if quick else 3000, rng)
    repeats = 5 if quick else 15
    # Same answers, or the comparison is meaningless (numpy.roots is good to ~1e-10 in h here).
    worst = max(abs(ph(a, b) - ph_numpy_roots(a, b)) for a, b in pts)
    if worst > 1e-6:
        raise RuntimeError(f"baseline disagrees with ph() by {worst:.3g} pH units")
    ours: list[float] = []
    baseline: list[float] = []
    for _ in range(repeats):
        ours.append(_mean_us(ph, pts))
        baseline.append(_mean_us(ph_numpy_roots, pts))
    results = {
        "ph_solve_us": statistics.median(ours),
        "ph_solve_numpy_roots_us": statistics.median(baseline),
    }
    for name in ("pilot", "pilot-ideal", "henson-seborg"):
        chem, states = _plant_states(name, len(pts), rng)
        cold: list[float | None] = [None] * len(states)
        warm: list[float | None] = [chem.ph(x) + 0.01 for x in states]
        runs: dict[str, list[float]] = {"cold": [], "warm": []}
        for _ in range(repeats):
            runs["cold"].append(_general_us(chem, states, cold))
            runs["warm"].append(_general_us(chem, states, warm))
        key = name.replace("-", "_")
        results[f"ph_solve_{key}_cold_us"] = statistics.median(runs["cold"])
        results[f"ph_solve_{key}_warm_us"] = statistics.median(runs["warm"])
    return results


if __name__ == "__main__":
    print(json.dumps(run(quick=False)))
