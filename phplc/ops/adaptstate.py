"""The adaptation's state file: what the curve's online correction learnt, kept across restarts.

``<state directory>/<plant>.adapt.json`` holds the learnt bins with a fingerprint of what they mean (the lab curve,
the bins, the bound: ``phplc.adapt_config.fingerprint``). At start ``load`` puts them into the config's
``strategy.characterizer.adapt.start``, so the controller starts on the learnt curve and the log's recorded config
says what was loaded (``phplc replay --verify`` starts from it); an absent or corrupt file, or one from another
curve or bins, leaves the configured curve, and the reason is logged. ``AdaptStore`` writes the file from the scan
thread when a point is learnt, at most every ``save_interval_s`` of wall time, and at stop; each write is atomic
(a temporary file, fsync, rename, fsync of the directory), so a crash leaves the old state or the new, never half.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..adapt_config import fingerprint
from ..config import Config, ConfigError, merge_patch, parse_config
from ..control.adapt import AdaptState, CurveAdapter
from ..control.strategy import Strategy

FORMAT = "phplc.adapt/1"


def state_path(directory: Path, plant: str) -> Path:
    return directory / f"{plant}.adapt.json"


def config_fingerprint(cfg: Config) -> str:
    ch = cfg.strategy.characterizer
    return fingerprint(ch.points, ch.sample_ml, ch.adapt)


@dataclass(frozen=True)
class Loaded:
    """What ``load`` did: ``cfg`` to run (with the learnt bins as its start, if they were taken), and why not."""

    cfg: Config
    path: Path
    points: int  # the points the loaded bins hold (0: none loaded)
    reason: str | None  # why the configured curve is used (None: the state was loaded)


def load(cfg: Config, directory: Path) -> Loaded:
    """The config to run with the state in ``directory`` (adaptation on: see the module docstring)."""
    path = state_path(directory, cfg.plant.name)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return Loaded(cfg, path, 0, "absent: no state file yet")
    except OSError as exc:
        return Loaded(cfg, path, 0, f"unreadable: {exc.strerror or exc}")
    try:
        doc = json.loads(text)
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} document")
        bins = [(float(c), float(lr), int(n)) for c, lr, n in doc["bins"]]
        if not all(math.isfinite(c) and math.isfinite(lr) and n > 0 for c, lr, n in bins):
            raise ValueError("a bin that is not finite or holds no point")
    except (ValueError, TypeError, KeyError) as exc:
        return Loaded(cfg, path, 0, f"corrupt: {type(exc).__name__}: {exc}")
    if doc.get("fingerprint") != config_fingerprint(cfg):
        return Loaded(cfg, path, 0, "another config: learnt on another lab curve, bins or bound")
    data = merge_patch(cfg.model_dump(mode="json"), {"strategy": {"characterizer": {"adapt": {"start": bins}}}})
    try:
        loaded = parse_config(data, str(path))
        Strategy(loaded.strategy_params())  # the bins must lie on this curve's grid
    except (ConfigError, ValueError) as exc:
        return Loaded(cfg, path, 0, f"corrupt: {exc}")
    return Loaded(loaded, path, sum(n for _, _, n in bins), None)


def write(path: Path, state: AdaptState, fp: str) -> None:
    """Atomically replace ``path`` with ``state`` (tmp + fsync + rename + fsync of the directory)."""
    doc: dict[str, Any] = {
        "format": FORMAT,
        "fingerprint": fp,
        "written_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "points": sum(state.points),
        "bins": [list(b) for b in zip(state.centres, state.log_ratio, state.points, strict=True)],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(doc, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class AdaptStore:
    """Writes the adapter's state: ``on_scan`` (an engine listener) after a learnt point, rate-limited; ``close``."""

    def __init__(self, adapter: CurveAdapter, path: Path, fp: str, interval_s: float) -> None:
        self.adapter, self.path, self.fp, self.interval_s = adapter, path, fp, interval_s
        self._written = sum(adapter.counts)  # what the file (or the config's start) already holds
        self._last = -math.inf
        self.writes = 0
        self.failure: str | None = None

    def _write(self) -> None:
        try:
            write(self.path, self.adapter.state, self.fp)
        except OSError as exc:  # never stops control: the next point or the stop tries again
            self.failure = f"{self.path}: {exc.strerror or exc}"
            return
        self.failure = None
        self._written = sum(self.adapter.counts)
        self._last = time.monotonic()
        self.writes += 1

    def on_scan(self, rec: dict[str, Any]) -> None:
        if sum(self.adapter.counts) != self._written and time.monotonic() - self._last >= self.interval_s:
            self._write()

    def close(self) -> None:
        """At stop: write what is not yet in the file."""
        if sum(self.adapter.counts) != self._written:
            self._write()
