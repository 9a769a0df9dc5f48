"""What every ``phplc`` command does alike: load a config with a ``--clock`` override, report an invalid config
(exit status 2)."""

from __future__ import annotations

import sys
from pathlib import Path

from ..config import Config, ConfigError, load_config, parse_config


def load_with_clock(path: str, clock: str | None) -> Config:
    """The config at ``path``, its ``scan.clock`` replaced by ``clock`` if given (files it names stay relative to
    its own folder)."""
    cfg = load_config(path)
    if clock and clock != cfg.scan.clock:
        data = cfg.model_dump(mode="json")
        data["scan"]["clock"] = clock
        cfg = parse_config(data, f"{path} (with --clock {clock})", Path(path).parent)
    return cfg


def report_config_error(exc: ConfigError) -> int:
    """Each problem as ``source: key.path: reason`` on stderr; returns the exit status, 2."""
    print(exc, file=sys.stderr)
    return 2
