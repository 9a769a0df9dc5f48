"""The one config-error type of both packages: a file that does not validate, with one line per problem.

phplc's controller config, the emulator's config, plant parameter files and scenario files all raise it (or a
subclass that names what kind of file it was), so every command reports them the same way: ``source: key.path:
reason``, exit status 2. It lives in phplc because the controller runs without the emulator; the emulator takes it
from here (``plant_emulator.errors``).
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any


class ConfigError(Exception):
    """An invalid config file: ``source`` (the file) and ``problems`` (one ``key.path: reason`` line each)."""

    #: What kind of file, for the message's heading (empty: one ``source: problem`` line per problem).
    kind: str = ""

    def __init__(self, source: str, problems: Iterable[str]) -> None:
        self.source = source
        self.problems = list(problems)
        if self.kind:
            message = f"{source}: invalid {self.kind}:\n" + "\n".join(f"  {p}" for p in self.problems)
        else:
            message = "\n".join(f"{source}: {p}" for p in self.problems)
        super().__init__(message)


def read_toml(path: Path, error: type[ConfigError] = ConfigError) -> dict[str, Any]:
    """A config file's TOML tables; ``error`` naming the file when it cannot be read or is not TOML."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise error(str(path), [f"cannot read: {exc.strerror or exc}"]) from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(str(path), [f"TOML syntax: {exc}"]) from exc
