"""``phplc experiment NAME --out DIR``: the paper's experiments and the control targets as reproducible
hardware-in-the-loop runs.

Each run starts the plant emulator as its own process (lockstep, seeded, on the scenario's plant with its overrides
and disturbances), runs the phplc service against it over Modbus TCP with the scenario's setpoints, records MCAP, and
scores the recorded log. A scenario is a TOML file under ``config/experiments/`` (users add their own): the plant it
runs on (``plant``, default pilot), plant overrides, disturbance events (a scenario file, inline ``[[events]]``, or
seeded random ``[feed_steps]``), controller overrides, variants (strategies or settings to compare on the same seed),
the bands it is scored with, and targets. The output directory gets one MCAP per variant, ``metrics.json``,
``plot.png`` and ``report.md``. The scenario format is phplc/tools/scenario.py; the scoring, the report, ``publish``
(into the docs tree) and ``write_index`` (every target tabulated) are phplc/tools/experiment_report.py.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from plant_emulator.resources import config_path
from plant_emulator.tools.process import EmulatorProcess

from ..config import Config, load_config, merge_patch, parse_config
from ..log.reader import iter_messages
from ..log.topics import EVENT_TOPIC, SCAN_TOPIC
from ..ops.service import Service
from ..progress import Progress
from .experiment_report import VariantRun, evaluate, plant_label, plot, report, run_metrics
from .scenario import Scenario, Variant, check_plant, events_toml, load_scenario, plant_sets, scenario_events


# -- running ----------------------------------------------------------------------------------------------------------
def variant_config(base: Config, scenario: Scenario, variant: Variant, port: int, log_dir: Path) -> Config:
    data = base.model_dump(mode="json")
    merge_patch(data, scenario.controller)
    merge_patch(data, variant.controller)
    for dev in data["devices"]:
        dev["host"], dev["port"] = "127.0.0.1", port
    data["scan"]["clock"] = "lockstep"
    data["record"]["directory"] = str(log_dir)
    data["plant"]["name"] = f"{scenario.name}-{variant.name}"
    return parse_config(data, f"experiment {scenario.name} / {variant.name}")


def run_variant(
    base: Config,
    scenario: Scenario,
    variant: Variant,
    out: Path,
    duration_s: float,
    seed: int,
    on_scan_time: Callable[[float], None] | None = None,
    plant: str = "pilot",
    events_file: Path | None = None,
) -> VariantRun:
    args = ["--plant", plant, "--lockstep", "--seed", str(seed)]
    for item in plant_sets(scenario):
        args += ["--set", item]
    if events_file is not None:
        args += ["--scenario", str(events_file)]
    with EmulatorProcess(*args) as emu:
        cfg = variant_config(base, scenario, variant, emu.port, out)
        svc = Service(cfg, config_text=json.dumps({"scenario": scenario.model_dump(), "variant": variant.name}))
        t0 = time.monotonic()
        engine = svc.start()
        if on_scan_time is not None:
            engine.listeners.append(lambda rec: on_scan_time(float(rec["t"])))
        try:
            svc.run(duration_s)
        finally:
            result = svc.stop()
        wall = time.monotonic() - t0
    log = result.files[-1]
    target = out / f"{scenario.name}-{variant.name}.mcap"
    log.replace(target)
    scans = [m.data for m in iter_messages(target, topics=[SCAN_TOPIC])]
    events = [m.data for m in iter_messages(target, topics=[EVENT_TOPIC])]
    return VariantRun(variant.name, target, scans, events, wall)


CONTROLLER_FOR_PLANT = {
    "pilot": "emulator.toml",
    "pilot-ideal": "pilot-ideal-tuned.toml",
    "henson-seborg": "henson-seborg.toml",
}
"""The shipped controller config each shipped plant runs with unless ``--config`` says otherwise."""


def run_experiment(
    name: str,
    out: Path,
    *,
    strategy: str | None = None,
    seed: int | None = None,
    short: bool = False,
    base_config: Path | None = None,
    progress: bool = False,
    plant: str | None = None,
    label: str | None = None,
) -> dict[str, Any]:
    """Run every variant on ``plant`` (a shipped plant's name or a plant file; default: the scenario's), score,
    write the outputs; ``label``: the run's name where it is published (default: the plant's); ``progress``: a bar
    on stderr if it is a terminal."""
    scenario, path = load_scenario(name)
    plant = plant or scenario.plant
    duration = scenario.short_duration_s if short and scenario.short_duration_s else scenario.duration_s
    seed = scenario.seed if seed is None else seed
    events = scenario_events(scenario, path)
    check_plant(scenario, path, plant, events)
    base_path = base_config or config_path(CONTROLLER_FOR_PLANT.get(plant, "emulator.toml"))
    base = load_config(base_path)
    variants = scenario.variants
    if strategy is not None:
        variants = [Variant(name=strategy, controller={"strategy": {"kind": strategy}})]
    out.mkdir(parents=True, exist_ok=True)
    events_file = None
    if events:
        events_file = out / "events.toml"
        events_file.write_text(events_toml(scenario.name, scenario.description, events), encoding="utf-8")
    disturbance_times = sorted({float(e["at_s"]) for e in events if float(e["at_s"]) < duration})
    runs: list[VariantRun] = []
    with Progress(f"experiment {scenario.name}", duration * len(variants)) as bar:
        for k, v in enumerate(variants):

            def show(t: float, done: float = k * duration, name: str = v.name) -> None:
                if progress:
                    bar.update(done + t, f"{name}, t = {t:.0f} s")

            runs.append(
                run_variant(
                    base, scenario, v, out, duration, seed, on_scan_time=show, plant=plant, events_file=events_file
                )
            )
    metrics: dict[str, Any] = {r.name: run_metrics(r, scenario, disturbance_times) for r in runs}
    ratios: dict[str, float] = {}
    for a in metrics:
        for b in metrics:
            if a != b and metrics[b]["iae"] > 0:
                ratios[f"iae_{a}_over_{b}"] = metrics[a]["iae"] / metrics[b]["iae"]
                if metrics[b]["valve_travel_pct"] > 0:
                    ratios[f"valve_travel_{a}_over_{b}"] = (
                        metrics[a]["valve_travel_pct"] / metrics[b]["valve_travel_pct"]
                    )
                sa, sb = metrics[a]["stem_travel_pct"], metrics[b]["stem_travel_pct"]
                if sa is not None and sb:
                    ratios[f"stem_travel_{a}_over_{b}"] = sa / sb
    if ratios:
        metrics["ratios"] = ratios
    results = evaluate(scenario.targets, metrics)
    doc = {
        "experiment": scenario.name,
        "plant": plant,
        "label": label or plant_label(plant),
        "seed": seed,
        "config": base_path.name,
        "duration_s": duration,
        "short": short,
        "settle_band_ph": scenario.settle_band_ph,
        "recovery_band_ph": scenario.recovery_band,
        "metrics": metrics,
        "targets": results,
    }
    (out / "metrics.json").write_text(json.dumps(doc, indent=2, allow_nan=False, default=_none) + "\n")
    units = {tag.name: tag.units for tag in base.tags}.get(base.bindings.base_flow, "")
    title = f"{scenario.name} ({plant_label(plant)}): {scenario.description}"
    acid_written = base.bindings.acid_valve is not None
    plot(runs, out / "plot.png", title, units, acid_written=acid_written)
    text = report(scenario, metrics, results, short, plant, acid_written, config=_shown(base_path))
    (out / "report.md").write_text(text, encoding="utf-8")
    return doc


def _shown(path: Path) -> str:
    """A config's path as the report shows it: relative to the working directory when under it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _none(obj: object) -> None:
    return None
