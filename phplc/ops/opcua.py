"""The OPC UA server: the operator interface's content as an address space, on its own thread, off the scan's path.

One object per plant under Objects (docs/opcua.md lists every node): the bound tags as Part 8 ``AnalogItemType``
variables (EngineeringUnits, EURange from the tag's valid range, the tag's quality as the status code, the scan's
time as the source timestamp), the setpoint, mode and outputs, the alarms (a Boolean each, and an
``AlarmConditionType`` event on every raise and clear) and the controller's state and counters.

The scan's part is ``publish``: it keeps a reference to the latest /scan record (never mutated once published)
and counts it; nothing else, no system call, no lock. The server looks for a new record every quarter scan period
on its own loop and writes its nodes from it, so subscriptions see a data change per scan; a slow server skips
records (``updates`` < ``published``), it never queues them, and the scan never waits. (Waking the server from the
scan instead, with ``call_soon_threadsafe``, cost the scan 48 µs p50 and 1.9 ms p99 in bench/bench_opcua.py: the
woken thread takes the GIL in the middle of the scan.)

Writes (setpoint, mode, the manual outputs) go through asyncua's pre-write hook, as a whole request: the user's
role first (read-only: ``BadUserAccessDenied``), then each value's type (``BadTypeMismatch``), then the operator
interface's own validation (``check_request``: ``BadOutOfRange``, or ``BadInvalidState`` for a request this mode
does not allow); only then is the request posted to the scan's inbox and logged (``operator_write`` in /events,
with ``via = "opcua"`` and the user). A refused request changes nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from ..config import Config
from ..control.safety import Mode
from ..engine.timing import p99
from ..io.server_thread import ServerThread
from ..io.tags import Quality
from .opcua_security import TrustedClients, UserManager, ensure_server_certificate
from .operator import (
    ALARM_BITS,
    REQUEST_AUTO,
    REQUEST_MANUAL,
    REQUEST_RESET,
    TIMING_WINDOW,
    RequestRefused,
    check_request,
    post_request,
)

if TYPE_CHECKING:
    from ..engine.scan import ScanEngine

NAMESPACE = "urn:phplc:opcua"
#: UNECE Rec. 20 codes (OPC UA Part 8 §5.6.3) of the units phplc's configs use; others get UnitId −1.
UNECE = {"pH": "Q30", "L/min": "L2", "%": "P1", "mS/cm": "H61", "ml/s": "40", "ml/min": "41", "s": "SEC", "ms": "C26"}
UNITS_URI = "http://www.opcfoundation.org/UA/units/un/cefact"
#: The tag's quality (phplc/io/tags.py) as an OPC UA status code: a frozen value is the last usable one.
QUALITY_STATUS = {
    Quality.GOOD: "Good",
    Quality.STALE: "UncertainLastUsableValue",
    Quality.OUT_OF_RANGE: "BadOutOfRange",
    Quality.NOT_FINITE: "BadSensorFailure",
    Quality.COMM_ERROR: "BadCommunicationError",
    Quality.TIMEOUT: "BadTimeout",
    Quality.EXCEPTION: "BadDeviceFailure",
}
MODE_WRITES = {"auto": REQUEST_AUTO, "manual": REQUEST_MANUAL, "reset": REQUEST_RESET}
#: Alarm transitions the server may fall behind by before the oldest is dropped (counted in transitions_dropped).
ALARM_BACKLOG = 256
#: Alarm event severities (1–1000): what stops control highest.
SEVERITY = {"failsafe": 900, "comm_loss": 800, "recording_failed": 600, "ph_high": 500, "ph_low": 500}
_POLICY_TYPES = {
    "Basic256Sha256": "Basic256Sha256_SignAndEncrypt",
    "Aes128Sha256RsaOaep": "Aes128Sha256RsaOaep_SignAndEncrypt",
    "Aes256Sha256RsaPss": "Aes256Sha256RsaPss_SignAndEncrypt",
    "None": "NoSecurity",
}


class OpcUaMissing(OSError):
    """``[opcua] enabled`` without the optional dependency (an OSError: ``phplc run`` reports it and exits 2, as
    for a port it cannot bind)."""


def require_asyncua() -> None:
    try:
        import asyncua  # noqa: F401
    except ImportError as exc:
        raise OpcUaMissing("opcua.enabled needs the asyncua package: pip install 'phplc[opcua]'") from exc


@dataclass(frozen=True, slots=True)
class Point:
    """One variable: where it sits, its type, and how a /scan record gives its value and status code name."""

    folder: str
    name: str
    kind: str  # "analog" (Double, AnalogItemType), "double", "uint64", "bool", "string", "strings"
    read: Callable[[Mapping[str, Any]], tuple[Any, str]]
    description: str
    units: str = ""
    eu_range: tuple[float, float] | None = None
    write: str | None = None  # the holding-register name a write maps onto (check_request's vocabulary)


def _num(v: Any, bad: str = "BadNotConnected") -> tuple[float, str]:
    return (math.nan, bad) if v is None else (float(v), "Good")


def points(cfg: Config) -> list[Point]:
    """The address space below the plant object, in browse order."""
    out: list[Point] = []
    for role, tag_name in cfg.bindings.inputs().items():
        tag = cfg.tag(tag_name)
        lo = tag.valid_min if tag.valid_min is not None else -math.inf
        hi = tag.valid_max if tag.valid_max is not None else math.inf

        def read_tag(rec: Mapping[str, Any], role: str = role) -> tuple[float, str]:
            t = rec["tags"].get(role)
            if t is None:
                return math.nan, "BadWaitingForInitialData"
            v = t["v"]
            return (math.nan if v is None else float(v)), QUALITY_STATUS[Quality(t["q"])]

        out.append(
            Point(
                "Tags",
                role,
                "analog",
                read_tag,
                f"{role}: tag {tag.name} ({tag.device} {tag.table} {tag.address}), the value the scan read",
                tag.units,
                (lo, hi),
            )
        )
    sp, flow = cfg.setpoint, cfg.tag(cfg.bindings.acid_flow).units
    out += [
        Point("Control", "setpoint", "analog", lambda r: (float(r["sp_target"]), "Good"),
              f"setpoint target, pH; write to set it (accepted {sp.min}–{sp.max})", "pH", (sp.min, sp.max),
              "setpoint"),
        Point("Control", "setpoint_ramped", "analog", lambda r: (float(r["sp"]), "Good"),
              "setpoint used this scan (after the rate limit)", "pH", (sp.min, sp.max)),
        Point("Control", "mode", "string", lambda r: (str(r["mode"]), "Good"),
              "auto | manual | failsafe; write auto, manual, or reset (from failsafe)", write="mode_request"),
        Point("Control", "acid_valve", "analog", lambda r: (float(r["acid_valve"]), "Good"),
              "CV200 output written this scan; write in manual to set it", "%", (0.0, 100.0), "acid_valve_manual"),
        Point("Control", "base_valve", "analog", lambda r: (float(r["base_valve"]), "Good"),
              "CV210 output written this scan; write in manual to set it", "%", (0.0, 100.0), "base_valve_manual"),
        Point("Control", "acid_flow_sp", "analog", lambda r: _num(r["acid_sp"]),
              "acid flow loop setpoint (BadNotConnected: no flow loop)", flow, (0.0, math.inf)),
        Point("Control", "base_flow_sp", "analog", lambda r: _num(r["base_sp"]),
              "base flow loop setpoint (BadNotConnected: no flow loop)", flow, (0.0, math.inf)),
        Point("Status", "scan_number", "uint64", lambda r: (int(r["scan"]), "Good"), "number of the last scan, from 0"),
        Point("Status", "plant_time", "double", lambda r: (float(r["t"]), "Good"),
              "scan time since start, s (plant time in lockstep)", "s"),
        Point("Status", "overruns", "uint64", lambda r: (int(r["overruns"]), "Good"),
              "scans that started a period or more late"),
        Point("Status", "comm_ok", "bool", lambda r: (bool(r["x"]["comm_ok"]), "Good"), "every device answered"),
        Point("Status", "write_ok", "bool", lambda r: (bool(r["write_ok"]), "Good"), "the outputs were written"),
        Point("Status", "overridden", "bool", lambda r: (bool(r["overridden"]), "Good"),
              "the safety block overrode the strategy's outputs"),
        Point("Alarms", "active", "strings", lambda r: (list(r["alarms"]), "Good"), "the alarms active this scan"),
    ]  # fmt: skip
    for name in ALARM_BITS:
        out.append(Point("Alarms", name, "bool", _alarm_reader(name), f"alarm {name} active"))
    return out


def _alarm_reader(name: str) -> Callable[[Mapping[str, Any]], tuple[Any, str]]:
    return lambda r: (name in r["alarms"], "Good")


class OpcUaServer:
    """The OPC UA server of one controller. ``publish`` is the scan listener; ``start``/``stop`` host it."""

    def __init__(self, cfg: Config, engine: ScanEngine, *, state_dir: Path) -> None:
        require_asyncua()
        self.cfg = cfg
        self.engine = engine
        oc = cfg.opcua
        self.host, self.port = oc.host, oc.port
        self.state_dir = state_dir
        self.users_file = Path(oc.users_file) if oc.users_file else state_dir / "users.json"
        self.trust_dir = Path(oc.trust_dir) if oc.trust_dir else state_dir / "trusted"
        self.application_uri = oc.application_uri or f"urn:phplc:{cfg.plant.name}"
        self._p99 = (math.nan, math.nan)  # latency, execution (ms): computed by the server from the timing ring
        self.points = [
            *points(cfg),
            Point("Status", "latency_p99", "double", lambda r: (self._p99[0], "Good"),
                  f"scan wake-up latency, p99 over the last {TIMING_WINDOW} scans", "ms"),
            Point("Status", "exec_p99", "double", lambda r: (self._p99[1], "Good"),
                  f"scan execution time, p99 over the last {TIMING_WINDOW} scans", "ms"),
        ]  # fmt: skip
        self.log = structlog.get_logger("phplc.opcua").bind(plant=cfg.plant.name)
        self.users = UserManager(
            self.users_file, allow_anonymous=oc.allow_anonymous, allow_unsecured="None" in oc.security_policies
        )
        if not self.users.users and not oc.allow_anonymous:
            raise OSError(
                f"opcua: no users in {self.users_file} and allow_anonymous is off, so nobody could log in: "
                f"add one with `phplc opcua-user add NAME --file {self.users_file}`"
            )
        self.clients = TrustedClients(self.trust_dir, state_dir / "crl", state_dir / "rejected")
        # Written by the scan thread only; read by the server thread.
        self._rec: dict[str, Any] | None = None
        # Every change of the active alarms, in order, so a raise and clear within one poll still give both events
        # (the records between polls are skipped, their transitions are not); a bounded deque, append/popleft atomic.
        self._pub_alarms: list[str] | None = None
        self._transitions: deque[tuple[float, list[str]]] = deque(maxlen=ALARM_BACKLOG)
        self.transitions_dropped = 0
        self._taken = 0  # ``published`` when the server last took a record
        self.served = 0  # ... and when it had written that record into its nodes
        # The server looks for a new record this often: a quarter period (5–250 ms), so every scan is seen.
        self.poll_s = min(max(cfg.scan.period_s / 4, 0.005), 0.25)
        self._lat = [math.nan] * TIMING_WINDOW
        self._exe = [math.nan] * TIMING_WINDOW
        self._n = 0
        self.published = 0  # records handed over by the scan
        self.updates = 0  # records written into the address space (the rest were superseded first)
        self.writes = 0
        self.refused = 0
        self.update_s: deque[float] = deque(maxlen=TIMING_WINDOW)  # how long the server took per record
        self._server: Any = None
        self._nodes: list[tuple[Point, Any]] = []
        self._last: list[tuple[Any, str] | None] = []  # per node: the (value, status) last written
        self._codes: dict[str, Any] = {}
        self._index: dict[Any, int] = {}
        self._writable: dict[Any, Point] = {}
        self._alarm_gen: Any = None
        self._alarms: frozenset[str] = frozenset()
        self._host = ServerThread("opcua", self._serve, self._shutdown, self._run)

    # -- the scan's part: O(1), no locks, no I/O -------------------------------------------------------------------
    def publish(self, rec: dict[str, Any]) -> None:
        k = self._n % TIMING_WINDOW
        self._lat[k] = rec["lat_ms"]
        self._exe[k] = rec["exec_ms"]
        self._n += 1
        alarms = rec["alarms"]
        if alarms != self._pub_alarms:
            self._pub_alarms = alarms
            if len(self._transitions) == ALARM_BACKLOG:
                self.transitions_dropped += 1
            self._transitions.append((float(rec["t"]), alarms))
        self._rec = rec
        self.published += 1

    # -- hosting ---------------------------------------------------------------------------------------------------
    def start(self, timeout_s: float = 60.0) -> int:
        """Serve in a background thread; returns the bound port. Re-raises a bind or certificate failure."""
        self._host.start(timeout_s)
        return self.port

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._host.stop(timeout_s):
            self.log.info(
                "opcua_stopped",
                updates=self.updates,
                writes=self.writes,
                refused=self.refused,
                alarm_transitions_dropped=self.transitions_dropped,
            )

    def call(self, fn: Callable[[], Any], timeout_s: float = 10.0) -> Any:
        return self._host.call(fn, timeout_s)

    async def _serve(self) -> None:
        from asyncua.common.callback import CallbackType
        from asyncua.server.server import Server

        ua = _ua()
        logging.getLogger("asyncua").setLevel(logging.ERROR)  # its per-request INFO/WARNING lines; ours say why
        oc = self.cfg.opcua
        cert, key = ensure_server_certificate(self.state_dir, self.application_uri, f"phplc {self.cfg.plant.name}")
        server = Server(user_manager=self.users)  # type: ignore[arg-type]  # asyncua's protocol, duck-typed
        await server.init()
        server.set_endpoint(f"opc.tcp://{self.host}:{self.port}/phplc/")
        server.set_server_name(f"phplc {self.cfg.plant.name}")
        await server.set_application_uri(self.application_uri)
        server.product_uri = "urn:phplc"
        await server.load_certificate(str(cert))
        await server.load_private_key(str(key))
        server.set_security_policy([getattr(ua.SecurityPolicyType, _POLICY_TYPES[p]) for p in oc.security_policies])
        tokens: list[type] = [ua.UserNameIdentityToken, ua.X509IdentityToken]
        if oc.allow_anonymous:
            tokens.append(ua.AnonymousIdentityToken)
        server.set_identity_tokens(tokens)
        server.set_certificate_validator(self.clients)
        server.subscribe_server_callback(CallbackType.PreWrite, self._pre_write)
        await self._build(server)
        await server.start()
        self._server = server
        self.port = int(server.bserver.port) if server.bserver is not None else self.port
        self.log.info("opcua_listening", host=self.host, port=self.port, policies=oc.security_policies)

    async def _run(self, stop: asyncio.Event) -> None:
        """Take the latest record whenever there is a new one, until stopped."""
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), self.poll_s)
            published, rec = self.published, self._rec
            if rec is None or published == self._taken:
                continue
            self._taken = published
            try:
                t0 = time.perf_counter()
                await self._update(rec)
                self.update_s.append(time.perf_counter() - t0)
                self.served = published
            except Exception as exc:  # a bad record must not end serving
                self.log.error("opcua_update_failed", error=str(exc))

    async def _shutdown(self) -> None:
        if self._server is not None:
            await self._server.stop()
            self._server = None

    # -- the address space -----------------------------------------------------------------------------------------
    async def _build(self, server: Any) -> None:
        ua = _ua()
        from asyncua.common.instantiate_util import instantiate

        idx = await server.register_namespace(NAMESPACE)
        plant = self.cfg.plant.name
        obj = await server.nodes.objects.add_object(ua.NodeId(plant, idx), ua.QualifiedName(plant, idx))
        await obj.write_attribute(
            ua.AttributeIds.Description,
            ua.DataValue(ua.Variant(ua.LocalizedText(f"phplc controller of plant {plant}"))),
        )
        folders: dict[str, Any] = {}
        analog_type = server.get_node(ua.ObjectIds.AnalogItemType)
        initial = ua.DataValue(StatusCode=ua.StatusCode(ua.StatusCodes.BadWaitingForInitialData))
        for p in self.points:
            if p.folder not in folders:
                folders[p.folder] = await obj.add_folder(
                    ua.NodeId(f"{plant}.{p.folder}", idx), ua.QualifiedName(p.folder, idx)
                )
            parent, nid, qn = (
                folders[p.folder],
                ua.NodeId(f"{plant}.{p.folder}.{p.name}", idx),
                ua.QualifiedName(p.name, idx),
            )
            if p.kind == "analog":
                node = (await instantiate(parent, analog_type, nodeid=nid, bname=qn, dname=ua.LocalizedText(p.name)))[0]
                await node.write_attribute(
                    ua.AttributeIds.DataType, ua.DataValue(ua.Variant(ua.NodeId(ua.ObjectIds.Double)))
                )
                await (await node.get_child(["0:EngineeringUnits"])).write_value(_eu(p.units))
                lo, hi = p.eu_range or (-math.inf, math.inf)
                await (await node.get_child(["0:EURange"])).write_value(ua.Range(lo, hi))
            else:
                value, vtype = {
                    "double": (math.nan, ua.VariantType.Double),
                    "uint64": (0, ua.VariantType.UInt64),
                    "bool": (False, ua.VariantType.Boolean),
                    "string": ("", ua.VariantType.String),
                    "strings": ([], ua.VariantType.String),
                }[p.kind]
                node = await parent.add_variable(nid, qn, ua.Variant(value, vtype, is_array=p.kind == "strings"))
                if p.units:
                    await node.add_property(idx, "EngineeringUnits", _eu(p.units))
            await node.write_attribute(
                ua.AttributeIds.Description, ua.DataValue(ua.Variant(ua.LocalizedText(p.description)))
            )
            await server.write_attribute_value(node.nodeid, initial)
            if p.write is not None:
                await node.set_writable()
                self._writable[node.nodeid] = p
            self._index[node.nodeid] = len(self._nodes)
            self._nodes.append((p, node.nodeid))
            self._last.append(None)
        sf = self.cfg.safety
        alarms = folders["Alarms"]
        await alarms.add_property(idx, "ph_high_limit", sf.ph_high_alarm)
        await alarms.add_property(idx, "ph_low_limit", sf.ph_low_alarm)
        await obj.add_property(idx, "strategy", self.cfg.strategy.kind)
        await obj.add_property(idx, "scan_period_s", self.cfg.scan.period_s)
        self._alarm_gen = await server.get_event_generator(ua.ObjectIds.AlarmConditionType, obj)
        self._alarm_gen.event.SourceName = plant

    async def _update(self, rec: Mapping[str, Any]) -> None:
        ua = _ua()

        server = self._server
        if server is None:
            return
        ts = datetime.fromtimestamp(self.engine.log_time_ns(float(rec["t"])) / 1e9, UTC)
        now = datetime.now(UTC)
        self._p99 = (p99(self._lat[:]), p99(self._exe[:]))  # list copies are atomic: no lock shared with the scan
        last = self._last
        for k, (p, nid) in enumerate(self._nodes):
            value, status = p.read(rec)
            # A tag carries the scan's time each scan; the other nodes change seldom (mode, alarms, setpoint) and
            # are written only when they do, which halves the server's work per scan.
            prev = last[k]
            if p.folder != "Tags" and prev is not None and _same(prev, (value, status)):
                continue
            last[k] = (value, status)
            code = self._codes.get(status)
            if code is None:
                code = self._codes[status] = ua.StatusCode(getattr(ua.StatusCodes, status))
            await server.write_attribute_value(nid, ua.DataValue(_variant(p.kind, value), code, ts, now))
        self.updates += 1
        while self._transitions:
            t, alarms = self._transitions.popleft()
            await self._alarm_events(alarms, datetime.fromtimestamp(self.engine.log_time_ns(t) / 1e9, UTC))

    async def _alarm_events(self, alarms: list[str], ts: datetime) -> None:
        ua = _ua()

        active = frozenset(alarms)
        gen = self._alarm_gen
        for name, on in [(a, True) for a in sorted(active - self._alarms)] + [
            (a, False) for a in sorted(self._alarms - active)
        ]:
            ev = gen.event
            ev.ConditionName = name
            ev.Severity = SEVERITY.get(name, 700 if name.startswith("bad_") else 400)
            ev.Retain = on
            ev.ActiveState = ua.LocalizedText("Active" if on else "Inactive")
            setattr(ev, "ActiveState/Id", on)
            await gen.trigger(time_attr=ts, message=f"{name} {'raised' if on else 'cleared'}")
        self._alarms = active

    # -- writes ----------------------------------------------------------------------------------------------------
    async def _pre_write(self, event: Any, dispatcher: Any) -> None:
        """Decide a client's write request as a whole before asyncua applies it; refusing raises a ServiceError,
        which answers the request with that status and applies nothing."""
        ua = _ua()
        from asyncua.common.utils import ServiceError

        if not event.is_external:
            return
        ours = [
            (wv, self._writable[wv.NodeId]) for wv in event.request_params.NodesToWrite if wv.NodeId in self._writable
        ]
        if not ours:
            return
        user = getattr(event.user, "name", None)

        def refuse(code: int, reason: str) -> ServiceError:
            self.refused += 1
            self.log.warning("opcua_write_refused", user=user, reason=reason)
            return ServiceError(code)

        if self.users.role_of(user) != "operator":
            raise refuse(ua.StatusCodes.BadUserAccessDenied, f"role {self.users.role_of(user)} may not write")
        rec = self._rec
        if rec is None:
            raise refuse(ua.StatusCodes.BadWaitingForInitialData, "no scan yet")
        new: dict[str, float] = {}
        for wv, p in ours:
            if wv.AttributeId != ua.AttributeIds.Value:
                raise refuse(ua.StatusCodes.BadUserAccessDenied, f"{p.name}: only the value is writable")
            variant = wv.Value.Value
            want = ua.VariantType.String if p.kind == "string" else ua.VariantType.Double
            if variant is None or variant.VariantType != want or variant.is_array:
                got = None if variant is None else variant.VariantType.name
                raise refuse(ua.StatusCodes.BadTypeMismatch, f"{p.name}: {got}, not {want.name}")
            assert p.write is not None
            if p.write == "mode_request":
                code = MODE_WRITES.get(str(variant.Value))
                if code is None:
                    raise refuse(ua.StatusCodes.BadOutOfRange, f"mode {variant.Value!r}: auto, manual or reset")
                new[p.write] = float(code)
            else:
                new[p.write] = float(variant.Value)
        try:
            check_request(self.cfg, new, Mode(rec["mode"]))
        except RequestRefused as exc:
            code = ua.StatusCodes.BadInvalidState if exc.state else ua.StatusCodes.BadOutOfRange
            raise refuse(code, exc.reason) from None
        post_request(self.engine, new, rec, via="opcua", user=user)
        for wv, _ in ours:  # asyncua now stores the written value: the next update must overwrite it
            self._last[self._index[wv.NodeId]] = None
        self.writes += 1


def _same(a: tuple[Any, str], b: tuple[Any, str]) -> bool:
    """Equal values and status (NaN equal to NaN: an unchanged missing value)."""
    if a[1] != b[1]:
        return False
    x, y = a[0], b[0]
    return bool(x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y)))


def _ua() -> Any:
    """asyncua.ua, untyped: its generated stubs do not type-check under strict mypy (NodeId's str, DateTime)."""
    import importlib

    return importlib.import_module("asyncua.ua")


def _eu(units: str) -> Any:
    ua = _ua()

    code = UNECE.get(units)
    unit_id = -1 if code is None else int.from_bytes(code.encode(), "big")
    return ua.EUInformation(
        NamespaceUri=UNITS_URI, UnitId=unit_id, DisplayName=ua.LocalizedText(units), Description=ua.LocalizedText(units)
    )


def _variant(kind: str, value: Any) -> Any:
    ua = _ua()

    vtype = {
        "analog": ua.VariantType.Double,
        "double": ua.VariantType.Double,
        "uint64": ua.VariantType.UInt64,
        "bool": ua.VariantType.Boolean,
        "string": ua.VariantType.String,
        "strings": ua.VariantType.String,
    }[kind]
    return ua.Variant(value, vtype, is_array=kind == "strings")
