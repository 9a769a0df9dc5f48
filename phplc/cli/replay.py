"""``phplc replay``: summarize, plot, verify bit for bit, re-run with another config, and play back MCAP logs.

Every /scan message holds the control program's inputs and everything it computed, and every file carries the
effective config, so a log can be executed again. ``--verify`` feeds the logged inputs to a fresh ``Controller`` and
demands the logged outputs bit for bit: that is the promise of the functional core, checked on real data. ``--config``
runs the same inputs through another config; that is open loop (the plant's response to the other outputs is not
in the log), so it tells what the blocks would have computed, not how the plant would have gone. ``--play`` serves
the logged raw input registers as a Modbus TCP device at the logged timing, so another controller or an HMI can be
tested against recorded data; ``--play --live [HOST:]PORT`` serves the log instead as a live Foxglove source (the
WebSocket ``phplc run``'s live view serves), so a recorded run shows in Foxglove as it did live.

Several files of one run (rotation) may be given in order; they are read as one log.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
from collections.abc import Callable
from types import FrameType
from typing import Any, Final

from ..log.topics import CONFIG_ATTACHMENT
from ..replay.liveplay import LivePlayback, parse_address
from ..replay.log import Log, ReplayError, load_other_config, open_log
from ..replay.playback import Playback
from ..replay.plot import plot
from ..replay.report import format_summary, format_verify, format_what_if, json_safe
from ..replay.summary import summarize
from ..replay.verify import verify
from ..replay.whatif import WhatIfResult, what_if


def add_parser(sub: Any) -> None:
    p: argparse.ArgumentParser = sub.add_parser(
        "replay",
        help="inspect, plot, verify and play back MCAP logs",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("log", nargs="+", help="MCAP file(s); several files of one rotated run in order")
    p.add_argument("--summary", action="store_true", help="duration, timing, modes, pH, alarms (the default)")
    p.add_argument("--json", action="store_true", help="machine-readable output: one JSON object per action")
    p.add_argument("--verify", action="store_true", help="re-run every scan and demand the logged outputs bit for bit")
    p.add_argument("--config", metavar="OTHER", help="re-run with this config (TOML, or JSON); alone: a what-if")
    p.add_argument("--what-if", action="store_true", help="per-output differences of the re-run vs the log (open loop)")
    p.add_argument("--plot", metavar="OUT.png", help="pH, flows and valves in three panels")
    p.add_argument("--start", type=float, help="plot from this scan time, s")
    p.add_argument("--end", type=float, help="plot up to this scan time, s")
    p.add_argument("--play", action="store_true", help="serve the logged input registers over Modbus TCP")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed: × logged timing (default 1)")
    p.add_argument("--host", default="127.0.0.1", help="playback bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=5020, help="playback port (default 5020; 0: any free port)")
    p.add_argument("--loop", action="store_true", help="playback: start over at the end of the log")
    p.add_argument("--device", help="playback: which device of the logged config to serve (default: the first)")
    p.add_argument(
        "--live",
        metavar="[HOST:]PORT",
        help="playback: serve the log as a live Foxglove source (WebSocket) instead of a Modbus device",
    )
    p.set_defaults(func=cmd_replay)


def cmd_replay(args: argparse.Namespace) -> int:
    try:
        return _replay(args)
    except ReplayError as exc:
        print(f"phplc replay: {exc}", file=sys.stderr)
        return 2


def _emit(args: argparse.Namespace, obj: dict[str, Any], text: str) -> None:
    print(json.dumps(json_safe(obj)) if args.json else text, flush=True)


def _replay(args: argparse.Namespace) -> int:
    play_only = [o for o in ("rate", "host", "port", "loop", "device", "live") if getattr(args, o) != _DEFAULTS[o]]
    if play_only and not args.play:
        raise ReplayError(f"--{play_only[0]} only goes with --play")
    modbus_only = [o for o in ("host", "port", "device") if getattr(args, o) != _DEFAULTS[o]]
    if args.live is not None and modbus_only:
        raise ReplayError(f"--{modbus_only[0]} is the Modbus device's; --live serves no Modbus device")
    if (args.start is not None or args.end is not None) and not args.plot:
        raise ReplayError("--start/--end only go with --plot")
    log = open_log(args.log, progress=sys.stderr.isatty())
    other = load_other_config(args.config) if args.config else None
    other_source = str(args.config) if args.config else None
    want_what_if = args.what_if or (other is not None and not args.verify)
    summary = args.summary or not (args.verify or want_what_if or args.plot or args.play)
    status = 0
    if summary:
        s = summarize(log)
        _emit(args, s, format_summary(s))
    if args.verify:
        v = verify(log, other, config_source=other_source)
        _emit(args, v.to_json(), format_verify(v))
        status = 0 if v.ok else 1
    w: WhatIfResult | None = None
    if want_what_if:
        cfg = other if other is not None else log.config()
        w = what_if(log, cfg, config_source=other_source or f"logged {CONFIG_ATTACHMENT}", keep_series=bool(args.plot))
        _emit(args, w.to_json(), format_what_if(w))
    if args.plot:
        n = plot(log, args.plot, start=args.start, end=args.end, what_if_result=w)
        _emit(args, {"action": "plot", "path": str(args.plot), "scans": n}, f"plot: {n} scans -> {args.plot}")
    if args.play:
        (_play_live if args.live is not None else _play)(args, log)
    return status


_DEFAULTS: Final[dict[str, Any]] = {
    "rate": 1.0,
    "host": "127.0.0.1",
    "port": 5020,
    "loop": False,
    "device": None,
    "live": None,
}


def _play(args: argparse.Namespace, log: Log) -> None:
    log = dataclasses.replace(log, progress=False)  # the playback shows its own status line
    pb = Playback(log, host=args.host, port=args.port, rate=args.rate, loop=args.loop, device=args.device)

    def on_signal(signum: int, frame: FrameType | None) -> None:
        pb.stop()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        port = pb.start()
        tags = ", ".join(f"{s.tag.name}@{s.tag.address}" for s in pb.served)
        print(
            f"phplc replay: serving {log.name} as device {pb.device.name!r} (unit {pb.device.unit_id}) on "
            f"{pb.host}:{port} at ×{pb.rate:g}{', looping' if pb.loop else ''}: input registers {tags}",
            file=sys.stderr,
            flush=True,
        )
        if pb.unserved:
            print(f"phplc replay: not in the log, not served: {', '.join(pb.unserved)}", file=sys.stderr)
        _show_until_done(pb, lambda: f"playing scan {pb.current_scan} ({pb.reads} reads, {pb.writes} writes)")
        if pb.error is not None:
            raise ReplayError(f"{log.paths[0]}: playback failed: {type(pb.error).__name__}: {pb.error}")
        print(
            f"phplc replay: playback ended after {pb.scans_served} scans ({pb.reads} reads, {pb.writes} writes)",
            file=sys.stderr,
        )
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _show_until_done(pb: Any, status: Callable[[], str]) -> None:
    """Wait for a playback to end, its ``status`` line redrawn on stderr when it is a terminal; then join it."""
    tty = sys.stderr.isatty()
    while not pb.wait(0.25):
        if tty:
            sys.stderr.write(f"\r{status()}\x1b[K")
            sys.stderr.flush()
    if tty:
        sys.stderr.write("\n")
    pb.join(5.0)


def _play_live(args: argparse.Namespace, log: Log) -> None:
    host, port = parse_address(args.live)
    pb = LivePlayback(dataclasses.replace(log, progress=False), host=host, port=port, rate=args.rate, loop=args.loop)

    def on_signal(signum: int, frame: FrameType | None) -> None:
        pb.stop()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        bound = pb.start()
        print(
            f"phplc replay: serving {log.name} live (Foxglove WebSocket) on ws://{pb.host}:{bound} at ×{pb.rate:g}"
            f"{', looping' if pb.loop else ''}: {', '.join(pb.topics)}",
            file=sys.stderr,
            flush=True,
        )
        _show_until_done(pb, lambda: f"played {pb.messages_played} messages")
        if pb.error is not None:
            raise ReplayError(f"{log.paths[0]}: live playback failed: {type(pb.error).__name__}: {pb.error}")
        print(
            f"phplc replay: live playback ended after {pb.messages_played} messages "
            f"({pb.server.published} published to clients)",
            file=sys.stderr,
        )
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
