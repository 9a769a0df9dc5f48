"""One-dimensional minimization for the commissioning's fits (the tank test's volume and ratio, the valve test's lag):
golden-section search, which needs no derivative and no bracket beyond the bounds."""

from __future__ import annotations

import math
from collections.abc import Callable


def golden_section(f: Callable[[float], float], a: float, b: float, iterations: int) -> float:
    """The minimizer of a unimodal ``f`` on [a, b] by golden-section search."""
    k = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - k * (b - a), a + k * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(iterations):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - k * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + k * (b - a)
            fd = f(d)
    return 0.5 * (a + b)
