"""``make questions-study``: the control issue's three questions (issue 21, item 7), decided by measurement.

(a) Feedforward after the ±20 % acid feed steps: its time outside 7 ± 1 against 1.5 × the oracle's bound
    (bench/feed-step-bound.json, ``make feed-step-bound``), for the shipped lead–lag and longer leads.
(b) Valve travel on experiment 3: the hybrid's stem travel, command travel and IAE over fuzzy-only's, for the
    shipped flow loops, half their gains and 1 % move gates; and what half the gains cost on the 1 h soak.
(c) The square wave is scored in ``phplc.tools.experiment_report`` (the transient's overshoot, each plateau's
    hold) and published with the experiments; its 8.5 holds are ``make hold-study``'s question.

Each scenario is one seed, every variant on it, through the same HIL runner as ``phplc experiment`` (the emulator
over Modbus TCP, lockstep). Writes bench/questions-study.json.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import structlog  # noqa: E402

from phplc.tools.experiment import run_experiment  # noqa: E402

STUDIES = ROOT / "bench" / "studies"
ORACLE_FACTOR = 1.5  # the bound: at most 1.5 × the oracle's time outside 7 ± 1


def _run(name: str, out: Path) -> dict[str, Any]:
    doc = run_experiment(str(STUDIES / f"{name}.toml"), out / name)
    return {k: v for k, v in doc["metrics"].items() if k != "ratios"}


def main() -> int:
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(30))  # warnings and errors only
    t0 = time.perf_counter()
    bound = json.loads((ROOT / "bench" / "feed-step-bound.json").read_text(encoding="utf-8"))
    oracle_s = sum(s["bang"]["first_excursion_outside_7pm1_s"] for s in bound["steps"])
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        ff = _run("feedforward", out)
        travel = _run("travel", out)
        soak = _run("travel-soak", out)
    fuzzy = travel["fuzzy"]
    doc: dict[str, Any] = {
        "a_feedforward": {
            "oracle_outside_7pm1_s": oracle_s,
            "bound_s": ORACLE_FACTOR * oracle_s,
            "variants": {
                name: {
                    "outside_7pm1_s": m["time_outside_band_s"],
                    "recovery_s": [d["recovery_s"] for d in m["disturbances"]],
                    "max_abs_dev_ph": [d["max_abs_dev_ph"] for d in m["disturbances"]],
                    "command_travel_pct": m["valve_travel_pct"],
                }
                for name, m in ff.items()
            },
        },
        "b_travel": {
            "bounds": {"stem_over_fuzzy": 2.0, "iae_over_fuzzy": 0.3, "command_over_fuzzy": 10.0},
            "variants": {
                name: {
                    "iae_over_fuzzy": m["iae"] / fuzzy["iae"],
                    "stem_over_fuzzy": m["stem_travel_pct"] / fuzzy["stem_travel_pct"],
                    "command_over_fuzzy": m["valve_travel_pct"] / fuzzy["valve_travel_pct"],
                    "time_in_band_pct": m["time_in_band_pct"],
                }
                for name, m in travel.items()
            },
            "soak": {
                name: {"time_in_7pm1_pct": m["time_in_7pm1_pct"], "time_in_band_pct": m["time_in_band_pct"]}
                for name, m in soak.items()
            },
        },
        "wall_s": time.perf_counter() - t0,
    }
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    (ROOT / "bench" / "questions-study.json").write_text(text, encoding="utf-8")
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
