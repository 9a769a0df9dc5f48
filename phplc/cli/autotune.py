"""``phplc autotune`` (and ``python -m phplc.cli.autotune``): argument parsing and output of the relay test."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from ..config import ConfigError
from ..ops.logsetup import configure
from ..progress import Progress
from ..tools.autotune import AutotuneError, AutotuneSettings, format_table, run_autotune
from ..tools.relay_analysis import TUNING_RULES
from .common import load_with_clock

_CLI_DESCRIPTION = """\
Relay-feedback (Åström–Hägglund) tuning of one flow loop over the configured I/O. The other valve is held, the
tested valve goes to --bias and the flow settles; then the valve is switched to bias ± --amplitude by the sign of
the flow error until the limit cycle is steady. Prints the ultimate gain Ku (% valve per % flow range) and period Pu,
the Ziegler–Nichols and Tyreus–Luyben gains, and a [flow_loops.<loop>] TOML snippet. The valves end at the
config's safety.safe_*_valve positions whatever happens (abort, bad quality, comm loss, SIGINT/SIGTERM).
Exit 0: tuned; 1: aborted or no steady oscillation; 2: config error."""


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="phplc config (TOML)")
    p.add_argument("--loop", required=True, choices=["acid", "base"], help="which flow loop to tune")
    p.add_argument("--clock", choices=["realtime", "lockstep"], help="override scan.clock")
    p.add_argument("--bias", type=float, default=50.0, help="valve %% at the relay's centre (default 50)")
    p.add_argument("--amplitude", type=float, default=40.0, help="relay half swing d, %% valve (default 40)")
    p.add_argument("--hysteresis", type=float, default=0.05, help="relay hysteresis ε, %% of flow range (default 0.05)")
    p.add_argument("--hold", type=float, help="other valve's %% during the test (default: its current command)")
    p.add_argument("--setpoint", type=float, help="flow %% of range to oscillate about (default: settled flow)")
    p.add_argument("--max-duration", type=float, default=1200.0, help="scan-time limit incl. settling, s")
    p.add_argument("--settle-window", type=float, default=30.0, help="settling check window, s (default 30)")
    p.add_argument("--settle-band", type=float, default=0.25, help="settled: spread within this %% (default 0.25)")
    p.add_argument("--settle-max", type=float, default=600.0, help="give up settling after this, s (default 600)")
    p.add_argument("--discard", type=int, default=2, help="transient cycles to discard (default 2)")
    p.add_argument("--cycles", type=int, default=4, help="cycles analysed, which must agree (default 4)")
    p.add_argument(
        "--estimator",
        choices=["fundamental", "peak"],
        default="fundamental",
        help="PV amplitude: its fundamental (default) or half its peak-to-peak",
    )
    p.add_argument("--max-spread", type=float, default=0.05, help="allowed period/amplitude spread (default 0.05)")
    p.add_argument("--rule", choices=list(TUNING_RULES), default="zn-pid", help="rule for the TOML snippet")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--record", metavar="OUT.csv", help="write the samples (phase, t, PV %%, valve %%) as CSV")


def add_parser(sub: Any) -> None:
    """Register ``phplc autotune`` on the ``phplc`` command's subparsers."""
    p: argparse.ArgumentParser = sub.add_parser(
        "autotune", help="relay-feedback tuning of one flow loop (Ku, Pu, PID gains)", description=_CLI_DESCRIPTION
    )
    _add_arguments(p)
    p.set_defaults(func=cmd_autotune)


def cmd_autotune(args: argparse.Namespace) -> int:
    try:
        cfg = load_with_clock(args.config, args.clock)
    except ConfigError as exc:
        for problem in exc.problems:
            print(f"{exc.source}: {problem}", file=sys.stderr)
        return 2
    settings = AutotuneSettings(
        loop=args.loop,
        bias_pct=args.bias,
        amplitude_pct=args.amplitude,
        hysteresis_pct=args.hysteresis,
        hold_pct=args.hold,
        setpoint_pct=args.setpoint,
        max_duration_s=args.max_duration,
        settle_window_s=args.settle_window,
        settle_band_pct=args.settle_band,
        settle_max_s=args.settle_max,
        discard_cycles=args.discard,
        cycles=args.cycles,
        estimator=args.estimator,
        max_period_spread=args.max_spread,
        max_amplitude_spread=args.max_spread,
        rule=args.rule,
    )
    configure(cfg.logging.level)  # to stderr: stdout is for the result (and must stay pure with --json)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}

    bar = Progress(f"autotune {settings.loop}", settings.max_duration_s)  # the upper bound: it may end sooner

    def progress(msg: str) -> None:
        bar.message(f"phplc autotune: {msg}")

    try:
        result = run_autotune(
            cfg,
            settings,
            stop=stop,
            progress=progress,
            record_csv=Path(args.record) if args.record else None,
            on_scan_time=lambda t: bar.update(t, f"t = {t:.0f} s"),
        )
    except (AutotuneError, ValueError) as exc:
        bar.close()
        safe = getattr(exc, "safe_outputs_written", None)
        note = (
            "" if safe is None else (" (valves set safe)" if safe else " (WARNING: safe valve positions NOT written)")
        )
        print(f"phplc autotune: {exc}{note}", file=sys.stderr)
        return 1
    finally:
        bar.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(json.dumps(result.to_json(), indent=2) if args.json else format_table(result))
    return 0 if result.safe_outputs_written else 1


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="phplc autotune", description=_CLI_DESCRIPTION)
    _add_arguments(parser)
    return cmd_autotune(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
