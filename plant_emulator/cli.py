"""``plant-emulator``: serve a pH plant over Modbus TCP, print its register map, run its calibration test."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

import structlog

from .devices.config import ConfigError, EmulatorConfig, load_config, load_scenarios, resolve_plant
from .devices.hosting import make_plant, register_map
from .devices.server import EmulatorDevice, EmulatorServer
from .plants.faults import ScenarioError, load_scenario
from .plants.params import PlantParams
from .resources import package_version

EXIT_STATUS = """exit status:
  0  success (serve: stopped by SIGTERM/SIGINT)
  2  usage: invalid arguments, config or scenario, an unreadable file, an address that cannot be bound"""


def configure_logging(level: str = "info") -> None:
    """structlog: JSON lines for services and pipes, a console renderer on a TTY."""
    renderer: structlog.typing.Processor = (
        structlog.dev.ConsoleRenderer() if sys.stderr.isatty() else structlog.processors.JSONRenderer()
    )
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(logging.getLevelNamesMapping()[level.upper()]),
        logger_factory=structlog.PrintLoggerFactory(sys.stderr),
        cache_logger_on_first_use=True,
    )


def _plant_path(args: argparse.Namespace) -> Path:
    try:
        return resolve_plant(args.plant)
    except ConfigError as exc:
        print(str(exc), file=sys.stderr)
        raise SystemExit(2) from exc


def _load(args: argparse.Namespace, overrides: Sequence[str] = ()) -> EmulatorConfig:
    try:
        return load_config(_plant_path(args), overrides=overrides)
    except ConfigError as exc:
        print(str(exc), file=sys.stderr)
        raise SystemExit(2) from exc


def _add_plant_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--plant",
        "--config",
        dest="plant",
        metavar="NAME|FILE",
        help="a shipped plant (pilot, pilot-ideal, henson-seborg) or a plant TOML file (default: pilot)",
    )


def cmd_serve(args: argparse.Namespace) -> int:
    config = _load(args, args.set or ())
    s = config.server
    try:
        scenario = load_scenario(Path(args.scenario)) if args.scenario else None
    except (ScenarioError, OSError) as exc:
        print(f"{args.scenario}: {exc}", file=sys.stderr)
        return 2
    try:
        plant = make_plant(config, seed=s.seed if args.seed is None else args.seed, scenario=scenario)
        device = EmulatorDevice(
            plant,
            register_map(config),
            lockstep=s.lockstep or args.lockstep,
            step_dt_s=args.step_dt if args.step_dt is not None else s.step_dt_s,
            scenarios=load_scenarios(config, _plant_path(args)),
            unit_id=s.unit_id,
            output_watchdog_s=s.output_watchdog_s,
        )
    except ValueError as exc:  # a scenario or server setting the plant model cannot take
        print(f"{_plant_path(args)}: {exc}", file=sys.stderr)
        return 2
    server = EmulatorServer(
        device,
        host=args.host or s.host,
        port=s.port if args.port is None else args.port,
        realtime_tick_s=s.realtime_tick_s,
        speed=args.speed if args.speed is not None else s.speed,
        modbus_server=args.modbus_server,
    )

    async def main() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        try:
            await server.start()
        except (RuntimeError, OSError) as exc:  # OSError: the bind; RuntimeError: pymodbus's server cannot listen
            print(f"plant-emulator: cannot serve on {server.host}:{server.port}: {exc}", file=sys.stderr)
            return 2
        if args.port_file:
            Path(args.port_file).write_text(f"{server.port}\n", encoding="utf-8")
        try:
            await stop.wait()
        finally:
            await server.stop()
        return 0

    return asyncio.run(main())


def cmd_registers(args: argparse.Namespace) -> int:
    config = _load(args)
    regmap = register_map(config)
    if args.json:
        print(json.dumps({"unit_id": config.server.unit_id, "registers": regmap.as_json()}, indent=2))
        return 0
    print(f"{'table':8} {'addr':>5} {'n':>2} {'type':8} {'access':6} {'units':6} name")
    for spec in regmap.specs:
        access = "rw" if spec.writable else "r"
        print(
            f"{spec.table.value:8} {spec.address:5d} {spec.count:2d} {spec.dtype.value:8} {access:6} "
            f"{spec.units:6} {spec.name}"
        )
    return 0


def cmd_relay_test(args: argparse.Namespace) -> int:
    from .plants.calibration import relay_test

    config = _load(args)
    if not isinstance(config.plant, PlantParams):
        print(f"relay-test: the {config.model} plant has no flow loops (pilot plants only)", file=sys.stderr)
        return 2
    result = relay_test(config.plant, args.line, seed=config.server.seed)
    print(json.dumps({"line": args.line, "ku": result.ku, "pu_s": result.pu_s, "cycles": result.cycles}))
    return 0


def cmd_lab_titrate(args: argparse.Namespace) -> int:
    from .tools import titrate

    names = args.plant or ["pilot"]
    if len(names) != 1:
        print("titrate --lab: one --plant at a time", file=sys.stderr)
        return 2
    overrides = args.set or []
    plant = _load(argparse.Namespace(plant=names[0]), overrides).plant
    try:
        result, comments = titrate.run_lab(
            plant,
            sample_ml=args.sample_ml,
            to_ph=args.to_ph,
            max_dph=args.max_dph,
            min_increment_ml=args.min_increment_ml,
            max_increment_ml=args.max_increment_ml,
            max_base_ml=args.max_base_ml,
            noise_sd_ph=args.noise_ph,
            seed=args.seed,
        )
    except ValueError as exc:
        print(f"titrate --lab: {exc}", file=sys.stderr)
        return 2
    if overrides:  # another batch than the plant file's: say which, in the record itself
        comments = [f"plant file overridden: {', '.join(overrides)}", *comments]
    text = titrate.lab_csv(Path(names[0]).stem, result, comments)
    if args.out:
        Path(args.out).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


def cmd_titrate(args: argparse.Namespace) -> int:
    from .tools import titrate

    if args.lab:
        return cmd_lab_titrate(args)
    names = args.plant or ["pilot"]
    results = []
    for name in names:
        config = _load(argparse.Namespace(plant=name))
        plant = config.plant
        run = titrate.run_fig5(plant, seed=config.server.seed) if isinstance(plant, PlantParams) else None
        results.append((titrate.titration_report(Path(name).stem, plant, fig5=run), plant, run))
    reports = [r for r, _, _ in results]
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "titration.json").write_text(titrate.dumps(reports) + "\n", encoding="utf-8")
        try:
            titrate.write_plots(results, out)
        except RuntimeError as exc:
            print(str(exc), file=sys.stderr)
            return 2
    if args.json:
        print(titrate.dumps(reports))
    else:
        print("\n".join(titrate.format_table(r) for r in reports))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="plant-emulator",
        description=__doc__ + "\nLogs go to stderr; data (the register map, test results) to stdout.",
        epilog=EXIT_STATUS,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    sub = parser.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="serve the plant over Modbus TCP")
    _add_plant_option(serve)
    serve.add_argument("--host", help="bind address (default from config: 127.0.0.1)")
    serve.add_argument("--port", type=int, help="TCP port (0 picks a free one)")
    serve.add_argument("--lockstep", action="store_true", help="advance only on writes of the step register")
    serve.add_argument("--step-dt", type=float, help="lockstep step length in seconds")
    serve.add_argument("--speed", type=float, help="real-time mode: plant seconds per wall second")
    serve.add_argument("--seed", type=int, help="noise seed (one seed reproduces a run exactly)")
    serve.add_argument("--port-file", help="write the bound port to this file once listening")
    serve.add_argument("--scenario", help="a scenario file (disturbances, faults) started at plant time 0")
    serve.add_argument(
        "--modbus-server",
        choices=["phplc", "pymodbus"],
        default="phplc",
        help="phplc's own Modbus server (default) or pymodbus's, hosting the same device (for comparison)",
    )
    serve.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a config value, e.g. acid_line.feed_concentration_mol_l=0.051 (TOML value; repeatable)",
    )
    serve.set_defaults(func=cmd_serve)

    regs = sub.add_parser("registers", help="print the register map")
    _add_plant_option(regs)
    regs.add_argument("--json", action="store_true", help="machine-readable map for other tools")
    regs.set_defaults(func=cmd_registers)

    relay = sub.add_parser("relay-test", help="relay-feedback test of one flow loop on the model (calibration)")
    _add_plant_option(relay)
    relay.add_argument("--line", choices=["acid", "base"], default="acid")
    relay.set_defaults(func=cmd_relay_test)

    titr = sub.add_parser("titrate", help="titration curve, band widths and the Fig. 5 experiment of plants")
    titr.add_argument(
        "--plant", action="append", metavar="NAME|FILE", help="a plant (repeat to compare; default: pilot)"
    )
    titr.add_argument("--out", help="write titration.json, titration.png and fig5.png here (--lab: the CSV file)")
    titr.add_argument("--json", action="store_true", help="JSON on stdout instead of a table")
    lab = titr.add_argument_group("--lab", "the lab titration an autotitrator records, as CSV base_ml,ph")
    lab.add_argument("--lab", action="store_true", help="a sample of the acid feed titrated with the base feed")
    lab.add_argument("--sample-ml", type=float, default=100.0, help="sample volume, ml (default 100)")
    lab.add_argument("--to-ph", type=float, help="final pH (default: 0.5 below the base feed's own pH)")
    lab.add_argument("--max-dph", type=float, default=0.1, help="largest pH step per addition (default 0.1)")
    lab.add_argument("--min-increment-ml", type=float, default=0.01, help="smallest addition, ml (default 0.01)")
    lab.add_argument("--max-increment-ml", type=float, default=1.0, help="largest addition, ml (default 1)")
    lab.add_argument("--max-base-ml", type=float, help="stop after this much base, ml (default 20 samples)")
    lab.add_argument("--noise-ph", type=float, default=0.0, help="reading noise sd, pH (default 0: exact)")
    lab.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    lab.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="titrate another batch than the plant file's, e.g. acid_line.feed_concentration_mol_l=0.06 (repeatable)",
    )
    titr.set_defaults(func=cmd_titrate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args.log_level)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
