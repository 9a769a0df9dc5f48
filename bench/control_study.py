"""``make control-study``: strategies × inner-loop structures × plants × seeds, the paper's experiment 1, measured.

The production control blocks (phplc.engine.controller.Controller) run against the production plant model
(plant_emulator.plants.plant.Plant) in lockstep, in one process, from the plant settled at its operating point (pH 7,
0.75 L/min): setpoint 7, a step to 10 at 300 s, back to 7 at 600 s, 900 s in all — the targets of the control
issue for that experiment, each measured on the measured pH:

- ``hold``: share of 200–300 s and 700–900 s within 7 ± 0.2 (target ≥ 0.99);
- ``up_90_s``: time to 90 % of the step 7 → 10 (≤ 80 s), ``up_over``: its overshoot (≤ 0.3);
- ``down_settle_s``: time after 600 s from which the pH stays within 7 ± 0.2 (≤ 60 s), ``down_under`` (≤ 0.3);
- ``travel_pct``: valve command travel, both valves, % summed (hybrid ≤ fuzzy-only).

Every variant starts from config/emulator.toml (pilot: hybrid, pid flow loops) or config/pilot-ideal-tuned.toml
(pilot-ideal: hybrid, trim structure with the valve lead, no feedforward); "belief ±50 %" rows tell the controller
the feed's carbonate 50 % off.
Medians over the seeds; JSON to bench/control-study.json.
"""

from __future__ import annotations

import itertools
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from phplc.config import load_config, merge_patch, parse_config  # noqa: E402
from phplc.engine.controller import Controller  # noqa: E402
from plant_emulator.devices.config import load_config as load_plant  # noqa: E402
from plant_emulator.devices.config import resolve_plant  # noqa: E402
from plant_emulator.plants.params import PlantParams  # noqa: E402
from plant_emulator.plants.plant import Plant  # noqa: E402

sys.path.insert(0, str(ROOT / "bench"))
from inprocess import scan  # noqa: E402

DT = 0.1
DURATION_S = 900.0
SCHEDULE = [{"at_s": 300.0, "ph": 10.0}, {"at_s": 600.0, "ph": 7.0}]
CONFIGS = {"pilot": "emulator.toml", "pilot-ideal": "pilot-ideal-tuned.toml"}


#: Each row names its structure and sets it in full, so a row means the same on either plant's base config.
PID = {"structure": "pid"}
TRIM = {"structure": "trim", "valve_lead_s": 0.0, "trim_ti_s": 300.0, "trim_meter_lag_s": 0.0}
TRIM_LEAD = {**TRIM, "valve_lead_s": 48.0}
#: The trim structure with the valves' lag led (48 s, the opening lag autotune measures), the trim integrating in
#: 100 s against what the meters should read 13 s after a move (their 10 s damping and the line's 2.9 s dead time).
TRIM_TUNED = {**TRIM_LEAD, "valve_lead_lag_s": 5.0, "trim_ti_s": 100.0, "trim_meter_lag_s": 13.0}
DIRECT = {"structure": "direct"}


def stem_servo_chain() -> dict[str, Any]:
    """config/pilot-ideal-tuned.toml's valve chain (the exact inverse of the stretched play, small reversals after
    2 s, the stem servo at 2 s against the actuators' lags) with the pilot's 0.4 % step for its stick-slip valves."""
    valves = load_config(ROOT / "config" / "pilot-ideal-tuned.toml").model_dump(mode="json")["valves"]
    pilot = load_config(ROOT / "config" / "emulator.toml").valves
    return {
        "valves": {
            "acid": {**valves["acid"], "min_step_pct": pilot.acid.min_step_pct},
            "base": {**valves["base"], "min_step_pct": pilot.base.min_step_pct},
        }
    }


STEM_SERVO = stem_servo_chain()
FF_OFF = {"feedforward": {"enabled": False}}


def belief(kind: str, co2: float) -> dict[str, Any]:
    return {"strategy": {"kind": kind, "hybrid": {"base_carbonate_per_naoh": co2}}, "flow_loops": PID}


NO_ESTIMATE_LOW = {**belief("hybrid", 0.0095)["strategy"], "buffer_estimation": {"enabled": False}}
NO_ESTIMATE_HIGH = {**belief("hybrid", 0.0285)["strategy"], "buffer_estimation": {"enabled": False}}


#: name → controller patch on top of the plant's shipped config, or another shipped config file
VARIANTS: dict[str, dict[str, Any] | str] = {
    "shipped config": {},
    "hybrid, pid": {"flow_loops": PID},
    "hybrid, pid, every move written": {
        "flow_loops": PID,
        "valves": {"acid": {"min_step_pct": 0.0}, "base": {"min_step_pct": 0.0}},
    },
    "hybrid, pid, no feedforward": {"flow_loops": PID, "strategy": FF_OFF},
    "hybrid, trim": {"flow_loops": TRIM},
    "hybrid, trim + valve lead 48 s": {"flow_loops": TRIM_LEAD},
    "hybrid, trim + lead + meter lag 13 s": {"flow_loops": TRIM_TUNED},
    "hybrid, direct": {"flow_loops": DIRECT},
    "hybrid, trim + stem servo": {"flow_loops": TRIM, **STEM_SERVO},
    "fuzzy-only": {"strategy": {"kind": "fuzzy"}},
    "pid strategy": {"strategy": {"kind": "pid"}, "flow_loops": PID},
    "hybrid, pid, belief −50 %": belief("hybrid", 0.0095),
    "hybrid, pid, belief +50 %": belief("hybrid", 0.0285),
    "hybrid, pid, no carbonate model": belief("hybrid", 0.0),
    "hybrid, pid, belief −50 %, no estimate": {**belief("hybrid", 0.0095), "strategy": NO_ESTIMATE_LOW},
    "hybrid, pid, belief +50 %, no estimate": {**belief("hybrid", 0.0285), "strategy": NO_ESTIMATE_HIGH},
    "model, pid": {"strategy": {"kind": "model"}, "flow_loops": PID},
    "model, trim + lead + meter lag 13 s": {"strategy": {"kind": "model"}, "flow_loops": TRIM_TUNED},
    "model, pid, belief −50 %": belief("model", 0.0095),
    "model, pid, belief +50 %": belief("model", 0.0285),
    "hybrid, pid, paper's settings": "pilot-ideal.toml",
}

#: rows about what only the buffered pilot has (its carbonate, its stick-slip valves)
PILOT_ONLY = {
    "belief −50 %",
    "belief +50 %",
    "no carbonate model",
    "every move written",
    "no estimate",
    "trim + stem servo",  # pilot-ideal's shipped valve chain already
}
#: rows that on the pilot repeat its shipped config
IDEAL_ONLY = {"hybrid, pid"}


def variant_names(plant: str) -> list[str]:
    if plant == "pilot":
        return [n for n in VARIANTS if n not in IDEAL_ONLY]
    return [n for n in VARIANTS if not PILOT_ONLY.intersection(n.split(", "))]


def simulate(plant_name: str, variant: dict[str, Any] | str, seed: int, duration_s: float) -> list[tuple[float, ...]]:
    """(t, measured pH, acid command, base command) per scan."""
    cfg_file = variant if isinstance(variant, str) else CONFIGS[plant_name]
    data = load_config(ROOT / "config" / cfg_file).model_dump(mode="json")
    data["setpoint"] = {**data["setpoint"], "value": 7.0, "schedule": SCHEDULE}
    if isinstance(variant, dict):
        merge_patch(data, json.loads(json.dumps(variant)))
    ctl = Controller(parse_config(data, "control-study"))
    pdata = load_plant(resolve_plant(plant_name)).plant.model_dump()
    pdata["operating_point"] = {"ph": 7.0, "total_flow_lpm": 0.75}
    plant = Plant(PlantParams.model_validate(pdata), seed=seed)
    rows: list[tuple[float, ...]] = []
    for k in range(round(duration_s / DT)):
        out = scan(ctl, plant, k * DT, DT)
        rows.append((plant.time_s, plant.snapshot().ph, out.acid_valve, out.base_valve))
    return rows


def score(rows: list[tuple[float, ...]]) -> dict[str, float]:
    def window(t0: float, t1: float) -> list[float]:
        return [r[1] for r in rows if t0 <= r[0] < t1]

    held = window(200.0, 300.0) + window(700.0, 900.0)
    up = window(300.0, 600.0)
    down = window(600.0, 900.0) or [math.nan]
    reach = next((r[0] - 300.0 for r in rows if r[0] >= 300.0 and r[1] >= 9.7), math.nan)
    outside = [r[0] for r in rows if 600.0 <= r[0] < 900.0 and abs(r[1] - 7.0) > 0.2]
    return {
        "hold": sum(abs(p - 7.0) <= 0.2 for p in held) / len(held),
        "up_90_s": reach,
        "up_over": max(up) - 10.0,
        "down_settle_s": (max(outside) - 600.0) if outside else 0.0,
        "down_under": 7.0 - min(down),
        "travel_pct": sum(abs(b[2] - a[2]) + abs(b[3] - a[3]) for a, b in itertools.pairwise(rows)),
    }


def run(quick: bool = False) -> dict[str, Any]:
    seeds = (1,) if quick else (1, 2, 3)
    duration = 700.0 if quick else DURATION_S
    plants = ("pilot",) if quick else ("pilot", "pilot-ideal")
    table: dict[str, dict[str, dict[str, float]]] = {}
    t0 = time.monotonic()
    for plant in plants:
        names = variant_names(plant)
        variants = {n: VARIANTS[n] for n in names[: 2 if quick else None]}
        for name, variant in variants.items():
            runs = [score(simulate(plant, variant, seed, duration)) for seed in seeds]
            table.setdefault(plant, {})[name] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    return {"seeds": list(seeds), "duration_s": duration, "wall_s": time.monotonic() - t0, "table": table}


def format_table(result: dict[str, Any]) -> str:
    lines = []
    for plant, rows in result["table"].items():
        lines.append(f"\n{plant} (medians over seeds {result['seeds']})")
        lines.append(
            f"{'variant':34} {'hold':>6} {'up90 s':>7} {'over':>6} {'settle s':>9} {'under':>6} {'travel %':>9}"
        )
        for name, m in rows.items():
            lines.append(
                f"{name:34} {m['hold']:6.3f} {m['up_90_s']:7.1f} {m['up_over']:6.2f} {m['down_settle_s']:9.1f}"
                f" {m['down_under']:6.2f} {m['travel_pct']:9.0f}"
            )
    return "\n".join(lines)


def main() -> int:
    quick = "--quick" in sys.argv
    result = run(quick)
    out = ROOT / "bench" / ("control-study-quick.json" if quick else "control-study.json")
    out.write_text(json.dumps(result, indent=2, allow_nan=True) + "\n")
    print(format_table(result))
    print(f"\nwritten to {out} ({result['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
