"""The characterizer from a lab titration curve: pH ↔ base share by monotone cubic interpolation.

Industry commissions a pH loop from a lab titration of the real effluent with the plant's reagent (McMillan,
*Advanced pH Measurement and Control*): the controller then works on the curve's reagent-ratio axis, where the tank's
mass balance is linear, without a model of the chemistry. The axis here is the base share of the mixed flow,
base_ml / (sample_ml + base_ml), the same as the controller's base share of the total flow (docs/strategy.md).

pH(share) is a Fritsch–Carlson (PCHIP) cubic through the points: monotone between them, so it never invents a
reversal the data does not have and it inverts uniquely; share(pH) is its inverse (a safeguarded Newton step on the
one monotone cubic the pH falls in) and d share/d pH the inverse of its slope. Beyond the points both run on as
straight lines with the end slopes, so a reading off the lab's range still moves the share the right way. The knot
slopes and the equivalence point are computed once per configuration (``titration_curve``); a scan evaluates one
cubic.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise

__all__ = ["TitrationCurve", "titration_curve"]


@dataclass(frozen=True, slots=True)
class TitrationCurve:
    """A titration curve as the controller reads it; build it with ``titration_curve`` (which checks the points).

    ``shares``, ``phs``: the points, both strictly increasing; ``slopes``: dpH/d share at each point (PCHIP);
    ``equivalence_share``: the share of the curve's steepest point, the lab's equivalence point (see
    ``titration_curve``).
    """

    shares: tuple[float, ...]
    phs: tuple[float, ...]
    slopes: tuple[float, ...]
    equivalence_share: float

    def _segment(self, table: tuple[float, ...], v: float) -> int:
        """The index i of the interval [table[i], table[i+1]] holding ``v`` (clamped to the first and last)."""
        return min(max(bisect_right(table, v) - 1, 0), len(table) - 2)

    def ph_at(self, share: float) -> float:
        """The pH of a mix at base ``share``."""
        s, p, m = self.shares, self.phs, self.slopes
        if share <= s[0]:
            return p[0] + m[0] * (share - s[0])
        if share >= s[-1]:
            return p[-1] + m[-1] * (share - s[-1])
        i = self._segment(s, share)
        h = s[i + 1] - s[i]
        t = (share - s[i]) / h
        return _hermite(t, p[i], p[i + 1], m[i] * h, m[i + 1] * h)

    def _ph_slope(self, share: float) -> float:
        """dpH/d share at ``share`` (the end slopes beyond the points)."""
        s, p, m = self.shares, self.phs, self.slopes
        if share <= s[0]:
            return m[0]
        if share >= s[-1]:
            return m[-1]
        i = self._segment(s, share)
        h = s[i + 1] - s[i]
        return _hermite_slope((share - s[i]) / h, p[i], p[i + 1], m[i] * h, m[i + 1] * h) / h

    def share_at(self, ph: float) -> float:
        """The base share whose mix has ``ph``: the inverse of ``ph_at``."""
        s, p, m = self.shares, self.phs, self.slopes
        if ph <= p[0]:
            return s[0] + (ph - p[0]) / m[0]
        if ph >= p[-1]:
            return s[-1] + (ph - p[-1]) / m[-1]
        i = self._segment(p, ph)
        h = s[i + 1] - s[i]
        y0, y1, d0, d1 = p[i], p[i + 1], m[i] * h, m[i + 1] * h
        lo, hi = 0.0, 1.0
        t = (ph - y0) / (y1 - y0)  # the chord's guess
        for _ in range(60):
            f = _hermite(t, y0, y1, d0, d1) - ph
            if f > 0.0:
                hi = t
            else:
                lo = t
            d = _hermite_slope(t, y0, y1, d0, d1)
            q = t - f / d if d > 0.0 else math.nan
            if not lo < q < hi:  # Newton left the bracket (or the cubic is flat there): bisect
                q = 0.5 * (lo + hi)
            if abs(q - t) <= 1e-13:
                t = q
                break
            t = q
        return s[i] + t * h

    def dshare_dph(self, ph: float) -> float:
        """d share/d pH at ``ph``: how much share one pH unit takes there (large in a buffer, small at neutral)."""
        return 1.0 / self._ph_slope(self.share_at(ph))


def _hermite(t: float, y0: float, y1: float, d0: float, d1: float) -> float:
    """The cubic Hermite on [0, 1] through y0, y1 with end derivatives d0, d1 (per unit t)."""
    t2 = t * t
    t3 = t2 * t
    return (2 * t3 - 3 * t2 + 1) * y0 + (t3 - 2 * t2 + t) * d0 + (-2 * t3 + 3 * t2) * y1 + (t3 - t2) * d1


def _hermite_slope(t: float, y0: float, y1: float, d0: float, d1: float) -> float:
    t2 = t * t
    return (6 * t2 - 6 * t) * (y0 - y1) + (3 * t2 - 4 * t + 1) * d0 + (3 * t2 - 2 * t) * d1


def titration_curve(shares: Sequence[float], phs: Sequence[float]) -> TitrationCurve:
    """The curve through (share, pH) points; ValueError unless both rise strictly and there are at least two.

    Knot slopes: Fritsch–Butland's weighted harmonic mean of the neighbouring secants inside (positive and at most
    three times either secant, Fritsch & Carlson's sufficient condition for a monotone cubic), the three-point
    formula at the ends, held within (0, 3·secant] so the end slope is positive and the inverse's slope finite.
    The equivalence share: where the curve is steepest (the largest knot slope, refined by a parabola through it and
    its neighbours), the lab's reading of the equivalence point from a curve (the inflection of the jump).
    """
    s, p = [float(v) for v in shares], [float(v) for v in phs]
    n = len(s)
    if n < 2 or len(p) != n:
        raise ValueError("a titration curve needs at least two (share, pH) points")
    if not all(math.isfinite(v) for v in (*s, *p)):
        raise ValueError("a titration curve's points must be finite")
    if any(b <= a for a, b in pairwise(s)) or any(b <= a for a, b in pairwise(p)):
        raise ValueError("a titration curve's shares and pH values must both rise strictly")
    h = [b - a for a, b in pairwise(s)]
    delta = [(p[i + 1] - p[i]) / h[i] for i in range(n - 1)]
    m = [0.0] * n
    for i in range(1, n - 1):
        w1, w2 = 2.0 * h[i] + h[i - 1], h[i] + 2.0 * h[i - 1]
        m[i] = (w1 + w2) / (w1 / delta[i - 1] + w2 / delta[i])
    if n == 2:
        m[0] = m[1] = delta[0]
    else:
        m[0] = _end_slope(h[0], h[1], delta[0], delta[1])
        m[-1] = _end_slope(h[-1], h[-2], delta[-1], delta[-2])
    return TitrationCurve(tuple(s), tuple(p), tuple(m), _steepest(s, m))


def _steepest(s: list[float], m: list[float]) -> float:
    """The share of the steepest knot, refined by the vertex of the parabola through its slope and its neighbours'."""
    k = max(range(len(s)), key=lambda i: m[i])
    if not 0 < k < len(s) - 1:
        return s[k]
    (x0, x1, x2), (y0, y1, y2) = s[k - 1 : k + 2], m[k - 1 : k + 2]
    den = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
    b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / den
    return min(max(-b / (2.0 * a), x0), x2) if a < 0.0 else s[k]


def _end_slope(h0: float, h1: float, d0: float, d1: float) -> float:
    """The three-point end slope, held within (0, 3·d0]: positive (the inverse's slope stays finite) and monotone."""
    m = ((2.0 * h0 + h1) * d0 - h0 * d1) / (h0 + h1)
    if m <= 0.0:
        return 0.5 * d0
    return min(m, 3.0 * d0)
