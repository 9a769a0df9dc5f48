"""Our fuzzy controller (precomputed table) against scikit-fuzzy's Mamdani inference on the paper's Tables 3–5."""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from phplc.control.fuzzy import PAPER_INPUT, PAPER_OUTPUT, PAPER_RULES, FuzzyBlock, paper_controller  # noqa: E402


def skfuzzy_controller():  # type: ignore[no-untyped-def]
    import skfuzzy as fuzz
    from skfuzzy import control as ctrl

    err = ctrl.Antecedent(np.linspace(-5, 5, 2001), "error")
    out = ctrl.Consequent(np.linspace(-100, 100, 4001), "output", defuzzify_method="centroid")
    for var, sets in ((err, PAPER_INPUT.sets), (out, PAPER_OUTPUT.sets)):
        for mf in sets:
            fn = fuzz.trimf if mf.kind == "triangle" else fuzz.trapmf
            var[mf.name] = fn(var.universe, list(mf.params))
    rules = [ctrl.Rule(err[r.if_set], out[r.then_set]) for r in PAPER_RULES]
    return ctrl.ControlSystemSimulation(ctrl.ControlSystem(rules))


def run(quick: bool = False) -> dict[str, float]:
    ours = FuzzyBlock.from_controller(paper_controller())
    sim = skfuzzy_controller()
    rng = np.random.default_rng(1)
    inputs = [float(v) for v in rng.uniform(-4.9, 4.9, 50 if quick else 400)]
    diffs = []
    t_sk: list[float] = []
    t_ours: list[float] = []
    for e in inputs:
        t0 = time.perf_counter()
        sim.input["error"] = e
        sim.compute()
        ref = float(sim.output["output"])
        t1 = time.perf_counter()
        for _ in range(20):
            got = ours.step(e).output
        t2 = time.perf_counter()
        t_sk.append(t1 - t0)
        t_ours.append((t2 - t1) / 20)
        diffs.append(abs(got - ref))
    return {
        "fuzzy_us_per_call": statistics.median(t_ours) * 1e6,
        "skfuzzy_us_per_call": statistics.median(t_sk) * 1e6,
        "fuzzy_speedup_vs_skfuzzy": statistics.median(t_sk) / statistics.median(t_ours),
        "fuzzy_max_abs_diff": max(diffs),
    }


if __name__ == "__main__":
    print(json.dumps(run("--quick" in sys.argv), indent=2))
