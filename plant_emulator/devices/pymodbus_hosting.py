"""The emulator's device hosted on pymodbus's own server, through its public API only
(``pymodbus.server.ModbusTcpServer`` + ``pymodbus.simulator.SimDevice``): kept to compare against our server
(``plant-emulator serve --modbus-server pymodbus``, ``make bench``, tests/test_pipelining.py), not to serve.
pymodbus 3.16.3 answers a burst of requests in order but a bad frame's exception ahead of the frames before it,
and costs more per request (docs/architecture.md, "The Modbus server").
"""

from __future__ import annotations

from typing import Any

from pymodbus.constants import ExcCodes
from pymodbus.pdu import ExceptionResponse, ModbusPDU
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from phplc.io.modbus_server import SUPPORTED, RegisterDevice, Request


class _Trace:
    """Counts the exception responses pymodbus produces itself (unmapped address, malformed request, other unit
    id) in the device's refusals, skipping the one the device's callback just refused (counted by the device)."""

    def __init__(self, device: RegisterDevice) -> None:
        self.device = device
        self.by_device = False

    def pdu(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU:
        refusals = self.device.refusals
        if sending and isinstance(pdu, ExceptionResponse) and refusals is not None:
            if self.by_device:
                self.by_device = False
            else:
                fc = pdu.function_code & 0x7F
                code = ExcCodes(pdu.exception_code)
                refusals.refuse(code, f"function code {fc}: refused by the server ({code.name}: by pymodbus)")
        return pdu


def sim_device(device: RegisterDevice, trace: _Trace | None = None) -> SimDevice:
    """A pymodbus device of the same blocks, answered by the same callback. Coils and discrete inputs are one
    dummy bit each (pymodbus needs every table) that the wrapper refuses like every unsupported function; a table
    without blocks is one invalid register, so every request to it is refused by pymodbus."""

    def blocks(spans: tuple[tuple[int, int], ...]) -> list[SimData]:
        out = [SimData(address=a, count=n, values=0, datatype=DataType.REGISTERS) for a, n in spans]
        return out or [SimData(address=0, count=1, datatype=DataType.INVALID)]

    def refused(code: ExcCodes, reason: str) -> ExcCodes:
        if device.refusals is not None:
            device.refusals.refuse(code, reason)
        if trace is not None:
            trace.by_device = True
        return code

    async def action(
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if function_code not in SUPPORTED:
            return refused(
                ExcCodes.ILLEGAL_FUNCTION, f"function code {function_code}: refused by the server (not supported)"
            )
        values: Any = set_values  # registers only: the bit tables never get here
        code = device.answer(Request(function_code, start_address, address, count, registers, values))
        if code is not None and trace is not None:
            trace.by_device = True
        return code

    bits = [SimData(address=0, count=1, values=False, datatype=DataType.BITS)]
    return SimDevice(
        id=device.unit_id, simdata=(bits, list(bits), blocks(device.holding), blocks(device.inputs)), action=action
    )


class PymodbusServer:
    """``ModbusServer``'s interface (start, stop, bound_port) on pymodbus's ``ModbusTcpServer``."""

    def __init__(self, device: RegisterDevice, host: str = "127.0.0.1", port: int = 0) -> None:
        self.device = device
        self.host = host
        self.port = port
        self._trace = _Trace(device)
        self._server: ModbusTcpServer | None = None

    @property
    def bound_port(self) -> int:
        transport: Any = None if self._server is None else self._server.transport
        if transport is None:
            raise RuntimeError("server not started")
        return int(transport.sockets[0].getsockname()[1])

    async def start(self) -> None:
        on_connect = self.device.on_connect
        self._server = ModbusTcpServer(
            context=[sim_device(self.device, self._trace)],
            address=(self.host, self.port),
            trace_pdu=self._trace.pdu,
            trace_connect=on_connect,
        )
        await self._server.serve_forever(background=True)
        self.port = self.bound_port

    async def stop(self) -> None:
        if self._server is not None:
            await self._server.shutdown()  # type: ignore[no-untyped-call]
            self._server = None
