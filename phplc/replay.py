"""``phplc replay``: placeholder until the replay module lands (being written this session)."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(sub: Any) -> None:
    p: argparse.ArgumentParser = sub.add_parser("replay", help="inspect, plot, verify and play back MCAP logs")
    p.add_argument("log")
