"""``make feed-step-bound``: how long must the pH leave 7 ± 1 after the disturbance experiment's acid feed steps,
whatever the controller? A lower bound, measured on the production plant model.

The disturbance experiment (config/experiments/disturbance.toml, seed 4) steps the acid feed 1.0 → 1.2 × nominal at
300 s and 1.2 → 0.8 × at 900 s; its target with feedforward is no time outside 7 ± 1. Here the plant starts settled
at pH 7 with the old recipe and the step comes at t = 0 to two oracles that know it at that instant (no
conductivity cell, no filter):

- ``static``: writes at once the commands that hold pH 7 with the new recipe (the plant settled there), from the
  side of the play the stems come from: a perfect static feedforward;
- ``bang``: drives both valves to their stops against the step and holds them there. No controller can counter the
  step sooner or harder (the valves' 48/38 s actuator lags, their 2 %/s stroke-rate limit and the 2.9 s line dead
  time are the plant's, config/plants/pilot.toml), so its first excursion beyond the band on the step's side is
  the shortest any controller can have. (Held there it overshoots to the other side afterwards; a controller lets
  go in time, which cannot shorten that first excursion.)

Both on the measured pH (the 5 s electrode), 300 s. JSON to bench/feed-step-bound.json.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from plant_emulator.devices.config import load_config as load_plant  # noqa: E402
from plant_emulator.devices.config import resolve_plant  # noqa: E402
from plant_emulator.plants.params import PlantParams  # noqa: E402
from plant_emulator.plants.plant import Plant  # noqa: E402

NOMINAL = 0.052  # mol/L, config/plants/pilot.toml acid_line.feed_concentration_mol_l
STEPS = [(1.0, 1.2), (1.2, 0.8)]  # acid feed, × nominal: the disturbance experiment's two steps
SEED = 4  # the disturbance experiment's
DT = 0.1
WINDOW_S = 300.0


def settled(acid_factor: float) -> Plant:
    """The pilot settled at pH 7 and 0.75 L/min with the acid feed at ``acid_factor`` × nominal."""
    data = load_plant(resolve_plant("pilot")).plant.model_dump()
    data["operating_point"] = {"ph": 7.0, "total_flow_lpm": 0.75}
    data["acid_line"]["feed_concentration_mol_l"] = NOMINAL * acid_factor
    return Plant(PlantParams.model_validate(data), seed=SEED)


def play_side(plant: Plant, line: str, settled_command: float, from_above: bool) -> float:
    """The command that puts the stem where ``settled_command`` (play centred) holds it, coming from above or below."""
    valve = plant.params.acid_line.valve if line == "acid" else plant.params.base_line.valve
    half = 0.5 * valve.deadband_pct * 100.0 / (100.0 + valve.deadband_pct)
    return settled_command - half if from_above else settled_command + half


def response(before: float, after: float, oracle: str) -> list[float]:
    """The measured pH every scan for WINDOW_S after the step, with ``oracle`` ("static" or "bang") on the valves."""
    target = settled(after)
    plant = settled(before)
    if oracle == "static":
        acid, base = (
            play_side(plant, line, target.valve_command(line), plant.valve_command(line) > target.valve_command(line))
            for line in ("acid", "base")
        )
    else:  # weaker acid: the pH rises, so open the acid valve and close the base valve; stronger acid: the reverse
        acid, base = (100.0, 0.0) if after < before else (0.0, 100.0)
    plant.set_feed_concentration("acid", NOMINAL * after)
    phs = []
    for _ in range(round(WINDOW_S / DT)):
        plant.command_valve("acid", acid)
        plant.command_valve("base", base)
        plant.step(DT)
        phs.append(plant.snapshot().ph)
    return phs


def first_excursion_s(phs: list[float], side: float) -> float:
    """Length of the first stretch beyond 7 + side·1 (side +1: above 8, −1: below 6), to the end of the window if it
    never comes back."""
    out = [side * (ph - 7.0) > 1.0 for ph in phs]
    if True not in out:
        return 0.0
    start = out.index(True)
    back = out.index(False, start) if False in out[start:] else len(out)
    return (back - start) * DT


def run() -> dict[str, Any]:
    t0 = time.monotonic()
    rows = []
    for before, after in STEPS:
        row: dict[str, Any] = {"acid_feed": f"{before:g} → {after:g} × nominal"}
        side = 1.0 if after < before else -1.0  # a weaker acid feed pushes the pH up
        for oracle in ("static", "bang"):
            phs = response(before, after, oracle)
            row[oracle] = {
                "first_excursion_outside_7pm1_s": round(first_excursion_s(phs, side), 1),
                "peak_on_the_steps_side_ph": round(7.0 + side * max(side * (ph - 7.0) for ph in phs), 2),
            }
        rows.append(row)
    return {"seed": SEED, "window_s": WINDOW_S, "steps": rows, "wall_s": time.monotonic() - t0}


def main() -> int:
    result = run()  # well under a second: --quick (make bench-smoke) only writes elsewhere
    out = ROOT / "bench" / ("feed-step-bound-quick.json" if "--quick" in sys.argv else "feed-step-bound.json")
    out.write_text(json.dumps(result, indent=2, ensure_ascii=False) + "\n")
    print(json.dumps(result, indent=2, ensure_ascii=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
