"""Scoring an experiment's runs and reporting them: the metrics of each variant's recorded /scan records (setpoint
steps, disturbances, time in band, travel), the targets evaluated against them, and the outputs — ``plot.png``,
``report.md``, ``publish`` into the docs tree and ``write_index``, the table of every published target.

It reads the recorded runs only, so it needs no emulator.
"""

from __future__ import annotations

import itertools
import json
import math
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ConfigError

if TYPE_CHECKING:
    from .scenario import Scenario, Target

LEGAL_CENTRE, LEGAL_BAND = 7.0, 1.0  # the legal band: pH 7 ± 1 (paper §1)


@dataclass
class VariantRun:
    """One variant's run: its log and what was recorded in it (the /scan records and the events)."""

    name: str
    log: Path
    scans: list[dict[str, Any]]
    events: list[dict[str, Any]]
    wall_s: float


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


TRANSIENT_S = 90.0
"""The transient's overshoot is the largest excursion past the new setpoint within this long of first reaching
90 % of the step: later excursions belong to the hold, scored on their own (the control issue's square wave)."""


def step_metrics(
    t: Sequence[float],
    ph: Sequence[float],
    sp: Sequence[float],
    dt: float,
    band: float = 0.2,
    *,
    hold_band: float = 0.3,
    hold_last_s: float = 200.0,
) -> list[dict[str, Any]]:
    """One entry per setpoint change: rise (10→90 %), settling into ±``band`` for good, overshoot (over the whole
    segment up to the next change, and the transient's alone: within ``TRANSIENT_S`` of reaching 90 %), the hold
    (percent of the segment's last ``hold_last_s`` within ±``hold_band``), IAE of the segment."""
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
        transient = None
        if t90 is not None:
            transient = max(
                0.0,
                max(direction * (pk - target) for tk, pk in zip(seg_t, seg_ph, strict=True) if tk <= t90 + TRANSIENT_S),
            )
        tail = [pk for tk, pk in zip(seg_t, seg_ph, strict=True) if tk >= seg_t[-1] + dt - hold_last_s]
        out.append(
            {
                "at_s": t[i],
                "from_ph": start_ph,
                "to_ph": target,
                "rise_time_s": None if t10 is None or t90 is None else t90 - t10,
                "reach_90_s": None if t90 is None else t90 - t[i],
                "settle_time_s": within_for_good(seg_t, [pk - target for pk in seg_ph], band, t[i], dt),
                "overshoot_ph": overshoot,
                "transient_overshoot_ph": transient,
                "hold_window_s": [seg_t[-1] + dt - hold_last_s, seg_t[-1] + dt],
                "hold_in_band_pct": percent_within(tail, [target] * len(tail), hold_band),
                "iae": sum(abs(pk - target) for pk in seg_ph) * dt,
            }
        )
    return out


def hold_metrics(
    t: Sequence[float], ph: Sequence[float], sp: Sequence[float], window: tuple[float, float], band: float
) -> dict[str, Any]:
    """A hold window ``[lo, hi)`` of plant time: the percent of its samples within ±``band`` of the setpoint, and
    the largest deviation (None for a window the run did not reach)."""
    lo, hi = window
    idx = [k for k, tk in enumerate(t) if lo <= tk < hi]
    return {
        "window_s": [lo, hi],
        "in_band_pct": percent_within([ph[k] for k in idx], [sp[k] for k in idx], band),
        "max_abs_dev_ph": max((abs(ph[k] - sp[k]) for k in idx), default=None),
    }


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
        "steps": step_metrics(
            t, ph, sp, dt, scenario.settle_band_ph, hold_band=scenario.hold_band_ph, hold_last_s=scenario.hold_last_s
        ),
        "holds": [hold_metrics(t, ph, sp, lo_hi, scenario.settle_band_ph) for lo_hi in scenario.holds_s],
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
        if name == "ratios" or not m.get(key):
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
    config: str = "",
) -> str:
    band, rband = scenario.settle_band_ph, scenario.recovery_band
    lines = [f"# Experiment `{scenario.name}` on `{plant}`", "", scenario.description, ""]
    if config:
        lines += [f"Controller config: `{config}`.", ""]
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
        [
            "at s",
            "from",
            "to",
            "rise s",
            f"settle ±{band:g} s",
            "overshoot",
            f"transient overshoot ({TRANSIENT_S:g} s)",
            f"last {scenario.hold_last_s:g} s in ±{scenario.hold_band_ph:g} %",
            "IAE",
        ],
        lambda st: [
            f"{st['at_s']:.0f}",
            f"{st['from_ph']:.2f}",
            f"{st['to_ph']:.1f}",
            *(
                fmt(st.get(k))
                for k in (
                    "rise_time_s",
                    "settle_time_s",
                    "overshoot_ph",
                    "transient_overshoot_ph",
                    "hold_in_band_pct",
                    "iae",
                )
            ),
        ],
    )
    lines += _variant_tables(
        metrics,
        "holds",
        "Holds",
        ["window s", f"in ±{band:g} %", "max dev pH"],
        lambda h: [f"{h['window_s'][0]:g}–{h['window_s'][1]:g}", fmt(h["in_band_pct"]), fmt(h["max_abs_dev_ph"])],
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
            "controller config is the one shipped for this plant or written by `phplc commission`; neither was "
            "tuned to meet these targets."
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
    """Copy one run's report, metrics and plot from ``out`` to ``docs/<label>/<name>.{md,json,png}`` (the label: the
    plant's unless the run was given one)."""
    doc = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    name, folder = doc["experiment"], docs / str(doc.get("label", plant_label(doc["plant"])))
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
            label = doc.get("label", plant_label(doc["plant"]))
            lines.append(
                f"| {label} | {link}{short} | {cell(r['label'])} | {r['op']} {r['value']:g} | "
                f"{fmt(r['measured'])} | {fmt_met(r)} |"
            )
    lines += ["", f"{met} of {total} targets met" + (f", {absent} not in their run." if absent else "."), ""]
    index = docs / "README.md"
    index.write_text("\n".join(lines), encoding="utf-8")
    return index
