"""Closed loop on config/plants/cycling.toml (the pilot with 0.4 % CO2 per NaOH and a 5 L tank), in process like
bench/control_study.py: the shipped controller (config/emulator.toml) cycles about pH 7 with a ~35 s period; the
detector, enabled, declares it, backs the gain off, and the pH's spread about 7 shrinks.

Measured (seed 1, 1800 s at setpoint 7): declared at 542 s; pH sd 0.086 before it (100 s to the declaration),
0.071 after (declaration + 60 s to 1800 s, gain 0.7 then 0.49); seed 2: 696 s, 0.077 → 0.065.
"""

from __future__ import annotations

import itertools
import statistics
import sys

from phplc.config import load_config, merge_patch, parse_config
from phplc.engine.controller import Controller
from plant_emulator.devices.config import load_config as load_plant
from plant_emulator.plants.params import PlantParams
from plant_emulator.plants.plant import Plant

from .conftest import ROOT

sys.path.insert(0, str(ROOT / "bench"))
from inprocess import scan

DT = 0.1


def simulate(enabled: bool, duration_s: float, seed: int = 1) -> list[tuple[float, float, bool, int, float]]:
    """(t, measured pH, declared, declarations, gain) per scan."""
    data = load_config(ROOT / "config" / "emulator.toml").model_dump(mode="json")
    data["setpoint"] = {**data["setpoint"], "value": 7.0, "schedule": []}
    ctl = Controller(parse_config(merge_patch(data, {"oscillation": {"enabled": enabled}}), "cycling"))
    pdata = load_plant(ROOT / "config" / "plants" / "cycling.toml").plant.model_dump()
    pdata["operating_point"] = {"ph": 7.0, "total_flow_lpm": 0.75}
    plant = Plant(PlantParams.model_validate(pdata), seed=seed)
    rows = []
    for k in range(round(duration_s / DT)):
        out = scan(ctl, plant, k * DT, DT)
        o = out.oscillation
        ph = plant.snapshot().ph
        rows.append(
            (plant.time_s, ph, False, 0, 1.0)
            if o is None
            else (plant.time_s, ph, o.oscillating, o.declarations, o.gain)
        )
    return rows


def half_period_s(rows: list[tuple[float, float, bool, int, float]], t0: float) -> float:
    """Mean time between crossings of 7 by the pH averaged over 3 s (the meter's noise crosses every scan)."""
    w = round(3.0 / DT)
    smooth = [(rows[k][0], sum(r[1] for r in rows[k - w : k]) / w) for k in range(w, len(rows))]
    xs = [b[0] for a, b in itertools.pairwise(smooth) if (a[1] - 7) * (b[1] - 7) < 0 and b[0] > t0]
    return (xs[-1] - xs[0]) / (len(xs) - 1)


def test_the_shipped_controller_cycles_on_the_cycling_plant() -> None:
    rows = simulate(False, 900.0)
    ph = [r[1] for r in rows if r[0] > 100.0]
    assert 0.2 < (max(ph) - min(ph)) / 2 < 0.4  # the meter reads ±0.27 peak
    assert 14.0 < half_period_s(rows, 100.0) < 22.0  # a ~35 s period


def test_the_detector_declares_backs_off_and_the_cycle_shrinks() -> None:
    rows = simulate(True, 1800.0)
    declared = next(r[0] for r in rows if r[3] > 0)
    assert declared < 700.0
    assert any(r[2] for r in rows)
    assert rows[-1][4] < 1.0 and min(r[4] for r in rows) >= 0.25
    before = statistics.pstdev(r[1] for r in rows if 100.0 <= r[0] < declared)
    after = statistics.pstdev(r[1] for r in rows if declared + 60.0 <= r[0])
    assert after < 0.9 * before
