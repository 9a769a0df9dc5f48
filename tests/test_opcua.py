"""The OPC UA server over real TCP: asyncua's client against the service (the code path of ``phplc run``) on the
emulator in lockstep, with encrypted sessions, users of a real users file and certificates made here."""

from __future__ import annotations

import asyncio
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, ua  # the opcua extra is in the lock: missing it is a failure, not a skip
from asyncua.crypto import cert_gen
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID

from phplc.log.reader import iter_messages
from phplc.ops.opcua import OpcUaMissing, require_asyncua
from phplc.ops.opcua_security import add_user, ensure_server_certificate, read_users
from phplc.ops.service import Service
from plant_emulator.plants.faults import SensorFault

from .conftest import ROOT, EmulatorFactory
from .test_fault_tolerance import FaultRegisters, rig_config

CLIENT_URI = "urn:phplc:test-client"
OPERATOR, VIEWER, PASSWORD = "op", "viewer", "correct horse battery"


@dataclass(frozen=True)
class Credential:
    cert: Path
    key: Path
    der: bytes


def _credential(where: Path, name: str, uri: str) -> Credential:
    key = cert_gen.generate_private_key()
    cert = cert_gen.generate_self_signed_app_certificate(
        key,
        name,
        {},
        [x509.UniformResourceIdentifier(uri), x509.DNSName(socket.gethostname())],
        extended=[ExtendedKeyUsageOID.CLIENT_AUTH],
    )
    der = cert.public_bytes(Encoding.DER)
    (where / f"{name}.der").write_bytes(der)
    (where / f"{name}.pem").write_bytes(cert_gen.dump_private_key_as_pem(key))
    return Credential(where / f"{name}.der", where / f"{name}.pem", der)


@pytest.fixture(scope="session")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """RSA keys take a while: the clients' certificates and the server's, made once for the session."""
    d = tmp_path_factory.mktemp("pki")
    server_state = d / "server"
    ensure_server_certificate(server_state, "urn:phplc:pilot", "phplc pilot")
    return {
        "trusted": _credential(d, "trusted-client", CLIENT_URI),
        "untrusted": _credential(d, "untrusted-client", CLIENT_URI),
        "user": _credential(d, "user-cert", "urn:phplc:user"),
        "server_state": server_state,
    }


@dataclass
class Rig:
    svc: Service
    records: list[dict[str, Any]] = field(default_factory=list)
    state: Path = Path()
    stopped: bool = False

    @property
    def port(self) -> int:
        assert self.svc.opcua is not None
        return self.svc.opcua.port

    def scan(self, n: int = 1) -> dict[str, Any]:
        assert self.svc.engine is not None
        for _ in range(n):
            self.svc.engine.scan_once()
        return self.records[-1]

    def stop(self) -> Any:
        self.stopped = True
        return self.svc.stop()

    def wait_served(self, scan: int, timeout_s: float = 10.0) -> None:
        """Until the server has written the record of ``scan`` into its nodes."""
        opcua = self.svc.opcua
        assert opcua is not None
        deadline = time.monotonic() + timeout_s
        assert self.records[-1]["scan"] == scan
        while opcua.served != opcua.published:
            assert time.monotonic() < deadline, "the server did not take the record"
            time.sleep(0.005)


def make_rig(make_emulator: EmulatorFactory, tmp_path: Path, pki: dict[str, Any], **opcua: Any) -> Rig:
    emu = make_emulator(lockstep=True, seed=21)
    state = tmp_path / "opcua"
    shutil.copytree(pki["server_state"], state)
    (state / "trusted").mkdir()
    shutil.copy(pki["trusted"].cert, state / "trusted" / "client.der")
    users = state / "users.json"
    add_user(users, OPERATOR, "operator", password=PASSWORD)
    add_user(users, VIEWER, "read-only", password=PASSWORD)
    add_user(users, "certuser", "operator", certificate_der=pki["user"].der)
    cfg = rig_config(
        emu.port,
        tmp_path,
        timeout_s=0.5,
        stale_scans={"ph": 10},
        opcua={"enabled": True, "port": 0, "state_dir": str(state), **opcua},
    )
    svc = Service(cfg)
    engine = svc.start()
    rig = Rig(svc, state=state)
    engine.on_scan = rig.records.append
    return rig


@pytest.fixture
def rig(make_emulator: EmulatorFactory, tmp_path: Path, pki: dict[str, Any]) -> Iterator[Rig]:
    r = make_rig(make_emulator, tmp_path, pki)
    yield r
    if not r.stopped:
        r.stop()


async def connect(
    port: int,
    pki: dict[str, Any],
    *,
    user: str | None = OPERATOR,
    password: str = PASSWORD,
    cert: str = "trusted",
    user_cert: bool = False,
) -> Client:
    c = Client(f"opc.tcp://127.0.0.1:{port}/phplc/", timeout=10)
    c.application_uri = CLIENT_URI
    cred = pki[cert]
    await c.set_security(SecurityPolicyBasic256Sha256, str(cred.cert), str(cred.key))
    if user_cert:
        await c.load_client_certificate(str(pki["user"].cert))
        await c.load_private_key(str(pki["user"].key))
    elif user is not None:
        c.set_user(user)
        c.set_password(password)
    await c.connect()
    return c


def run(coro: Any) -> Any:
    return asyncio.run(asyncio.wait_for(coro, 120))


def node(c: Client, path: str) -> Any:
    return c.get_node(ua.NodeId(f"pilot.{path}", 2))


# -- the address space ------------------------------------------------------------------------------------------
def test_browse_and_read_ph_with_units_range_timestamp(rig: Rig, pki: dict[str, Any]) -> None:
    rec = rig.scan(5)
    rig.wait_served(4)
    opcua = rig.svc.opcua
    assert opcua is not None and rig.svc.engine is not None

    async def body() -> None:
        c = await connect(rig.port, pki)
        try:
            ns = await c.get_namespace_index("urn:phplc:opcua")
            plant = await c.nodes.objects.get_child([f"{ns}:pilot"])
            folders = {(await n.read_browse_name()).Name for n in await plant.get_children()}
            assert {"Tags", "Control", "Status", "Alarms", "strategy", "scan_period_s"} <= folders
            tags = await plant.get_child([f"{ns}:Tags"])
            names = [(await n.read_browse_name()).Name for n in await tags.get_children()]
            assert names == list(rig.svc.cfg.bindings.inputs())  # every bound tag, in role order
            ph = await tags.get_child([f"{ns}:ph"])
            assert (await ph.read_type_definition()) == ua.NodeId(ua.ObjectIds.AnalogItemType)
            dv = await ph.read_data_value()
            assert dv.StatusCode.is_good() and dv.Value.Value == rec["x"]["ph"]  # float64: exact
            want_ts = rig.svc.engine.log_time_ns(rec["t"]) / 1e9
            assert abs(dv.SourceTimestamp.timestamp() - want_ts) < 1e-5
            eu = await (await ph.get_child(["0:EngineeringUnits"])).read_value()
            assert eu.DisplayName.Text == "pH" and eu.UnitId == int.from_bytes(b"Q30", "big")
            rng = await (await ph.get_child(["0:EURange"])).read_value()
            assert (rng.Low, rng.High) == (0.0, 14.0)
            flow = await (await tags.get_child([f"{ns}:acid_flow"])).get_child(["0:EngineeringUnits"])
            assert (await flow.read_value()).DisplayName.Text == "L/min"
            assert await node(c, "Control.mode").read_value() == "auto"
            assert await node(c, "Control.setpoint").read_value() == rec["sp_target"]
            assert await node(c, "Control.base_valve").read_value() == rec["base_valve"]
            assert await node(c, "Status.scan_number").read_value() == 4
            assert await node(c, "Status.comm_ok").read_value() is True
            assert await node(c, "Status.exec_p99").read_value() > 0
            assert await node(c, "Alarms.active").read_value() == rec["alarms"]
        finally:
            await c.disconnect()

    run(body())


def test_status_follows_the_tag_quality(rig: Rig, pki: dict[str, Any]) -> None:
    assert rig.svc.cfg.devices[0].port
    faults = FaultRegisters(rig.svc.cfg.devices[0].port)

    async def ph_status() -> tuple[Any, str]:
        rig.wait_served(rig.records[-1]["scan"])
        dv = await node(c, "Tags.ph").read_data_value(raise_on_bad_status=False)
        return dv.Value.Value, dv.StatusCode.name

    async def body() -> None:
        nonlocal c
        c = await connect(rig.port, pki, user=VIEWER)
        try:
            rig.scan(3)
            value, status = await ph_status()
            assert status == "Good" and 0 < value < 14
            faults.sensor("ph", SensorFault.DEAD)  # the meter unplugged: 0 mA, below the range
            rig.scan(2)
            value, status = await ph_status()
            assert rig.records[-1]["tags"]["ph"]["q"] == "out_of_range" and status == "BadOutOfRange"
            assert value is None and rig.records[-1]["tags"]["ph"]["v"] < 0  # Part 4: a Bad value reads null
            faults.sensor("ph", SensorFault.NAN)
            rig.scan(2)
            assert (await ph_status())[1] == "BadSensorFailure"
            faults.clear()
            rig.scan(2)
            faults.sensor("ph", SensorFault.FREEZE)  # bit-identical for stale_scans: the last usable value
            rig.scan(14)
            assert rig.records[-1]["tags"]["ph"]["q"] == "stale"
            assert (await ph_status())[1] == "UncertainLastUsableValue"
            faults.clear()
            rig.scan(2)
            assert (await ph_status())[1] == "Good"
        finally:
            await c.disconnect()

    c: Any = None
    try:
        run(body())
    finally:
        faults.close()


def test_a_subscription_sees_every_scan(rig: Rig, pki: dict[str, Any]) -> None:
    n = 30

    class Handler:
        def __init__(self) -> None:
            self.scans: list[int] = []
            self.ph: list[float] = []
            self.events: list[Any] = []

        def datachange_notification(self, n: Any, val: Any, data: Any) -> None:
            (self.scans if isinstance(val, int) else self.ph).append(val)

        def event_notification(self, ev: Any) -> None:
            self.events.append(ev)

    async def body() -> None:
        c = await connect(rig.port, pki, user=VIEWER)
        h = Handler()
        try:
            sub = await c.create_subscription(rig.svc.cfg.scan.period_s * 1000, h)
            await sub.subscribe_data_change([node(c, "Status.scan_number"), node(c, "Tags.ph")])
            await sub.subscribe_events(c.get_node(ua.NodeId("pilot", 2)), ua.ObjectIds.AlarmConditionType)
            await asyncio.sleep(0.3)
            for k in range(n):
                await asyncio.to_thread(rig.scan)
                deadline = time.monotonic() + 5
                while k not in h.scans:  # each scan's change arrives before the next scan
                    assert time.monotonic() < deadline, f"no data change for scan {k}"
                    await asyncio.sleep(0.01)
            assert h.scans == list(range(n))
            assert h.ph[-1] == rig.records[-1]["x"]["ph"]
            # An alarm raised and cleared: an AlarmConditionType event each, from the plant object.
            faults = FaultRegisters(rig.svc.cfg.devices[0].port)
            faults.sensor("ph", SensorFault.NAN)
            await asyncio.to_thread(rig.scan, 2)
            faults.clear()
            faults.close()
            await asyncio.to_thread(rig.scan, 2)
            deadline = time.monotonic() + 5
            while len(ph := [e for e in h.events if e.ConditionName == "bad_ph"]) < 2:
                assert time.monotonic() < deadline, h.events
                await asyncio.sleep(0.02)
            assert [e.Message.Text for e in ph] == ["bad_ph raised", "bad_ph cleared"]
            assert ph[0].Severity == 700 and ph[0].SourceName == "pilot" and ph[0].Retain and not ph[1].Retain
        finally:
            await c.disconnect()

    run(body())


# -- writes -----------------------------------------------------------------------------------------------------
def test_writes_operator_accepted_and_logged_viewer_and_bad_values_refused(rig: Rig, pki: dict[str, Any]) -> None:
    rig.scan(3)
    rig.wait_served(2)

    async def refused(n: Any, value: Any, code: str) -> None:
        with pytest.raises(ua.UaStatusCodeError) as err:
            await n.write_value(value)
        assert type(err.value).__name__ == code, err.value

    async def body() -> None:
        viewer = await connect(rig.port, pki, user=VIEWER)
        try:
            await refused(
                node(viewer, "Control.setpoint"), ua.Variant(8.0, ua.VariantType.Double), "BadUserAccessDenied"
            )
        finally:
            await viewer.disconnect()
        c = await connect(rig.port, pki)
        try:
            sp = node(c, "Control.setpoint")
            await refused(sp, ua.Variant(12.5, ua.VariantType.Double), "BadOutOfRange")
            await refused(sp, ua.Variant(math.nan, ua.VariantType.Double), "BadOutOfRange")
            await refused(sp, ua.Variant("8", ua.VariantType.String), "BadTypeMismatch")
            await refused(sp, ua.Variant(8, ua.VariantType.Int32), "BadTypeMismatch")
            await refused(node(c, "Control.acid_valve"), ua.Variant(40.0, ua.VariantType.Double), "BadInvalidState")
            await refused(node(c, "Control.mode"), ua.Variant("reset", ua.VariantType.String), "BadInvalidState")
            await refused(node(c, "Control.mode"), ua.Variant("off", ua.VariantType.String), "BadOutOfRange")
            assert rig.scan()["x"]["sp_override"] is None  # nothing of the refused writes reached the scan
            await sp.write_value(ua.Variant(8.0, ua.VariantType.Double))
            rec = rig.scan()
            assert rec["x"]["sp_override"] == 8.0 and rec["sp_target"] == 8.0
            await node(c, "Control.mode").write_value(ua.Variant("manual", ua.VariantType.String))
            assert rig.scan()["mode"] == "manual"
            await node(c, "Control.acid_valve").write_value(ua.Variant(42.0, ua.VariantType.Double))
            assert rig.scan()["acid_valve"] == 42.0
            await refused(node(c, "Control.base_valve"), ua.Variant(150.0, ua.VariantType.Double), "BadOutOfRange")
            rig.wait_served(rig.records[-1]["scan"])
            assert await node(c, "Control.acid_valve").read_value() == 42.0
            assert await node(c, "Control.mode").read_value() == "manual"
        finally:
            await c.disconnect()
        cu = await connect(rig.port, pki, user_cert=True)  # an X.509 user certificate with the operator role
        try:
            await node(cu, "Control.mode").write_value(ua.Variant("auto", ua.VariantType.String))
        finally:
            await cu.disconnect()
        assert rig.scan()["mode"] == "auto"

    run(body())
    opcua = rig.svc.opcua
    assert opcua is not None and opcua.writes == 4 and opcua.refused == 9
    summary = rig.stop()
    events = [m.data for m in iter_messages(summary.files[0], topics=["/events"])]
    writes = [{k: v for k, v in e.items() if k not in ("t", "kind")} for e in events if e["kind"] == "operator_write"]
    assert writes == [
        {"mode": "auto", "setpoint": 8.0, "via": "opcua", "user": OPERATOR},
        {"mode": "auto", "mode_request": "manual", "via": "opcua", "user": OPERATOR},
        {"mode": "manual", "acid_valve_manual": 42.0, "via": "opcua", "user": OPERATOR},
        {"mode": "manual", "mode_request": "auto", "via": "opcua", "user": "certuser"},
    ]
    assert any(e["kind"] == "opcua_listening" for e in events)


# -- security ---------------------------------------------------------------------------------------------------
def test_endpoints_are_encrypted_only_and_none_or_anonymous_is_refused(rig: Rig, pki: dict[str, Any]) -> None:
    rig.scan(2)
    url = f"opc.tcp://127.0.0.1:{rig.port}/phplc/"

    async def body() -> None:
        c = Client(url, timeout=10)
        endpoints = await c.connect_and_get_server_endpoints()
        assert {e.SecurityMode for e in endpoints} == {ua.MessageSecurityMode.SignAndEncrypt}
        assert {e.SecurityPolicyUri.rsplit("#", 1)[1] for e in endpoints} == {
            "Basic256Sha256",
            "Aes128_Sha256_RsaOaep",
            "Aes256_Sha256_RsaPss",
        }
        tokens = {t.TokenType for e in endpoints for t in e.UserIdentityTokens}
        assert ua.UserTokenType.Anonymous not in tokens
        # A session on an unsecured channel, password in clear (asyncua's server would open one): refused.
        c, _ = await _unsecured_session(url, "none")
        try:
            token = ua.UserNameIdentityToken(PolicyId="username", UserName=OPERATOR, Password=PASSWORD.encode())
            with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                await c.uaclient.activate_session(ua.ActivateSessionParameters(UserIdentityToken=token))
            with pytest.raises(ua.uaerrors.BadIdentityTokenRejected):
                await c.uaclient.activate_session(
                    ua.ActivateSessionParameters(UserIdentityToken=ua.AnonymousIdentityToken())
                )
        finally:
            c.disconnect_socket()
        # Encrypted, but anonymous, or a wrong password: refused.
        with pytest.raises(ua.UaError):
            await connect(rig.port, pki, user=None)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await connect(rig.port, pki, password="wrong")

    run(body())
    assert rig.svc.opcua is not None and rig.svc.opcua.logins_refused >= 2


def test_untrusted_client_certificate_is_refused_until_trusted(rig: Rig, pki: dict[str, Any]) -> None:
    rig.scan(2)

    async def body() -> None:
        with pytest.raises(ua.uaerrors.BadCertificateUntrusted):
            await connect(rig.port, pki, cert="untrusted")
        rejected = list((rig.state / "rejected").iterdir())
        assert len(rejected) == 1 and rejected[0].read_bytes() == pki["untrusted"].der
        shutil.move(rejected[0], rig.state / "trusted" / rejected[0].name)  # docs/deploy.md: trust = mv
        c = await connect(rig.port, pki, cert="untrusted")  # no restart: the trust directory is re-read
        await c.disconnect()

    run(body())


def test_anonymous_when_allowed_is_read_only(
    make_emulator: EmulatorFactory, tmp_path: Path, pki: dict[str, Any]
) -> None:
    r = make_rig(make_emulator, tmp_path, pki, allow_anonymous=True)
    try:
        r.scan(2)
        r.wait_served(1)

        async def body() -> None:
            c = await connect(r.port, pki, user=None)
            try:
                assert await node(c, "Status.scan_number").read_value() == 1
                with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                    await node(c, "Control.setpoint").write_value(ua.Variant(8.0, ua.VariantType.Double))
            finally:
                await c.disconnect()

        run(body())
    finally:
        r.stop()


# -- the scan's side --------------------------------------------------------------------------------------------
def test_the_scan_never_waits_for_the_opcua_server(rig: Rig, pki: dict[str, Any]) -> None:
    """The server's process stopped (SIGSTOP) while the scan runs on and an alarm is raised and cleared: the scans
    do not wait, the stalled records are superseded (not queued), and both alarm events still arrive."""
    opcua = rig.svc.opcua
    assert opcua is not None and opcua.pid is not None
    events: list[Any] = []

    class Handler:
        def event_notification(self, ev: Any) -> None:
            events.append(ev)

    async def body() -> None:
        c = await connect(rig.port, pki, user=VIEWER)
        try:
            sub = await c.create_subscription(rig.svc.cfg.scan.period_s * 1000, Handler())
            await sub.subscribe_events(c.get_node(ua.NodeId("pilot", 2)), ua.ObjectIds.AlarmConditionType)
            await asyncio.to_thread(rig.scan, 2)
            await asyncio.to_thread(rig.wait_served, 1)
            updates = opcua.updates
            faults = FaultRegisters(rig.svc.cfg.devices[0].port)
            os.kill(opcua.pid, signal.SIGSTOP)  # the server's process can no longer run
            try:
                t0 = time.monotonic()
                await asyncio.to_thread(rig.scan, 20)
                faults.sensor("ph", SensorFault.NAN)
                await asyncio.to_thread(rig.scan, 2)
                faults.clear()
                await asyncio.to_thread(rig.scan, 28)
                assert time.monotonic() - t0 < 30
                assert opcua.published == 52 and opcua.updates == updates  # handed over, nothing taken yet
                assert any("bad_ph" in r["alarms"] for r in rig.records[-30:])
                assert "bad_ph" not in rig.records[-1]["alarms"]
            finally:
                os.kill(opcua.pid, signal.SIGCONT)
                faults.close()
            await asyncio.to_thread(rig.scan)
            await asyncio.to_thread(rig.wait_served, 52)
            assert opcua.updates <= updates + 3  # the stalled records were superseded, not queued
            deadline = time.monotonic() + 10
            while len(ph := [e for e in events if e.ConditionName == "bad_ph"]) < 2:
                assert time.monotonic() < deadline, events
                await asyncio.sleep(0.02)
            assert [e.Message.Text for e in ph] == ["bad_ph raised", "bad_ph cleared"]  # no transition lost
        finally:
            await c.disconnect()

    run(body())


def test_a_dead_opcua_server_is_logged_and_the_scan_goes_on(rig: Rig) -> None:
    opcua = rig.svc.opcua
    assert opcua is not None and opcua.pid is not None
    rig.scan(2)
    os.kill(opcua.pid, signal.SIGKILL)
    deadline = time.monotonic() + 10
    while opcua.alive:
        assert time.monotonic() < deadline, "the death was not noticed"
        time.sleep(0.01)
    rec = rig.scan(5)  # the controller scans on
    assert rec["scan"] == 6 and rec["x"]["comm_ok"]
    t0 = time.monotonic()
    summary = rig.stop()
    assert time.monotonic() - t0 < 10
    events = [m.data for m in iter_messages(summary.files[0], topics=["/events"])]
    died = [e for e in events if e["kind"] == "opcua_server_died"]
    assert len(died) == 1 and died[0]["exitcode"] == -signal.SIGKILL


def test_stop_is_bounded_when_the_server_hangs(rig: Rig) -> None:
    opcua = rig.svc.opcua
    assert opcua is not None and opcua.pid is not None
    rig.scan(2)
    pid = opcua.pid
    os.kill(pid, signal.SIGSTOP)  # a hung server: it will not answer "stop"
    t0 = time.monotonic()
    opcua.stop(timeout_s=1.0)
    assert time.monotonic() - t0 < 8
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # ended (killed, then reaped)


def test_off_by_default_and_a_clear_error_without_asyncua(
    make_emulator: EmulatorFactory, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    emu = make_emulator(lockstep=True)
    cfg = rig_config(emu.port, tmp_path)
    assert not cfg.opcua.enabled and cfg.opcua.host == "127.0.0.1"
    assert cfg.opcua.security_policies == ["Basic256Sha256", "Aes128Sha256RsaOaep", "Aes256Sha256RsaPss"]
    svc = Service(cfg)
    svc.start()
    try:
        assert svc.opcua is None and not any(t.name == "opcua" for t in threading.enumerate())
    finally:
        svc.stop()
    monkeypatch.setitem(sys.modules, "asyncua", None)
    with pytest.raises(OpcUaMissing, match=r"pip install 'phplc\[opcua\]'"):
        require_asyncua()


def test_no_users_and_no_anonymous_is_a_start_error(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    emu = make_emulator(lockstep=True)
    cfg = rig_config(emu.port, tmp_path, opcua={"enabled": True, "port": 0})
    svc = Service(cfg)
    with pytest.raises(OSError, match="phplc opcua-user add"):
        svc.start()
    svc.stop()


def test_opcua_user_cli_writes_salted_hashes(tmp_path: Path, pki: dict[str, Any]) -> None:
    users = tmp_path / "users.json"

    def cli(*args: str, stdin: str = "") -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "phplc.cli", "opcua-user", *args, "--file", str(users)],
            input=stdin, capture_output=True, text=True, timeout=60, cwd=ROOT,
        )  # fmt: skip

    assert cli("add", "alice", "--role", "operator", stdin="s3cret\n").returncode == 0
    assert cli("add", "bob", stdin="s3cret\n").returncode == 0  # read-only by default
    assert cli("add", "carol", "--certificate", str(pki["user"].cert)).returncode == 0
    assert users.stat().st_mode & 0o777 == 0o600
    text = users.read_text()
    assert "s3cret" not in text
    got = read_users(users)
    assert got["alice"].role == "operator" and got["alice"].check_password("s3cret")
    assert not got["alice"].check_password("s3cret!") and got["bob"].role == "read-only"
    assert got["alice"].password != got["bob"].password  # salted: same password, different hashes
    assert got["carol"].password is None and got["carol"].certificate_sha256 is not None
    listed = cli("list").stdout.splitlines()
    assert [line.split("\t")[:2] for line in listed] == [
        ["alice", "operator"],
        ["bob", "read-only"],
        ["carol", "read-only"],
    ]
    assert cli("add", "bad name", stdin="x\n").returncode == 2
    assert cli("remove", "bob").returncode == 0 and set(read_users(users)) == {"alice", "carol"}


def test_config_checks_the_opcua_section(tmp_path: Path) -> None:
    from phplc.config import ConfigError

    from .conftest import controller_config

    with pytest.raises(ConfigError, match=r"opcua\.port: 5021 is also the operator interface's port"):
        controller_config(5020, tmp_path, opcua={"enabled": True, "port": 5021}, operator={"enabled": True})
    with pytest.raises(ConfigError, match=r"opcua\.security_policies\.0"):
        controller_config(5020, tmp_path, opcua={"security_policies": ["Basic128Rsa15"]})
    out = subprocess.run(
        [sys.executable, "-m", "phplc.cli", "check-config", str(ROOT / "config" / "emulator.toml")],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )  # fmt: skip
    assert out.returncode == 0 and "OPC UA" not in out.stdout  # off by default


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_phplc_run_serves_opcua_and_refuses_to_start_without_users(tmp_path: Path, pki: dict[str, Any]) -> None:
    from plant_emulator.tools.process import EmulatorProcess

    emulator = EmulatorProcess()
    try:
        port = _free_port()
        text = (ROOT / "config" / "emulator.toml").read_text().replace("port = 5020", f"port = {emulator.port}")
        config = tmp_path / "phplc.toml"
        config.write_text(text + f"\n[opcua]\nenabled = true\nport = {port}\n")
        cmd = [sys.executable, "-m", "phplc.cli", "run", "--config", str(config), "--clock", "realtime"]
        logs = tmp_path / "logs"
        out = subprocess.run(
            [*cmd, "--duration", "5", "--log-dir", str(logs)], cwd=ROOT, capture_output=True, text=True, timeout=120
        )
        assert out.returncode == 2 and "phplc opcua-user add NAME --file" in out.stderr
        state = logs / "opcua"  # the default: <record.state_directory>/opcua, the log directory unless set
        add_user(state / "users.json", VIEWER, "read-only", password=PASSWORD)
        (state / "trusted").mkdir(exist_ok=True)
        shutil.copy(pki["trusted"].cert, state / "trusted")
        proc = subprocess.Popen(
            [*cmd, "--duration", "30", "--log-dir", str(logs)], cwd=ROOT, stderr=subprocess.PIPE, text=True
        )

        async def body() -> list[int]:
            deadline = time.monotonic() + 60
            while True:
                try:
                    c = await connect(port, pki, user=VIEWER)
                    break
                except (TimeoutError, OSError, ua.UaError):
                    assert proc.poll() is None and time.monotonic() < deadline, "no OPC UA server"
                    await asyncio.sleep(0.5)
            try:
                seen = [await node(c, "Status.scan_number").read_value()]
                await asyncio.sleep(1.0)
                seen.append(await node(c, "Status.scan_number").read_value())
                return seen
            finally:
                await c.disconnect()

        try:
            first, later = run(body())
            assert later >= first + 5  # scanning at 100 ms, served live
            proc.send_signal(signal.SIGTERM)
            _, stderr = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 0, stderr[-2000:]
        assert (state / "server-cert.der").exists() and (state / "server-key.pem").stat().st_mode & 0o777 == 0o600
        assert '"event": "opcua_listening"' in stderr
    finally:
        emulator.close()


def test_none_when_configured_is_an_unsecured_endpoint(
    make_emulator: EmulatorFactory, tmp_path: Path, pki: dict[str, Any]
) -> None:
    """The escape hatch for a trusted network: "None" in security_policies adds the unsecured endpoint, and a
    password login on it is then accepted (the token's password still encrypted to the server's certificate, the
    session itself not); the encrypted endpoints stay."""
    r = make_rig(make_emulator, tmp_path, pki, security_policies=["None", "Basic256Sha256"])
    try:
        r.scan(2)
        r.wait_served(1)

        async def body() -> None:
            c = Client(f"opc.tcp://127.0.0.1:{r.port}/phplc/", timeout=10)
            modes = {e.SecurityMode for e in await c.connect_and_get_server_endpoints()}
            assert modes == {ua.MessageSecurityMode.None_, ua.MessageSecurityMode.SignAndEncrypt}
            c = Client(f"opc.tcp://127.0.0.1:{r.port}/phplc/", timeout=10)
            c.set_user(VIEWER)
            c.set_password(PASSWORD)
            async with c:
                assert await node(c, "Status.scan_number").read_value() == 1

        run(body())
    finally:
        r.stop()


async def _unsecured_session(url: str, name: str) -> tuple[Client, Any]:
    """A session created on an unsecured channel, not yet activated (asyncua's server opens one even without a
    None endpoint); the socket is closed again if creating fails."""
    c = Client(url, timeout=10)
    await c.connect_socket()
    await c.send_hello()
    await c.open_secure_channel()
    try:
        params = ua.CreateSessionParameters(
            ClientDescription=ua.ApplicationDescription(ApplicationUri=CLIENT_URI),
            EndpointUrl=url,
            SessionName=name,
            ClientNonce=os.urandom(32),
            RequestedSessionTimeout=60000,
        )
        return c, await c.uaclient.create_session(params)
    except BaseException:
        c.disconnect_socket()
        raise


async def _x509_on_an_unsecured_channel(port: int, pki: dict[str, Any], *, keep: bool = False) -> Client:
    """Activate a session with the operator's X.509 user token, correctly signed, on an unsecured channel."""
    from asyncua.crypto import uacrypto

    c, created = await _unsecured_session(f"opc.tcp://127.0.0.1:{port}/phplc/", "x509-none")
    try:
        key = await uacrypto.load_private_key(str(pki["user"].key))
        server_cert = (pki["server_state"] / "server-cert.der").read_bytes()
        signature = ua.SignatureData(
            Algorithm="http://www.w3.org/2001/04/xmldsig-more#rsa-sha256",
            # the challenge: the server's certificate (not sent on this channel) and the session's nonce
            Signature=uacrypto.sign_sha256(key, server_cert + created.ServerNonce),
        )
        token = ua.X509IdentityToken(PolicyId="certificate", CertificateData=pki["user"].der)
        await c.uaclient.activate_session(
            ua.ActivateSessionParameters(UserIdentityToken=token, UserTokenSignature=signature)
        )
    except BaseException:
        c.disconnect_socket()
        raise
    if not keep:
        c.disconnect_socket()
    return c


def test_an_x509_user_token_is_refused_when_none_is_configured(
    make_emulator: EmulatorFactory, tmp_path: Path, pki: dict[str, Any]
) -> None:
    """With an unsecured endpoint configured, X.509 user tokens are neither offered nor accepted: asyncua would
    take one on the unsecured channel (the user's key proven, the session in clear)."""
    r = make_rig(make_emulator, tmp_path, pki, security_policies=["None", "Basic256Sha256"])
    try:
        r.scan(2)

        async def body() -> None:
            c = Client(f"opc.tcp://127.0.0.1:{r.port}/phplc/", timeout=10)
            endpoints = await c.connect_and_get_server_endpoints()
            tokens = {t.TokenType for e in endpoints for t in e.UserIdentityTokens}
            assert tokens == {ua.UserTokenType.UserName}
            with pytest.raises(ua.uaerrors.BadIdentityTokenRejected):
                await _x509_on_an_unsecured_channel(r.port, pki)
            with pytest.raises(ua.UaError):  # nor on an encrypted channel
                await connect(r.port, pki, user_cert=True)

        run(body())
    finally:
        r.stop()


def test_an_x509_session_on_an_unsecured_channel_can_do_nothing(rig: Rig, pki: dict[str, Any]) -> None:
    """Without a None endpoint (the default), asyncua still opens an unsecured channel (for discovery) and activates
    a session on it with an X.509 user token; every request of that session is then refused."""
    rig.scan(2)
    rig.wait_served(1)

    async def body() -> None:
        c = await _x509_on_an_unsecured_channel(rig.port, pki, keep=True)
        try:
            for call in (
                node(c, "Status.scan_number").read_value,
                node(c, "Control").get_children,
                lambda: node(c, "Control.mode").write_value(ua.Variant("manual", ua.VariantType.String)),
                lambda: c.create_subscription(100, None),
            ):
                with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                    await call()
        finally:
            c.disconnect_socket()
        c = await connect(rig.port, pki, user_cert=True)  # the same user on an encrypted channel: served
        try:
            assert await node(c, "Status.scan_number").read_value() == 1
        finally:
            await c.disconnect()

    run(body())
    assert rig.scan()["mode"] == "auto"


def test_the_record_slot_gives_the_latest_whole_record_or_nothing() -> None:
    """The scan's hand-off: the latest record, newer than the one the reader has; a torn copy (the writer lapped
    the reader) is refused by its CRC, not served; a record too large for a buffer is refused to the writer."""
    from phplc.ops.opcua_shared import SLOT_BYTES, Shared

    slot = Shared.create().slot
    assert slot.read(0) is None  # nothing yet
    assert slot.write(1, b"first") and slot.read(0) == b"first" and slot.read(1) is None
    assert slot.write(2, b"second") and slot.write(3, b"third")  # the reader skipped 2: it gets the latest
    assert slot.read(1) == b"third"
    current = int(slot.hdr[0])
    slot.data[current * SLOT_BYTES] ^= 0xFF  # as if overwritten during the copy
    assert slot.read(1) is None
    assert slot.write(4, b"fourth") and slot.read(3) == b"fourth"
    assert not slot.write(5, b"x" * (SLOT_BYTES + 1)) and slot.read(4) is None
