"""The operator interface: a Modbus TCP server for an HMI, kept off the scan's critical path.

The server runs on its own asyncio loop in its own thread. The scan's only part is a listener that keeps a reference
to the latest /scan record (which nobody mutates once published, see ``Recorder``) and writes two floats into a
ring of recent timings; the server encodes registers from that record when a read arrives. A write is validated
as a whole (a partial float, an unmapped address, a value out of range: refused with a Modbus exception, nothing of
it takes effect, logged) and then only posted to ``engine.inbox``, which the next scan takes; an accepted write is
also an ``operator_write`` event (MCAP /events and the log). Nothing here ever waits for the scan, and the scan
never waits for a client.

Holding registers: the setpoint, the mode request and the two manual valve outputs; they read back what is in
force (the setpoint target, the mode, the valve outputs). Mode requests: 1 AUTO, 2 MANUAL, 3 failsafe reset. The
safety block decides when a request takes effect: from FAILSAFE it only chooses the mode to return to, and the
return itself happens after ``safety.recover_scans`` good scans; "reset" is the request to return to AUTO, and is
legal only in FAILSAFE. Manual valve values are accepted in MANUAL only (or in the same write that requests MANUAL
from AUTO), else refused with ILLEGAL_VALUE. Setpoints outside ``setpoint.min``–``max`` are refused; the rate limit
is the setpoint block's.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, TypeVar

import structlog
from pymodbus.constants import ExcCodes

from ..config import Config
from ..control.safety import Mode
from ..engine.timing import p99
from ..io.modbus_server import ModbusServer, Refusals, RegisterDevice, Request, WriteRejected
from ..io.server_thread import ServerThread

if TYPE_CHECKING:
    from ..engine.scan import ScanEngine

T = TypeVar("T")
TableName = Literal["input", "holding"]
RegType = Literal["float32", "uint16", "uint32"]

#: Status enum of the ``mode`` register; the mode request uses 1 and 2 alike, and 3 for the failsafe reset.
MODE_CODES = {Mode.AUTO: 1, Mode.MANUAL: 2, Mode.FAILSAFE: 3}
REQUEST_AUTO, REQUEST_MANUAL, REQUEST_RESET = 1, 2, 3
#: Bit k of the ``alarms`` register is ``ALARM_BITS[k]``; bit 15 is any alarm not in this list.
ALARM_BITS = (
    "failsafe",
    "comm_loss",
    "bad_ph",
    "bad_acid_flow",
    "bad_base_flow",
    "ph_high",
    "ph_low",
    "acid_valve_discrepancy",
    "base_valve_discrepancy",
    "recording_failed",
    "oscillation",  # the limit-cycle detector ([oscillation] on)
)
ALARM_OTHER_BIT = 15
#: Bits of the ``status`` register.
STATUS_COMM_OK, STATUS_WRITE_OK, STATUS_OVERRIDDEN = 1 << 0, 1 << 1, 1 << 2
#: Scans in the timing window of the p99 registers.
TIMING_WINDOW = 1000
_WRITE_FCS = (6, 16)
_FORMATS = {"float32": ">f", "uint16": ">H", "uint32": ">I"}


@dataclass(frozen=True, slots=True)
class Register:
    """One value of the operator interface. 32-bit values: high word first (big-endian word order)."""

    name: str
    table: TableName
    address: int
    type: RegType
    units: str
    description: str
    scale: float = 1.0  # engineering = raw × scale (integer types)
    wraps: bool = False  # integer types: modulo the raw range (a counter) instead of saturating

    @property
    def count(self) -> int:
        return 1 if self.type == "uint16" else 2

    @property
    def access(self) -> str:
        return "rw" if self.table == "holding" else "r"

    def encode(self, value: float) -> list[int]:
        if self.type == "float32":
            v = min(max(value, -3.4e38), 3.4e38) if math.isfinite(value) else value  # NaN, ±inf exist in float32
            data = struct.pack(">f", v)
        else:
            hi = 0xFFFF if self.type == "uint16" else 0xFFFFFFFF
            raw = 0 if not math.isfinite(value) else round(value / self.scale)
            data = struct.pack(_FORMATS[self.type], raw % (hi + 1) if self.wraps else min(max(raw, 0), hi))
        return [int.from_bytes(data[i : i + 2], "big") for i in range(0, len(data), 2)]

    def decode(self, registers: Sequence[int]) -> float:
        data = b"".join(int(r).to_bytes(2, "big") for r in registers)
        value: float = struct.unpack(_FORMATS[self.type], data)[0]
        return value if self.type == "float32" else value * self.scale

    def as_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "table": self.table,
            "address": self.address,
            "count": self.count,
            "type": self.type,
            "scale": self.scale,
            "units": self.units,
            "access": self.access,
            "description": self.description,
        }


def register_map(cfg: Config | None = None) -> tuple[Register, ...]:
    """The map; flow units come from the bound flow tags when a config is given."""
    flow = "L/min"
    if cfg is not None:
        flow = cfg.tag(cfg.bindings.acid_flow).units or flow
    sp = cfg.setpoint if cfg is not None else None
    limits = f" (accepted {sp.min}–{sp.max})" if sp is not None else " (accepted within setpoint.min–max)"

    def i(
        name: str, address: int, type_: RegType, units: str, description: str, scale: float = 1.0, wraps: bool = False
    ) -> Register:
        return Register(name, "input", address, type_, units, description, scale, wraps)

    def h(name: str, address: int, type_: RegType, units: str, description: str) -> Register:
        return Register(name, "holding", address, type_, units, description)

    return (
        i("ph", 0, "float32", "pH", "measured pH as the program saw it (NaN: bad quality)"),
        i("setpoint", 2, "float32", "pH", "setpoint used this scan (after the rate limit)"),
        i("setpoint_target", 4, "float32", "pH", "setpoint target: program or operator, clamped"),
        i("acid_valve", 6, "float32", "%", "CV200 output written this scan"),
        i("base_valve", 8, "float32", "%", "CV210 output written this scan"),
        i("acid_flow", 10, "float32", flow, "FT200 acid flow (NaN: bad quality)"),
        i("base_flow", 12, "float32", flow, "FT210 base flow (NaN: bad quality)"),
        i("acid_flow_sp", 14, "float32", flow, "acid flow loop setpoint (NaN: no flow loop)"),
        i("base_flow_sp", 16, "float32", flow, "base flow loop setpoint (NaN: no flow loop)"),
        i("latency_p99", 18, "float32", "ms", f"scan wake-up latency, p99 over the last {TIMING_WINDOW} scans"),
        i("exec_p99", 20, "float32", "ms", f"scan execution time, p99 over the last {TIMING_WINDOW} scans"),
        i("plant_time", 22, "uint32", "s", "scan time since start (plant time in lockstep)", 0.1),
        i("scan_number", 24, "uint32", "1", "number of the last scan, from 0 (wraps at 2^32)", wraps=True),
        i("overruns", 26, "uint32", "1", "scans that started a period or more late"),
        i("mode", 28, "uint16", "enum", "1 AUTO, 2 MANUAL, 3 FAILSAFE"),
        i("alarms", 29, "uint16", "bits", "bit k: " + ", ".join(ALARM_BITS) + "; bit 15: other"),
        i("status", 30, "uint16", "bits", "bit0 every device answered, bit1 outputs written, bit2 outputs overridden"),
        h("setpoint", 0, "float32", "pH", "operator setpoint" + limits + "; reads the setpoint target"),
        h("acid_valve_manual", 2, "float32", "%", "CV200 in MANUAL (0–100; MANUAL only); reads the output"),
        h("base_valve_manual", 4, "float32", "%", "CV210 in MANUAL (0–100; MANUAL only); reads the output"),
        h("mode_request", 6, "uint16", "enum", "1 AUTO, 2 MANUAL, 3 failsafe reset (FAILSAFE only); reads the mode"),
    )


def register_map_json(cfg: Config | None = None) -> dict[str, Any]:
    """What ``phplc registers --json`` prints."""
    op = cfg.operator if cfg is not None else None
    return {
        "unit_id": op.unit_id if op is not None else 1,
        "word_order": "big",
        "registers": [r.as_json() for r in register_map(cfg)],
    }


def _f(v: Any) -> float:
    return math.nan if v is None else float(v)


def _bits(rec: Mapping[str, Any]) -> tuple[int, int]:
    alarms = 0
    for name in rec["alarms"]:
        alarms |= 1 << (ALARM_BITS.index(name) if name in ALARM_BITS else ALARM_OTHER_BIT)
    status = STATUS_COMM_OK if rec["x"]["comm_ok"] else 0
    status |= STATUS_WRITE_OK if rec["write_ok"] else 0
    status |= STATUS_OVERRIDDEN if rec["overridden"] else 0
    return alarms, status


def input_values(rec: Mapping[str, Any], latency_p99: float, exec_p99: float) -> dict[str, float]:
    """The input registers' values from one /scan record."""
    x = rec["x"]
    alarms, status = _bits(rec)
    return {
        "ph": _f(x["ph"]),
        "setpoint": float(rec["sp"]),
        "setpoint_target": float(rec["sp_target"]),
        "acid_valve": float(rec["acid_valve"]),
        "base_valve": float(rec["base_valve"]),
        "acid_flow": _f(x["acid_flow"]),
        "base_flow": _f(x["base_flow"]),
        "acid_flow_sp": _f(rec["acid_sp"]),
        "base_flow_sp": _f(rec["base_sp"]),
        "latency_p99": latency_p99,
        "exec_p99": exec_p99,
        "plant_time": float(rec["t"]),
        "scan_number": float(rec["scan"]),
        "overruns": float(rec["overruns"]),
        "mode": float(MODE_CODES[Mode(rec["mode"])]),
        "alarms": float(alarms),
        "status": float(status),
    }


def holding_values(rec: Mapping[str, Any]) -> dict[str, float]:
    """What the holding registers read back: the values in force."""
    return {
        "setpoint": float(rec["sp_target"]),
        "acid_valve_manual": float(rec["acid_valve"]),
        "base_valve_manual": float(rec["base_valve"]),
        "mode_request": float(MODE_CODES[Mode(rec["mode"])]),
    }


class RequestRefused(Exception):
    """An operator request that must not take effect. ``state``: refused in this mode (a manual output outside
    MANUAL, a reset outside FAILSAFE), else a value out of its range."""

    def __init__(self, reason: str, *, state: bool = False) -> None:
        super().__init__(reason)
        self.reason = reason
        self.state = state


def check_request(cfg: Config, new: Mapping[str, float], mode: Mode) -> None:
    """The validation of one operator request, whichever interface it came from (Modbus, OPC UA): ``new`` maps
    holding-register names (setpoint, mode_request, acid_valve_manual, base_valve_manual) to values; ``mode`` is
    the mode in force. Raises ``RequestRefused``."""
    sp = cfg.setpoint
    if "setpoint" in new:
        v = new["setpoint"]
        if not (math.isfinite(v) and sp.min <= v <= sp.max):
            raise RequestRefused(f"setpoint {v} outside {sp.min}–{sp.max} pH")
    request = new.get("mode_request")
    if request is not None:
        if request not in (REQUEST_AUTO, REQUEST_MANUAL, REQUEST_RESET):
            raise RequestRefused(f"mode_request {request:g}: 1 auto, 2 manual, 3 reset")
        if request == REQUEST_RESET and mode is not Mode.FAILSAFE:
            raise RequestRefused(f"failsafe reset requested in {mode.value}", state=True)
    manual_after = mode is Mode.MANUAL or (request == REQUEST_MANUAL and mode is Mode.AUTO)
    for name in ("acid_valve_manual", "base_valve_manual"):
        if name in new:
            v = new[name]
            if not manual_after:
                raise RequestRefused(f"{name}: manual outputs only in MANUAL, not {mode}", state=True)
            if not (math.isfinite(v) and 0.0 <= v <= 100.0):
                raise RequestRefused(f"{name} {v} outside 0–100 %")


#: The mode request codes by name, as the event and the live view's ``mode`` parameter spell them.
REQUEST_NAMES = {REQUEST_AUTO: "auto", REQUEST_MANUAL: "manual", REQUEST_RESET: "reset"}


def post_request(engine: ScanEngine, new: Mapping[str, float], rec: Mapping[str, Any], **context: Any) -> None:
    """Post an accepted request to the scan's inbox and record it as an ``operator_write`` event (``context``:
    who sent it, e.g. ``via="opcua", user=NAME``)."""
    request = new.get("mode_request")
    mode = None if request is None else Mode.MANUAL if request == REQUEST_MANUAL else Mode.AUTO
    manual = {line: new[f"{line}_manual"] for line in ("acid_valve", "base_valve") if f"{line}_manual" in new}
    engine.inbox.post(setpoint=new.get("setpoint"), mode=mode, **manual)
    fields: dict[str, Any] = {k: v for k, v in new.items() if k != "mode_request"}
    if request is not None:
        fields["mode_request"] = REQUEST_NAMES[int(request)]
    engine.event(float(rec["t"]), "operator_write", mode=rec["mode"], **fields, **context)


@dataclass
class OperatorCounters:
    reads: int = 0
    writes: int = 0
    rejected: int = 0
    connections: int = 0
    last_rejection: str = ""
    rejections: list[str] = field(default_factory=list)  # the first 1000 reasons, for tests and diagnosis


class OperatorInterface:
    """The Modbus TCP server of one controller. ``publish`` is the scan listener; ``start``/``stop`` host it."""

    def __init__(self, cfg: Config, engine: ScanEngine) -> None:
        self.cfg = cfg
        self.engine = engine
        self.host = cfg.operator.host
        self.port = cfg.operator.port
        self.unit_id = cfg.operator.unit_id
        self.registers = register_map(cfg)
        self._input = [r for r in self.registers if r.table == "input"]
        self._holding = [r for r in self.registers if r.table == "holding"]
        self._holding_owner = {a: r for r in self._holding for a in range(r.address, r.address + r.count)}
        self.counters = OperatorCounters()
        self.log = structlog.get_logger("phplc.operator").bind(plant=cfg.plant.name)
        self.refusals = Refusals(self.counters, self.log, "operator_request_rejected")
        # Written by the scan thread only; read (copied) by the server thread.
        self._rec: dict[str, Any] | None = None
        self._lat = [math.nan] * TIMING_WINDOW
        self._exe = [math.nan] * TIMING_WINDOW
        self._n = 0
        self._p99_cache: tuple[int, float, float] = (-1, math.nan, math.nan)
        self._server: ModbusServer | None = None
        self._host = ServerThread("operator", self._serve, self._shutdown)

    # -- the scan's part: O(1), no locks, no I/O -------------------------------------------------------------------
    def publish(self, rec: dict[str, Any]) -> None:
        k = self._n % TIMING_WINDOW
        self._lat[k] = rec["lat_ms"]
        self._exe[k] = rec["exec_ms"]
        self._n += 1
        self._rec = rec

    # -- status, in the server thread ------------------------------------------------------------------------------
    def timing_p99(self) -> tuple[float, float]:
        """p99 of latency and execution time (ms) over the last ``TIMING_WINDOW`` scans; cached per scan."""
        n = self._n
        cached_n, lat, exe = self._p99_cache
        if cached_n == n:
            return lat, exe
        # List copies are atomic: no lock is shared with the scan. Slots not yet written hold NaN and are skipped.
        lat, exe = p99(self._lat[:]), p99(self._exe[:])
        self._p99_cache = (n, lat, exe)
        return lat, exe

    def input_image(self, rec: Mapping[str, Any]) -> list[int]:
        return _image(self._input, input_values(rec, *self.timing_p99()))

    def holding_image(self, rec: Mapping[str, Any]) -> list[int]:
        return _image(self._holding, holding_values(rec))

    # -- writes ----------------------------------------------------------------------------------------------------
    def decide(self, address: int, values: Sequence[int], rec: Mapping[str, Any]) -> dict[str, float]:
        """Validate one write as a whole; returns {register name: value} or raises ``WriteRejected``."""
        end = address + len(values)
        touched: list[Register] = []
        for a in range(address, end):
            reg = self._holding_owner.get(a)
            if reg is None:
                raise WriteRejected(ExcCodes.ILLEGAL_ADDRESS, f"holding register {a} is not mapped")
            if reg.address < address or reg.address + reg.count > end:
                raise WriteRejected(ExcCodes.ILLEGAL_ADDRESS, f"write {address}..{end - 1} splits {reg.name}")
            if not touched or touched[-1] is not reg:
                touched.append(reg)
        new = {r.name: r.decode(values[r.address - address : r.address - address + r.count]) for r in touched}
        try:
            check_request(self.cfg, new, Mode(rec["mode"]))
        except RequestRefused as exc:
            raise WriteRejected(ExcCodes.ILLEGAL_VALUE, exc.reason) from None
        return new

    def apply(self, new: Mapping[str, float], rec: Mapping[str, Any]) -> None:
        """Post an accepted write to the scan's inbox and record it."""
        post_request(self.engine, new, rec)

    # -- Modbus device --------------------------------------------------------------------------------------------
    def register_device(self) -> RegisterDevice:
        return RegisterDevice.of(
            self.unit_id,
            [(r.address, r.count) for r in self._holding],
            [(r.address, r.count) for r in self._input],
            self._action,
            self.refusals,
            self._trace_connect,
        )

    def _action(self, request: Request) -> ExcCodes | None:
        function_code, _, address, _, registers, set_values = request
        if function_code not in (3, 4, *_WRITE_FCS):
            return self._reject(ExcCodes.ILLEGAL_FUNCTION, f"function code {function_code} not supported")
        rec = self._rec
        if rec is None:
            return self._reject(ExcCodes.DEVICE_BUSY, "no scan yet")
        if set_values is None:
            self.counters.reads += 1
            image = self.input_image(rec) if function_code == 4 else self.holding_image(rec)
            registers[: len(image)] = image
            return None
        try:
            new = self.decide(address, [int(v) for v in set_values], rec)
        except WriteRejected as exc:
            return self._reject(exc.code, exc.reason)
        self.apply(new, rec)
        self.counters.writes += 1
        return None

    def _reject(self, code: ExcCodes, reason: str) -> ExcCodes:
        return self.refusals.refuse(code, reason)

    def _trace_connect(self, connected: bool) -> None:
        if connected:
            self.counters.connections += 1
        self.log.info("operator_client_connected" if connected else "operator_client_disconnected")

    # -- hosting ---------------------------------------------------------------------------------------------------
    @property
    def bound_port(self) -> int:
        if self._server is None:
            raise RuntimeError("operator interface not started")
        return self._server.bound_port

    def start(self, timeout_s: float = 10.0) -> int:
        """Serve in a background thread; returns the bound port. Re-raises a bind failure (e.g. port in use)."""
        self._host.start(timeout_s)
        return self.port

    async def _serve(self) -> None:
        self._server = ModbusServer(self.register_device(), self.host, self.port)
        await self._server.start()
        self.port = self.bound_port

    async def _shutdown(self) -> None:
        if self._server is not None:
            await self._server.stop()
            self._server = None

    def call(self, fn: Callable[[], T], timeout_s: float = 10.0) -> T:
        """Run ``fn`` on the server's loop (diagnostics; tests use it to stall the server)."""
        return self._host.call(fn, timeout_s)

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._host.stop(timeout_s):
            self.log.info("operator_stopped", reads=self.counters.reads, writes=self.counters.writes)


def _image(regs: list[Register], values: Mapping[str, float]) -> list[int]:
    end = max(r.address + r.count for r in regs)
    image = [0] * end
    for r in regs:
        image[r.address : r.address + r.count] = r.encode(values[r.name])
    return image
