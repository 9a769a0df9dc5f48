"""``phplc commission``: from a lab titration and relay tests on the plant, a complete tuned config (TOML, every
derived value commented with what was measured) and a summary table."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from types import FrameType
from typing import Any

from ..config import Config, ConfigError
from ..ops.logsetup import configure
from ..tools.commission import (
    CommissionError,
    LabCurve,
    Setting,
    check_tuned,
    derive,
    fit_tank_volume,
    read_lab_curve,
    relative_name,
    tank_test_commands,
    tuned_data,
)
from ..tools.commission_session import RelayOptions, SessionError, SessionResult, run_session
from ..tools.config_toml import render_toml
from ..tools.valve_test import ValveSignature
from ..version import package_version
from .common import load_with_clock, report_config_error

_CLI_DESCRIPTION = """\
Commission the controller for a plant (docs/commissioning.md): read the lab titration of the plant's acid feed
with its base feed (CSV base_ml,ph), test each valve's play and resolution on its stem position readback,
relay-test both flow loops over the configured I/O (the emulator or a real PLC; `phplc autotune`'s test), record
the tank's response, and write a complete config whose characterizer is the lab curve, with the flow loops from Ku
and Pu, the valves' compensation from their test and the share loop from the curve; every derived value carries
a comment saying what was measured. The valve commands are read before and written back after, whatever happens
(SIGINT too). Exit 0: written; 1: a test aborted, did not oscillate or a valve did not behave as one (the valves
put back); 2: usage: bad arguments, config or curve, a curve that does not cover the setpoint, I/O that does not
answer (nothing written)."""


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="the base config (TOML): the plant's I/O and the strategy")
    p.add_argument("--titration", required=True, help="the lab titration, CSV with header base_ml,ph")
    p.add_argument("--sample-ml", type=float, default=100.0, help="the lab sample's volume, ml (default 100)")
    p.add_argument("--out", required=True, help="the tuned config to write (TOML)")
    p.add_argument("--no-relay", action="store_true", help="no relay tests: keep the base config's flow loops")
    p.add_argument("--clock", choices=["realtime", "lockstep"], help="override scan.clock")
    p.add_argument("--bias", type=float, default=50.0, help="relay centre, %% valve (default 50)")
    p.add_argument("--amplitude", type=float, default=40.0, help="relay half swing, %% valve (default 40)")
    p.add_argument("--max-duration", type=float, default=1200.0, help="scan-time limit of each relay test, s")
    p.add_argument(
        "--tank-test",
        type=float,
        default=1200.0,
        help="after the relay tests, hold the valves at the setpoint's share (the curve's) and record the tank "
        "this long, s, to measure its volume (0: none, keep strategy.model.tank_volume; default 1200, three "
        "residence times of a 5 L tank at 0.75 L/min)",
    )
    p.add_argument(
        "--no-valve-test",
        action="store_true",
        help="no valve test (before the relay tests: steps and slow reversals of each valve read on its stem position "
        "readback, for its play, resolution and lags): keep the base config's [valves] compensation",
    )
    p.add_argument("--json", action="store_true", help="print the derived values as JSON instead of a table")


def add_parser(sub: Any, help_line: str) -> None:
    """Register ``phplc commission`` on the ``phplc`` command's subparsers."""
    p: argparse.ArgumentParser = sub.add_parser("commission", help=help_line, description=_CLI_DESCRIPTION)
    _add_arguments(p)
    p.set_defaults(func=cmd_commission)


def _fail(msg: str, status: int) -> int:
    print(f"phplc commission: {msg}", file=sys.stderr)
    return status


def cmd_commission(args: argparse.Namespace) -> int:
    try:
        cfg = load_with_clock(args.config, args.clock)
    except ConfigError as exc:
        return report_config_error(exc)
    out = Path(args.out)
    if not out.resolve().parent.is_dir():
        return _fail(f"--out {out}: no directory {out.resolve().parent}", 2)
    try:  # everything that can be checked off the plant is, before the plant is touched
        lab = read_lab_curve(Path(args.titration), args.sample_ml, cfg)
        derive(cfg, lab, relative_name(lab.path, out), None, None)
    except CommissionError as exc:
        for p in exc.problems:
            print(f"phplc commission: {p}", file=sys.stderr)
        return 2
    configure(cfg.logging.level)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        session = run_session(
            cfg,
            relay=not args.no_relay,
            options=RelayOptions(
                args.bias,
                args.amplitude,
                args.max_duration,
                tank_test_s=args.tank_test,
                tank_valves=tank_test_commands(cfg, lab.curve),
                valve_test=not args.no_valve_test,
            ),
            stop=stop,
            progress=lambda m: print(f"phplc commission: {m}", file=sys.stderr, flush=True),
        )
    except SessionError as exc:
        note = {None: "", True: " (valves put back)", False: " (WARNING: the valves could NOT be put back)"}
        return _fail(f"{exc}{note[exc.restored]}", 2 if exc.usage else 1)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    try:
        tank = None
        if session.tank is not None:
            r = session.tank
            unit = cfg.strategy.model.flow_time_unit_s
            tank = fit_tank_volume(r.t_s, r.ph, r.acid_flow, r.base_flow, lab.curve, unit)
        settings = derive(
            cfg, lab, relative_name(lab.path, out), session.ultimate() or None, session.cells, tank, session.valve_tests
        )
        text, expected = render(cfg, args, lab, settings, session)
        check_tuned(text, out, expected)
    except (CommissionError, ConfigError) as exc:  # the valves are back already: only the file is not written
        for p in exc.problems:
            print(f"phplc commission: {p}", file=sys.stderr)
        return 2
    out.write_text(text, encoding="utf-8")
    print(json.dumps(to_json(settings, session, out), indent=2) if args.json else table(settings, out))
    return 0


def render(
    cfg: Config, args: argparse.Namespace, lab: LabCurve, settings: list[Setting], session: SessionResult
) -> tuple[str, dict[str, Any]]:
    """The tuned file's text and the data it must reload to."""
    data = tuned_data(cfg, settings)
    comments = {s.path: f"commissioned: {s.why}" for s in settings}
    when = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    relays = (
        "relay tests: " + "; ".join(f"{u.loop} Ku {u.ku:.3g} Pu {u.pu_s:.3g} s" for u in session.ultimate().values())
        if session.relays
        else "no relay tests (--no-relay): the base config's flow loops"
    )
    header = [
        f"phplc commission ({package_version()}), {when}: written by the tool, every derived value commented.",
        f"base config: {args.config}; lab titration: {lab.path} ({args.sample_ml:g} ml sample)",
        relays,
        "valves found at acid {:.2f} %, base {:.2f} %, and put back".format(*session.valves),
        *([session.valve_test_note] if session.valve_test_note else []),
        "Method and keys: docs/commissioning.md. Check with `phplc check-config`, run with `phplc run`.",
        "",
    ]
    return render_toml(data, comments, header), data


def table(settings: list[Setting], out: Path) -> str:
    """The summary on stdout: each derived key, its value and what it came from."""
    width = max(len(s.key) for s in settings)
    lines = [f"{'key':{width}}  {'value':>12}  from", f"{'-' * width}  {'-' * 12}  ----"]
    for s in settings:
        v = s.value if isinstance(s.value, str) else f"{s.value:g}" if isinstance(s.value, float) else str(s.value)
        lines.append(f"{s.key:{width}}  {v:>12}  {s.why}")
    lines.append(f"written: {out}")
    return "\n".join(lines)


def to_json(settings: list[Setting], session: SessionResult, out: Path) -> dict[str, Any]:
    """``--json``: the derived values, the relay tests' results and what was found on the plant."""
    return {
        "out": str(out),
        "settings": [{"key": s.key, "value": s.value, "why": s.why} for s in settings],
        "valves_found": list(session.valves),
        "cells": None if session.cells is None else list(session.cells),
        "relay": {loop: r.to_json() for loop, r in session.relays.items()},
        "valve_test": {loop: valve_json(sig) for loop, sig in session.valve_tests.items()},
    }


def valve_json(sig: ValveSignature) -> dict[str, float]:
    """One valve test's measurements (``--json``)."""
    return {
        "test_point_pct": sig.test_point_pct,
        "reversal_down_pct": sig.reversal_down_pct,
        "reversal_up_pct": sig.reversal_up_pct,
        "jump_down_pct": sig.jump_down_pct,
        "jump_up_pct": sig.jump_up_pct,
        "resolution_pct": sig.resolution_pct,
        "tau_open_s": sig.tau_open_s,
        "tau_close_s": sig.tau_close_s,
        "detect_pct": sig.detect_pct,
        "noise_sd_pct": sig.noise_sd_pct,
        "duration_s": sig.duration_s,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="phplc commission", description=_CLI_DESCRIPTION)
    _add_arguments(parser)
    return cmd_commission(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
