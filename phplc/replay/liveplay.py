"""``phplc replay --play --live [HOST:]PORT``: a recorded run served as a live Foxglove source at the logged timing.

The same server as ``phplc run``'s live view (``phplc.ops.live.LiveServer``), fed with the log's own messages: each
channel as the file declares it (topic, schema name, schema) and each payload's bytes as they are in the file, so
Foxglove shows a recorded run through the shipped layout exactly as it showed it live. Log times are the recorded
ones (the app's clock follows them); with ``loop`` each pass is shifted by the log's length, so time only moves on.
Playback waits for the publisher instead of dropping: a replay has no scan to protect.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Iterator
from typing import Final

from ..log.reader import iter_raw, raw_channels
from ..log.recorder import Channel
from ..ops.live import LiveServer, require_sdk
from .log import Log, ReplayError

_QUEUE: Final = 4096
_STOP_POLL_S: Final = 0.05


def parse_address(text: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``[HOST:]PORT`` → (host, port); ``ReplayError`` naming the option when it is not one."""
    host, sep, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        raise ReplayError(f"--live {text!r}: expected [HOST:]PORT") from None
    if not 0 <= number <= 65535:
        raise ReplayError(f"--live {text!r}: port outside 0–65535")
    return (host.strip("[]") or default_host) if sep else default_host, number


class LivePlayback:
    """Serve a log's /scan, /events, /stats and /log as a live Foxglove source, at the logged timing × ``rate``."""

    def __init__(
        self, log: Log, *, host: str = "127.0.0.1", port: int = 8765, rate: float = 1.0, loop: bool = False
    ) -> None:
        if not (math.isfinite(rate) and rate > 0):
            raise ReplayError(f"--rate must be a positive number, got {rate}")
        try:
            require_sdk()
        except Exception as exc:
            raise ReplayError(f"--live: {exc}") from None
        self.log = log
        self.rate = rate
        self.loop = loop
        channels = raw_channels(log.paths[0])
        if not channels:
            raise ReplayError(f"{log.paths[0]}: no JSON channels to serve")
        self.server = LiveServer(
            [Channel(c.topic, c.schema_name, json.loads(c.schema)) for c in channels],
            host=host,
            port=port,
            queue_size=_QUEUE,
            name=f"phplc replay {log.paths[0].name}",
        )
        self.topics = tuple(c.topic for c in channels)
        self.messages_played = 0
        self.current_log_time: int | None = None
        self._stop = threading.Event()
        self.finished = threading.Event()
        self.error: BaseException | None = None
        self._thread: threading.Thread | None = None

    @property
    def host(self) -> str:
        return self.server.host

    def start(self) -> int:
        """Bind and start playing in a background thread; returns the bound port."""
        try:
            port = self.server.start()
        except OSError as exc:
            raise ReplayError(f"{self.log.paths[0]}: cannot serve live: {exc}") from None
        self._thread = threading.Thread(target=self._run, name="replay-live", daemon=True)
        self._thread.start()
        return port

    def stop(self) -> None:
        """Stop playing (thread-safe; what SIGINT/SIGTERM do)."""
        self._stop.set()

    def wait(self, timeout_s: float | None = None) -> bool:
        return self.finished.wait(timeout_s)

    def join(self, timeout_s: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)
        self.server.stop()

    def _timeline(self) -> Iterator[tuple[str, int, bytes]]:
        offset = 0
        while True:
            first = last = None
            for path in self.log.paths:
                for channel, log_time, data in iter_raw(path):
                    first = log_time if first is None else first
                    last = log_time
                    yield channel.topic, log_time + offset, data
            if first is None or last is None or not self.loop:
                return
            offset += last - first + 1

    def _run(self) -> None:
        try:
            self._play()
        except BaseException as exc:  # surfaced by the CLI after the thread ends
            self.error = exc
        finally:
            self.finished.set()

    def _play(self) -> None:
        server, stop = self.server, self._stop
        t0 = time.monotonic()
        start: int | None = None
        for topic, log_time, data in self._timeline():
            if start is None:
                start = log_time
            while True:  # the logged timing, and the publisher's pace: never drop in a replay
                delay = t0 + (log_time - start) / 1e9 / self.rate - time.monotonic()
                if stop.is_set():
                    return
                if delay <= 0 and server.queued < _QUEUE // 2:
                    break
                stop.wait(min(max(delay, 0.001), _STOP_POLL_S))
            if topic in self.topics:
                server.write(topic, log_time, data)
            self.messages_played += 1
            self.current_log_time = log_time
