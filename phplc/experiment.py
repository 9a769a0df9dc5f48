"""``phplc experiment``: placeholder until the experiments module lands (being written this session)."""

from __future__ import annotations

from typing import Any


def add_parser(sub: Any) -> None:
    sub.add_parser("experiment", help="run one of the paper's experiments against the emulator")
