"""Shortened versions of every experiment scenario through the real CLI (emulator process + service + MCAP)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from phplc.tools.experiment_report import (
    ABSENT,
    disturbance_metrics,
    evaluate,
    find,
    hold_metrics,
    lookup,
    percent_within,
    publish,
    step_metrics,
    within_for_good,
    write_index,
)
from phplc.tools.scenario import Target, check_plant, feed_steps, load_scenario, scenario_events, scenario_names

from .conftest import ROOT


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "phplc.cli", "experiment", *args], cwd=ROOT, capture_output=True, text=True, timeout=600
    )


def run(name: str, out: Path, *extra: str, plant: str | None = "pilot-ideal") -> dict[str, Any]:
    """The bounds below were measured on pilot-ideal (eqs. 1–10 as printed) with the paper's controller
    (config/pilot-ideal.toml); on the buffered pilot the targets are the control issue's, reported by ``make
    experiments``. ``plant`` None: the scenario's own plant, with its own controller config."""
    where = () if plant is None else ("--plant", plant, "--config", str(ROOT / "config" / "pilot-ideal.toml"))
    proc = cli(name, "--out", str(out), "--short", *where, *extra)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for f in ("metrics.json", "plot.png", "report.md"):
        assert (out / f).stat().st_size > 500, f
    assert (out / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc: dict[str, Any] = json.loads((out / "metrics.json").read_text())
    assert doc["short"] is True and doc["plant"] == (plant or load_scenario(name)[0].plant)
    return doc


def test_step(tmp_path: Path) -> None:
    doc = run("step", tmp_path)
    m = doc["metrics"]["hybrid"]
    assert m["scans"] == 9000 and (tmp_path / "step-hybrid.mcap").exists()
    up, down = m["steps"]
    assert (up["at_s"], up["to_ph"], down["at_s"], down["to_ph"]) == (300.0, 10.0, 600.0, 7.0)
    assert up["reach_90_s"] is not None and up["reach_90_s"] <= 80.0  # the paper: 80 s
    assert up["overshoot_ph"] <= 0.3
    assert m["failsafe_scans"] == 0
    report = (tmp_path / "report.md").read_text()
    assert "80 s" in report and "| hybrid |" in report


def test_square(tmp_path: Path) -> None:
    doc = run("square", tmp_path)
    m = doc["metrics"]["hybrid"]
    assert [s["to_ph"] for s in m["steps"]] == [8.5, 7.0]
    assert m["steps"][0]["reach_90_s"] is not None and m["steps"][0]["reach_90_s"] <= 120.0


def test_compare_runs_every_strategy_on_one_seed(tmp_path: Path) -> None:
    doc = run("compare", tmp_path)
    metrics = doc["metrics"]
    assert set(metrics) == {"hybrid", "fuzzy", "pid", "model", "ratios"}
    assert {metrics[k]["scans"] for k in ("hybrid", "fuzzy", "pid", "model")} == {7000}
    assert metrics["ratios"]["iae_hybrid_over_fuzzy"] == pytest.approx(
        metrics["hybrid"]["iae"] / metrics["fuzzy"]["iae"]
    )
    assert metrics["hybrid"]["iae"] < metrics["fuzzy"]["iae"]  # the paper: hybrid tracks better
    for name in ("hybrid", "fuzzy"):  # the stems move less than their commands: the play and stick-slip absorb some
        assert 0.0 < metrics[name]["stem_travel_pct"] < metrics[name]["valve_travel_pct"]
    assert metrics["ratios"]["stem_travel_hybrid_over_fuzzy"] == pytest.approx(
        metrics["hybrid"]["stem_travel_pct"] / metrics["fuzzy"]["stem_travel_pct"]
    )


def test_disturbance_on_the_pilot_is_rejected_with_and_without_feedforward(tmp_path: Path) -> None:
    """The control issue's load-rejection targets on the short run (the +20 % acid step at 300 s, its first event
    only), on ``pilot`` with its shipped config: felt, no failsafe, and back within ±0.2 in 180 s with the
    feedforward and without it (the trim's fast rate); every target has its verdict. (The same scenario on
    pilot-ideal with the paper's config asserted only a subset of this, so it is not run again; the plant and
    config override is exercised by the step, square and compare tests.)"""
    doc = run("disturbance", tmp_path, plant=None)
    assert doc["plant"] == "pilot" and doc["config"] == "emulator.toml"
    for name in ("ff", "no_ff"):
        m = doc["metrics"][name]
        (d,) = m["disturbances"]
        assert m["failsafe_scans"] == 0, name
        assert d["at_s"] == 300.0 and d["max_abs_dev_ph"] > 0.2  # felt
        assert d["recovery_s"] is not None and d["recovery_s"] <= 180.0, name
    assert doc["targets"] and all(t["met"] in (True, False, None) for t in doc["targets"])


def test_step_metrics_on_a_known_signal() -> None:
    dt = 1.0
    t = [float(k) for k in range(200)]
    sp = [7.0] * 50 + [10.0] * 150
    # a first-order approach from 7 to 10 with time constant 20 s, starting at t = 50, overshooting by 0.1
    ph = [7.0 if k < 50 else 10.0 - 3.0 * 2.718281828 ** (-(k - 50) / 20.0) for k in range(200)]
    ph[120] = 10.1
    (step,) = step_metrics(t, ph, sp, dt)
    assert step["at_s"] == 50.0 and step["from_ph"] == 7.0 and step["to_ph"] == 10.0
    # 10 % at ln(1/0.9)·20 = 2.1 s, 90 % at ln(10)·20 = 46.1 s (sampled at whole seconds)
    assert step["rise_time_s"] == pytest.approx(44.0, abs=1.5)
    assert step["overshoot_ph"] == pytest.approx(0.1, abs=1e-9)
    assert step["settle_time_s"] == pytest.approx(55.0, abs=1.0)  # 3·exp(−t/20) ≤ 0.2 from t = 54.2 s
    assert lookup({"a": {"steps": [step]}}, "a.steps.0.to_ph") == 10.0
    assert lookup({"a": {"steps": []}}, "a.steps.3.to_ph") is None


def test_transient_overshoot_and_the_plateau_hold_are_scored_apart() -> None:
    """The square wave's scoring (control issue, question c): a late excursion counts against the hold, not the
    transient; the hold is the plateau's last 200 s within ±0.3."""
    dt = 1.0
    t = [float(k) for k in range(600)]
    sp = [7.0] * 100 + [8.5] * 500
    ph = [7.0 if k < 100 else 8.5 - 1.5 * 2.718281828 ** (-(k - 100) / 10.0) for k in range(600)]
    ph[130] = 8.62  # within 90 s of reaching 90 % (t ≈ 123 s): the transient's
    ph[300] = 8.95  # 177 s after: the hold's, before its last 200 s
    for k in range(450, 460):  # 10 of the last 200 samples outside ±0.3: 95 % held
        ph[k] = 8.85
    (step,) = step_metrics(t, ph, sp, dt)
    assert step["overshoot_ph"] == pytest.approx(0.45)
    assert step["transient_overshoot_ph"] == pytest.approx(0.12)
    assert step["hold_window_s"] == [400.0, 600.0]
    assert step["hold_in_band_pct"] == pytest.approx(95.0)
    (never,) = step_metrics(t, [7.0] * 600, sp, dt)
    assert never["transient_overshoot_ph"] is None and never["hold_in_band_pct"] == 0.0


def test_hold_windows() -> None:
    t = [float(k) for k in range(100)]
    sp = [7.0] * 100
    ph = [7.0] * 50 + [7.3] * 10 + [7.0] * 40
    h = hold_metrics(t, ph, sp, (40.0, 80.0), 0.2)
    assert h == {"window_s": [40.0, 80.0], "in_band_pct": 75.0, "max_abs_dev_ph": pytest.approx(0.3)}
    assert hold_metrics(t, ph, sp, (200.0, 300.0), 0.2)["in_band_pct"] is None


# -- the control issue's targets, each on its own plant ---------------------------------------------------------------
ISSUE_SCENARIOS = {
    "soak": "pilot",
    "ideal-hour": "pilot-ideal",
    "ideal-step": "pilot-ideal",
    "hs-setpoints": "henson-seborg",
    "hs-buffer": "henson-seborg",
    "hs-acid": "henson-seborg",
}


@pytest.mark.parametrize("name", list(ISSUE_SCENARIOS))
def test_issue_scenario_on_its_own_plant(name: str, tmp_path: Path) -> None:
    """Whatever the controller does: the scenario's plant is chosen, every figure is there and finite, and the
    report lists every target with its verdict."""
    doc = run(name, tmp_path, plant=None)
    scenario, _ = load_scenario(name)
    assert doc["plant"] == ISSUE_SCENARIOS[name] == scenario.plant
    assert doc["duration_s"] == scenario.short_duration_s
    m = doc["metrics"]["hybrid"]
    assert m["scans"] == round(scenario.short_duration_s / 0.1) and m["failsafe_scans"] == 0
    for key in ("time_in_7pm1_pct", "time_in_band_pct", "mean_ph", "abs_mean_error_ph", "iae", "max_abs_dev_ph"):
        assert math.isfinite(m[key]), key
    assert 0.0 <= m["time_in_band_pct"] <= 100.0 and 0.0 <= m["time_in_7pm1_pct"] <= 100.0
    assert m["window_s"] == [0.0, pytest.approx(scenario.short_duration_s)]
    assert doc["settle_band_ph"] == scenario.settle_band_ph
    assert [t["label"] for t in doc["targets"]] == [t.label for t in scenario.targets]
    report = (tmp_path / "report.md").read_text()
    assert f"on `{scenario.plant}`" in report
    rows = {line.split(" | ")[0].lstrip("| "): line for line in report.splitlines() if line.startswith("| ")}
    for t in doc["targets"]:
        assert t["met"] in (True, False, None)
        verdict = rows[t["label"]].rstrip(" |").rsplit(" | ", 1)[1]
        assert verdict.startswith({True: "yes", False: "**no**", None: "—"}[t["met"]]), rows[t["label"]]
        if t["met"] is False and t["measured"] is not None:
            assert t["missed_by"] == pytest.approx(abs(t["measured"] - t["value"]))
        if t["met"] is False and t["why"]:  # a miss the scenario explains is explained in the report
            assert f"- **{t['label']}**: {t['why']}" in report.split("### Why the misses", 1)[1]
    for st in m["steps"]:
        assert st["settle_time_s"] is None or 0.0 <= st["settle_time_s"] <= scenario.short_duration_s
    for d in m["disturbances"]:
        assert d["recovery_s"] is None or 0.0 <= d["recovery_s"] <= scenario.short_duration_s
    if name == "soak":  # the seeded feed steps of tests/test_soak.py's generator, those inside the short run
        expected = [t for t, _, _ in feed_steps(np.random.default_rng(41), 3600.0) if t < 600.0]
        assert [d["at_s"] for d in m["disturbances"]] == expected == [291.7, 560.6]
        assert "[[event]]" in (tmp_path / "events.toml").read_text()
    if name == "hs-setpoints":
        assert [(s["at_s"], s["to_ph"]) for s in m["steps"]] == [(300.0, 8.0)]  # the short run: the first step
        assert [t["met"] is None for t in doc["targets"]] == [False, False, True, True, True, True]
    if name == "ideal-hour":  # the targets themselves, on the short run: config/pilot-ideal-tuned.toml holds 7
        assert doc["config"] == "pilot-ideal-tuned.toml"
        assert m["time_in_7pm1_pct"] >= 99.0 and m["time_in_band_pct"] >= 90.0
    if name == "ideal-step":  # the whole run: the step back from 10 lands at 7 (the stem servo, docs/strategy.md)
        assert doc["config"] == "pilot-ideal-tuned.toml"
        assert [t["met"] for t in doc["targets"]] == [True]
        assert m["steps"][1]["settle_time_s"] <= 90.0 and m["steps"][1]["overshoot_ph"] <= 0.3
    if name in ("hs-buffer", "hs-acid"):
        assert [d["at_s"] for d in m["disturbances"]] == [300.0]
        assert doc["recovery_band_ph"] == 0.1


def test_every_shipped_scenario_fits_its_plant() -> None:
    names = scenario_names()
    assert set(ISSUE_SCENARIOS) | {"step", "square", "compare", "disturbance"} <= set(names)
    for name in names:
        scenario, path = load_scenario(name)
        check_plant(scenario, path, scenario.plant, scenario_events(scenario, path))  # raises if not


def test_a_scenario_on_a_plant_it_does_not_fit_is_refused_before_running(tmp_path: Path) -> None:
    proc = cli("step", "--plant", "henson-seborg", "--out", str(tmp_path))
    assert proc.returncode == 2
    assert "step.toml (on plant 'henson-seborg'): plant_overrides do not fit this plant: acid_line" in proc.stderr
    proc = cli("hs-acid", "--plant", "pilot", "--out", str(tmp_path))
    assert proc.returncode == 2 and "events: scenario event 'flow' at 300.0 s is for the henson-seborg" in proc.stderr
    legacy = tmp_path / "legacy.toml"
    legacy.write_text('name = "x"\ndescription = "y"\nduration_s = 1.0\n[plant]\n"tank.initial_ph" = 7.0\n')
    proc = cli(str(legacy), "--out", str(tmp_path))
    assert proc.returncode == 2 and "overrides go in [plant_overrides]" in proc.stderr
    assert not list(tmp_path.glob("*.mcap"))


def test_publish_and_index(tmp_path: Path) -> None:
    out, docs = tmp_path / "out", tmp_path / "docs"
    out.mkdir()
    targets = [
        Target(metric="h.a", op="<=", value=1.0, label="|a| small"),
        Target(metric="h.b", op=">=", value=90.0, label="b large"),
    ]
    doc = {
        "experiment": "demo",
        "plant": "henson-seborg",
        "short": False,
        "targets": evaluate(targets, {"h": {"a": 0.5, "b": 80.0}}),
    }
    (out / "metrics.json").write_text(json.dumps(doc))
    (out / "report.md").write_text("# demo\n\n![plot](plot.png)\n")
    (out / "plot.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    assert publish(out, docs) == docs / "henson-seborg" / "demo.md"
    assert "![plot](demo.png)" in (docs / "henson-seborg" / "demo.md").read_text()
    assert (docs / "henson-seborg" / "demo.png").exists() and (docs / "henson-seborg" / "demo.json").exists()
    proc = cli("--index", str(docs))
    assert proc.returncode == 0, proc.stderr
    index = (docs / "README.md").read_text()
    assert "| henson-seborg | [demo](henson-seborg/demo.md) | \\|a\\| small | <= 1 | 0.5 | yes |" in index
    assert "| henson-seborg | [demo](henson-seborg/demo.md) | b large | >= 90 | 80 | **no** (by 10) |" in index
    assert "1 of 2 targets met." in index
    assert index == write_index(docs).read_text()  # generated: the same again
    (out / "metrics.json").write_text(json.dumps({**doc, "label": "henson-seborg-commissioned"}))
    assert publish(out, docs) == docs / "henson-seborg-commissioned" / "demo.md"  # a labelled run: its own folder
    assert (
        "| henson-seborg-commissioned | [demo](henson-seborg-commissioned/demo.md) | b large |"
        in write_index(docs).read_text()
    )


# -- the metrics on synthetic series ----------------------------------------------------------------------------------
def test_within_for_good_counts_from_the_last_exit() -> None:
    t = [float(k) for k in range(10)]
    # leaves at 2, back in at 4, out again at 6 (a brief return is not "for good"), in for good from 7
    err = [0.0, 0.05, 0.3, 0.2, 0.05, 0.0, -0.15, 0.09, 0.0, 0.01]
    assert within_for_good(t, err, 0.1, since=1.0, dt=1.0) == 6.0  # last outside at 6 s: in for good at 7 s
    assert within_for_good(t, err, 0.2, since=1.0, dt=1.0) == 2.0  # ±0.2: only 0.3 at 2 s is outside
    assert within_for_good(t, err, 0.5, since=1.0, dt=1.0) == 0.0  # never left
    assert within_for_good(t, [*err[:-1], 0.4], 0.1, since=1.0, dt=1.0) is None  # outside at the end: never


def test_disturbance_recovery_per_event_segment() -> None:
    dt = 1.0
    t = [float(k) for k in range(300)]
    sp = [7.0] * 300
    ph = [7.0] * 300
    for k in range(100, 130):  # event 1 at 100 s: out of ±0.1 until 129 s, then back for good
        ph[k] = 7.0 + 0.5 * (130 - k) / 30
    for k in range(200, 300):  # event 2 at 200 s: drifts away and never comes back
        ph[k] = 7.0 - 0.01 * (k - 198)
    first, second = disturbance_metrics(t, ph, sp, dt, [100.0, 200.0], band=0.1)
    # 7 + 0.5·(130 − k)/30 > 7.1 for k < 124: last outside at 123 s, in for good from 124 s, 24 s after the event
    assert first["at_s"] == 100.0 and first["recovery_s"] == 24.0
    assert first["max_abs_dev_ph"] == pytest.approx(0.5) and first["left_band"] is False
    assert second["recovery_s"] is None and second["max_abs_dev_ph"] == pytest.approx(1.01)
    assert second["left_band"] is True  # 5.99 at the end: outside 7 ± 1
    (wide,) = disturbance_metrics(t, ph, sp, dt, [100.0], band=0.2)  # one event: its segment runs to the end
    assert wide["recovery_s"] is None  # the second drift is now inside its segment


def test_time_in_band_and_the_step_band() -> None:
    assert percent_within([7.0, 7.15, 6.7, 8.2], [7.0] * 4, 0.2) == 50.0
    assert percent_within([7.0, 7.15, 6.7, 8.2], [7.0] * 4, 1.0) == 75.0
    assert percent_within([8.05, 7.95], [8.0, 8.0], 0.1) == 100.0  # against each sample's own setpoint
    assert percent_within([], [], 0.2) is None
    t = [float(k) for k in range(200)]
    sp = [7.0] * 50 + [8.0] * 150
    ph = [7.0 if k < 50 else 8.0 - 2.718281828 ** (-(k - 50) / 20.0) for k in range(200)]
    (wide,) = step_metrics(t, ph, sp, 1.0, band=0.2)
    (narrow,) = step_metrics(t, ph, sp, 1.0, band=0.1)
    assert wide["settle_time_s"] == pytest.approx(33.0)  # exp(−t/20) ≤ 0.2 from t = 32.2 s
    assert narrow["settle_time_s"] == pytest.approx(47.0)  # ≤ 0.1 from t = 46.1 s
    assert narrow["overshoot_ph"] == 0.0


def test_evaluate_missed_by_never_and_not_in_this_run() -> None:
    metrics = {"v": {"x": 2.0, "none": None, "steps": [{"s": 5.0}]}}
    targets = [
        Target(metric="v.x", op="<=", value=1.5, label="over"),
        Target(metric="v.x", op=">=", value=1.5, label="met"),
        Target(metric="v.none", op="<=", value=1.0, label="never"),
        Target(metric="v.steps.3.s", op="<=", value=1.0, label="absent"),
    ]
    over, met, never, absent = evaluate(targets, metrics)
    assert (over["met"], over["missed_by"]) == (False, 0.5)
    assert (met["met"], met["missed_by"]) == (True, None)
    assert (never["met"], never["measured"], never["missed_by"]) == (False, None, None)
    assert (absent["met"], absent["measured"]) == (None, None)
    assert find(metrics, "v.steps.3.s") is ABSENT and find(metrics, "v.none") is None
    assert find(metrics, "v.x.deeper") is ABSENT and lookup(metrics, "v.steps.0.s") == 5.0
