"""``phplc replay --play``: a log's raw input registers served as a Modbus TCP device at the logged timing.

So another controller or an HMI can be tested against recorded data.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from pymodbus.constants import ExcCodes

from ..config import Tag
from ..io.modbus_server import ModbusServer, RegisterDevice, Request
from ..io.server_thread import ServerThread
from .log import Log, ReplayError


@dataclass(frozen=True)
class _Served:
    role: str
    tag: Tag


class Playback:
    """Serve a log's raw input registers as a Modbus TCP device, scan by scan at the logged timing (× ``rate``).

    The device is the logged config's device (the first one unless named): its input-table tags that the log
    recorded (those bound to a role) sit at their configured addresses with the registers exactly as they were
    read, so word order, type and scaling are whatever the real device had. A tag the logged scan could not read
    (comm error: no raw registers) answers with a Modbus exception for that scan, so the controller under test
    sees the comm loss too. Its holding tags accept writes (and read them back), so a controller under test
    can write its outputs. It stops after the last scan's period, or starts over with ``loop``.
    """

    def __init__(
        self,
        log: Log,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        rate: float = 1.0,
        loop: bool = False,
        device: str | None = None,
    ) -> None:
        if not (math.isfinite(rate) and rate > 0):
            raise ReplayError(f"--rate must be a positive number, got {rate}")
        cfg = log.config()
        try:
            dev = cfg.devices[0] if device is None else cfg.device(device)
        except KeyError:
            names = [d.name for d in cfg.devices]
            raise ReplayError(f"{log.paths[0]}: the logged config has no device {device!r} (it has {names})") from None
        roles = {tag: role for role, tag in cfg.bindings.inputs().items()}
        inputs = [t for t in cfg.tags if t.device == dev.name and t.table == "input"]
        served = [_Served(roles[t.name], t) for t in inputs if t.name in roles]
        if not served:
            raise ReplayError(f"{log.paths[0]}: device {dev.name!r} has no logged input tags to serve")
        self.log = log
        self.host = host
        self.port = port
        self.rate = rate
        self.loop = loop
        self.device = dev
        self.served = tuple(sorted(served, key=lambda s: s.tag.address))
        self.unserved = tuple(t.name for t in inputs if t.name not in roles)  # not in the log: not served
        self.holding = tuple(t for t in cfg.tags if t.device == dev.name and t.table == "holding")
        self._base = self.served[0].tag.address
        self._image = [0] * (max(s.tag.address + s.tag.count for s in self.served) - self._base)
        self._missing: set[int] = {a for s in self.served for a in range(s.tag.address, s.tag.address + s.tag.count)}
        self.scans_served = 0  # scan images put on the device so far (counting every pass with ``loop``)
        self.current_scan: int | None = None
        self.reads = 0
        self.writes = 0
        self._server: ModbusServer | None = None
        self._timeline_it: Iterator[tuple[float, float, dict[str, Any]]] | None = None
        self._first: tuple[float, float, dict[str, Any]] | None = None
        self._host = ServerThread("replay-play", self._serve, self._shutdown, self._play)
        self.finished = self._host.finished

    @property
    def error(self) -> BaseException | None:
        return self._host.error

    # -- the device ------------------------------------------------------------------------------------------------
    def _register_device(self) -> RegisterDevice:
        return RegisterDevice.of(
            self.device.unit_id,
            [(t.address, t.count) for t in self.holding],
            [(s.tag.address, s.tag.count) for s in self.served],
            self._action,
        )

    def _action(self, request: Request) -> ExcCodes | None:
        function_code, _, address, count, registers, set_values = request
        if function_code == 4:
            if any(a in self._missing for a in range(address, address + count)):
                return ExcCodes.GATEWAY_NO_RESPONSE  # the logged scan could not read this tag either
            registers[: len(self._image)] = self._image
            self.reads += 1
            return None
        if set_values is not None:
            self.writes += 1
        return None

    def _apply(self, rec: dict[str, Any]) -> None:
        """Put one logged scan's raw registers on the device."""
        tags = rec.get("tags")
        tags = tags if isinstance(tags, dict) else {}
        for s in self.served:
            entry = tags.get(s.role)
            raw = entry.get("raw") if isinstance(entry, dict) else None
            addresses = range(s.tag.address, s.tag.address + s.tag.count)
            ok = (
                isinstance(raw, list)
                and len(raw) == s.tag.count
                and all(isinstance(r, int) and 0 <= r <= 0xFFFF for r in raw)
            )
            if ok:
                assert isinstance(raw, list)
                off = s.tag.address - self._base
                self._image[off : off + s.tag.count] = raw
                self._missing.difference_update(addresses)
            else:
                self._missing.update(addresses)
        self.scans_served += 1
        scan = rec.get("scan")
        self.current_scan = scan if isinstance(scan, int) else None

    def _timeline(self) -> Iterator[tuple[float, float, dict[str, Any]]]:
        """(seconds of log time since the playback began, scan period, record), once or looping."""
        offset = 0.0
        while True:
            first: float | None = None
            last = dt = 0.0
            for rec in self.log.scans():
                t, dt = float(rec["t"]), float(rec["dt"])
                if first is None:
                    first = t
                last = t
                yield offset + t - first, dt, rec
            if first is None or not self.loop:
                return
            offset += last - first + dt

    # -- running ---------------------------------------------------------------------------------------------------
    def start(self, timeout_s: float = 10.0) -> int:
        """Start serving in a background thread; returns the bound port (useful with port 0)."""
        try:
            self._host.start(timeout_s)
        except TimeoutError:
            raise TimeoutError("playback server did not start") from None
        except Exception as exc:
            raise ReplayError(f"{self.log.paths[0]}: cannot serve on {self.host}:{self.port}: {exc}") from None
        return self.port

    def stop(self) -> None:
        """Stop serving (thread-safe; also what SIGINT/SIGTERM do)."""
        self._host.stop(join=False)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait until playback ended (end of log, or stopped); True if it did."""
        return self.finished.wait(timeout_s)

    def join(self, timeout_s: float | None = None) -> None:
        self._host.join(timeout_s)

    async def _serve(self) -> None:
        self._timeline_it = self._timeline()
        self._first = next(self._timeline_it, None)
        if self._first is None:
            return
        self._apply(self._first[2])
        self._server = ModbusServer(self._register_device(), self.host, self.port)
        await self._server.start()
        self.port = self._server.bound_port

    async def _shutdown(self) -> None:
        if self._server is not None:
            await self._server.stop()
            self._server = None

    async def _play(self, stop: asyncio.Event) -> None:
        """Put each logged scan on the device at its time; hold the last one for its period."""
        first, timeline = self._first, self._timeline_it
        if first is None or timeline is None:
            return
        aloop = asyncio.get_running_loop()
        end = first[0] + first[1]
        t0 = aloop.time()
        behind = 0
        for rel, dt, rec in timeline:
            delay = t0 + rel / self.rate - aloop.time()
            if delay > 0:
                behind = 0
                if await _stopped(stop, delay):
                    return
            else:  # behind the logged timing (high rate): catch up, yielding to the server now and then
                behind += 1
                if behind % 64 == 0:
                    await asyncio.sleep(0)
                if stop.is_set():
                    return
            self._apply(rec)
            end = rel + dt
        await _stopped(stop, t0 + end / self.rate - aloop.time())  # hold the last scan for its period


async def _stopped(stop: asyncio.Event, delay: float) -> bool:
    """Sleep ``delay`` seconds unless ``stop`` is set first; True if it was."""
    if delay <= 0:
        return stop.is_set()
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), delay)
    return stop.is_set()
