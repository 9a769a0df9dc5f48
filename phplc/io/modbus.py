"""Modbus TCP links: short timeouts, no retries inside a scan, reconnection with back-off off the critical path.

Each device has one pymodbus synchronous client. The scan thread only ever issues requests on a link that is up; a
link that fails (timeout, closed socket, garbled answer) is closed at once and handed to its reconnect thread, which
retries with exponential back-off while the scan goes on reporting COMM_ERROR for that device's tags.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import structlog
from pymodbus import ModbusException
from pymodbus.client import ModbusTcpClient
from pymodbus.constants import ExcCodes

from ..config import Config, Device, Tag
from .tags import (
    BAD_COMM,
    Block,
    Quality,
    ReadWritePlan,
    StaleDetector,
    TagValue,
    bad_block,
    coalesce,
    decode_block,
    read_write_plan,
    write_blocks,
    write_plan,
)

logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # pymodbus logs every failed connect; we log our own


@dataclass
class LinkStats:
    requests: int = 0
    failures: int = 0
    timeouts: int = 0
    exceptions: int = 0
    reconnects: int = 0
    last_error: str = ""


class DeviceLink:
    """One Modbus TCP device."""

    def __init__(self, device: Device) -> None:
        self.device = device
        self.client = ModbusTcpClient(
            device.host, port=device.port, timeout=device.timeout_s, retries=0, reconnect_delay=0
        )
        self.stats = LinkStats()
        self.log = structlog.get_logger("phplc.io").bind(device=device.name)
        self._up = threading.Event()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._reconnect_loop, name=f"reconnect-{device.name}", daemon=True)

    @property
    def up(self) -> bool:
        return self._up.is_set()

    def start(self, wait_s: float = 0.0) -> bool:
        """Start the reconnect thread; optionally wait up to ``wait_s`` for the first connection."""
        self._thread.start()
        self._wake.set()
        if wait_s > 0:
            self._up.wait(wait_s)
        return self.up

    def wait_up(self, timeout_s: float) -> bool:
        return self._up.wait(timeout_s)

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        self._up.clear()
        self.client.close()  # type: ignore[no-untyped-call]

    def _reconnect_loop(self) -> None:
        delay = self.device.reconnect_min_s
        first = True
        while not self._stop.is_set():
            self._wake.wait()
            if self._stop.is_set():
                return
            if self._up.is_set():
                self._wake.clear()
                continue
            if self.client.connect():  # type: ignore[no-untyped-call]
                self._up.set()
                self._wake.clear()
                if not first:
                    self.stats.reconnects += 1
                self.log.info("device_connected", host=self.device.host, port=self.device.port)
                delay = self.device.reconnect_min_s
                first = False
                continue
            first = False
            self._stop.wait(delay)
            delay = min(delay * 2, self.device.reconnect_max_s)

    def _fail(self, why: str, quality: Quality) -> Quality:
        self.stats.failures += 1
        self.stats.last_error = why
        if quality is Quality.EXCEPTION:
            self.stats.exceptions += 1
            return quality  # the device answered: the link is fine
        if quality is Quality.TIMEOUT:
            self.stats.timeouts += 1
        # A late answer would confuse the next transaction: drop the connection and reconnect off the scan.
        self._up.clear()
        self.client.close()  # type: ignore[no-untyped-call]
        self._wake.set()
        self.log.warning("device_link_down", reason=why)
        return quality

    def read(self, table: str, address: int, count: int) -> list[int] | Quality:
        if not self._up.is_set():
            return Quality.COMM_ERROR
        self.stats.requests += 1
        try:
            if table == "input":
                rr = self.client.read_input_registers(address, count=count, device_id=self.device.unit_id)
            else:
                rr = self.client.read_holding_registers(address, count=count, device_id=self.device.unit_id)
        except ModbusException as exc:
            return self._fail(str(exc), _classify(exc))
        except OSError as exc:
            return self._fail(str(exc), Quality.COMM_ERROR)
        if rr.isError():
            return self._fail(f"exception response {rr} reading {table} {address}+{count}", Quality.EXCEPTION)
        regs = list(rr.registers)
        if len(regs) != count:
            return self._fail(f"short answer: {len(regs)} of {count} registers", Quality.COMM_ERROR)
        return regs

    def write(self, address: int, registers: Sequence[int]) -> Quality:
        if not self._up.is_set():
            return Quality.COMM_ERROR
        self.stats.requests += 1
        try:
            rr = self.client.write_registers(address, list(registers), device_id=self.device.unit_id)
        except ModbusException as exc:
            return self._fail(str(exc), _classify(exc))
        except OSError as exc:
            return self._fail(str(exc), Quality.COMM_ERROR)
        if rr.isError():
            return self._fail(f"exception response {rr} writing {address}+{len(registers)}", Quality.EXCEPTION)
        return Quality.GOOD

    def write_read(
        self, address: int, registers: Sequence[int], read_at: int, count: int
    ) -> list[int] | Quality | None:
        """FC 23: write ``registers`` at ``address``, then read ``count`` holding registers at ``read_at``, in one
        transaction. None: the device does not implement FC 23 (exception ILLEGAL_FUNCTION); nothing was written,
        it is not a failure, and the caller goes back to separate requests."""
        if not self._up.is_set():
            return Quality.COMM_ERROR
        self.stats.requests += 1
        try:
            rr = self.client.readwrite_registers(
                read_address=read_at,
                read_count=count,
                write_address=address,
                values=list(registers),
                device_id=self.device.unit_id,
            )
        except ModbusException as exc:
            return self._fail(str(exc), _classify(exc))
        except OSError as exc:
            return self._fail(str(exc), Quality.COMM_ERROR)
        if rr.isError():
            if getattr(rr, "exception_code", None) == ExcCodes.ILLEGAL_FUNCTION:
                return None
            return self._fail(
                f"exception response {rr} to read/write {read_at}+{count} / {address}+{len(registers)}",
                Quality.EXCEPTION,
            )
        regs = list(rr.registers)
        if len(regs) != count:
            return self._fail(f"short answer: {len(regs)} of {count} registers", Quality.COMM_ERROR)
        return regs


def _classify(exc: ModbusException) -> Quality:
    text = str(exc).lower()
    return Quality.TIMEOUT if ("no response" in text or "timeout" in text) else Quality.COMM_ERROR


@dataclass
class ReadResult:
    values: dict[str, TagValue]
    comm_ok: bool  # every device answered every request
    failures: list[str] = field(default_factory=list)
    # Devices whose link failed (timeout, closed, garbled; not an exception answer) during this read: the rest of
    # the scan does not ask them again, even if the reconnect thread is quick, so a half-open device costs a scan
    # one timeout, not one per request.
    lost: frozenset[str] = frozenset()


class TagIO:
    """Reads every input tag each scan in as few requests as possible; writes outputs the same way."""

    def __init__(self, cfg: Config, read_tags: Iterable[Tag]) -> None:
        self.tags = {t.name: t for t in cfg.tags}
        self.links = {d.name: DeviceLink(d) for d in cfg.devices}
        self.read_blocks: list[Block] = []
        for dev in cfg.devices:
            mine = [t for t in read_tags if t.device == dev.name]
            self.read_blocks += coalesce(mine, max_gap=dev.max_gap)
        self.stale = StaleDetector(read_tags)
        self._plans: dict[tuple[str, ...], list[Block]] = {}
        self._rw_plans: dict[tuple[str, ...], ReadWritePlan | None] = {}
        self._devices = {d.name: d for d in cfg.devices}
        self._no_fc23: set[str] = set()  # devices that answered FC 23 with ILLEGAL_FUNCTION
        self.log = structlog.get_logger("phplc.io")

    def start(self, wait_s: float = 0.0) -> bool:
        deadline = time.monotonic() + wait_s
        for link in self.links.values():
            link.start()
        ok = True
        for link in self.links.values():
            ok = link.wait_up(max(0.0, deadline - time.monotonic())) and ok
        return ok

    def close(self) -> None:
        for link in self.links.values():
            link.close()

    def link_status(self) -> dict[str, tuple[LinkStats, bool]]:
        """Per device: its request counters and whether its TCP link is up (metrics, diagnostics)."""
        return {name: (link.stats, link.up) for name, link in self.links.items()}

    def read_all(self) -> ReadResult:
        values: dict[str, TagValue] = {}
        failures: list[str] = []
        lost: set[str] = set()
        for block in self.read_blocks:
            link = self.links[block.device]
            regs = Quality.COMM_ERROR if block.device in lost else link.read(block.table, block.start, block.count)
            if isinstance(regs, Quality):
                values.update(bad_block(block, regs))
                failures.append(f"{block.device}/{block.table}/{block.start}+{block.count}: {regs.value}")
                if regs is not Quality.EXCEPTION:
                    lost.add(block.device)
            else:
                values.update(decode_block(block, regs))
        self.stale.apply(values)
        return ReadResult(values, not failures, failures, frozenset(lost))

    def _write_plan(self, key: tuple[str, ...]) -> list[Block]:
        plan = self._plans.get(key)
        if plan is None:
            plan = self._plans[key] = write_plan(self.tags, key)
        return plan

    def read_write_plan(self, outputs: Iterable[str]) -> ReadWritePlan | None:
        """The FC 23 transaction that writes these outputs and reads every input, or None (``tags.read_write_plan``:
        the device must allow it, the inputs fit one read block and the outputs one write block)."""
        key = tuple(outputs)
        if key not in self._rw_plans:
            plan = self._write_plan(key)
            device = self._devices.get(plan[0].device) if plan else None
            self._rw_plans[key] = None if device is None else read_write_plan(device, self.read_blocks, plan)
        rw = self._rw_plans[key]
        return None if rw is None or rw.write.device in self._no_fc23 else rw

    def write_read(self, outputs: Mapping[str, float], skip: Iterable[str] = ()) -> tuple[list[str], ReadResult | None]:
        """Write the outputs and read every input after the write, in one FC 23 transaction when the plan allows
        (lockstep: the read is the plant after the step the write carries, i.e. the next scan's inputs). Returns
        the write's failures and that read; None: no read was made (no FC 23 plan, or it failed), so the next scan
        reads as usual. A device that answers ILLEGAL_FUNCTION is not asked again (logged once) and the write goes
        out as ``write`` sends it."""
        plan = self.read_write_plan(outputs)
        if plan is None:
            return self.write(outputs, skip), None
        w, r = plan.write, plan.read
        if w.device in set(skip):
            return [f"{w.device}/{w.table}/{w.start}+{w.count}: {Quality.COMM_ERROR.value}"], None
        ((_, regs),) = write_blocks(self.tags, outputs, [w])
        got = self.links[w.device].write_read(w.start, regs, plan.read_at, r.count)
        if got is None:
            self.log.warning("read_write_multiple_unsupported", device=w.device, fallback="separate read and write")
            self._no_fc23.add(w.device)
            return self.write(outputs, skip), None
        if isinstance(got, Quality):
            return [f"{w.device}/read_write/{w.start}+{w.count},{plan.read_at}+{r.count}: {got.value}"], None
        values = decode_block(r, got)
        self.stale.apply(values)
        return [], ReadResult(values, True)

    def write(self, outputs: Mapping[str, float], skip: Iterable[str] = ()) -> list[str]:
        """Write output values (engineering units); returns the failures (empty when all went through).

        ``skip``: devices not to ask (``ReadResult.lost`` of this scan's read); their blocks fail as COMM_ERROR.
        """
        failures = []
        lost = set(skip)
        plan = self._write_plan(tuple(outputs))
        for block, regs in write_blocks(self.tags, outputs, plan):
            q = Quality.COMM_ERROR if block.device in lost else self.links[block.device].write(block.start, regs)
            if q is not Quality.GOOD:
                failures.append(f"{block.device}/{block.table}/{block.start}+{block.count}: {q.value}")
                if q is not Quality.EXCEPTION:
                    lost.add(block.device)
        return failures

    def read_tag(self, name: str) -> float:
        """One-off read of a single tag (start-up checks); NaN on failure."""
        tag = self.tags[name]
        block = coalesce([tag])[0]
        regs = self.links[tag.device].read(block.table, block.start, block.count)
        if isinstance(regs, Quality):
            return math.nan
        return decode_block(block, regs)[tag.name].value


__all__ = ["BAD_COMM", "DeviceLink", "ReadResult", "TagIO"]
