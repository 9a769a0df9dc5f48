"""Online estimate of the base feed's buffer (mol CO2 per mol NaOH) from two settled operating points.

The characterizer needs the carbonate the base feed carries, and a lab titration gives it only roughly (the issue's
±50 %). The tank tells it: settled at pH p with delivered base share s, the inflow's strong excess base equals what
the tank holds at p, s·E − 2·C1 = f(p, s) + c·C2·s·n(p), with f the sulfate-and-water part of the characterizer,
n(p) the protons the carbonate has given up per mol at p (0.82 at 7, 1.31 at 10) and c the CO2 per NaOH. One such
point alone is swamped by the feeds' own uncertainty (2 % of C1 is more than the whole carbonate term at 7), but
the difference between two points at different pH cancels it to first order:

    c = (E·(s_b − s_a) − (f_b − f_a)) / (C2·(s_b·n_b − s_a·n_a))

A point is the mean of pH, measured share, E and C1 over ``window_s`` once the pH has stayed within ``band_ph`` of
the setpoint for ``settle_s``; the newest point at each setpoint is kept, and an estimate is made when a point
completes whose carbonate sensitivity differs from the previous setpoint's by at least ``min_sensitivity`` (a step
7 → 10 or 10 → 7, not 7 → 7.5). The estimate is clamped to ``[low, high]`` × the configured belief. One ``step`` per
scan; no clock, no I/O; deterministic, so logs replay bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .titration import excess_base

__all__ = ["BufferEstimationParams", "BufferEstimator", "SettledPoint"]


@dataclass(frozen=True, slots=True)
class BufferEstimationParams:
    """``phplc.strategy_config.BufferEstimationConfig.to_params`` builds it; the fields are documented there."""

    enabled: bool
    band_ph: float
    settle_s: float
    window_s: float
    min_sensitivity: float
    low: float
    high: float


@dataclass(frozen=True, slots=True)
class SettledPoint:
    """Means over one window at one setpoint."""

    setpoint: float
    ph: float
    share: float
    excess_per_share: float
    acid_feed: float


class BufferEstimator:
    """``step(...)`` → a new CO2-per-NaOH estimate on the scan one completes, else None."""

    __slots__ = ("_previous", "_setpoint", "_settled_s", "_sums", "_window_s", "belief", "k1", "k2", "latest", "p")

    def __init__(self, p: BufferEstimationParams, belief: float, k1: float, k2: float) -> None:
        self.p, self.belief, self.k1, self.k2 = p, belief, k1, k2
        self._setpoint = math.nan
        self._settled_s = 0.0
        self._sums = [0.0, 0.0, 0.0, 0.0, 0.0]  # Σ ph, share, E, C1, and the scans' count
        self._window_s = 0.0
        self._previous: SettledPoint | None = None  # the newest point at the last other setpoint
        self.latest: SettledPoint | None = None  # the newest point at this setpoint

    def _sensitivity(self, q: SettledPoint) -> tuple[float, float]:
        """(f, n) of the characterizer at the point: its strong excess without carbonate, and per mol of it."""
        sulfate = (1.0 - q.share) * q.acid_feed
        f = excess_base(q.ph, sulfate, self.k1, self.k2, 0.0)
        return f, excess_base(q.ph, sulfate, self.k1, self.k2, 1.0) - f

    def estimate(self, a: SettledPoint, b: SettledPoint) -> float | None:
        """CO2 per NaOH from two points, clamped; None if they are too alike to tell it."""
        fa, na = self._sensitivity(a)
        fb, nb = self._sensitivity(b)
        if abs(nb - na) < self.p.min_sensitivity:
            return None
        e = 0.5 * (a.excess_per_share + b.excess_per_share)
        c2 = e - (a.acid_feed + b.acid_feed)  # E − 2·C1, the base feed's strength
        den = c2 * (b.share * nb - a.share * na)
        if not (math.isfinite(den) and den != 0.0):
            return None
        c = (e * (b.share - a.share) - (fb - fa)) / den
        if not math.isfinite(c):
            return None
        return min(max(c, self.p.low * self.belief), self.p.high * self.belief)

    def step(
        self, ph: float, setpoint: float, share: float, excess_per_share: float, acid_feed: float, dt: float
    ) -> float | None:
        """``share``: the delivered base share from the flow meters (NaN: not usable this scan)."""
        p = self.p
        if setpoint != self._setpoint:
            if self.latest is not None:
                self._previous = self.latest
            self.latest = None
            self._setpoint = setpoint
            self._restart()
        ok = math.isfinite(ph) and math.isfinite(share) and abs(ph - setpoint) <= p.band_ph
        if not ok:
            self._restart()
            return None
        self._settled_s += dt
        if self._settled_s < p.settle_s:
            return None
        s = self._sums
        s[0] += ph
        s[1] += share
        s[2] += excess_per_share
        s[3] += acid_feed
        s[4] += 1.0
        self._window_s += dt
        if self._window_s < p.window_s:
            return None
        n = s[4]
        self.latest = SettledPoint(setpoint, s[0] / n, s[1] / n, s[2] / n, s[3] / n)
        self._sums = [0.0, 0.0, 0.0, 0.0, 0.0]
        self._window_s = 0.0
        if self._previous is None:
            return None
        return self.estimate(self._previous, self.latest)

    def _restart(self) -> None:
        self._settled_s = 0.0
        self._sums = [0.0, 0.0, 0.0, 0.0, 0.0]
        self._window_s = 0.0
