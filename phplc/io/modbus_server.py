"""Our Modbus TCP server (asyncio + struct): the emulator, the operator interface and the log playback serve
through it. pymodbus's server is kept only for comparison (the emulator's ``devices/pymodbus_hosting.py``); we do
not build on its internals, which change in patch releases (3.16.3 broke a subclass of its request handler).

A device is holding and input register blocks, answered by one synchronous callback (``RegisterDevice``). The
server answers every request of a connection in arrival order — several in one TCP segment, one split across
segments, a malformed one among good ones (its exception in its place) — because each complete frame is decoded
and answered, callback included, before the next is looked at. The server counts and logs its own refusals
(unmapped address, unsupported function, bad quantity, other unit id) in the device's ``Refusals``; the device
counts the ones its callback returns.
"""

from __future__ import annotations

import asyncio
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import structlog
from pymodbus.constants import ExcCodes

#: Unparsed bytes a connection may hold (reading pauses well before: one read is at most 256 KiB).
MAX_BUFFER = 1 << 20
#: Requests answered per pass over a connection's buffer; a longer burst is finished on later loop iterations
#: with reading paused, so one client cannot hold the loop (or other connections) for a whole burst.
MAX_BATCH = 256
#: Response bytes queued unsent (a client that does not read): above it the connection is not read.
MAX_WRITE_BUFFER = 1 << 16
#: Register counts of the Modbus specification (V1.1b3 §6).
MAX_READ = 125
MAX_WRITE = 123
MAX_RW_WRITE = 121
SUPPORTED = (3, 4, 6, 16, 23)

_MBAP = struct.Struct(">HHHB")  # transaction id, protocol id, length (unit id + PDU), unit id
_ADDR_QTY = struct.Struct(">HH")
_WRITE_MULTI = struct.Struct(">HHB")
_READ_WRITE = struct.Struct(">HHHHB")
_EXCEPTION = struct.Struct(">HHHBBB")


class Request(NamedTuple):
    """One request as the device callback sees it, before the server reads or stores the block."""

    function_code: int
    start_address: int  # of the table: ``registers[0]`` is this address
    address: int
    quantity: int  # registers requested
    registers: list[int]  # the table's registers; a read fills them in
    set_values: list[int] | None  # what a write writes (the callback may change them); None: a read


class RefusalCounters(Protocol):
    rejected: int
    last_rejection: str
    rejections: list[str]  # the first ``Refusals.KEEP`` reasons, for tests and diagnosis


class Refusals:
    """Every refused request counted and logged exactly once: the device refuses through ``refuse`` (its
    callback's return value), the server through the same method for what it refuses itself."""

    KEEP = 1000

    def __init__(self, counters: RefusalCounters, log: Any, event: str) -> None:
        self.counters = counters
        self.log = log
        self.event = event  # the log event of a refusal

    def refuse(self, code: ExcCodes, reason: str) -> ExcCodes:
        c = self.counters
        c.rejected += 1
        c.last_rejection = reason
        if len(c.rejections) < self.KEEP:
            c.rejections.append(reason)
        self.log.warning(self.event, reason=reason, modbus_exception=code.name)
        return code


class WriteRejected(Exception):
    """A holding-register write that must be answered with a Modbus exception."""

    def __init__(self, code: ExcCodes, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


Answer = Callable[[Request], ExcCodes | None]


@dataclass(frozen=True)
class RegisterDevice:
    """What a server serves: one unit id, its holding and input blocks as (address, count), the callback that
    answers each request, where refusals are counted (None: not counted) and who hears of connections."""

    unit_id: int
    holding: tuple[tuple[int, int], ...]
    inputs: tuple[tuple[int, int], ...]
    answer: Answer
    refusals: Refusals | None = None
    on_connect: Callable[[bool], None] | None = None

    @classmethod
    def of(
        cls,
        unit_id: int,
        holding: Iterable[tuple[int, int]],
        inputs: Iterable[tuple[int, int]],
        answer: Answer,
        refusals: Refusals | None = None,
        on_connect: Callable[[bool], None] | None = None,
    ) -> RegisterDevice:
        return cls(unit_id, tuple(holding), tuple(inputs), answer, refusals, on_connect)


class Table:
    """One register table: a list from its lowest block address to its highest block end, as pymodbus's
    simulator lays it out, and which of those addresses a block maps (the gaps are refused)."""

    def __init__(self, blocks: Iterable[tuple[int, int]]) -> None:
        spans = [(a, n) for a, n in blocks if n > 0]
        self.start = min((a for a, _ in spans), default=0)
        end = max((a + n for a, n in spans), default=0)
        self.registers = [0] * (end - self.start)
        mapped = [False] * (end - self.start)
        for a, n in spans:
            mapped[a - self.start : a - self.start + n] = [True] * n
        # unmapped[k]: unmapped addresses below start + k, so a range check is two lookups
        self._unmapped = [0]
        for m in mapped:
            self._unmapped.append(self._unmapped[-1] + (not m))

    def covers(self, address: int, quantity: int) -> bool:
        lo, hi = address - self.start, address - self.start + quantity
        return lo >= 0 and hi <= len(self.registers) and self._unmapped[hi] == self._unmapped[lo]


class _Refused(Exception):
    """A request the server refuses itself (not the device)."""

    def __init__(self, code: ExcCodes, detail: str) -> None:
        super().__init__(detail)
        self.code = code
        self.detail = detail


class ModbusServer:
    """A Modbus TCP server of one ``RegisterDevice``: FC 3, 4, 6, 16 and 23; every other function is refused
    with ILLEGAL_FUNCTION. ``start`` binds (port 0: the OS picks, see ``bound_port``), ``stop`` closes it and
    every connection."""

    def __init__(self, device: RegisterDevice, host: str = "127.0.0.1", port: int = 0) -> None:
        self.device = device
        self.host = host
        self.port = port
        self.holding = Table(device.holding)
        self.inputs = Table(device.inputs)
        self.log = structlog.get_logger("phplc.modbus_server")
        self._server: asyncio.Server | None = None
        self._connections: set[_Connection] = set()

    @property
    def bound_port(self) -> int:
        """The TCP port actually bound (with port 0, the one the OS picked)."""
        if self._server is None:
            raise RuntimeError("server not started")
        return int(self._server.sockets[0].getsockname()[1])

    async def start(self) -> None:
        """Bind and listen; raises OSError if the address cannot be bound."""
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(lambda: _Connection(self), self.host, self.port)
        self.port = self.bound_port

    async def stop(self) -> None:
        if self._server is None:
            return
        self._server.close()
        for conn in list(self._connections):
            conn.close()
        await self._server.wait_closed()
        self._server = None

    # -- one request -----------------------------------------------------------------------------------------------
    def answer(self, tid: int, unit: int, pdu: bytes) -> bytes:
        """The response ADU to one request PDU (never raises: every failure is an exception response)."""
        fc = pdu[0]
        try:
            if unit != self.device.unit_id:  # as pymodbus did for an unknown id (no broadcast: 0 is unknown too)
                raise _Refused(ExcCodes.GATEWAY_NO_RESPONSE, f"unit id {unit} is not this device's")
            body = self._answer(fc, pdu)
        except _Refused as r:
            if self.device.refusals is not None:
                self.device.refusals.refuse(r.code, f"function code {fc}: refused by the server ({r.detail})")
            return _EXCEPTION.pack(tid, 0, 3, unit, fc | 0x80, r.code)
        except _DeviceRefused as r:  # counted by the device
            return _EXCEPTION.pack(tid, 0, 3, unit, fc | 0x80, r.code)
        except Exception as exc:  # a bug in the device callback must cost one request, not the server
            self.log.exception("modbus_device_failure", function_code=fc)
            if self.device.refusals is not None:
                self.device.refusals.refuse(ExcCodes.DEVICE_FAILURE, f"function code {fc}: device failure: {exc!r}")
            return _EXCEPTION.pack(tid, 0, 3, unit, fc | 0x80, ExcCodes.DEVICE_FAILURE)
        return _MBAP.pack(tid, 0, 1 + len(body), unit) + body

    def _answer(self, fc: int, pdu: bytes) -> bytes:
        """The response PDU; raises ``_Refused`` or ``_DeviceRefused``."""
        if fc == 3 or fc == 4:
            address, qty = _fixed(pdu)
            _check_quantity(qty, MAX_READ)
            table = self.holding if fc == 3 else self.inputs
            return _read_response(fc, self._read(fc, table, address, qty))
        if fc == 6:
            address, value = _fixed(pdu)
            self._write(6, address, [value])
            return pdu
        if fc == 16:
            if len(pdu) < 6:
                raise _Refused(ExcCodes.ILLEGAL_VALUE, f"{len(pdu)}-byte PDU")
            address, qty, nbytes = _WRITE_MULTI.unpack_from(pdu, 1)
            _check_quantity(qty, MAX_WRITE)
            values = _values(pdu, 6, qty, nbytes)
            self._write(16, address, values)
            return pdu[:5]
        if fc == 23:
            if len(pdu) < 10:
                raise _Refused(ExcCodes.ILLEGAL_VALUE, f"{len(pdu)}-byte PDU")
            r_address, r_qty, w_address, w_qty, nbytes = _READ_WRITE.unpack_from(pdu, 1)
            _check_quantity(r_qty, MAX_READ)
            _check_quantity(w_qty, MAX_RW_WRITE)
            values = _values(pdu, 10, w_qty, nbytes)
            self._covered(self.holding, r_address, r_qty)  # refuse before the write, not between write and read
            self._write(23, w_address, values)
            return _read_response(23, self._read(23, self.holding, r_address, r_qty))
        raise _Refused(ExcCodes.ILLEGAL_FUNCTION, "function not supported")

    @staticmethod
    def _covered(table: Table, address: int, qty: int) -> None:
        if not table.covers(address, qty):
            raise _Refused(ExcCodes.ILLEGAL_ADDRESS, f"registers {address}..{address + qty - 1} not mapped")

    def _read(self, fc: int, table: Table, address: int, qty: int) -> list[int]:
        self._covered(table, address, qty)
        code = self.device.answer(Request(fc, table.start, address, qty, table.registers, None))
        if code is not None:
            raise _DeviceRefused(code)
        off = address - table.start
        return table.registers[off : off + qty]

    def _write(self, fc: int, address: int, values: list[int]) -> None:
        table = self.holding
        self._covered(table, address, len(values))
        code = self.device.answer(Request(fc, table.start, address, len(values), table.registers, values))
        if code is not None:
            raise _DeviceRefused(code)
        off = address - table.start
        table.registers[off : off + len(values)] = values


class _DeviceRefused(Exception):
    def __init__(self, code: ExcCodes) -> None:
        super().__init__(code.name)
        self.code = code


def _fixed(pdu: bytes) -> tuple[int, int]:
    """The two 16-bit fields of a 5-byte request PDU (FC 3, 4, 6)."""
    if len(pdu) != 5:
        raise _Refused(ExcCodes.ILLEGAL_VALUE, f"{len(pdu)}-byte PDU, 5 expected")
    a, b = _ADDR_QTY.unpack_from(pdu, 1)
    return int(a), int(b)


def _check_quantity(qty: int, most: int) -> None:
    if not 1 <= qty <= most:
        raise _Refused(ExcCodes.ILLEGAL_VALUE, f"quantity {qty} outside 1..{most}")


def _values(pdu: bytes, at: int, qty: int, nbytes: int) -> list[int]:
    if nbytes != 2 * qty or len(pdu) != at + nbytes:
        raise _Refused(ExcCodes.ILLEGAL_VALUE, f"byte count {nbytes} for {qty} registers in a {len(pdu)}-byte PDU")
    return list(struct.unpack_from(f">{qty}H", pdu, at))


def _read_response(fc: int, registers: list[int]) -> bytes:
    return struct.pack(f">BB{len(registers)}H", fc, 2 * len(registers), *registers)


class _Connection(asyncio.Protocol):
    """One client: frames parsed from a buffer and answered in order, in bounded batches."""

    def __init__(self, server: ModbusServer) -> None:
        self.server = server
        self.transport: asyncio.Transport | None = None
        self._buf = bytearray()
        self._writing_paused = False
        self._reading_paused = False
        self._scheduled = False

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        transport.set_write_buffer_limits(high=MAX_WRITE_BUFFER)
        self.server._connections.add(self)
        if self.server.device.on_connect is not None:
            self.server.device.on_connect(True)

    def connection_lost(self, exc: Exception | None) -> None:
        self.server._connections.discard(self)
        self.transport = None
        self._buf.clear()
        if self.server.device.on_connect is not None:
            self.server.device.on_connect(False)

    def data_received(self, data: bytes) -> None:
        self._buf += data
        if len(self._buf) > MAX_BUFFER:
            self._lost("buffer overflow")
            return
        self._drain()

    def pause_writing(self) -> None:
        self._writing_paused = True
        self._pause_reading()

    def resume_writing(self) -> None:
        self._writing_paused = False
        self._drain()

    def close(self) -> None:
        if self.transport is not None:
            self.transport.abort()

    def _drain(self) -> None:
        """Answer the complete frames in the buffer, at most ``MAX_BATCH``, as one write."""
        self._scheduled = False
        transport = self.transport
        if transport is None or transport.is_closing():
            return
        buf, pos = self._buf, 0
        out: list[bytes] = []
        while not self._writing_paused and len(out) < MAX_BATCH and len(buf) - pos >= 8:
            tid, protocol, length, unit = _MBAP.unpack_from(buf, pos)
            if protocol != 0 or not 2 <= length <= 254:  # not Modbus TCP, or a length no frame has: framing lost
                if out:
                    transport.write(b"".join(out))
                self._lost(f"protocol id {protocol}, length {length}")
                return
            end = pos + 6 + length
            if end > len(buf):
                break  # the rest of this frame is still on its way
            out.append(self.server.answer(tid, unit, bytes(buf[pos + 7 : end])))
            pos = end
        del buf[:pos]
        if out:
            transport.write(b"".join(out))
        if self._writing_paused:
            return  # resume_writing drains the rest
        if len(out) == MAX_BATCH and len(buf) >= 8:  # more to answer: after other connections had their turn
            self._pause_reading()
            if not self._scheduled:
                self._scheduled = True
                asyncio.get_running_loop().call_soon(self._drain)
        elif self._reading_paused:
            self._reading_paused = False
            transport.resume_reading()

    def _pause_reading(self) -> None:
        if self.transport is not None and not self._reading_paused:
            self._reading_paused = True
            self.transport.pause_reading()

    def _lost(self, why: str) -> None:
        self.server.log.info("modbus_connection_dropped", reason=why)
        self.close()
