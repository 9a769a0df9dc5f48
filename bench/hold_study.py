"""``make hold-study``: how well the shipped pilot controller holds a setpoint, at pH 7 and at 8.5, and what limits it.

Experiment 2 (the square wave 7 ↔ 8.5) scores each edge's overshoot over the whole half period. On the rising
edges that figure is set by the hold at 8.5, not by the step's transient. This study measures the hold directly,
in the same way as ``make control-study``: the production blocks run against the production plant model in
lockstep, in one process. Each run starts from the operating point (pH 7, 0.75 L/min). The setpoint steps to
the held value at 60 s, and the hold is judged from 200 s to 600 s after the step:

- ``peak``: the largest excursion of the measured pH above the setpoint in the hold (the square's overshoot);
- ``sd_ph``: the measured pH's standard deviation in the hold;
- ``sd_share``: the same wander as base share. The true pH is mapped back through the plant's own titration
  curve, so the figure is the share error the tank's contents carry, whatever the slope at that pH.

The share band ±0.2 pH spans is 5.9e-4 wide at 7 and 1.06e-4 at 8.5 (``plant-emulator titrate``; the carbonate's
bicarbonate end point is near 8.3). A controller that delivers the same share at both points therefore wanders
5.6 times as far at 8.5. The variants switch off one source of share error at a time: the flow meters' noise,
the electrode's and the conductivity cells' noise, the valves' 0.4 % stick-slip (resolution) and 2.5 % play, and
the compensator's two gates (reversals under 1 % left in the play, moves under 0.4 % held). Medians over seeds
1–3; JSON to bench/hold-study.json.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from phplc.config import load_config, merge_patch, parse_config  # noqa: E402
from phplc.engine.controller import Controller  # noqa: E402
from plant_emulator.chemistry.titration import band_width, share_curve  # noqa: E402
from plant_emulator.devices.config import load_config as load_plant  # noqa: E402
from plant_emulator.devices.config import resolve_plant  # noqa: E402
from plant_emulator.plants.params import PlantParams  # noqa: E402
from plant_emulator.plants.plant import Plant  # noqa: E402
from plant_emulator.tools.titrate import pilot_streams  # noqa: E402

sys.path.insert(0, str(ROOT / "bench"))
import control_study  # noqa: E402
from control_study import TRIM  # noqa: E402
from inprocess import scan  # noqa: E402

DT = 0.1
STEP_AT_S = 60.0
HOLD_FROM_S, HOLD_TO_S = 200.0, 600.0
SETPOINTS = (7.0, 8.5)


def _both_lines(table: str, key: str, value: float) -> dict[str, Any]:
    return {line: {table: {key: value}} for line in ("acid_line", "base_line")}


def _merged(*patches: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for p in patches:
        merge_patch(out, json.loads(json.dumps(p)))
    return out


METERS_QUIET = _both_lines("flow_transmitter", "noise_sd_lpm", 0.0)
ELECTRODE_QUIET = {"ph_meter": {"noise_sd_ph": 0.0}}
CELLS_QUIET = {"acid_conductivity_meter": {"noise_sd_mscm": 0.0}, "base_conductivity_meter": {"noise_sd_mscm": 0.0}}
INSTRUMENTS_QUIET = _merged(METERS_QUIET, ELECTRODE_QUIET, CELLS_QUIET)
VALVES_FINE = _both_lines("valve", "resolution_pct", 0.0)
NO_PLAY = _both_lines("valve", "deadband_pct", 0.0)
#: the compensator inverts every reversal and writes every move (config/emulator.toml: 1 % and 0.4 %)
NO_GATES = {"valves": {v: {"min_reversal_pct": 0.0, "min_step_pct": 0.0} for v in ("acid", "base")}}
#: the stem servo chain on the trim structure (docs/strategy.md, "Placing a stem to a thousandth of a percent")
STEM_SERVO = {"flow_loops": TRIM, **control_study.STEM_SERVO}
NO_COMPENSATION = {
    "valves": {v: {"backlash_pct": 0.0, "min_reversal_pct": 0.0, "min_step_pct": 0.0} for v in ("acid", "base")}
}

#: name → (patch on config/plants/pilot.toml, patch on config/emulator.toml)
VARIANTS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "pilot as shipped": ({}, {}),
    "flow meters noise-free": (METERS_QUIET, {}),
    "electrode noise-free": (ELECTRODE_QUIET, {}),
    "cells noise-free": (CELLS_QUIET, {}),
    "valves without stick-slip": (VALVES_FINE, {}),
    "compensator without gates": ({}, NO_GATES),
    "trim + stem servo": ({}, STEM_SERVO),
    "instruments noise-free": (INSTRUMENTS_QUIET, {}),
    "noise-free, no stick-slip": (_merged(INSTRUMENTS_QUIET, VALVES_FINE), {}),
    "noise-free, no stick-slip, no gates": (_merged(INSTRUMENTS_QUIET, VALVES_FINE), NO_GATES),
    "noise-free, no gates": (INSTRUMENTS_QUIET, NO_GATES),
    "noise-free, no play, no gates": (_merged(INSTRUMENTS_QUIET, NO_PLAY), NO_COMPENSATION),
    "noise-free, ideal valves": (_merged(INSTRUMENTS_QUIET, VALVES_FINE, NO_PLAY), NO_COMPENSATION),
}


def simulate(
    plant_patch: dict[str, Any], controller_patch: dict[str, Any], setpoint: float, seed: int
) -> dict[str, float]:
    """Hold ``setpoint`` with the shipped pilot controller (config/emulator.toml); the hold's figures."""
    data = load_config(ROOT / "config" / "emulator.toml").model_dump(mode="json")
    merge_patch(data, json.loads(json.dumps(controller_patch)))
    data["setpoint"] = {**data["setpoint"], "value": 7.0, "schedule": [{"at_s": STEP_AT_S, "ph": setpoint}]}
    ctl = Controller(parse_config(data, "hold-study"))
    pdata = load_plant(resolve_plant("pilot")).plant.model_dump()
    pdata["operating_point"] = {"ph": 7.0, "total_flow_lpm": 0.75}
    merge_patch(pdata, json.loads(json.dumps(plant_patch)))
    params = PlantParams.model_validate(pdata)
    plant = Plant(params, seed=seed)
    measured: list[float] = []
    true_ph: list[float] = []
    for k in range(round((STEP_AT_S + HOLD_TO_S) / DT)):
        scan(ctl, plant, k * DT, DT)
        s = plant.snapshot()
        if STEP_AT_S + HOLD_FROM_S <= s.time_s < STEP_AT_S + HOLD_TO_S:
            measured.append(s.ph)
            true_ph.append(s.true_ph)
    # the titration curve on a grid 3e-7 of share fine, inverted by interpolation (pH rises with the share)
    grid = np.linspace(0.665, 0.68, 50001)
    shares = np.interp(true_ph, share_curve(pilot_streams(params), grid), grid)
    return {
        "peak": max(measured) - setpoint,
        "sd_ph": statistics.pstdev(measured),
        "sd_share": float(np.std(shares)),
    }


def run(quick: bool = False) -> dict[str, Any]:
    seeds = (1,) if quick else (1, 2, 3)
    names = list(VARIANTS)[:1] if quick else list(VARIANTS)
    t0 = time.monotonic()
    streams = pilot_streams(PlantParams.model_validate(load_plant(resolve_plant("pilot")).plant.model_dump()))
    bands = {f"{sp:g}": band_width(streams, sp - 0.2, sp + 0.2) for sp in SETPOINTS}
    table: dict[str, dict[str, dict[str, float]]] = {}
    for name in names:
        plant_patch, controller_patch = VARIANTS[name]
        for sp in SETPOINTS:
            runs = [simulate(plant_patch, controller_patch, sp, seed) for seed in seeds]
            row = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
            row["peak_max"] = max(r["peak"] for r in runs)
            table.setdefault(name, {})[f"{sp:g}"] = row
    return {
        "seeds": list(seeds),
        "band_share_pm0.2": bands,
        "hold_window_s": [HOLD_FROM_S, HOLD_TO_S],
        "wall_s": time.monotonic() - t0,
        "table": table,
    }


def format_table(result: dict[str, Any]) -> str:
    bands = result["band_share_pm0.2"]
    lines = [
        "share band of ±0.2 pH: " + ", ".join(f"pH {sp}: {w:.3g}" for sp, w in bands.items()),
        f"{'variant':36} {'sp':>4} {'peak':>6} {'peak max':>8} {'sd pH':>7} {'sd share':>9}",
    ]
    for name, rows in result["table"].items():
        for sp, m in rows.items():
            lines.append(
                f"{name:36} {sp:>4} {m['peak']:6.3f} {m['peak_max']:8.3f} {m['sd_ph']:7.3f} {m['sd_share']:9.2e}"
            )
    return "\n".join(lines)


def main() -> int:
    quick = "--quick" in sys.argv  # make bench-smoke: one variant, one seed, written elsewhere
    result = run(quick)
    out = ROOT / "bench" / ("hold-study-quick.json" if quick else "hold-study.json")
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(format_table(result))
    print(f"\nwritten to {out} ({result['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
