"""A plant's titration curve and the paper's Fig. 5 experiment: what the chemistry asks of a pH controller.

Pure functions of a chemistry (`AcidBase`) and two stream states: the *acid side* (what the controller does not
manipulate: the pilot's acid feed; Henson–Seborg's acid and buffer streams at their nominal ratio) and the
*base* stream. A steady CSTR fed both at base share s = F_base / F_total holds (1 − s)·acid + s·base, so its pH
against s is the titration curve a continuous plant runs on; a batch adds base to a fixed volume of acid side.

Fig. 5 of Naseer & Khan: from pH 3, under constant flows, the pH rises through regions of very different speed
("3–4 low, 4–6 very high, 6–8 moderate, 8–10 again higher, 10–12 low"). `region_times` measures the time spent
crossing each region of a recorded run, and `fig5_criterion` states the paper's description as a test.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .acidbase import AcidBase

__all__ = [
    "FIG5_REGIONS",
    "RegionTimes",
    "TitrationStreams",
    "band_width",
    "batch_curve",
    "fig5_criterion",
    "region_times",
    "share_at_ph",
    "share_curve",
]

FIG5_REGIONS: tuple[tuple[float, float], ...] = ((3.0, 4.0), (4.0, 6.0), (6.0, 8.0), (8.0, 10.0), (10.0, 12.0))
"""The pH regions the paper describes Fig. 5 by (§4)."""


@dataclass(frozen=True)
class TitrationStreams:
    """What a titration mixes: the plant's chemistry, the acid side's and the base stream's invariants."""

    chemistry: AcidBase
    acid: tuple[float, ...]
    base: tuple[float, ...]

    def mix(self, share: float) -> tuple[float, ...]:
        """The invariants of (1 − share) of acid side with ``share`` of base."""
        return tuple(a + share * (b - a) for a, b in zip(self.acid, self.base, strict=True))

    def ph_at_share(self, share: float) -> float:
        return self.chemistry.ph(self.mix(share))


def share_curve(
    streams: TitrationStreams, shares: Sequence[float] | npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """pH at each base share (0–1) of a steady continuous mix."""
    return streams.chemistry.ph_array(np.array([streams.mix(float(s)) for s in shares]))


def share_at_ph(streams: TitrationStreams, ph: float) -> float:
    """The base share whose steady mix has ``ph`` (bisection: pH rises strictly with the share).

    ValueError if ``ph`` lies outside what the two streams can make (pure acid side … pure base).
    """
    lo, hi = 0.0, 1.0
    ph_lo, ph_hi = streams.ph_at_share(lo), streams.ph_at_share(hi)
    if not (ph_lo <= ph <= ph_hi):
        raise ValueError(f"pH {ph} is outside {ph_lo:.3f}..{ph_hi:.3f}, what these streams can make")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if streams.ph_at_share(mid) < ph:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-16:
            break
    return 0.5 * (lo + hi)


def band_width(streams: TitrationStreams, ph_lo: float, ph_hi: float) -> float:
    """Width in base share of the steady mixes whose pH lies in [ph_lo, ph_hi]: how exactly a controller must
    deliver the share to hold that band."""
    return share_at_ph(streams, ph_hi) - share_at_ph(streams, ph_lo)


def batch_curve(
    streams: TitrationStreams, base_per_acid: Sequence[float] | npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """pH of one volume of acid side after adding ``base_per_acid`` volumes of base (a batch titration)."""
    v = np.asarray(base_per_acid, dtype=np.float64)
    return share_curve(streams, v / (1.0 + v))


@dataclass(frozen=True)
class RegionTimes:
    """Seconds a run spent crossing each pH region (first entry to first exit upward), by region."""

    regions: tuple[tuple[float, float], ...]
    seconds: tuple[float, ...]

    def of(self, lo: float, hi: float) -> float:
        return self.seconds[self.regions.index((lo, hi))]

    def as_json(self) -> dict[str, float]:
        return {f"{lo:g}-{hi:g}": s for (lo, hi), s in zip(self.regions, self.seconds, strict=True)}


def region_times(
    t_s: Sequence[float] | npt.NDArray[np.float64],
    ph: Sequence[float] | npt.NDArray[np.float64],
    regions: Sequence[tuple[float, float]] = FIG5_REGIONS,
) -> RegionTimes:
    """Time from the first crossing of each region's lower bound to the first crossing of its upper bound,
    interpolated linearly between samples; NaN where the run does not cross it."""
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(ph, dtype=np.float64)

    def crossing(level: float) -> float:
        above = np.nonzero(p >= level)[0]
        if above.size == 0:
            return math.nan
        i = int(above[0])
        if i == 0:
            return float(t[0])
        f = (level - p[i - 1]) / (p[i] - p[i - 1])
        return float(t[i - 1] + f * (t[i] - t[i - 1]))

    return RegionTimes(tuple(regions), tuple(crossing(hi) - crossing(lo) for lo, hi in regions))


def fig5_criterion(times: RegionTimes) -> bool:
    """The paper's Fig. 5 description as a test: the pH crosses 6–8 slower than 4–6 and than 8–10 ("from 4–6
    variation is very high … from 6–8 … the variation is moderate … from 8–10 variation is again higher")."""
    mid = times.of(6.0, 8.0)
    return mid > times.of(4.0, 6.0) and mid > times.of(8.0, 10.0)
