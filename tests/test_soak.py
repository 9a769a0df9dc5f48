"""Soak: the production service in lockstep against the emulator process, sensor noise on, seeded random feed
concentration steps, setpoint 7. Nothing may be missed (every scan numbered, every scan one emulator step, every scan
in the log), memory must stay flat, and the controller must reject each disturbance: after a feed step the base share
moves toward the new stoichiometric share. The fraction of time inside the legal band 7 ± 1 is measured and
reported; docs/strategy.md ("What the plant allows at pH 7") and docs/reliability.md say why it is not "most of
the time" once feed concentrations move: ±1 pH at 7 is a share within ±6e-6 of stoichiometric.

The default run is ``PHPLC_SOAK_S`` = 600 s of plant time (~15 s of wall time); the full hour:

    PHPLC_SOAK_S=3600 .venv/bin/pytest tests/test_soak.py -s
"""

from __future__ import annotations

import bisect
import math
import os
import resource
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from phplc.log.reader import is_finished, iter_messages
from phplc.ops.service import Service
from phplc.tools.scenario import FeedStep, events_toml, feed_step_event, feed_steps
from plant_emulator.plants.params import PlantParams

from .conftest import controller_config
from .test_crash_recovery import device_values
from .test_fault_tolerance import EmulatorProcess

SOAK_S = float(os.environ.get("PHPLC_SOAK_S", "600"))
PERIOD_S = 0.1
SEED = 41
STEP_PERCENT = 10.0  # feed steps of up to ±10 % of nominal: a new batch of reagent
PAGE = resource.getpagesize()
# The operating point the experiments start from: pH 7, acid 0.25 L/min, base 0.5 L/min.
OPERATING_POINT = {"tank.initial_ph": 7.0, "acid_line.initial_valve_pct": 25.0, "base_line.initial_valve_pct": 50.0}
NOMINAL = {
    "acid": PlantParams.default().acid_line.feed_concentration_mol_l,
    "base": PlantParams.default().base_line.feed_concentration_mol_l,
}


def rss_bytes() -> int:
    """Resident set size of this process, from /proc/self/statm (pages)."""
    with open("/proc/self/statm", encoding="ascii") as f:
        return int(f.read().split()[1]) * PAGE


def stoichiometric_shares(events: list[FeedStep]) -> list[float]:
    """Base share at stoichiometry (F2·C2 = 2·F1·C1, sulfuric acid is diprotic) before and after each event."""
    conc = dict(NOMINAL)
    shares = [2 * conc["acid"] / (2 * conc["acid"] + conc["base"])]
    for _, line, percent in events:
        conc[line] = NOMINAL[line] * (1 + percent / 100)  # percent steps are relative to nominal, not cumulative
        shares.append(2 * conc["acid"] / (2 * conc["acid"] + conc["base"]))
    return shares


@dataclass
class SoakStats:
    """Streaming figures over the scans (the scans themselves are not kept: that would be the memory growth)."""

    event_times: list[float]
    target_shares: list[float]
    scans: int = 0
    contiguous: bool = True
    in_band: int = 0
    within_3: int = 0
    ph_sum: float = 0.0
    worst: float = 0.0
    write_failures: int = 0
    modes: Counter[str] = field(default_factory=Counter)
    rss: list[tuple[int, int]] = field(default_factory=list)  # (scan, bytes)
    # Per interval between feed steps: distance of the share from stoichiometric at its start and at its end, and
    # the interval's first and last scan time.
    share_gap: list[list[float]] = field(default_factory=list)

    def add(self, rec: dict[str, Any]) -> None:
        self.contiguous &= rec["scan"] == self.scans
        self.scans += 1
        ph = rec["x"]["ph"]
        if ph is not None:
            self.in_band += abs(ph - 7.0) <= 1.0
            self.within_3 += abs(ph - 7.0) <= 3.0
            self.ph_sum += ph
            self.worst = max(self.worst, abs(ph - 7.0))
        self.write_failures += not rec["write_ok"]
        self.modes[rec["mode"]] += 1
        interval = bisect.bisect_right(self.event_times, rec["t"])
        gap = abs(rec["share"] - self.target_shares[interval])
        if interval == len(self.share_gap):
            self.share_gap.append([gap, gap, rec["t"], rec["t"]])
        self.share_gap[interval][1] = gap
        self.share_gap[interval][3] = rec["t"]
        if self.scans % 500 == 0:
            self.rss.append((self.scans, rss_bytes()))


def test_soak_lockstep_noise_and_feed_steps_at_setpoint_7(tmp_path: Path, record_property: Any) -> None:
    events = feed_steps(np.random.default_rng(SEED), SOAK_S, percent=STEP_PERCENT)
    scenario = tmp_path / "soak.toml"
    scenario.write_text(events_toml("soak", "seeded random feed concentration steps", map(feed_step_event, events)))
    sets = [f"--set={k}={v}" for k, v in OPERATING_POINT.items()]
    emu = EmulatorProcess("--lockstep", "--seed", str(SEED), "--scenario", str(scenario), *sets)
    port = emu.start()
    try:
        steps_before = device_values(port, "step_count")["step_count"]
        cfg = controller_config(port, tmp_path, setpoint={"value": 7.0})
        svc = Service(cfg)
        engine = svc.start()
        stats = SoakStats([t for t, _, _ in events], stoichiometric_shares(events))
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
    # Disturbance rejection: after each feed step that moved the stoichiometric share by more than 0.003 (far above
    # the share's noise), the share has moved at least halfway to the new stoichiometric share by the next step, 2–5
    # min later (a last step less than 2 min before the end of the run is not judged).
    judged = [(a, b) for a, b, t0, t1 in stats.share_gap if a > 0.003 and t1 - t0 >= 119.0]
    rejected = sum(b <= 0.5 * a for a, b in judged)
    # The characterized proportional path bounds every excursion: a share error Δ leaves |x| = E·Δ/(1 + K) in the
    # tank until the trim catches up, against E·Δ with no proportional path. Δ is at most the span of the
    # stoichiometric shares the feed steps produced; 1.5× for the trim's own motion, the electrode lag and the noise.
    hybrid = cfg.strategy.hybrid
    shares = stats.target_shares
    x_bound = 1.5 * hybrid.excess_per_share * (max(shares) - min(shares)) / (1.0 + hybrid.proportional_gain)
    dev_bound = 7.0 + math.log10(x_bound)  # |x| ≫ 1e-7: pH ≈ −log10|x| or 14 + log10 x
    timing = summary.stats
    figures = {
        "soak_s": SOAK_S,
        "scans": stats.scans,
        "feed_steps": len(events),
        "steps_rejected": f"{rejected}/{len(judged)}",
        "write_failures": stats.write_failures,
        "modes": dict(stats.modes),
        "rss_growth_mb": round(growth_mb, 2),
        "rss_end_mb": round(stats.rss[-1][1] / 2**20, 1),
        "ph_in_7pm1": round(stats.in_band / stats.scans, 3),
        "ph_in_7pm3": round(stats.within_3 / stats.scans, 3),
        "ph_mean": round(stats.ph_sum / stats.scans, 2),
        "ph_worst_dev": round(stats.worst, 2),
        "ph_dev_bound": round(dev_bound, 2),
        "exec_mean_ms": round(timing["exec_mean_ms"], 3),
        "exec_p99_ms": round(timing["exec_p99_ms"], 3),
        "exec_max_ms": round(timing["exec_max_ms"], 1),
    }
    for k, v in figures.items():
        record_property(k, v)
    print("soak figures:", figures)
    assert growth_mb < 20.0, figures
    assert stats.modes["failsafe"] == 0 and stats.write_failures == 0, figures
    assert judged and rejected == len(judged), (stats.share_gap, figures)
    assert stats.worst < dev_bound, figures
