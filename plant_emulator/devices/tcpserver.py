"""pymodbus's Modbus TCP server, made to answer pipelined requests, and the one hosting of it in a thread: the
emulator, the operator interface and the log playback all serve through ``PipelinedTcpServer`` on a
``ServerThread``, and refuse a write with ``WriteRejected``.

pymodbus 3.16 answers only the first request of a TCP segment that holds several (the upstream class of bug
"server drops requests sent back to back"), for three reasons in its installed source:

- ``FramerBase.handleFrame`` (framer/base.py) returns after the first complete ADU, and
  ``ModbusProtocol.datagram_received`` (transport/transport.py) leaves the rest in ``recv_buffer`` without looking
  at it again until more bytes arrive;
- ``ServerRequestHandler`` (server/requesthandler.py) keeps one ``last_pdu`` and answers it from a task scheduled
  later, so a second parsed request would overwrite the first;
- ``ModbusProtocol.send`` clears ``recv_buffer`` on every response, discarding requests received but not yet
  parsed; and ``TransactionManager`` caps that buffer at one frame (264 bytes), dropping a longer burst whole.

``PipelinedTcpServer`` is ``ModbusTcpServer`` with a request handler that parses every complete ADU of the
buffer, queues them, and answers them one at a time in arrival order (so the device callbacks and the PDU trace
still see strict request/response pairs).
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections import deque
from collections.abc import Awaitable, Callable, Iterable
from typing import Any, NamedTuple, Protocol, TypeVar

from pymodbus.constants import ExcCodes
from pymodbus.exceptions import ModbusIOException
from pymodbus.pdu import ExceptionResponse, ModbusPDU
from pymodbus.server import ModbusTcpServer
from pymodbus.server.requesthandler import ServerRequestHandler
from pymodbus.simulator import DataType, SimData, SimDevice
from pymodbus.transaction import TransactionManager

#: Bytes a connection may hold unparsed (upstream: one frame); a burst beyond it is discarded, as upstream does.
MAX_BUFFER = 65536
#: Requests parsed but not yet answered, per connection: at this many the socket is not read until they are.
MAX_PENDING = 256
T = TypeVar("T")


class Request(NamedTuple):
    """One request as pymodbus's device callback sees it, before it reads or stores the block."""

    function_code: int
    start_address: int  # of the block: ``registers[0]`` is this address
    address: int
    quantity: int  # registers requested
    registers: list[int]  # the block's registers; a read fills them in
    set_values: list[int] | list[bool] | None  # what a write writes (None: a read)


def register_device(
    unit_id: int,
    holding: Iterable[tuple[int, int]],
    inputs: Iterable[tuple[int, int]],
    answer: Callable[[Request], ExcCodes | None],
) -> SimDevice:
    """A pymodbus device of holding and input register blocks, (address, count) each, answered by ``answer``.

    Coils and discrete inputs are one dummy bit each (pymodbus needs every table), for ``answer`` to refuse; a
    table without blocks is one invalid register, so every request to it is refused by pymodbus."""

    def blocks(spans: Iterable[tuple[int, int]]) -> list[SimData]:
        out = [SimData(address=a, count=n, values=0, datatype=DataType.REGISTERS) for a, n in spans]
        return out or [SimData(address=0, count=1, datatype=DataType.INVALID)]

    async def action(
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        return answer(Request(function_code, start_address, address, count, registers, set_values))

    bits = [SimData(address=0, count=1, values=False, datatype=DataType.BITS)]
    return SimDevice(id=unit_id, simdata=(bits, list(bits), blocks(holding), blocks(inputs)), action=action)


class RefusalCounters(Protocol):
    rejected: int
    last_rejection: str
    rejections: list[str]  # the first ``Refusals.KEEP`` reasons, for tests and diagnosis


class Refusals:
    """Every refused request counted and logged exactly once, whoever refused it.

    The device refuses through ``refuse`` (its callback's return value); pymodbus answers some requests with an
    exception on its own (unmapped address, unknown function), which ``trace_pdu`` (the server's PDU hook) counts,
    skipping the one response the device itself just refused."""

    KEEP = 1000

    def __init__(self, counters: RefusalCounters, log: Any, event: str, *, name_code: bool = False) -> None:
        self.counters = counters
        self.log = log
        self.event = event  # the log event of a refusal
        self.name_code = name_code  # pymodbus's own refusals name the exception code in their reason
        self._by_device = False

    def refuse(self, code: ExcCodes, reason: str) -> ExcCodes:
        self._count(code, reason)
        self._by_device = True
        return code

    def trace_pdu(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU:
        if sending and isinstance(pdu, ExceptionResponse):
            if self._by_device:
                self._by_device = False
            else:
                code = ExcCodes(pdu.exception_code)
                named = f" ({code.name})" if self.name_code else ""
                self._count(code, f"function code {pdu.function_code & 0x7F}: refused by the server{named}")
        return pdu

    def _count(self, code: ExcCodes, reason: str) -> None:
        c = self.counters
        c.rejected += 1
        c.last_rejection = reason
        if len(c.rejections) < self.KEEP:
            c.rejections.append(reason)
        self.log.warning(self.event, reason=reason, modbus_exception=code.name)


class WriteRejected(Exception):
    """A holding-register write that must be answered with a Modbus exception."""

    def __init__(self, code: ExcCodes, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


class _PipelinedHandler(ServerRequestHandler):
    """One client connection: every request of a segment answered, in order."""

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)  # type: ignore[no-untyped-call]
        self.max_buffer_size = MAX_BUFFER
        # (PDU, address, True if it is already the response: a frame that could not be decoded)
        self._pending: deque[tuple[ModbusPDU, Any, bool]] = deque()
        self._worker: asyncio.Task[None] | None = None

    def callback_data(self, data: bytes, addr: tuple[str, int] | None = None) -> int:
        """Queue every complete request in ``data``; returns the bytes used (a partial frame stays buffered)."""
        in_flight = self.last_pdu, self.last_addr  # the parse below resets them; the worker may be mid-request
        used = 0
        while used < len(data):  # bounded: each pass consumes at least one frame's bytes or stops
            try:
                n = TransactionManager.callback_data(self, data[used:], addr)
            except ModbusIOException as exc:  # as upstream: answer ILLEGAL_FUNCTION and drop the rest
                code = 0 if exc.fcode is None else exc.fcode
                response = ExceptionResponse(
                    code, ExcCodes.ILLEGAL_FUNCTION, device_id=exc.dev_id, transaction=exc.transaction_id
                )
                self._pending.append((response, addr, True))
                used = len(data)
                break
            if n == 0:
                break
            used += n
            if self.last_pdu is not None:
                self._pending.append((self.last_pdu, addr, False))
        self.last_pdu, self.last_addr = in_flight
        if self._pending and (self._worker is None or self._worker.done()):
            self._worker = self.loop.create_task(self._answer())
        if len(self._pending) >= MAX_PENDING and isinstance(self.transport, asyncio.ReadTransport):
            self.transport.pause_reading()
        return used

    async def _answer(self) -> None:
        while self._pending:
            pdu, addr, is_response = self._pending.popleft()
            if is_response:
                self.server_send(pdu, addr)  # type: ignore[no-untyped-call]
            else:
                self.last_pdu, self.last_addr = pdu, addr
                await self.handle_request()  # type: ignore[no-untyped-call]
                self.last_pdu = self.last_addr = None
            transport = self.transport
            if isinstance(transport, asyncio.ReadTransport) and not transport.is_reading():
                transport.resume_reading()  # below MAX_PENDING again: at most one request is out of the queue

    def send(self, data: bytes, addr: tuple[str, int] | None = None) -> None:
        """Send a response without clearing the receive buffer (upstream does: queued requests would be lost)."""
        kept = self.recv_buffer
        super().send(data, addr)
        self.recv_buffer = kept

    def callback_disconnected(self, exc: Exception | None) -> None:
        self._pending.clear()
        super().callback_disconnected(exc)


class PipelinedTcpServer(ModbusTcpServer):
    """``ModbusTcpServer`` whose connections answer pipelined requests (see the module docstring)."""

    def callback_new_connection(self) -> ServerRequestHandler:
        return _PipelinedHandler(self, self.trace_packet, self.trace_pdu, self.trace_connect)

    @property
    def bound_port(self) -> int:
        """The TCP port actually bound (with port 0, the one the OS picked)."""
        transport: Any = self.transport
        if transport is None:
            raise RuntimeError("server not started")
        return int(transport.sockets[0].getsockname()[1])


class ServerThread:
    """An asyncio server on its own event loop in a daemon thread.

    ``serve`` binds and starts serving (its failure, e.g. a port in use, is re-raised by ``start``); then ``run``
    runs until it returns or ``stop`` is called (without ``run``: until ``stop``), and ``shutdown`` always follows.
    The server's callbacks run on that loop only; other threads reach it through ``call``.
    """

    def __init__(
        self,
        name: str,
        serve: Callable[[], Awaitable[None]],
        shutdown: Callable[[], Awaitable[None]],
        run: Callable[[asyncio.Event], Awaitable[None]] | None = None,
    ) -> None:
        self.name = name
        self._serve = serve
        self._shutdown = shutdown
        self._run = run
        self.error: BaseException | None = None  # why serving failed or ended early
        self.finished = threading.Event()  # the loop has ended (stopped, ``run`` over, or failed)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()

    def start(self, timeout_s: float = 10.0) -> None:
        """Serve in the background; returns once ``serve`` has bound, re-raising its failure."""
        self._ready.clear()
        self.finished.clear()
        self.error = None
        self._thread = threading.Thread(target=self._main, name=self.name, daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError(f"{self.name} did not start")
        if self.error is not None:
            raise self.error

    def _main(self) -> None:
        try:
            asyncio.run(self._body())
        except BaseException as exc:  # surfaced through start() or .error
            self.error = exc
        finally:
            self._ready.set()
            self.finished.set()

    async def _body(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = stop = asyncio.Event()
        try:
            await self._serve()
        except BaseException as exc:  # re-raised by start()
            self.error = exc
            return
        self._ready.set()
        try:
            await (stop.wait() if self._run is None else self._run(stop))
        finally:
            await self._shutdown()

    def call(self, fn: Callable[[], T], timeout_s: float = 10.0) -> T:
        """Run ``fn`` on the server's loop (to inspect or change state without racing the server)."""
        assert self._loop is not None, "start() first"

        async def wrapper() -> T:
            return fn()

        return asyncio.run_coroutine_threadsafe(wrapper(), self._loop).result(timeout_s)

    def stop(self, timeout_s: float | None = 10.0, *, join: bool = True) -> bool:
        """Stop serving (thread-safe; ``join=False`` from a signal handler); True if it was running."""
        loop, stop, thread = self._loop, self._stop, self._thread
        if loop is None or stop is None or thread is None:
            return False
        with contextlib.suppress(RuntimeError):  # the loop already closed
            loop.call_soon_threadsafe(stop.set)
        if join:
            thread.join(timeout_s)
            self._loop = self._thread = None
        return True

    def join(self, timeout_s: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)
