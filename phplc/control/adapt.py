"""Online correction of the lab titration curve from the plant's settled operating points.

The lab curve (phplc/control/curve.py) is the effluent of one day titrated with the reagent of one batch; the
plant's feeds drift from it. Where the plant settles it shows its own curve: at steady state the tank holds what
flows in, so the measured base share of the total flow s and the pH p are a point of the plant's titration curve.
This block keeps such points in pH bins, as the adaptive pH controller of US 5,132,916 does (Gulaian, Lane, Loparo &
Scheib, Elsag International (Bailey), 1992: measured (reagent/influent ratio, pH) points stored in bins by pH, older
points replaced by newer, the curve modelled from them), and estimates per bin one parameter recursively with a
forgetting floor: the weighted mean with weight max(1/(n + 1), ``min_weight``), the scalar case of the recursive
least squares with forgetting by which Lee, Lee & Park estimate a pH process's parameters online ("Nonlinear
self-tuning regulator for pH systems", *Automatica* 30(10), 1579–1586, 1994). The parameter is the log of the factor
k by which the plant's reagent/influent ratio r = s/(1 − s) differs from the lab's at that pH. A ratio factor is the
natural correction: a feed's strength off the lab's scales r by the same k at every pH, so one learnt bin already
corrects the curve everywhere (k is interpolated linearly in pH between the learnt bins' centres and held beyond
them), while bins learnt apart follow a change of the curve's shape (a buffer the lab sample lacked).

Settled: the pH has stayed within ``band_ph`` of the setpoint, and the controller's share within ``share_band`` (max
− min of its means over each tenth of the window: its trend, not the loop's noise), for ``window_s``, at least one
residence time τ = V/F of the tank (configured): over a window W the mean inflow share differs from the tank's by
τ/W times the tank's change, which the steady pH bounds (the mass balance). A point is the window's mean pH and
measured share; the window then starts again.

Bounded: each bin's factor is held so that the learnt curve's share at the bin's centre is within ``max_shift`` of
the lab's, and every point of the learnt curve within ``max_shift`` of the lab's point at the same pH; the points
are kept rising (each at least a thousandth of the lab's step above the previous), so the curve stays monotone and
invertible. The learnt curve is a new ``TitrationCurve`` through the lab's pH values at the corrected shares, built
once per learnt point; ``step`` returns it on that scan (the loops re-base on it bumplessly), else None. No clock,
no I/O: the state (``AdaptState``) is given at construction and read back by the shell, which persists it."""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import pairwise

from .curve import TitrationCurve, titration_curve
from .perscan import per_scan

__all__ = ["AdaptOutput", "AdaptParams", "AdaptState", "CurveAdapter", "bin_centres"]


@dataclass(frozen=True, slots=True)
class AdaptState:
    """What the adaptation has learnt: per bin (by centre pH) the log ratio factor and the points it holds."""

    centres: tuple[float, ...]
    log_ratio: tuple[float, ...]
    points: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class AdaptParams:
    """``phplc.adapt_config.AdaptConfig.to_params`` builds it; the fields are documented there."""

    bin_width_ph: float
    max_shift: float
    band_ph: float
    share_band: float
    window_s: float
    min_weight: float
    start: tuple[tuple[float, float, int], ...] = ()  # (centre pH, log ratio, points) of the bins learnt before


@per_scan
class AdaptOutput:
    points: int  # points learnt, all bins (those loaded at start included)
    settled_s: float  # how long the current window has been settled
    learnt: bool  # a point was learnt this scan
    bins_ph: tuple[float, ...]  # the learnt bins' centres
    shift: tuple[float, ...]  # the learnt curve's share less the lab's at those centres


def bin_centres(curve: TitrationCurve, width: float) -> tuple[float, ...]:
    """The bins' centres: the multiples of ``width`` from the one nearest the curve's first pH to its last's."""
    lo, hi = round(curve.phs[0] / width), round(curve.phs[-1] / width)
    return tuple(round(k * width, 9) for k in range(lo, hi + 1))


def _log_ratio(s: float) -> float:
    return math.log(s / (1.0 - s))


class CurveAdapter:
    """``step(...)`` → the learnt curve on the scan a point is learnt, else None; ``curve``: the one in force."""

    __slots__ = (
        "_block",
        "_bounds",
        "_k0",
        "_max",
        "_min",
        "_n",
        "_setpoint",
        "_settled_s",
        "_sums",
        "centres",
        "counts",
        "curve",
        "lab",
        "log_k",
        "output",
        "p",
    )

    def __init__(self, p: AdaptParams, lab: TitrationCurve) -> None:
        self.p, self.lab = p, lab
        self.centres = bin_centres(lab, p.bin_width_ph)
        self._k0 = round(lab.phs[0] / p.bin_width_ph)
        self._bounds = tuple(self._bound(c) for c in self.centres)
        self.log_k = [0.0] * len(self.centres)
        self.counts = [0] * len(self.centres)
        for centre, lr, n in p.start:
            i = self._bin(centre)
            if i is None or n <= 0:
                raise ValueError(f"adapt: no bin at pH {centre:g} on this curve")
            lo, hi = self._bounds[i]
            self.log_k[i], self.counts[i] = min(max(lr, lo), hi), n
        self._setpoint = math.nan
        self._settled_s = 0.0
        self._sums = [0.0, 0.0, 0.0]  # Σ pH, Σ measured share, scans
        self._min = self._max = math.nan  # the range of the controller's share's block means over the window
        self._block = [0.0, 0.0, 0.0]  # Σ share, scans, s of the block under way
        self._n = sum(self.counts)
        self.curve = self._build()
        self.output = AdaptOutput(self._n, 0.0, False, *self._shifts())

    def _bin(self, ph: float) -> int | None:
        i = round(ph / self.p.bin_width_ph) - self._k0
        return i if 0 <= i < len(self.centres) else None

    def _bound(self, centre: float) -> tuple[float, float]:
        """The log ratio factors that keep the share at ``centre`` within max_shift of the lab's."""
        s = self.lab.share_at(centre)
        if not 0.0 < s < 1.0:
            return 0.0, 0.0  # off the lab's shares: nothing to scale
        m, eps = self.p.max_shift, 1e-12
        base = _log_ratio(s)
        return _log_ratio(max(s - m, eps)) - base, _log_ratio(min(s + m, 1.0 - eps)) - base

    @property
    def state(self) -> AdaptState:
        """The learnt bins (the shell persists them)."""
        idx = [i for i, n in enumerate(self.counts) if n]
        return AdaptState(
            tuple(self.centres[i] for i in idx), tuple(self.log_k[i] for i in idx), tuple(self.counts[i] for i in idx)
        )

    def _log_k_at(self, ph: float, learnt: list[int]) -> float:
        """ln k at ``ph``: linear between the learnt bins' centres, held beyond the outermost."""
        c, lk = self.centres, self.log_k
        if ph <= c[learnt[0]]:
            return lk[learnt[0]]
        for a, b in pairwise(learnt):
            if ph <= c[b]:
                u = (ph - c[a]) / (c[b] - c[a])
                return lk[a] + u * (lk[b] - lk[a])
        return lk[learnt[-1]]

    def _build(self) -> TitrationCurve:
        """The lab's curve with each point's share scaled in ratio by the bins' k, bounded and kept rising."""
        learnt = [i for i, n in enumerate(self.counts) if n]
        if not learnt:
            return self.lab
        m = self.p.max_shift
        shares: list[float] = []
        prev = 0.0
        for s, ph in zip(self.lab.shares, self.lab.phs, strict=True):
            kr = math.exp(self._log_k_at(ph, learnt)) * s / (1.0 - s)
            q = min(max(kr / (1.0 + kr), s - m), s + m)
            if shares:
                q = max(q, shares[-1] + 1e-3 * (s - prev))
            shares.append(q)
            prev = s
        return titration_curve(shares, self.lab.phs)

    def _shifts(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        idx = [i for i, n in enumerate(self.counts) if n]
        cs = tuple(self.centres[i] for i in idx)
        return cs, tuple(self.curve.share_at(c) - self.lab.share_at(c) for c in cs)

    def _restart(self) -> None:
        self._settled_s = 0.0
        self._sums = [0.0, 0.0, 0.0]
        self._min = self._max = math.nan
        self._block = [0.0, 0.0, 0.0]

    def step(self, ph: float, setpoint: float, measured: float, commanded: float, dt: float) -> TitrationCurve | None:
        """``measured``: the base share the flow meters read, on the lab curve's axis (NaN: not usable this scan:
        overridden, flows off their setpoints, bad meters); ``commanded``: the share the controller asked for. The
        scan's ``output`` is a new ``AdaptOutput``."""
        curve = self._window(ph, setpoint, measured, commanded, dt)
        out = self.output
        if curve is None:
            self.output = AdaptOutput(self._n, self._settled_s, False, out.bins_ph, out.shift)
        else:
            self.output = AdaptOutput(self._n, self._settled_s, True, *self._shifts())
        return curve

    def _window(
        self, ph: float, setpoint: float, measured: float, commanded: float, dt: float
    ) -> TitrationCurve | None:
        p = self.p
        if setpoint != self._setpoint:
            self._setpoint = setpoint
            self._restart()
        if not (math.isfinite(ph) and math.isfinite(measured) and abs(ph - setpoint) <= p.band_ph):
            self._restart()
            return None
        b = self._block  # the share's mean over each tenth of the window: its trend, not the loop's noise
        b[0] += commanded
        b[1] += 1.0
        b[2] += dt
        if b[2] >= 0.1 * p.window_s:
            mean = b[0] / b[1]
            self._block = [0.0, 0.0, 0.0]
            lo, hi = min(self._min, mean), max(self._max, mean)
            if not hi - lo <= p.share_band:  # NaN at the first block: none before it
                lo = hi = mean
                if math.isfinite(self._min):
                    self._restart()  # the share moved: a new window from this block
            self._min, self._max = lo, hi
        s = self._sums
        s[0] += ph
        s[1] += measured
        s[2] += 1.0
        self._settled_s += dt
        if self._settled_s < p.window_s:
            return None
        ph_m, share_m = s[0] / s[2], s[1] / s[2]
        self._restart()
        return self.curve if self._learn(ph_m, share_m) else None

    def _learn(self, ph: float, share: float) -> bool:
        """Fold the point (``share``, ``ph``) into its bin; False when it lies off the lab's curve or bins."""
        i = self._bin(ph)
        lab = self.lab.share_at(ph)
        if i is None or not (0.0 < share < 1.0 and 0.0 < lab < 1.0 and self.lab.phs[0] <= ph <= self.lab.phs[-1]):
            return False
        target = _log_ratio(share) - _log_ratio(lab)
        n = self.counts[i]
        w = 1.0 if n == 0 else max(1.0 / (n + 1), self.p.min_weight)
        lo, hi = self._bounds[i]
        self.log_k[i] = min(max(self.log_k[i] + w * (target - self.log_k[i]), lo), hi)
        self.counts[i] = n + 1
        self._n += 1
        self.curve = self._build()
        return True
