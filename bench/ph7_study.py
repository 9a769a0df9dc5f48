"""``make ph7-study``: what stops the hybrid loop holding pH 7 ± 0.2 on the emulator, measured.

The production control blocks (phplc.engine.controller.Controller, config/emulator.toml) run against the
production plant model (plant_emulator.plants.plant.Plant, config/plants/pilot-ideal.toml: the unbuffered plant
this study is about) in lockstep, in one process: the same blocks and the same plant as ``phplc run`` against
``plant-emulator serve --lockstep``, minus Modbus, which changes nothing in the physics and would make the sweep 30×
slower (tests/test_closed_loop.py runs the shipped and the quiet-meter cases over TCP).
Variants change either the controller (backlash compensation, characterizer, flow-loop tuning, the pH loop's
gains) or the plant (flow-meter noise, valve backlash), so the table says which element sets the floor.

Each run is the issue's test: from the acid-filled tank (pH 3) at setpoint 7, a step to 10 at 1200 s and back to 7 at
1500 s, 2400 s in all. Scores, from the tank's true pH and the delivered (true) flows, sampled every second, median
over seeds:

* ``reach_s``: first time within 7 ± 0.2;
* ``in_0p2`` / ``in_1``: fraction of 900…1200 s within 7 ± 0.2 / 7 ± 1; ``ph_mean``, ``ph_sd`` of the same;
* ``share_sd``: standard deviation of the base share the valves actually deliver, F2/(F1 + F2), over 900…1200 s,
  and ``share_sd_over_band``: the same over the width of ``band``;
* ``up_s``: time from the step to 10 until within 10 ± 0.2; ``held_high``: fraction of 1260…1500 s within 10 ± 0.2;
* ``down_s``: time from the step back until within 7 ± 0.2; ``in_0p2_after``: fraction of 1900…2400 s within it;
* ``band``: the share interval that the emulator's exact chemistry maps onto pH 6.8…7.2 at steady state (computed,
  not simulated).
"""

from __future__ import annotations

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
from plant_emulator.chemistry.chemistry import ph as tank_ph  # noqa: E402
from plant_emulator.plants.params import PlantParams, load_plant_params  # noqa: E402
from plant_emulator.plants.plant import Plant  # noqa: E402

sys.path.insert(0, str(ROOT / "bench"))
from inprocess import scan  # noqa: E402

DT = 0.1
SETPOINT = 7.0
#: the issue's test: from pH 3 to 7, held; a step to 10 and back (times in s)
SCHEDULE = ((1200.0, 10.0), (1500.0, SETPOINT))
HOLD_FROM_S = 900.0
DURATION_S = 2400.0
LINES = ("acid_line", "base_line")


def _meters(noise_sd_lpm: float) -> dict[str, Any]:
    patch = {"flow_transmitter": {"noise_sd_lpm": noise_sd_lpm}}
    return {"acid_line": patch, "base_line": patch}


def _loops(patch: dict[str, Any]) -> dict[str, Any]:
    return {"flow_loops": {"acid": patch, "base": patch}}


def _compensation(backlash_pct: float) -> dict[str, Any]:
    return {"valves": {"acid": {"backlash_pct": backlash_pct}, "base": {"backlash_pct": backlash_pct}}}


def _hybrid(patch: dict[str, Any]) -> dict[str, Any]:
    return {"strategy": {"hybrid": patch}}


#: name → (controller config patch, plant parameter patch); the shipped meters have noise_sd_lpm 0.0002 (0.02 %).
VARIANTS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "shipped": ({}, {}),
    "no backlash compensation": (_compensation(0.0), {}),
    "strong acid–base characterizer": (_hybrid({"acid_feed_mol_l": 0.0}), {}),
    "trim slope factor off": (_hybrid({"trim_slope_ph": None}), {}),
    "compensation 20 % short": (_compensation(2.0), {}),
    "compensation 20 % over": (_compensation(3.0), {}),
    "pH loop: P gain 2": (_hybrid({"proportional_gain": 2.0}), {}),
    "pH loop: P gain 8": (_hybrid({"proportional_gain": 8.0}), {}),
    "pH loop: trim rate 0.2": (_hybrid({"trim_rate": 0.2}), {}),
    "pH loop: trim band 0.3": (_hybrid({"trim_band": 0.3}), {}),
    "flow loops: Tyreus-Luyben PID": (_loops({"kp": 8.2, "ki": 0.11, "kd": 43.0}), {}),
    "flow loops: Tyreus-Luyben PI": (_loops({"kp": 5.6, "ki": 0.077, "kd": 0.0}), {}),
    "flow loops: slow PI": (_loops({"kp": 2.0, "ki": 0.05, "kd": 0.0}), {}),
    "plant: valves without backlash": (_compensation(0.0), {k: {"valve": {"deadband_pct": 0.0}} for k in LINES}),
    "plant: meters 3× quieter": ({}, _meters(0.00007)),
    "plant: meters 10× quieter": ({}, _meters(0.00002)),
    "  same, trim slope factor off": (_hybrid({"trim_slope_ph": None}), _meters(0.00002)),
    "  same, strong acid–base char.": (_hybrid({"acid_feed_mol_l": 0.0}), _meters(0.00002)),
    "plant: meters 30× quieter": ({}, _meters(0.000007)),
    "plant: noise-free meters": ({}, _meters(0.0)),
}


def share_band(params: PlantParams, low: float, high: float) -> tuple[float, float]:
    """Base shares whose steady-state mix has pH ``low`` and ``high`` (bisection on the exact chemistry)."""
    c1 = params.acid_line.feed_concentration_mol_l
    c2 = params.base_line.feed_concentration_mol_l
    ch = params.chemistry

    def solve(target: float) -> float:
        lo, hi = 1e-6, 1.0 - 1e-6
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if tank_ph((1.0 - mid) * c1, mid * c2, k1=ch.k1, k2=ch.k2, kw=ch.kw) < target:
                lo = mid
            else:
                hi = mid
        return lo

    return solve(low), solve(high)


def simulate(
    ctrl_patch: dict[str, Any], plant_patch: dict[str, Any], duration_s: float, seed: int
) -> list[tuple[float, float, float]]:
    """(t, true pH, delivered base share) every second of a lockstep run of the production blocks."""
    data = load_config(ROOT / "config" / "emulator.toml").model_dump(mode="json")
    data["setpoint"] = {
        **data["setpoint"],
        "value": SETPOINT,
        "schedule": [{"at_s": t, "ph": ph} for t, ph in SCHEDULE],
    }
    merge_patch(data, ctrl_patch)
    ctl = Controller(parse_config(data, "ph7-study"))
    pdata = load_plant_params(ROOT / "config" / "plants" / "pilot-ideal.toml").model_dump()
    merge_patch(pdata, plant_patch)
    plant = Plant(PlantParams.model_validate(pdata), seed=seed)
    every = round(1.0 / DT)
    samples: list[tuple[float, float, float]] = []
    for k in range(round(duration_s / DT)):
        scan(ctl, plant, k * DT, DT)
        if k % every == every - 1:
            s = plant.snapshot()
            total = s.true_acid_flow_lpm + s.true_base_flow_lpm
            samples.append((s.time_s, s.true_ph, s.true_base_flow_lpm / total if total > 0.0 else math.nan))
    return samples


def _frac(samples: list[tuple[float, float, float]], t0: float, t1: float, target: float, band: float) -> float:
    ph = [p for t, p, _ in samples if t0 <= t < t1]
    return sum(abs(p - target) <= band for p in ph) / len(ph)


def _first(samples: list[tuple[float, float, float]], t0: float, target: float, band: float) -> float:
    return next((t - t0 for t, p, _ in samples if t >= t0 and abs(p - target) <= band), math.nan)


def score(samples: list[tuple[float, float, float]]) -> dict[str, float]:
    """The module docstring's scores of one run of ``SCHEDULE``."""
    (t_up, high), (t_down, _) = SCHEDULE
    held = [r for r in samples if HOLD_FROM_S <= r[0] < t_up]
    ph = [r[1] for r in held]
    return {
        "reach_s": _first(samples, 0.0, SETPOINT, 0.2),
        "in_0p2": _frac(samples, HOLD_FROM_S, t_up, SETPOINT, 0.2),
        "in_1": _frac(samples, HOLD_FROM_S, t_up, SETPOINT, 1.0),
        "ph_mean": statistics.fmean(ph),
        "ph_sd": statistics.pstdev(ph),
        "share_sd": statistics.pstdev([r[2] for r in held]),
        "up_s": _first(samples, t_up, high, 0.2),
        "held_high": _frac(samples, t_up + 60.0, t_down, high, 0.2),
        "down_s": _first(samples, t_down, SETPOINT, 0.2),
        "in_0p2_after": _frac(samples, t_down + 400.0, samples[-1][0] + 1.0, SETPOINT, 0.2),
    }


def run(quick: bool = False) -> dict[str, Any]:
    duration = 300.0 if quick else DURATION_S
    seeds = (1,) if quick else (1, 2, 3)
    params = load_plant_params(ROOT / "config" / "plants" / "pilot-ideal.toml")
    lo, hi = share_band(params, SETPOINT - 0.2, SETPOINT + 0.2)
    result: dict[str, Any] = {
        "duration_s": duration,
        "schedule": [[0.0, SETPOINT], *map(list, SCHEDULE)],
        "held_from_s": HOLD_FROM_S,
        "seeds": list(seeds),
        "band_share_low": lo,
        "band_share_high": hi,
        "band_width": hi - lo,
        "variants": {},
    }
    names = list(VARIANTS)[:2] if quick else list(VARIANTS)
    for name in names:
        ctrl_patch, plant_patch = VARIANTS[name]
        t = time.perf_counter()
        runs = [simulate(ctrl_patch, plant_patch, duration, s) for s in seeds]
        if quick:  # too short for the schedule: only check that the machinery runs
            result["variants"][name] = {"samples": len(runs[0]), "wall_s": time.perf_counter() - t}
            continue
        per_seed = [score(r) for r in runs]
        row = {key: statistics.median(r[key] for r in per_seed) for key in per_seed[0]}
        row["share_sd_over_band"] = row["share_sd"] / (hi - lo)
        row["wall_s"] = time.perf_counter() - t
        result["variants"][name] = row
    return result


def main() -> int:
    quick = "--quick" in sys.argv
    result = run(quick)
    out = ROOT / "bench" / ("ph7-study-quick.json" if quick else "ph7-study.json")
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"pH 7 ± 0.2 = base share {result['band_share_low']:.9f} … {result['band_share_high']:.9f}", end=" ")
    print(f"(width {result['band_width']:.3g})")
    if not quick:
        cols = ("reach_s", "in_0p2", "in_1", "ph_sd", "share_sd", "up_s", "held_high", "down_s", "in_0p2_after")
        heads = ("reach s", "±0.2", "±1", "pH sd", "share sd", "up s", "held", "down s", "±0.2 after")
        print(f"{'variant':34}" + "".join(f" {h:>10}" for h in heads))
        for name, r in result["variants"].items():
            cells = "".join(f" {r[c]:10.2e}" if c == "share_sd" else f" {r[c]:10.3g}" for c in cols)
            print(f"{name:34}{cells}")
    print(f"written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
