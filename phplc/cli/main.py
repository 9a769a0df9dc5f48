"""``phplc``: run the controller, check a config, replay logs, run the paper's experiments."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from ..config import Config, ConfigError, load_config, parse_config
from ..control.signals import INPUT_ROLES, OUTPUT_ROLES
from ..version import package_version
from .common import report_config_error

#: Exit statuses, shown by ``phplc --help`` and ``phplc run --help``.
EXIT_STATUS = """exit status:
  0  success (run: stopped by SIGTERM/SIGINT or --duration over, the I/O answered; replay --verify: the log
     reproduces; experiment: it ran, whether or not each target was met — see metrics.json)
  1  failure: replay --verify differs, autotune or commission found no result (a relay test that did not
     oscillate or aborted), the scan did not stop within its grace time
  2  usage: invalid arguments or config, an unreadable file or lab curve (commission: one that does not
     cover the setpoint limits, I/O that does not answer), a port that cannot be bound, a lockstep emulator
     that does not answer at start
  3  run --duration: no scan ever reached the I/O (every device read failed); the service form (no
     --duration) keeps retrying instead"""

#: The subcommands that drive an emulator (their modules import plant_emulator), with their ``phplc --help`` line.
#: ``build_parser`` registers one in full only when it is the command given, so ``run``, ``check-config`` and
#: ``replay`` never import the emulator: a box wired to a real PLC carries none (tests/test_imports.py).
EMULATOR_COMMANDS = {"experiment": "run one of the experiments against the emulator (HIL, lockstep)"}


#: ``phplc --help``'s line for ``commission`` (registered in full only when it is the command given).
COMMISSION_HELP = "tune a config from a lab titration and relay tests of the flow loops (docs/commissioning.md)"


def _load(path: str) -> tuple[Config, str]:
    try:
        cfg = load_config(path)
    except ConfigError as exc:
        raise SystemExit(report_config_error(exc)) from exc
    return cfg, Path(path).read_text(encoding="utf-8")


def cmd_check_config(args: argparse.Namespace) -> int:
    cfg, _ = _load(args.config)
    print(summary(cfg))
    return 0


def summary(cfg: Config) -> str:
    """A one-screen description of a valid config."""
    lines = [f"plant {cfg.plant.name!r}: strategy {cfg.strategy.kind}, scan {cfg.scan.period_s} s ({cfg.scan.clock})"]
    for d in cfg.devices:
        n = sum(1 for t in cfg.tags if t.device == d.name)
        lines.append(f"  device {d.name}: {d.host}:{d.port} unit {d.unit_id}, timeout {d.timeout_s} s, {n} tags")
    b = cfg.bindings
    for role in (*INPUT_ROLES, *OUTPUT_ROLES):
        name = getattr(b, role)
        if name is None:
            continue
        t = cfg.tag(name)
        lines.append(
            f"  {role:18} <- {t.name} ({t.device} {t.table} {t.address}, {t.type}/{t.word_order}, "
            f"x{t.scale:g}+{t.offset:g} {t.units})"
        )
    sp = cfg.setpoint
    lines.append(
        f"  setpoint {sp.value} pH (limits {sp.min}–{sp.max}, {len(sp.schedule)} scheduled steps"
        f"{', square wave' if sp.square else ''})"
    )
    al, bl = cfg.flow_loops.acid, cfg.flow_loops.base
    lines.append(f"  flow PID acid Kp {al.kp} Ki {al.ki} Kd {al.kd}; base Kp {bl.kp} Ki {bl.ki} Kd {bl.kd}")
    va, vb = cfg.valves.acid, cfg.valves.base
    lines.append(f"  backlash compensation acid {va.backlash_pct} %, base {vb.backlash_pct} %")
    for name, v in (("acid", va.to_params()), ("base", vb.to_params())):
        if v.servo_s > 0.0:
            lines.append(
                f"  stem servo {name} {v.servo_s} s against actuator lags {v.actuator_open_s}/{v.actuator_close_s} s"
                f" (deadband {v.servo_deadband_pct} %)"
            )
    s = cfg.safety
    lines.append(
        f"  safety: FAILSAFE after {s.comm_loss_scans} bad scans -> valves {s.safe_acid_valve}/{s.safe_base_valve} %,"
        f" AUTO after {s.recover_scans} good; pH alarms {s.ph_low_alarm}/{s.ph_high_alarm}"
    )
    ch = cfg.strategy.characterizer
    curve, ibs = ch.to_params(), cfg.strategy.hybrid.initial_base_share
    if curve is None:
        lines.append("  characterizer: the sulfate–carbonate formula (strategy.hybrid)")
    else:
        lines.append(
            f"  characterizer: titration {ch.titration or '(recorded points)'}, {len(curve.phs)} points on "
            f"{ch.sample_ml:g} ml, pH {curve.phs[0]:g}–{curve.phs[-1]:g}; steepest at share "
            f"{curve.equivalence_share:.4f} (strategy.hybrid.initial_base_share {ibs:.4f}, the share it is "
            "referenced to)"
        )
    ad = cfg.strategy.characterizer.adapt
    if ad.enabled:
        p = cfg.strategy_params().adapt
        lines.append(
            f"  adaptation on: {ad.bin_width_ph:g} pH bins, within {ad.max_shift:g} of the lab's share, settled "
            f"{p.window_s if p else math.nan:.0f} s; state in {cfg.record.state_directory or cfg.record.directory}"
            f"/{cfg.plant.name}.adapt.json"
        )
    lines.append(f"  feedforward {'on' if cfg.strategy.feedforward.enabled else 'off'}; logs -> {cfg.record.directory}")
    ua = cfg.opcua
    if ua.enabled:
        lines.append(
            f"  OPC UA on {ua.host}:{ua.port}: {', '.join(ua.security_policies)}; anonymous "
            f"{'read-only' if ua.allow_anonymous else 'refused'}"
        )
    return "\n".join(lines)


def cmd_run(args: argparse.Namespace) -> int:
    from ..ops.runner import run_process

    cfg, text = _load(args.config)
    if args.clock:
        data = cfg.model_dump(mode="json")
        data["scan"]["clock"] = args.clock
        try:
            cfg = parse_config(data, f"{args.config} (with --clock {args.clock})")
        except ConfigError as exc:
            return report_config_error(exc)
    log_dir = Path(args.log_dir) if args.log_dir else None
    return run_process(cfg, config_text=text, log_dir=log_dir, duration_s=args.duration)


def cmd_registers(args: argparse.Namespace) -> int:
    from ..ops.operator import register_map, register_map_json

    cfg = _load(args.config)[0] if args.config else None
    if args.json:
        print(json.dumps(register_map_json(cfg), indent=2))
        return 0
    print(f"{'table':8} {'addr':>5} {'n':>2} {'type':8} {'access':6} {'units':6} name")
    for r in register_map(cfg):
        print(f"{r.table:8} {r.address:5d} {r.count:2d} {r.type:8} {r.access:6} {r.units:6} {r.name}")
    return 0


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``phplc`` parser; ``command``: the subcommand given, which an emulator-driving one needs in full."""
    parser = argparse.ArgumentParser(
        prog="phplc", description=__doc__, epilog=EXIT_STATUS, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser(
        "run",
        help="run the controller",
        description="Run the controller: logs to stderr (JSON lines, or the console renderer on a terminal).",
        epilog=EXIT_STATUS,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    run.add_argument("--config", required=True)
    run.add_argument("--clock", choices=["realtime", "lockstep"], help="override scan.clock")
    run.add_argument("--duration", type=float, help="seconds of scan time (plant time in lockstep)")
    run.add_argument("--log-dir", help="override record.directory")
    run.set_defaults(func=cmd_run)

    check = sub.add_parser("check-config", help="validate a config file (exit 2 on errors)")
    check.add_argument("config")
    check.set_defaults(func=cmd_check_config)

    regs = sub.add_parser("registers", help="print the operator interface's Modbus register map")
    regs.add_argument("--config", help="take flow units and setpoint limits from this config")
    regs.add_argument("--json", action="store_true", help="machine-readable map (name, table, address, type, ...)")
    regs.set_defaults(func=cmd_registers)

    from .replay import add_parser as add_replay_parser

    add_replay_parser(sub)

    if command == "experiment":
        from .experiment import add_parser as add_experiment_parser

        add_experiment_parser(sub, EMULATOR_COMMANDS["experiment"])
    else:  # listed in ``phplc --help`` only: ``main`` builds the full one whenever it is the command
        sub.add_parser("experiment", help=EMULATOR_COMMANDS["experiment"], add_help=False)

    from .autotune import add_parser as add_autotune_parser

    add_autotune_parser(sub)

    from .opcua import add_parser as add_opcua_parser

    add_opcua_parser(sub)

    if command == "commission":  # in full only when given: ``run`` and ``check-config`` never import the method
        from .commission import add_parser as add_commission_parser

        add_commission_parser(sub, COMMISSION_HELP)
    else:
        sub.add_parser("commission", help=COMMISSION_HELP, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)  # the top level has no option with a value
    args = build_parser(command).parse_args(argv)
    return int(args.func(args))
