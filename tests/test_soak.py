"""Soak: the production service in lockstep against the emulator process, sensor noise on, seeded random feed
disturbances, setpoint 7. Nothing may be missed (every scan numbered, every scan an emulator step, every scan in the
log), memory must stay flat, and pH must stay in the legal band 7 ± 1 most of the time (docs/strategy.md, "What the
plant allows at pH 7", says why ±0.2 is not held there).

The default run is ``PHPLC_SOAK_S`` = 600 s of plant time (~15 s of wall time); the full hour:

    PHPLC_SOAK_S=3600 .venv/bin/pytest tests/test_soak.py -s
"""

from __future__ import annotations

import math
import os
import resource
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from phplc.logread import is_finished, iter_messages
from phplc.service import Service

from .conftest import controller_config
from .test_crash_recovery import device_values
from .test_fault_tolerance import EmulatorProcess

SOAK_S = float(os.environ.get("PHPLC_SOAK_S", "600"))
PERIOD_S = 0.1
SEED = 41
PCT = float(os.environ.get("PCT", "15"))
PAGE = resource.getpagesize()
# The operating point the experiments start from: pH 7, acid 0.25 L/min, base 0.5 L/min.
OPERATING_POINT = {"tank.initial_ph": 7.0, "acid_line.initial_valve_pct": 25.0, "base_line.initial_valve_pct": 50.0}


def rss_bytes() -> int:
    """Resident set size of this process, from /proc/self/statm (pages)."""
    with open("/proc/self/statm", encoding="ascii") as f:
        return int(f.read().split()[1]) * PAGE


def feed_disturbances(rng: np.random.Generator, duration_s: float) -> str:
    """A scenario file: a feed concentration step every 2–5 min on a random line, ±15 % of nominal."""
    lines = ['name = "soak"', 'description = "seeded random feed concentration steps"']
    t = 0.0
    while (t := t + float(rng.uniform(120.0, 300.0))) < duration_s:
        line = "acid" if rng.random() < 0.5 else "base"
        percent = float(rng.uniform(-PCT, PCT))
        lines += ["", "[[event]]", f"at_s = {t:.1f}", 'action = "feed_step_percent"', f'line = "{line}"']
        lines.append(f"percent = {percent:.2f}")
    return "\n".join(lines) + "\n"


@dataclass
class SoakStats:
    """Streaming figures over the scans (the scans themselves are not kept: that would be the memory growth)."""

    scans: int = 0
    contiguous: bool = True
    in_band: int = 0
    ph_sum: float = 0.0
    worst: float = 0.0
    write_failures: int = 0
    modes: Counter[str] = field(default_factory=Counter)
    rss: list[tuple[int, int]] = field(default_factory=list)  # (scan, bytes)
    conductivity: dict[str, tuple[float, float]] = field(default_factory=dict)  # role: (min, max)

    def add(self, rec: dict[str, Any]) -> None:
        self.contiguous &= rec["scan"] == self.scans
        self.scans += 1
        ph = rec["x"]["ph"]
        if ph is not None:
            self.in_band += abs(ph - 7.0) <= 1.0
            self.ph_sum += ph
            self.worst = max(self.worst, abs(ph - 7.0))
        self.write_failures += not rec["write_ok"]
        self.modes[rec["mode"]] += 1
        for role in ("acid_conductivity", "base_conductivity"):
            v = rec["x"][role]
            if v is not None:
                lo, hi = self.conductivity.get(role, (v, v))
                self.conductivity[role] = (min(lo, v), max(hi, v))
        if self.scans % 500 == 0:
            self.rss.append((self.scans, rss_bytes()))


def test_soak_lockstep_noise_and_disturbances_at_setpoint_7(tmp_path: Path, record_property: Any) -> None:
    scenario = tmp_path / "soak.toml"
    scenario.write_text(feed_disturbances(np.random.default_rng(SEED), SOAK_S))
    emu = EmulatorProcess(tmp_path, lockstep=True, seed=SEED)
    emu.extra_args = ["--scenario", str(scenario), *(f"--set={k}={v}" for k, v in OPERATING_POINT.items())]
    port = emu.start()
    try:
        steps_before = device_values(port, "step_count")["step_count"]
        cfg = controller_config(port, tmp_path, setpoint={"value": 7.0})
        svc = Service(cfg)
        engine = svc.start()
        stats = SoakStats()
        engine.on_scan = stats.add
        svc.run(SOAK_S)
        summary = svc.stop()
        steps = device_values(port, "step_count")["step_count"] - steps_before
    finally:
        emu.stop()

    expected = math.floor(SOAK_S / PERIOD_S + 1e-9)
    # Accounting: every period a scan, numbered without gaps, each one exactly one plant step, each one logged.
    assert stats.contiguous and stats.scans == expected == summary.scans
    assert steps == expected - stats.write_failures
    assert summary.dropped == 0 and summary.record_failure is None
    logged = 0
    for path in summary.files:
        assert is_finished(path)
        for m in iter_messages(path, "/scan"):
            assert m.data["scan"] == logged
            logged += 1
    assert logged == expected
    # Memory: flat once warmed up (the timing window of 10 000 scans is the last thing that fills).
    warm = next(b for s, b in stats.rss if s >= min(12_000, expected // 2))
    growth_mb = (stats.rss[-1][1] - warm) / 2**20
    # Control: pH inside 7 ± 1 most of the time, and no trip (a trip needs 5 bad scans in a row).
    fraction = stats.in_band / stats.scans
    mean = stats.ph_sum / stats.scans
    timing = summary.stats
    figures = {
        "soak_s": SOAK_S,
        "scans": stats.scans,
        "write_failures": stats.write_failures,
        "modes": dict(stats.modes),
        "rss_growth_mb": round(growth_mb, 2),
        "rss_end_mb": round(stats.rss[-1][1] / 2**20, 1),
        "ph_in_7pm1": round(fraction, 4),
        "ph_mean": round(mean, 3),
        "ph_worst_dev": round(stats.worst, 3),
        "exec_mean_ms": round(timing["exec_mean_ms"], 3),
        "exec_p99_ms": round(timing["exec_p99_ms"], 3),
        "exec_max_ms": round(timing["exec_max_ms"], 1),
    }
    # The disturbances did happen: a feed tank's conductivity moved by well over its noise.
    spread = max((hi - lo) / hi for lo, hi in stats.conductivity.values())
    figures["conductivity_spread"] = round(spread, 3)
    for k, v in figures.items():
        record_property(k, v)
    print("soak figures:", figures)
    assert spread > 0.05, figures
    assert growth_mb < 20.0, figures
    assert stats.modes["failsafe"] == 0, figures
    assert fraction >= 0.8 and abs(mean - 7.0) < 0.5, figures
