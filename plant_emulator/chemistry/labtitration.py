"""A lab titration as an autotitrator records it: a sample of the acid side dosed with the base, pH per addition.

Dynamic dosing (the DET mode of potentiometric autotitrators): each addition is chosen so the pH moves by at most
``max_dph``, within a smallest and a largest increment, so the record is dense where the curve is steep (the
equivalence points) and sparse on the buffer plateaus, the shape a characterizer fitting the curve needs.
Volumes are dosed on a 0.1 µl grid (a 10 000-step burette cylinder resolves ~1–2 µl; 0.1 µl keeps the grid out
of the way) and the pH is the mixture's equilibrium pH (``acidbase``). The dosing is decided on the exact pH; the
optional reading noise (seeded) is added to the recorded values only, as the titrator's drift criterion would
average it out before it doses on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .titration import TitrationStreams

__all__ = ["DOSE_RESOLUTION_ML", "LabTitration", "lab_titration"]

DOSE_RESOLUTION_ML = 1e-4
"""The dosing grid, ml: every recorded volume is a multiple of it."""


@dataclass(frozen=True)
class LabTitration:
    """A recorded titration: base volume added (ml) and the pH read after each addition (the first row is the
    sample alone)."""

    sample_ml: float
    base_ml: tuple[float, ...]
    ph: tuple[float, ...]
    end_ph: float
    max_base_ml: float


def lab_titration(
    streams: TitrationStreams,
    *,
    sample_ml: float = 100.0,
    end_ph: float,
    max_dph: float = 0.1,
    min_increment_ml: float = 0.01,
    max_increment_ml: float = 1.0,
    max_base_ml: float | None = None,
    noise_sd_ph: float = 0.0,
    seed: int = 0,
) -> LabTitration:
    """Titrate ``sample_ml`` of ``streams.acid`` with ``streams.base`` until the pH reaches ``end_ph`` or the
    added volume ``max_base_ml`` (default 20 sample volumes).

    Each addition starts from twice the last (capped at ``max_increment_ml``) and, while it would move the pH
    by more than ``max_dph``, shrinks in proportion to the overshoot, never below ``min_increment_ml``.
    """
    if not (sample_ml > 0.0 and math.isfinite(sample_ml)):
        raise ValueError(f"sample volume must be finite and > 0 ml, got {sample_ml!r}")
    if not (0.0 < max_dph <= 2.0):
        raise ValueError(f"max_dph must be in (0, 2], got {max_dph!r}")
    if not (DOSE_RESOLUTION_ML <= min_increment_ml <= max_increment_ml < math.inf):
        raise ValueError(
            f"increments must satisfy {DOSE_RESOLUTION_ML} <= min ({min_increment_ml!r}) <= max "
            f"({max_increment_ml!r}) < inf"
        )
    limit = 20.0 * sample_ml if max_base_ml is None else max_base_ml
    if not (limit >= DOSE_RESOLUTION_ML and math.isfinite(limit)):
        raise ValueError(f"max_base_ml must be finite and >= {DOSE_RESOLUTION_ML} ml, got {limit!r}")
    if noise_sd_ph < 0.0 or not math.isfinite(noise_sd_ph):
        raise ValueError(f"noise_sd_ph must be finite and >= 0, got {noise_sd_ph!r}")
    chem = streams.chemistry

    def ph_at(v: float) -> float:
        return chem.ph(streams.mix(v / (sample_ml + v)))

    def on_grid(v: float) -> float:
        return round(v / DOSE_RESOLUTION_ML) * DOSE_RESOLUTION_ML

    limit = on_grid(limit)  # on the grid, so the last addition lands on it and the loop ends

    ph_base = chem.ph(streams.base)
    if end_ph >= ph_base:
        raise ValueError(f"end pH {end_ph} is at or above the base's own pH {ph_base:.3f}: never reached")
    v, ph = 0.0, ph_at(0.0)
    volumes, phs = [v], [ph]
    dv = max_increment_ml
    while ph < end_ph and v < limit:
        dv = min(2.0 * dv, max_increment_ml)
        while True:
            v_new = on_grid(min(v + dv, limit))
            ph_new = ph_at(v_new)
            rise = ph_new - ph
            if rise <= max_dph or dv <= min_increment_ml:
                break
            dv = max(min_increment_ml, dv * 0.9 * max_dph / rise)
        v, ph = v_new, ph_new
        volumes.append(v)
        phs.append(ph)
    if noise_sd_ph > 0.0:
        noise = np.random.default_rng(seed).standard_normal(len(phs)) * noise_sd_ph
        phs = [p + float(z) for p, z in zip(phs, noise.tolist(), strict=True)]
    return LabTitration(sample_ml, tuple(volumes), tuple(phs), end_ph, limit)
