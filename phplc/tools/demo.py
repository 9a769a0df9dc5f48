"""``make run``: the main job on a desk — the plant emulator and phplc over Modbus TCP, recorded to logs/.

Starts ``plant-emulator serve --lockstep`` as its own process on a free loopback port (the plant at its operating
point), runs ``phplc run`` (the real CLI) against it with config/emulator.toml for the paper's experiment-1
setpoints (7, a step to 10 at 300 s and back to 7 at 600 s, 900 s of plant time), then prints a summary of the log
and the verdict: experiment 1's targets (config/experiments/step.toml, scored as ``phplc experiment step`` scores
them) and the hold at 7 (≥ 99 % of 200–300 s and 700–900 s within ±0.2), each measured on this run's log.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from plant_emulator.resources import config_path
from plant_emulator.tools.process import EmulatorProcess

from ..log.reader import iter_messages
from ..log.topics import SCAN_TOPIC
from .experiment_report import VariantRun, evaluate, fmt, fmt_met, run_metrics
from .scenario import load_scenario

HOLD_WINDOWS = ((200.0, 300.0), (700.0, 900.0))
HOLD_TARGET = 0.99  # share of the hold windows within ±0.2 of 7


def verdict(log: Path, scans: list[dict[str, Any]], wall_s: float) -> list[tuple[str, str, str, str]]:
    """(target, measured, bound, met) rows: experiment 1's targets on this run, then the hold at 7."""
    scenario, _ = load_scenario("step")
    metrics = {"hybrid": run_metrics(VariantRun("hybrid", log, scans, [], wall_s), scenario, [])}
    rows = [
        (r["label"], fmt(r["measured"]), f"{r['op']} {r['value']:g}", fmt_met(r))
        for r in evaluate(scenario.targets, metrics)
    ]
    held = [
        abs(s["x"]["ph"] - 7.0) <= 0.2
        for s in scans
        if any(a <= s["t"] < b for a, b in HOLD_WINDOWS) and s["x"].get("ph") is not None
    ]
    if held:
        share = sum(held) / len(held)
        met = "yes" if share >= HOLD_TARGET else f"**no** (by {HOLD_TARGET - share:.3g})"
        rows.append(("hold at 7: share of 200–300 s and 700–900 s within ±0.2", f"{share:.3f}", ">= 0.99", met))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m phplc.demo", description=__doc__)
    parser.add_argument("--duration", type=float, default=900.0, help="plant seconds to run")
    parser.add_argument("--log-dir", default="logs")
    args = parser.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="phplc-demo-"))
    # The plant settled at its operating point (pH 7, 0.75 L/min at its own neutral share), as experiment 1 starts.
    emulator = EmulatorProcess(
        "--lockstep",
        "--set",
        "operating_point.ph=7.0",
        "--set",
        "operating_point.total_flow_lpm=0.75",
    )
    try:
        port = emulator.port
        text = config_path("emulator.toml").read_text().replace("port = 5020", f"port = {port}")
        text = text.replace(
            "[setpoint]\nvalue = 7.0\n",
            "[setpoint]\nvalue = 7.0\nschedule = [{ at_s = 300.0, ph = 10.0 }, { at_s = 600.0, ph = 7.0 }]\n",
        )
        config = work / "demo.toml"
        config.write_text(text)
        print(f"demo: emulator on 127.0.0.1:{port} (lockstep); running phplc for {args.duration:.0f} s of plant time")
        before = set(Path(args.log_dir).glob("*.mcap")) if Path(args.log_dir).exists() else set()
        t0 = time.monotonic()
        run = subprocess.run(
            [
                sys.executable,
                "-P",
                "-m",
                "phplc.cli",
                "run",
                "--config",
                str(config),
                "--duration",
                str(args.duration),
                "--log-dir",
                args.log_dir,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,  # its JSON log lines: shown only when it fails
            text=True,
        )
        wall = time.monotonic() - t0
        if run.returncode != 0:
            sys.stderr.write(run.stderr[-5000:])
            return run.returncode
        sys.stderr.writelines(line for line in run.stderr.splitlines(keepends=True) if line.startswith("phplc:"))
        new = sorted(set(Path(args.log_dir).glob("*.mcap")) - before)
        if not new:
            print("demo: no log was written", file=sys.stderr)
            return 1
        scans = [m.data for m in iter_messages(new[-1], topics=[SCAN_TOPIC])]
        ph = [s["x"]["ph"] for s in scans if s["x"].get("ph") is not None]
        print(f"demo: {len(scans)} scans in {wall:.1f} s wall ({len(scans) / wall:.0f} scans/s), log {new[-1]}")
        for t0_, t1_, sp in ((0, 300, 7.0), (300, 600, 10.0), (600, args.duration, 7.0)):
            part = [s["x"]["ph"] for s in scans if t0_ <= s["t"] < t1_ and s["x"].get("ph") is not None]
            if part:
                tail = part[-len(part) // 3 :]
                print(
                    f"  {t0_:4.0f}–{t1_:4.0f} s  setpoint {sp:4.1f}: last third mean pH {statistics.fmean(tail):5.2f},"
                    f" min {min(tail):5.2f}, max {max(tail):5.2f}"
                )
        print(f"  final pH {ph[-1]:.2f}; replay with: .venv/bin/phplc replay {new[-1]} --summary")
        learnt = [(s["t"], s["co2_per_naoh"]) for s in scans if s.get("co2_per_naoh") is not None]
        if learnt and learnt[-1][1] != learnt[0][1]:
            t_learnt = next(t for t, c in learnt if c != learnt[0][1])
            print(
                f"  buffer learnt online: CO2/NaOH {learnt[0][1]:.4f} (configured) → {learnt[-1][1]:.4f}"
                f" (first estimate at {t_learnt:.0f} s, from the settled points at 7 and at 10)"
            )
        rows = verdict(new[-1], scans, wall)
        width = max(len(r[0]) for r in rows)
        print("demo: verdict, experiment 1 (the paper's targets and the control issue's)")
        for label, measured, bound, met in rows:
            print(f"  {label:{width}}  {measured:>8}  {bound:>8}  {met.replace('**', '')}")
        return 0
    finally:
        emulator.close()


if __name__ == "__main__":
    raise SystemExit(main())
