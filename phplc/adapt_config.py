"""``[strategy.characterizer.adapt]``: the online correction of the lab curve (phplc/control/adapt.py), and the
fingerprint that ties a persisted state to the curve and the settings it was learnt on.

Off by default. ``start`` is not meant to be written by hand: the service fills it from the state file it loads
(phplc/ops/adaptstate.py), so the config recorded in the log holds what the run started from and ``phplc replay
--verify`` starts there too.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from .control.adapt import AdaptParams


class AdaptConfig(BaseModel):
    """A section like every other (``strategy_config.Model``: unknown keys are errors, frozen), defined apart so
    that the characterizer's section can hold it without an import cycle."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = False
    bin_width_ph: float = Field(
        0.5, gt=0, le=2, description="the pH bins' width: a learnt point corrects its bin (centres at multiples)"
    )
    max_shift: float = Field(
        0.05,
        gt=0,
        lt=0.5,
        description="the learnt curve's share may differ from the lab's by at most this at any point (base share "
        "of the total flow; a base feed 20 % weaker than the lab's moves the pilot's share at pH 7 by 0.047)",
    )
    band_ph: float = Field(
        0.2, gt=0, le=1, description="settled: the pH within this of the setpoint (the point is the window's mean)"
    )
    share_band: float = Field(
        0.005, gt=0, description="settled: the controller's share within this (max − min) over the window"
    )
    window_residence: float = Field(
        1.0,
        ge=0.5,
        le=20,
        description="settled: for this many tank residence times, strategy.model.tank_volume / "
        "strategy.hybrid.total_flow (the window a point is averaged over)",
    )
    min_weight: float = Field(
        0.2, gt=0, le=1, description="the least weight of a new point in its bin (the estimate's forgetting)"
    )
    save_interval_s: float = Field(
        60.0, ge=0, description="the state file is written at most this often while points are learnt (and at stop)"
    )
    start: list[tuple[float, float, int]] | None = Field(
        None,
        description="the learnt bins the run starts from, (centre pH, log ratio factor, points): filled by the "
        "service from its state file, so the recorded config replays",
    )

    @model_validator(mode="after")
    def _start_on_grid(self) -> AdaptConfig:
        for i, (centre, _, n) in enumerate(self.start or []):
            k = centre / self.bin_width_ph
            if abs(k - round(k)) > 1e-6 or n < 1:
                raise ValueError(f".start.{i}: ({centre}, n {n}) is no learnt bin of width {self.bin_width_ph}")
        return self

    def to_params(self, residence_s: float) -> AdaptParams:
        return AdaptParams(
            self.bin_width_ph,
            self.max_shift,
            self.band_ph,
            self.share_band,
            self.window_residence * residence_s,
            self.min_weight,
            tuple((float(c), float(lr), int(n)) for c, lr, n in self.start or ()),
        )


def fingerprint(points: list[tuple[float, float]] | None, sample_ml: float | None, adapt: AdaptConfig) -> str:
    """What a learnt state means: the lab curve and the bins and bound it was learnt in (not the settling
    settings, which change how points are taken, not what they say)."""
    doc: dict[str, Any] = {
        "points": points,
        "sample_ml": sample_ml,
        "bin_width_ph": adapt.bin_width_ph,
        "max_shift": adapt.max_shift,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
