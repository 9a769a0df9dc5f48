"""The emulator's in-process plant step compute: the pilot plant (config/plants/pilot.toml) stepped 0.1 s, no I/O.

The valve commands alternate in slow square waves so the stems, the dead time and the pH keep moving (a settled
plant would flatter the pH solve's warm start). Median over rounds of the mean µs per step.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from plant_emulator.devices.config import load_config, resolve_plant  # noqa: E402
from plant_emulator.plants.plant import Plant  # noqa: E402


def run(quick: bool = False) -> dict[str, float]:
    plant = Plant(load_config(resolve_plant("pilot")).plant, seed=1)
    n = 500 if quick else 4000
    rounds = 3 if quick else 9
    k = 0
    means: list[float] = []
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(n):
            plant.command_valve("acid", 25.0 + 5.0 * ((k // 50) % 2))
            plant.command_valve("base", 50.0 - 5.0 * ((k // 70) % 2))
            plant.step(0.1)
            k += 1
        means.append((time.perf_counter() - start) / n * 1e6)
    return {"plant_step_pilot_us": statistics.median(means)}


if __name__ == "__main__":
    print(json.dumps(run("--quick" in sys.argv), indent=2))
