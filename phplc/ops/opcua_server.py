"""The OPC UA server's own process: asyncua, the address space, the users and the client writes, on another
interpreter's GIL, so that its Python work (asyncua deep-copies every value for every monitored item, encodes and
encrypts in Python: 1.6 ms p50, 3.3 ms p99 per scan measured in the scan's process) never delays a scan.

``main`` is the process's entry (``opcua.OpcUaServer`` starts it). Two channels to the controller's process:

- records: a ``RecordSlot`` in shared memory holding the latest pickled ``(seq, log_time_ns, slim record, alarm
  transitions)``. The scan overwrites it (no system call, so it never lets go of the GIL mid-scan); the server
  reads it every quarter period, so subscriptions see a data change per scan and a slow server skips records, it
  never queues them. Alarm transitions are repeated in every record until the server acknowledges them.
- control: a ``multiprocessing`` connection. Down: ``("init", config, paths)`` first, then ``("answer", id,
  status | None, reason)`` and ``("stop",)``; up: ``("ready", port)`` or ``("failed", kind, message)`` once, then
  ``("log", level, fields)`` (structlog events, logged by the controller's pipeline) and ``("write", id, user,
  request)``. The controller decides a write
  (``check_request``, ``post_request``) and answers; the client's answer waits for it, the scan does not.

Counters and the record slot live in a mapping both processes share (``opcua_shared``). The process is started with
``subprocess`` (``ENTRY``), not ``multiprocessing``: spawn would re-run the main script of the controller's process,
which breaks any script that starts a service without an ``if __name__ == "__main__"`` guard.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import pickle
import signal
import threading
import time
from collections import deque
from collections.abc import Mapping, MutableMapping, Sequence
from datetime import UTC, datetime
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import structlog

from ..config import Config
from ..engine.timing import p99
from .opcua_security import TrustedClients, UserManager, ensure_server_certificate
from .opcua_shared import (
    CERTS_REFUSED,
    COUNTERS,
    LOGINS_REFUSED,
    RECEIVED,
    REFUSED,
    SERVED,
    TRANSITIONS_ACK,
    UPDATE_N,
    UPDATES,
    WRITES,
    RecordSlot,
    Shared,
)
from .opcua_space import MODE_WRITES, NAMESPACE, POLICY_TYPES, SEVERITY, UNECE, UNITS_URI, Point, points
from .operator import TIMING_WINDOW

#: How long a client's write waits for the controller's answer before it is refused with BadTimeout.
ANSWER_TIMEOUT_S = 5.0


#: The command line of the server's process (``opcua.OpcUaServer.start``): its two inherited descriptors.
ENTRY = "import sys; from phplc.ops.opcua_server import main; main(int(sys.argv[1]), int(sys.argv[2]))"


def main(ctl_fd: int, shm_fd: int) -> None:
    """The server's process: its config comes first on the control pipe; serve until told to stop or until the
    controller's end of the pipe closes."""
    # The controller stops us (a message, or its pipe closing when it exits): a Ctrl-C or a SIGTERM sent to the
    # whole group must not kill the server before the controller has written its safe outputs and logged.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    ctl = Connection(ctl_fd)
    shared = Shared(shm_fd)
    send = _Sender(ctl)
    structlog.configure(
        processors=[structlog.processors.add_log_level, send.log],
        wrapper_class=structlog.make_filtering_bound_logger(logging.INFO),
        cache_logger_on_first_use=False,
    )
    logging.getLogger("asyncua").setLevel(logging.ERROR)  # its per-request INFO/WARNING lines; ours say why
    try:
        _, cfg, paths = ctl.recv()
    except EOFError:
        return
    asyncio.run(ServerProcess(cfg, paths, shared.slot, ctl, shared.counters, send).run())


class _Sender:
    """The up direction of the control pipe, from the loop's thread (and structlog, on the same thread)."""

    def __init__(self, ctl: Any) -> None:
        self.ctl = ctl
        self.lock = threading.Lock()

    def __call__(self, msg: tuple[Any, ...]) -> bool:
        with self.lock:
            try:
                self.ctl.send(msg)
                return True
            except (OSError, ValueError):  # the controller is gone: we stop on the pipe's EOF
                return False

    def log(self, logger: Any, method: str, event: MutableMapping[str, Any]) -> Any:
        self(("log", method, dict(event)))
        raise structlog.DropEvent


class ServerProcess:
    """The asyncua server of one controller, in the process ``main`` runs."""

    def __init__(
        self, cfg: Config, paths: Mapping[str, str], slot: RecordSlot, ctl: Any, counters: Any, send: _Sender
    ) -> None:
        self.cfg = cfg
        oc = cfg.opcua
        self.state_dir = Path(paths["state_dir"])
        self.application_uri = paths["application_uri"]
        self.slot, self.ctl, self.c, self.send = slot, ctl, counters, send
        self._transitions_seen = 0  # the index of the last alarm transition taken
        self.log = structlog.get_logger("phplc.opcua")
        unsecured = "None" in oc.security_policies
        users_file = Path(paths["users_file"])
        self.users = UserManager(users_file, allow_anonymous=oc.allow_anonymous, allow_unsecured=unsecured)
        self.clients = TrustedClients(Path(paths["trust_dir"]), self.state_dir / "crl", self.state_dir / "rejected")
        self.users.on_refused = lambda: self._count(LOGINS_REFUSED)
        self.clients.on_refused = lambda: self._count(CERTS_REFUSED)
        self._p99 = (math.nan, math.nan)  # latency, execution (ms), over the records received
        self.points = [
            *points(cfg),
            Point("Status", "latency_p99", "double", lambda r: (self._p99[0], "Good"),
                  f"scan wake-up latency, p99 over the last {TIMING_WINDOW} records served", "ms"),
            Point("Status", "exec_p99", "double", lambda r: (self._p99[1], "Good"),
                  f"scan execution time, p99 over the last {TIMING_WINDOW} records served", "ms"),
        ]  # fmt: skip
        self._lat = [math.nan] * TIMING_WINDOW
        self._exe = [math.nan] * TIMING_WINDOW
        self._received = 0
        self._rec: dict[str, Any] | None = None  # the latest record received, its seq and log time
        self._seq = 0
        self._ts_ns = 0
        self._served = 0
        # Every change of the active alarms, in order, so a raise and clear between two updates still give both.
        self._transitions: deque[tuple[int, list[str]]] = deque()
        self._wake = asyncio.Event()  # set by stop
        # The server looks for new records this often: a quarter period (5–250 ms), so every scan is seen.
        self.poll_s = min(max(cfg.scan.period_s / 4, 0.005), 0.25)
        self._stopping = False
        self._asks: dict[int, asyncio.Future[tuple[str | None, str]]] = {}
        self._ids = itertools.count()
        self._server: Any = None
        self._nodes: list[tuple[Point, Any]] = []
        self._last: list[tuple[Any, str] | None] = []  # per node: the (value, status) last written
        self._codes: dict[str, Any] = {}
        self._index: dict[Any, int] = {}
        self._writable: dict[Any, Point] = {}
        self._alarm_gen: Any = None
        self._alarms: frozenset[str] = frozenset()

    def _count(self, slot: int) -> None:
        self.c[slot] += 1

    async def run(self) -> None:
        try:
            await self._serve()
        except Exception as exc:  # a bind or certificate failure: the controller re-raises it at start
            self.send(("failed", type(exc).__name__, str(exc)))
            return
        loop = asyncio.get_running_loop()
        loop.add_reader(self.ctl.fileno(), self._control)
        self.send(("ready", self.port))
        try:
            while not self._stopping:
                # A timer wakes us, not the scan: a process woken by the scan (a datagram, tried first) was often
                # run at once on the scan's core (82 µs p50, 4.8 ms p99 per publish, measured).
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._wake.wait(), self.poll_s)
                self._take()
                await self._serve_latest()
        finally:
            loop.remove_reader(self.ctl.fileno())
            await self._server.stop()

    async def _serve_latest(self) -> None:
        rec, seq = self._rec, self._seq
        if rec is not None and seq != self._served:
            try:
                t0 = time.perf_counter()
                await self._update(rec, self._ts_ns)
                k = int(self.c[UPDATE_N])
                self.c[COUNTERS + k % TIMING_WINDOW] = time.perf_counter() - t0
                self.c[UPDATE_N] = k + 1
                self.c[UPDATES] += 1
            except Exception as exc:  # a bad record must not end serving
                self.log.error("opcua_update_failed", error=str(exc))
            self._served = seq
            self.c[SERVED] = seq
        while self._transitions:
            ts_ns, alarms = self._transitions.popleft()
            await self._alarm_events(alarms, datetime.fromtimestamp(ts_ns / 1e9, UTC))
        self.c[TRANSITIONS_ACK] = self._transitions_seen  # the scan's side may forget them now

    # -- the channels ----------------------------------------------------------------------------------------------
    def _take(self) -> None:
        """The latest record, if new: it is served, the alarm transitions it carries that are new are kept."""
        data = self.slot.read(self._seq)
        if data is None:
            return
        seq, ts_ns, rec, transitions = pickle.loads(data)
        if seq == self._seq:
            return
        k = self._received % TIMING_WINDOW
        self._lat[k], self._exe[k] = rec["lat_ms"], rec["exec_ms"]
        self._received += 1
        for index, tr_ns, alarms in transitions:
            if index > self._transitions_seen:
                self._transitions.append((tr_ns, alarms))
                self._transitions_seen = index
        self._rec, self._seq, self._ts_ns = rec, seq, ts_ns
        self.c[RECEIVED] = self._received

    def _control(self) -> None:
        try:
            while self.ctl.poll():
                msg = self.ctl.recv()
                if msg[0] == "answer":
                    fut = self._asks.pop(msg[1], None)
                    if fut is not None and not fut.done():
                        fut.set_result((msg[2], msg[3]))
                elif msg[0] == "stop":
                    self._stop()
        except (EOFError, OSError):  # the controller is gone
            asyncio.get_running_loop().remove_reader(self.ctl.fileno())
            self._stop()

    def _stop(self) -> None:
        self._stopping = True
        self._wake.set()

    async def _ask(self, user: str | None, new: dict[str, float]) -> tuple[str | None, str]:
        """The controller's answer to an accepted-so-far write request: (None, "") or (status code name, why)."""
        wid = next(self._ids)
        fut: asyncio.Future[tuple[str | None, str]] = asyncio.get_running_loop().create_future()
        self._asks[wid] = fut
        try:
            if not self.send(("write", wid, user, new)):
                return "BadCommunicationError", "the controller is gone"
            return await asyncio.wait_for(fut, ANSWER_TIMEOUT_S)
        except TimeoutError:
            return "BadTimeout", f"the controller did not answer within {ANSWER_TIMEOUT_S} s"
        finally:
            self._asks.pop(wid, None)

    # -- the server ------------------------------------------------------------------------------------------------
    async def _serve(self) -> None:
        from asyncua.common.callback import CallbackType
        from asyncua.server.server import Server

        ua = _ua()
        oc = self.cfg.opcua
        cert, key = ensure_server_certificate(self.state_dir, self.application_uri, f"phplc {self.cfg.plant.name}")
        server = Server(user_manager=self.users)  # type: ignore[arg-type]  # asyncua's protocol, duck-typed
        await server.init()
        server.set_endpoint(f"opc.tcp://{oc.host}:{oc.port}/phplc/")
        server.set_server_name(f"phplc {self.cfg.plant.name}")
        await server.set_application_uri(self.application_uri)
        server.product_uri = "urn:phplc"
        await server.load_certificate(str(cert))
        await server.load_private_key(str(key))
        server.set_security_policy([getattr(ua.SecurityPolicyType, POLICY_TYPES[p]) for p in oc.security_policies])
        server.set_identity_tokens(identity_tokens(oc.security_policies, oc.allow_anonymous))
        server.set_certificate_validator(self.clients)
        server.subscribe_server_callback(CallbackType.PreWrite, self._pre_write)
        await self._build(server)
        await server.start()
        if "None" not in oc.security_policies and server.bserver is not None:
            server.bserver.set_policies(channel_policies(server, oc.security_policies))
        self._server = server
        self.port = int(server.bserver.port) if server.bserver is not None else oc.port
        self.log.info("opcua_serving", host=oc.host, port=self.port, policies=oc.security_policies)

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

    async def _update(self, rec: Mapping[str, Any], ts_ns: int) -> None:
        ua = _ua()

        server = self._server
        ts = datetime.fromtimestamp(ts_ns / 1e9, UTC)
        now = datetime.now(UTC)
        self._p99 = (p99(self._lat), p99(self._exe))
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
            self.c[REFUSED] += 1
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
        # The controller validates (check_request, against the mode in force) and posts it to the scan's inbox;
        # the client's answer waits for that, so a Good write has reached the inbox.
        status, reason = await self._ask(user, new)
        if status is not None:
            raise refuse(getattr(ua.StatusCodes, status), reason)
        for wv, _ in ours:  # asyncua now stores the written value: the next update must overwrite it
            self._last[self._index[wv.NodeId]] = None
        self.c[WRITES] += 1


def _same(a: tuple[Any, str], b: tuple[Any, str]) -> bool:
    """Equal values and status (NaN equal to NaN: an unchanged missing value)."""
    if a[1] != b[1]:
        return False
    x, y = a[0], b[0]
    return bool(x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y)))


def identity_tokens(policies: Sequence[str], allow_anonymous: bool) -> list[type]:
    """The user token types offered and accepted. No X.509 user token when an unsecured endpoint is configured:
    asyncua 2.1.0 accepts one on an unsecured channel (it proves the user's key, but the session then travels in
    clear), and its user manager cannot see the channel the token came on."""
    ua = _ua()
    tokens: list[type] = [ua.UserNameIdentityToken]
    if "None" not in policies:
        tokens.append(ua.X509IdentityToken)
    if allow_anonymous:
        tokens.append(ua.AnonymousIdentityToken)
    return tokens


def channel_policies(server: Any, policies: Sequence[str]) -> list[Any]:
    """The secure channels' policies as asyncua makes them, plus an unsecured one for discovery only.

    asyncua 2.1.0 opens an unsecured channel even when no None endpoint is offered (clients need one for
    GetEndpoints), and on it a session's requests go unchecked: an X.509 user token activates a session there (the
    user manager cannot see the channel). The None policy added here carries a ruleset that refuses every request
    but discovery and the session services (which asyncua never submits to a ruleset), so such a session can
    activate and then do nothing: every read, browse, subscription or write answers BadUserAccessDenied."""
    from asyncua.crypto import security_policies as sp
    from asyncua.crypto.permission_rules import PermissionRuleset, SimpleRoleRuleset

    class DiscoveryOnly(PermissionRuleset):
        def check_validity(self, user: Any, action_type: Any, body: Any) -> bool:
            return False

    ua = _ua()
    factory: Any = sp.SecurityPolicyFactory  # untyped in asyncua, as is its default ruleset
    roles: Any = SimpleRoleRuleset
    out = []
    for p in policies:
        policy, mode, _ = sp.SECURITY_POLICY_TYPE_MAP[getattr(ua.SecurityPolicyType, POLICY_TYPES[p])]
        cert, key = server.iserver.certificate, server.iserver.private_key
        out.append(factory(policy, mode, cert, key, permission_ruleset=roles()))
    out.append(factory(sp.SecurityPolicyNone, ua.MessageSecurityMode.None_, permission_ruleset=DiscoveryOnly()))
    return out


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
