"""``phplc experiment``: argument parsing and the console table of one experiment; ``--index`` tabulates them."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, get_args

from ..config import ConfigError
from ..strategy_config import StrategyKind
from ..tools.experiment import run_experiment
from ..tools.experiment_report import fmt, fmt_met, publish, write_index
from ..tools.scenario import scenario_names
from .common import report_config_error


def add_parser(sub: Any, help_line: str) -> None:
    p: argparse.ArgumentParser = sub.add_parser("experiment", help=help_line)
    p.add_argument(
        "name",
        nargs="?",
        help=f"scenario name under config/experiments/ ({', '.join(scenario_names())}) or a path",
    )
    p.add_argument("--out", help="output directory: MCAP logs, metrics.json, plot.png, report.md")
    p.add_argument("--strategy", choices=list(get_args(StrategyKind)), help="run only this strategy")
    p.add_argument("--seed", type=int, help="emulator noise seed (default: the scenario's)")
    p.add_argument("--short", action="store_true", help="the shortened (CI) version")
    p.add_argument(
        "--plant",
        help="the emulated plant: pilot, pilot-ideal, henson-seborg or a plant file (default: the scenario's plant)",
    )
    p.add_argument(
        "--config", help="base controller config (default: the plant's, e.g. config/emulator.toml for pilot)"
    )
    p.add_argument(
        "--publish", metavar="DOCS", help="also copy the report, metrics and plot to DOCS/<label>/<name>.{md,json,png}"
    )
    p.add_argument(
        "--label",
        help="the run's name in the published folders and the index (default: the plant's), e.g. pilot-commissioned",
    )
    p.add_argument(
        "--index",
        metavar="DOCS",
        help="run nothing: write DOCS/README.md, the table of every target of DOCS/<plant>/<name>.json",
    )
    p.set_defaults(func=_cmd)


def _cmd(args: argparse.Namespace) -> int:
    import structlog

    if args.index:
        if args.name:
            print("phplc experiment: --index runs nothing; give it no scenario name", file=sys.stderr)
            return 2
        print(f"written: {write_index(Path(args.index))}")
        return 0
    if not args.name or not args.out:
        print("phplc experiment: a scenario name and --out DIR are required (or --index DOCS)", file=sys.stderr)
        return 2
    structlog.configure(
        wrapper_class=structlog.make_filtering_bound_logger(30), logger_factory=structlog.PrintLoggerFactory(sys.stderr)
    )
    try:
        doc = run_experiment(
            args.name,
            Path(args.out),
            strategy=args.strategy,
            seed=args.seed,
            short=args.short,
            base_config=Path(args.config) if args.config else None,
            plant=args.plant,
            label=args.label,
            progress=True,
        )
    except ConfigError as exc:
        return report_config_error(exc)
    for r in doc["targets"]:
        print(f"{r['label']:55} {fmt(r['measured']):>10} {r['op']} {r['value']:g}  {fmt_met(r).replace('**', '')}")
    print(f"written: {args.out}/metrics.json, plot.png, report.md (plant {doc['plant']})")
    if args.publish:
        print(f"published: {publish(Path(args.out), Path(args.publish))}")
    return 0
