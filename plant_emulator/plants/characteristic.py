"""A control valve's inherent flow characteristic (linear or equal percentage) and its inverse.

Pure functions of the stem position and the valve's kind and rangeability, below everything else of the plants:
the valve and feed-line models use them, and so does ``PlantParams.resolved`` (stems for an operating point).
"""

from __future__ import annotations

import math

__all__ = ["inverse_valve_characteristic", "valve_characteristic"]


def valve_characteristic(position_pct: float, kind: str, rangeability: float) -> float:
    """Flow fraction (0–1) of full capacity at stem ``position_pct`` (0–100).

    ``linear``: f = x. ``equal_percentage``: f = (R^(x−1) − 1/R)/(1 − 1/R), the ideal R^(x−1) shifted and
    rescaled so the valve shuts at 0 % (a real valve seats) and passes full flow at 100 %; equal steps of
    travel still change the flow by nearly equal percentages above a few % open.
    """
    x = position_pct * 0.01
    if kind == "linear":
        return x
    inv_r = 1.0 / rangeability
    return (math.pow(rangeability, x - 1.0) - inv_r) / (1.0 - inv_r)


def inverse_valve_characteristic(fraction: float, kind: str, rangeability: float) -> float:
    """Stem position (%) giving flow ``fraction`` (0–1) of capacity; inverse of `valve_characteristic`."""
    f = min(max(fraction, 0.0), 1.0)
    if kind == "linear":
        return 100.0 * f
    inv_r = 1.0 / rangeability
    return 100.0 * (1.0 + math.log(f * (1.0 - inv_r) + inv_r) / math.log(rangeability))
