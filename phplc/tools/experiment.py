"""``phplc experiment NAME --out DIR``: the paper's experiments and the control targets as reproducible
hardware-in-the-loop runs.

Each run starts the plant emulator as its own process (lockstep, seeded, on the scenario's plant with its overrides
and disturbances), runs the phplc service against it over Modbus TCP with the scenario's setpoints, records MCAP, and
scores the recorded log. A scenario is a TOML file under ``config/experiments/`` (users add their own): the plant it
runs on (``plant``, default pilot), plant overrides, disturbance events (a scenario file, inline ``[[events]]``, or
seeded random ``[feed_steps]``), controller overrides, variants (strategies or settings to compare on the same seed),
the bands it is scored with, and targets. The output directory gets one MCAP per variant, ``metrics.json``,
``plot.png`` and ``report.md``; ``publish`` copies them into the docs tree and ``write_index`` tabulates every target.
"""

from __future__ import annotations

import itertools
import json
import math
import shutil
import time
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from plant_emulator.devices.config import load_config as load_plant_config
from plant_emulator.devices.config import resolve_plant
from plant_emulator.devices.hosting import make_plant
from plant_emulator.plants.faults import Scenario as EventScenario
from plant_emulator.resources import config_path
from plant_emulator.tools.process import EmulatorProcess

from ..config import Config, ConfigError, load_config, merge_patch, parse_config
from ..log.reader import iter_messages
from ..log.topics import EVENT_TOPIC, SCAN_TOPIC
from ..ops.service import Service
from ..progress import Progress

EXPERIMENTS = config_path("experiments")
LEGAL_CENTRE, LEGAL_BAND = 7.0, 1.0  # the legal band: pH 7 ± 1 (paper §1)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Variant(_Model):
    name: str
    controller: dict[str, Any] = Field(default_factory=dict, description="controller config overrides (merged)")


class Target(_Model):
    """A bound on one metric: ``metric`` is a path into metrics.json (``<variant>.<key>...`` or ``ratios.<key>``)."""

    metric: str
    op: str = Field(pattern=r"^(<=|>=|<|>)$")
    value: float
    label: str
    paper: str = ""
    why: str = Field("", description="when it is missed, why: the measurement that shows it, and the command for it")


class FeedSteps(_Model):
    """Seeded random feed concentration steps (a new batch of reagent): one every ``every_s`` (uniform), on the acid
    or the base line (even odds), uniform within ±``percent`` of nominal (not cumulative)."""

    seed: int = Field(ge=0)
    every_s: tuple[float, float] = Field((120.0, 300.0), description="least and most time between steps, s")
    percent: float = Field(10.0, gt=0, le=100.0)


class Scenario(_Model):
    name: str
    description: str
    plant: str = Field("pilot", description="the plant it is written for: a shipped plant's name or a plant file")
    duration_s: float = Field(gt=0)
    short_duration_s: float | None = Field(None, gt=0, description="the CI version's length")
    seed: int = 1
    plant_overrides: dict[str, Any] = Field(default_factory=dict, description="emulator overrides: key.path = value")
    disturbances: str | None = Field(None, description="emulator scenario file (relative to this file)")
    events: list[dict[str, Any]] = Field(default_factory=list, description="emulator scenario events, inline")
    feed_steps: FeedSteps | None = Field(None, description="seeded random feed concentration steps")
    settle_band_ph: float = Field(0.2, gt=0, description="a setpoint step has settled once within ±this for good")
    recovery_band_ph: float | None = Field(
        None, gt=0, description="a disturbance is recovered once back within ±this for good (default: settle band)"
    )
    window_s: tuple[float, float] | None = Field(
        None, description="plant-time window of the time-in-band fractions and the mean (default: the whole run)"
    )
    controller: dict[str, Any] = Field(default_factory=dict, description="controller config overrides (merged)")
    variants: list[Variant] = Field(default_factory=lambda: [Variant(name="hybrid")], min_length=1)
    targets: list[Target] = Field(default_factory=list)
    paper: list[str] = Field(default_factory=list, description="what the paper reports, for the report")

    @model_validator(mode="before")
    @classmethod
    def _plant_is_a_name(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and isinstance(data.get("plant"), Mapping):
            raise ValueError("plant = NAME names the plant; its overrides go in [plant_overrides]")
        return data

    @property
    def recovery_band(self) -> float:
        return self.settle_band_ph if self.recovery_band_ph is None else self.recovery_band_ph


def load_scenario(name_or_path: str) -> tuple[Scenario, Path]:
    path = Path(name_or_path)
    if not path.suffix:
        path = EXPERIMENTS / f"{name_or_path}.toml"
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
        return Scenario.model_validate(data), path
    except OSError as exc:
        raise ConfigError(str(path), [f"cannot read: {exc.strerror}"]) from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), [f"TOML syntax: {exc}"]) from exc
    except ValidationError as exc:
        raise ConfigError(
            str(path), [f"{'.'.join(str(p) for p in e['loc']) or '(top)'}: {e['msg']}" for e in exc.errors()]
        ) from exc


def scenario_names() -> list[str]:
    """The shipped scenarios, by name."""
    return sorted(p.stem for p in EXPERIMENTS.glob("*.toml"))


# -- disturbance events -----------------------------------------------------------------------------------------------
FeedStep = tuple[float, str, float]
"""(plant time s, line, percent of nominal)"""


def feed_steps(
    rng: np.random.Generator, duration_s: float, *, every_s: tuple[float, float] = (120.0, 300.0), percent: float = 10.0
) -> list[FeedStep]:
    """A feed concentration step every ``every_s`` (uniform) on a random line, uniform in ±``percent`` of nominal."""
    events: list[FeedStep] = []
    t = 0.0
    while (t := t + float(rng.uniform(*every_s))) < duration_s:
        events.append((round(t, 1), "acid" if rng.random() < 0.5 else "base", round(rng.uniform(-1, 1) * percent, 2)))
    return events


def feed_step_event(step: FeedStep) -> dict[str, Any]:
    """One feed step as the emulator's scenario event."""
    t, line, percent = step
    return {"at_s": t, "action": "feed_step_percent", "line": line, "percent": percent}


def events_toml(name: str, description: str, events: Iterable[Mapping[str, Any]]) -> str:
    """An emulator scenario file (``[[event]]`` tables of scalar values) for ``plant-emulator serve --scenario``."""
    lines = [f"name = {json.dumps(name)}", f"description = {json.dumps(description)}"]
    for ev in events:
        lines += ["", "[[event]]"] + [f"{k} = {json.dumps(v)}" for k, v in ev.items()]
    return "\n".join(lines) + "\n"


def scenario_events(scenario: Scenario, path: Path) -> list[dict[str, Any]]:
    """Every disturbance event of the scenario over its full length: its file's, its inline ones, its feed steps."""
    events: list[dict[str, Any]] = []
    if scenario.disturbances:
        events += tomllib.loads((path.parent / scenario.disturbances).read_text(encoding="utf-8")).get("event", [])
    events += scenario.events
    if (fs := scenario.feed_steps) is not None:
        steps = feed_steps(np.random.default_rng(fs.seed), scenario.duration_s, every_s=fs.every_s, percent=fs.percent)
        events += [feed_step_event(s) for s in steps]
    return sorted(events, key=lambda e: float(e["at_s"]))


def plant_sets(scenario: Scenario) -> list[str]:
    """The scenario's plant overrides as the emulator's ``--set KEY=VALUE`` items."""
    return [f"{key}={json.dumps(value)}" for key, value in scenario.plant_overrides.items()]


def check_plant(scenario: Scenario, path: Path, plant: str, events: Sequence[Mapping[str, Any]]) -> None:
    """ConfigError (naming the scenario file) unless its overrides and events fit ``plant``: checked here, in
    process, before any emulator starts."""
    source = f"{path} (on plant {plant!r})"
    try:
        cfg = load_plant_config(resolve_plant(plant), plant_sets(scenario))
    except ConfigError as exc:
        raise ConfigError(source, [f"plant_overrides do not fit this plant: {p}" for p in exc.problems]) from exc
    try:
        sc = EventScenario.model_validate({"name": scenario.name, "event": list(events)})
    except ValidationError as exc:
        problems = [f"events.{'.'.join(str(p) for p in e['loc'][1:])}: {e['msg']}" for e in exc.errors()]
        raise ConfigError(source, problems) from exc
    try:
        make_plant(cfg, seed=scenario.seed, scenario=sc)
    except ValueError as exc:
        raise ConfigError(source, [f"events: {exc}"]) from exc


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


@dataclass
class VariantRun:
    name: str
    log: Path
    scans: list[dict[str, Any]]
    events: list[dict[str, Any]]
    wall_s: float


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


# -- metrics ----------------------------------------------------------------------------------------------------------
def _series(scans: Sequence[Mapping[str, Any]]) -> tuple[list[float], list[float], list[float]]:
    t, ph, sp = [], [], []
    for s in scans:
        if s["x"].get("ph") is not None:
            t.append(float(s["t"]))
            ph.append(float(s["x"]["ph"]))
            sp.append(float(s["sp_target"]))
    return t, ph, sp


def within_for_good(t: Sequence[float], err: Sequence[float], band: float, since: float, dt: float) -> float | None:
    """Time from ``since`` until ``err`` (samples at times ``t``) is within ±``band`` for good: 0 if it never
    leaves the band, None if it is outside at the last sample (it has not come back by the end)."""
    outside = [tk for tk, ek in zip(t, err, strict=True) if abs(ek) > band]
    if not outside:
        return 0.0
    if outside[-1] < t[-1]:
        return outside[-1] + dt - since
    return None


def percent_within(values: Sequence[float], centres: Sequence[float], band: float) -> float | None:
    """Percent of the samples within ±``band`` of their centre (None for no samples)."""
    if not values:
        return None
    return 100.0 * sum(abs(v - c) <= band for v, c in zip(values, centres, strict=True)) / len(values)


def step_metrics(
    t: Sequence[float], ph: Sequence[float], sp: Sequence[float], dt: float, band: float = 0.2
) -> list[dict[str, Any]]:
    """One entry per setpoint change: rise (10→90 %), settling into ±``band`` for good, overshoot, IAE of the
    segment (up to the next change)."""
    changes = [i for i in range(1, len(sp)) if sp[i] != sp[i - 1]]
    out = []
    for n, i in enumerate(changes):
        end = changes[n + 1] if n + 1 < len(changes) else len(sp)
        start_ph, target = ph[i], sp[i]
        span = target - start_ph
        direction = 1.0 if span > 0 else -1.0
        seg_t, seg_ph = t[i:end], ph[i:end]
        t10 = t90 = None
        for tk, pk in zip(seg_t, seg_ph, strict=True):
            frac = (pk - start_ph) / span if span else 1.0
            if t10 is None and frac >= 0.1:
                t10 = tk
            if t90 is None and frac >= 0.9:
                t90 = tk
                break
        overshoot = max(0.0, max(direction * (pk - target) for pk in seg_ph))
        out.append(
            {
                "at_s": t[i],
                "from_ph": start_ph,
                "to_ph": target,
                "rise_time_s": None if t10 is None or t90 is None else t90 - t10,
                "reach_90_s": None if t90 is None else t90 - t[i],
                "settle_time_s": within_for_good(seg_t, [pk - target for pk in seg_ph], band, t[i], dt),
                "overshoot_ph": overshoot,
                "iae": sum(abs(pk - target) for pk in seg_ph) * dt,
            }
        )
    return out


def disturbance_metrics(
    t: Sequence[float], ph: Sequence[float], sp: Sequence[float], dt: float, times: Sequence[float], band: float
) -> list[dict[str, Any]]:
    """One entry per disturbance event at ``times``, over the segment up to the next: the largest deviation from
    the setpoint, the recovery (back within ±``band`` for good, from the event), whether it left 7 ± 1."""
    out = []
    for n, at in enumerate(times):
        until = times[n + 1] if n + 1 < len(times) else math.inf
        seg = [(tk, pk, sk) for tk, pk, sk in zip(t, ph, sp, strict=True) if at <= tk < until]
        if not seg:
            continue
        seg_t = [tk for tk, _, _ in seg]
        err = [pk - sk for _, pk, sk in seg]
        out.append(
            {
                "at_s": at,
                "max_abs_dev_ph": max(abs(e) for e in err),
                "recovery_s": within_for_good(seg_t, err, band, at, dt),
                "left_band": any(abs(pk - LEGAL_CENTRE) > LEGAL_BAND for _, pk, sk in seg if sk == LEGAL_CENTRE),
            }
        )
    return out


def stem_travel(scans: Sequence[Mapping[str, Any]]) -> float | None:
    """How far the stems moved, both valves, % summed, from their position readbacks (None: not bound). Unlike the
    command travel it leaves out what the play and the stick-slip absorb."""
    total, seen = 0.0, False
    for a, b in itertools.pairwise(scans):
        pa = (a["x"].get("acid_valve_position"), a["x"].get("base_valve_position"))
        pb = (b["x"].get("acid_valve_position"), b["x"].get("base_valve_position"))
        if None not in pa and None not in pb:
            total += abs(pb[0] - pa[0]) + abs(pb[1] - pa[1])
            seen = True
    return total if seen else None


def run_metrics(run: VariantRun, scenario: Scenario, disturbance_times: Sequence[float]) -> dict[str, Any]:
    scans = run.scans
    dt = float(scans[0]["dt"])
    t, ph, sp = _series(scans)
    err = [p - s for p, s in zip(ph, sp, strict=True)]
    travel = sum(
        abs(b["acid_valve"] - a["acid_valve"]) + abs(b["base_valve"] - a["base_valve"])
        for a, b in itertools.pairwise(scans)
    )
    outside = sum(dt for p, s in zip(ph, sp, strict=True) if s == LEGAL_CENTRE and abs(p - LEGAL_CENTRE) > LEGAL_BAND)
    lo, hi = scenario.window_s or (-math.inf, math.inf)
    win = [k for k, tk in enumerate(t) if lo <= tk < hi]
    w_ph, w_sp = [ph[k] for k in win], [sp[k] for k in win]
    return {
        "scans": len(scans),
        "duration_s": len(scans) * dt,
        "wall_s": run.wall_s,
        "iae": sum(abs(e) for e in err) * dt,
        "ise": sum(e * e for e in err) * dt,
        "valve_travel_pct": travel,
        "stem_travel_pct": stem_travel(scans),
        "max_abs_dev_ph": max(abs(e) for e in err) if err else math.nan,
        "time_outside_band_s": outside,
        "window_s": [t[win[0]], t[win[-1]] + dt] if win else None,
        "time_in_7pm1_pct": percent_within(w_ph, [LEGAL_CENTRE] * len(w_ph), LEGAL_BAND),
        "time_in_band_pct": percent_within(w_ph, w_sp, scenario.settle_band_ph),
        "mean_ph": sum(w_ph) / len(w_ph) if w_ph else None,
        "abs_mean_error_ph": abs(sum(w_ph) - sum(w_sp)) / len(w_ph) if w_ph else None,
        "failsafe_scans": sum(1 for s in scans if s["mode"] == "failsafe"),
        "steps": step_metrics(t, ph, sp, dt, scenario.settle_band_ph),
        "disturbances": disturbance_metrics(t, ph, sp, dt, disturbance_times, scenario.recovery_band),
        "log": run.log.name,
    }


class _Absent:
    """What ``find`` returns for a path that is not in the metrics (a step or event the run did not reach)."""


ABSENT = _Absent()


def find(metrics: Mapping[str, Any], path: str) -> Any:
    """The value at ``path`` (dots; list indices as numbers), None where it is null, ``ABSENT`` where the path is
    not there."""
    node: Any = metrics
    for part in path.split("."):
        if isinstance(node, list):
            ok = part.lstrip("-").isdigit() and -len(node) <= int(part) < len(node)
            node = node[int(part)] if ok else ABSENT
        elif isinstance(node, Mapping):
            node = node.get(part, ABSENT)
        else:
            return ABSENT
        if node is ABSENT or node is None:
            return node
    return node


def lookup(metrics: Mapping[str, Any], path: str) -> Any:
    """``find``, with None for a path that is not there."""
    value = find(metrics, path)
    return None if value is ABSENT else value


def evaluate(targets: Sequence[Target], metrics: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Each target with its measured value, whether it is met (None: not in this run, e.g. a step after a short
    run's end) and, when missed, by how much (``missed_by``, in the metric's units; None when there is no value,
    e.g. the pH never settled)."""
    ops = {"<=": float.__le__, ">=": float.__ge__, "<": float.__lt__, ">": float.__gt__}
    out = []
    for tg in targets:
        value = find(metrics, tg.metric)
        met: bool | None
        missed_by = None
        if value is ABSENT:
            value = met = None
        elif value is None:
            met = False  # the event happened but the value never came (e.g. the pH never settled): missed
        else:
            met = bool(ops[tg.op](float(value), tg.value))
            missed_by = None if met else abs(float(value) - tg.value)
        out.append({**tg.model_dump(), "measured": value, "met": met, "missed_by": missed_by})
    return out


# -- outputs ----------------------------------------------------------------------------------------------------------
def plot(runs: Sequence[VariantRun], path: Path, title: str, flow_units: str = "", acid_written: bool = True) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise ConfigError(str(path), [f"plotting needs matplotlib: pip install 'phplc[plot]' ({exc})"]) from exc

    fig, axes = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    for k, run in enumerate(runs):
        t = [s["t"] for s in run.scans]
        ph = [math.nan if s["x"].get("ph") is None else s["x"]["ph"] for s in run.scans]
        style = "-" if k == 0 else "--"
        axes[0].plot(t, ph, style, lw=1, label=f"pH ({run.name})")
        if k == 0:
            axes[0].plot(t, [s["sp"] for s in run.scans], "k:", lw=1.2, label="setpoint")
        for key, name in (("acid_flow", "acid"), ("base_flow", "base")):
            axes[1].plot(
                t,
                [math.nan if s["x"].get(key) is None else s["x"][key] for s in run.scans],
                style,
                lw=0.8,
                label=f"{name} flow ({run.name})",
            )
        axes[2].plot(
            t,
            [s["acid_valve"] for s in run.scans],
            style,
            lw=0.8,
            label=f"acid output ({run.name}){'' if acid_written else ', not written'}",
        )
        axes[2].plot(t, [s["base_valve"] for s in run.scans], style, lw=0.8, label=f"base output ({run.name})")
    axes[0].axhspan(LEGAL_CENTRE - LEGAL_BAND, LEGAL_CENTRE + LEGAL_BAND, color="g", alpha=0.06, label="7 ± 1")
    axes[0].set_ylabel("pH")
    axes[1].set_ylabel(f"flow, {flow_units}" if flow_units else "flow")
    axes[2].set_ylabel("output command, %")
    axes[2].set_xlabel("plant time, s")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best", ncol=2)
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fmt(v: Any) -> str:
    if v is None:
        return "never"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def cell(text: str) -> str:
    """Text for a markdown table cell (a ``|`` would end the cell)."""
    return text.replace("|", "\\|")


def fmt_met(result: Mapping[str, Any]) -> str:
    """A target's verdict: yes, or no with the amount it is missed by, or not in this run."""
    if result["met"] is None:
        return "— (not in this run)"
    if result["met"]:
        return "yes"
    if result["missed_by"] is None:
        return "**no** (never)"
    return f"**no** (by {fmt(result['missed_by'])})"


def _variant_tables(
    metrics: Mapping[str, Any],
    key: str,
    title: str,
    header: Sequence[str],
    cells: Callable[[Mapping[str, Any]], Sequence[str]],
) -> list[str]:
    """One markdown table per variant of its ``key`` entries (steps, disturbances); none for a variant without."""
    lines: list[str] = []
    for name, m in metrics.items():
        if name == "ratios" or not m[key]:
            continue
        lines += ["", f"### {title}, {name}", "", f"| {' | '.join(header)} |", "|" + "---|" * len(header)]
        lines += [f"| {' | '.join(cells(entry))} |" for entry in m[key]]
    return lines


def report(
    scenario: Scenario,
    metrics: Mapping[str, Any],
    results: Sequence[Mapping[str, Any]],
    short: bool,
    plant: str,
    acid_written: bool = True,
) -> str:
    band, rband = scenario.settle_band_ph, scenario.recovery_band
    lines = [f"# Experiment `{scenario.name}` on `{plant}`", "", scenario.description, ""]
    if short:
        lines += ["*Shortened run (CI): durations and times differ from the full experiment.*", ""]
    if scenario.paper:
        lines += ["## What the paper reports", ""] + [f"- {p}" for p in scenario.paper] + [""]
    lines += [
        "## Targets",
        "",
        f"Settling and time in band: within ±{band:g} of the setpoint; disturbance recovery: back within ±{rband:g} "
        "for good after the event (a step or event whose pH is still outside at its end has no value: *never*).",
        "",
        "| target | measured | bound | paper | met |",
        "|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {cell(r['label'])} | {fmt(r['measured'])} | {r['op']} {r['value']:g} | {cell(r['paper'])} | "
            f"{fmt_met(r)} |"
        )
    whys = [f"- **{r['label']}**: {r['why']}" for r in results if r["met"] is False and r["why"]]
    if whys:
        lines += ["", "### Why the misses", "", *whys]
    lines += [
        "",
        "## Runs",
        "",
        "| variant | IAE | ISE | valve travel % | stem travel % | max dev pH | outside 7±1 s | in 7±1 % "
        f"| in ±{band:g} % | mean pH |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in metrics.items():
        if name == "ratios":
            continue
        lines.append(
            f"| {name} | {fmt(m['iae'])} | {fmt(m['ise'])} | {fmt(m['valve_travel_pct'])} | "
            f"{'—' if m['stem_travel_pct'] is None else fmt(m['stem_travel_pct'])} | "
            f"{fmt(m['max_abs_dev_ph'])} | {fmt(m['time_outside_band_s'])} | {fmt(m['time_in_7pm1_pct'])} | "
            f"{fmt(m['time_in_band_pct'])} | {fmt(m['mean_ph'])} |"
        )
    lines += _variant_tables(
        metrics,
        "steps",
        "Setpoint steps",
        ["at s", "from", "to", "rise s", f"settle ±{band:g} s", "overshoot", "IAE"],
        lambda st: [
            f"{st['at_s']:.0f}",
            f"{st['from_ph']:.2f}",
            f"{st['to_ph']:.1f}",
            *(fmt(st[k]) for k in ("rise_time_s", "settle_time_s", "overshoot_ph", "iae")),
        ],
    )
    lines += _variant_tables(
        metrics,
        "disturbances",
        "Disturbances",
        ["at s", "max dev pH", f"back within ±{rband:g} s", "left 7±1"],
        lambda d: [f"{d['at_s']:.0f}", *(fmt(d[k]) for k in ("max_abs_dev_ph", "recovery_s", "left_band"))],
    )
    if "ratios" in metrics:
        lines += ["", "## Ratios", ""] + [f"- {k}: {fmt(v)}" for k, v in metrics["ratios"].items()]
    missed = [r for r in results if r["met"] is False]
    lines += ["", "## Where a target is missed", ""]
    if not missed:
        lines.append("Every target is met.")
    else:
        lines.append(
            "The emulator is calibrated only from the plant's published facts (docs/plant-model.md) and the "
            "controller config is the one shipped for this plant; neither was tuned to meet these targets."
        )
        if plant == "pilot":
            lines[-1] += (
                " See docs/strategy.md, 'What the plant allows at pH 7', for the measured limit at pH 7 (make "
                "ph7-study): the flow meters' noise, passed on by the flow loops, moves the delivered base share ~50× "
                "more than the pH 7 ± 0.2 band is wide; with 10× quieter meters the same controller holds it."
            )
        if not acid_written:
            lines[-1] += (
                " On this plant the controller config binds no acid output: the strategy's acid output is computed "
                "but not written (the plot's 'not written' trace), so only what it does with the base output moves "
                "the plant."
            )
        lines.append("")
        for r in missed:
            by = "no value within the run" if r["missed_by"] is None else f"missed by {fmt(r['missed_by'])}"
            lines.append(f"- {r['label']}: measured {fmt(r['measured'])}, bound {r['op']} {r['value']:g}: {by}.")
    lines += ["", "![plot](plot.png)", ""]
    return "\n".join(lines)


def plant_label(plant: str) -> str:
    """A plant's name for folders and tables: a shipped plant's name, or a plant file's stem."""
    return Path(plant).stem


def publish(out: Path, docs: Path) -> Path:
    """Copy one run's report, metrics and plot from ``out`` to ``docs/<plant>/<name>.{md,json,png}``."""
    doc = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    name, folder = doc["experiment"], docs / plant_label(doc["plant"])
    folder.mkdir(parents=True, exist_ok=True)
    text = (out / "report.md").read_text(encoding="utf-8").replace("](plot.png)", f"]({name}.png)")
    (folder / f"{name}.md").write_text(text, encoding="utf-8")
    shutil.copyfile(out / "metrics.json", folder / f"{name}.json")
    shutil.copyfile(out / "plot.png", folder / f"{name}.png")
    return folder / f"{name}.md"


def write_index(docs: Path) -> Path:
    """``docs/README.md``: every target of every published run (``docs/<plant>/<name>.json``), measured and met."""
    lines = [
        "# Experiments: every target, measured",
        "",
        "Generated by `make experiments` (`phplc experiment --index docs/experiments`) from the runs' metrics.json;",
        "do not edit by hand. Each experiment's report (linked) has its plot, its runs and where a target is missed.",
        "",
        "| plant | experiment | target | bound | measured | met |",
        "|---|---|---|---|---|---|",
    ]
    met = total = absent = 0
    for path in sorted(docs.glob("*/*.json")):
        doc = json.loads(path.read_text(encoding="utf-8"))
        link = f"[{doc['experiment']}]({path.parent.name}/{path.stem}.md)"
        short = " (short run)" if doc.get("short") else ""
        for r in doc["targets"]:
            total += 1
            met += r["met"] is True
            absent += r["met"] is None
            lines.append(
                f"| {plant_label(doc['plant'])} | {link}{short} | {cell(r['label'])} | {r['op']} {r['value']:g} | "
                f"{fmt(r['measured'])} | {fmt_met(r)} |"
            )
    lines += ["", f"{met} of {total} targets met" + (f", {absent} not in their run." if absent else "."), ""]
    index = docs / "README.md"
    index.write_text("\n".join(lines), encoding="utf-8")
    return index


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
) -> dict[str, Any]:
    """Run every variant on ``plant`` (a shipped plant's name or a plant file; default: the scenario's), score,
    write the outputs; ``progress``: a bar on stderr if it is a terminal."""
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
    text = report(scenario, metrics, results, short, plant, acid_written)
    (out / "report.md").write_text(text, encoding="utf-8")
    return doc


def _none(obj: object) -> None:
    return None
