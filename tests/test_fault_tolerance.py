"""Communication faults on real Modbus TCP: the device process killed and restarted, and through a fault proxy slow,
half-open, corrupted and refusing links and Modbus exception responses. Each one must end in FAILSAFE within
``safety.comm_loss_scans`` bad scans with the valves at their safe positions and the scans recorded with bad quality,
then reconnect and return bumplessly to AUTO. (The in-process emulator stop/restart in lockstep is
``test_closed_loop.test_failsafe_on_emulator_loss_and_bumpless_return``; this file does not repeat it.)

The helpers here (``Rig``, ``rig_config``, ``EmulatorProcess``, ``FaultRegisters``) are shared with the other fault
test files.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from pymodbus import ModbusException
from pymodbus.client import ModbusTcpClient

from phplc.config import Config, load_config
from phplc.engine.scan import ScanEngine
from phplc.log.reader import is_finished, iter_messages
from phplc.ops.service import RunSummary, Service
from plant_emulator.devices.registers import RegisterMap
from plant_emulator.plants.faults import SensorFault
from plant_emulator.tools.process import EmulatorProcess as Launcher

from .conftest import EMULATOR_TOML, EmulatorFactory, controller_config
from .faultproxy import FaultProxy

COMM_LOSS_SCANS = 5
RECOVER_SCANS = 10
REGMAP = RegisterMap.build()


def rig_config(
    port: int,
    tmp_path: Path,
    *,
    timeout_s: float = 0.2,
    stale_scans: dict[str, int] | None = None,
    read_write_multiple: bool = True,
    **changes: Any,
) -> Config:
    """The shipped emulator config on ``port`` with a short timeout and fast reconnects (bad scans cost little);
    ``read_write_multiple`` False: separate reads and writes (FC 4 answers, e.g. for a proxy that rewrites them)."""
    base = load_config(EMULATOR_TOML).model_dump(mode="json")
    device = base["devices"][0] | {
        "port": port,
        "timeout_s": timeout_s,
        "reconnect_min_s": 0.05,
        "reconnect_max_s": 0.5,
        "read_write_multiple": read_write_multiple,
    }
    tags = [t | {"stale_scans": (stale_scans or {}).get(t["name"], t["stale_scans"])} for t in base["tags"]]
    safety = {"comm_loss_scans": COMM_LOSS_SCANS, "recover_scans": RECOVER_SCANS} | changes.pop("safety", {})
    return controller_config(port, tmp_path, devices=[device], tags=tags, safety=safety, **changes)


@dataclass
class Rig:
    """The production service in lockstep, scanned one scan at a time by the test."""

    svc: Service
    engine: ScanEngine
    records: list[dict[str, Any]] = field(default_factory=list)
    summary: RunSummary | None = None

    @classmethod
    def start(cls, cfg: Config) -> Rig:
        svc = Service(cfg)
        engine = svc.start()
        rig = cls(svc, engine)
        engine.on_scan = rig.records.append
        return rig

    def scan(self, n: int = 1) -> dict[str, Any]:
        for _ in range(n):
            self.engine.scan_once()
        return self.records[-1]

    def scan_until(self, done: Callable[[dict[str, Any]], bool], max_scans: int) -> int:
        """Scan until ``done(record)``; returns the index of that record (fails after ``max_scans``)."""
        for _ in range(max_scans):
            if done(self.scan()):
                return len(self.records) - 1
        raise AssertionError(f"condition not reached in {max_scans} scans; last: {summary_of(self.records[-1])}")

    def stop(self) -> RunSummary:
        if self.summary is None:
            self.summary = self.svc.stop()
        return self.summary

    def logged(self, topic: str = "/scan") -> list[dict[str, Any]]:
        summary = self.stop()
        assert len(summary.files) == 1 and is_finished(summary.files[0])
        return [m.data for m in iter_messages(summary.files[0], topics=[topic])]


def start_in_background(
    cfg: Config,
) -> tuple[Service, threading.Thread, list[dict[str, Any]], list[float]]:
    """The service scanning in its own thread (real time), every record kept with the wall time it arrived."""
    svc = Service(cfg)
    engine = svc.start()
    records: list[dict[str, Any]] = []
    wall: list[float] = []

    def on_scan(rec: dict[str, Any]) -> None:
        wall.append(time.monotonic())
        records.append(rec)

    engine.on_scan = on_scan
    worker = threading.Thread(target=svc.run, name="scan", daemon=True)
    worker.start()
    return svc, worker, records, wall


def wait_for_auto(records: list[dict[str, Any]], why: str, timeout_s: float = 20.0) -> None:
    """Until at least 20 scans ran and the last is in AUTO (bounded)."""
    deadline = time.monotonic() + timeout_s
    while len(records) < 20 or records[-1]["mode"] != "auto":
        assert time.monotonic() < deadline, why
        time.sleep(0.05)


def summary_of(rec: dict[str, Any]) -> str:
    return f"scan {rec['scan']} mode {rec['mode']} comm_ok {rec['x']['comm_ok']} ph {rec['x']['ph']} {rec['alarms']}"


@pytest.fixture
def rigs() -> Iterator[list[Rig]]:
    """Rigs to stop at teardown whatever the test did (safe outputs written, log finished, links closed)."""
    started: list[Rig] = []
    yield started
    for rig in started:
        rig.stop()


class FaultRegisters:
    """The emulator's test-control registers, written over Modbus TCP like any client would."""

    def __init__(self, port: int) -> None:
        self.client = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
        assert self.client.connect()  # type: ignore[no-untyped-call]

    def write(self, **values: float) -> None:
        specs = sorted((REGMAP.by_name[k] for k in values), key=lambda s: s.address)
        regs: list[int] = []
        for s in specs:
            assert s.address == specs[0].address + len(regs), "contiguous registers only"
            regs += s.encode(values[s.name])
        rr = self.client.write_registers(specs[0].address, regs, device_id=1)
        assert not rr.isError(), rr

    def sensor(self, sensor: str, mode: SensorFault, value: float = 0.0) -> None:
        self.write(**{f"{sensor}_fault_mode": float(mode), f"{sensor}_fault_value": value})

    def clear(self) -> None:
        self.write(clear_faults=1.0)

    def close(self) -> None:
        self.client.close()  # type: ignore[no-untyped-call]


# -- the emulator as a process, killed with SIGKILL and restarted -------------------------------------------------
class EmulatorProcess:
    """The shared launcher (``plant_emulator.tools.process``), plus SIGKILL and a restart on the same port."""

    def __init__(self, *args: str) -> None:
        self.args = args
        self.port = 0
        self.launcher: Launcher | None = None

    def start(self) -> int:
        self.launcher = Launcher(*self.args, port=self.port)
        self.port = self.launcher.port
        return self.port

    def kill(self) -> None:
        assert self.launcher is not None
        self.launcher.proc.send_signal(signal.SIGKILL)
        self.launcher.proc.wait(timeout=10)
        self.launcher.close()

    def stop(self) -> None:
        if self.launcher is not None:
            self.launcher.close()


@pytest.fixture
def emulator_process() -> Iterator[EmulatorProcess]:
    emu = EmulatorProcess("--seed", "7")
    yield emu
    emu.stop()


def test_emulator_process_killed_and_restarted_5s_later_in_real_time(
    emulator_process: EmulatorProcess, tmp_path: Path
) -> None:
    """SIGKILL of the device process, restart on the same port 5 s later; phplc in real time at 0.1 s."""
    period = 0.1
    port = emulator_process.start()
    cfg = controller_config(
        port,
        tmp_path,
        scan={"clock": "realtime", "period_s": period},
        safety={"comm_loss_scans": COMM_LOSS_SCANS, "recover_scans": RECOVER_SCANS},
    )
    svc, worker, records, wall = start_in_background(cfg)
    try:
        wait_for_auto(records, "no AUTO scans before the kill")
        emulator_process.kill()
        killed_at = time.monotonic()
        time.sleep(5.0)
        assert emulator_process.start() == port
        restarted_at = time.monotonic()
        deadline = restarted_at + 20
        while not (wall[-1] > restarted_at and records[-1]["mode"] == "auto" and records[-1]["x"]["comm_ok"]):
            assert time.monotonic() < deadline, f"no return to AUTO; last {summary_of(records[-1])}"
            time.sleep(0.05)
        time.sleep(1.0)
    finally:
        svc.stop_event.set()
        worker.join(10)
        summary = svc.stop()

    first_bad = next(i for i, w in enumerate(wall) if w > killed_at and not records[i]["x"]["comm_ok"])
    first_good = next(i for i in range(first_bad, len(records)) if records[i]["x"]["comm_ok"])
    outage = records[first_bad:first_good]
    # FAILSAFE on exactly the comm_loss_scans-th consecutive bad scan, safe outputs and alarms from there on.
    modes = [r["mode"] for r in outage]
    assert modes[: COMM_LOSS_SCANS - 1] == ["auto"] * (COMM_LOSS_SCANS - 1)
    assert set(modes[COMM_LOSS_SCANS - 1 :]) == {"failsafe"}
    for r in outage[COMM_LOSS_SCANS - 1 :]:
        assert (r["acid_valve"], r["base_valve"]) == (0.0, 0.0)
        assert {"failsafe", "comm_loss", "bad_ph"} <= set(r["alarms"])
    # Every outage scan ran and carries bad quality: no value, a comm error on every tag.
    for r in outage:
        assert r["x"]["ph"] is None and r["x"]["acid_flow"] is None and not r["write_ok"]
        assert {tag["q"] for tag in r["tags"].values()} <= {"comm_error", "timeout"}
    outage_s = wall[first_good] - wall[first_bad]
    assert 4.5 < outage_s < 5.0 + 2 * cfg.devices[0].reconnect_max_s + 1.0  # down 5 s, then the reconnect back-off
    # Reconnected: recover_scans good scans in FAILSAFE, then AUTO, starting from the safe outputs (bumpless).
    back = next(i for i in range(first_good, len(records)) if records[i]["mode"] == "auto")
    assert back - first_good == RECOVER_SCANS - 1
    assert all(r["x"]["comm_ok"] for r in records[first_good : back + 1])
    assert (records[back]["acid_valve"], records[back]["base_valve"]) == (0.0, 0.0)
    assert records[-1]["mode"] == "auto" and records[-1]["write_ok"]
    # Accounting: the clock's ticks are contiguous; every period is either a scan or a counted missed period.
    missed = 0
    for k, r in enumerate(records):
        missed += r["missed"]
        assert r["scan"] == k and round(r["t"] / period) == k + missed
    span = wall[-1] - wall[0]
    assert abs(span - (records[-1]["t"] - records[0]["t"])) < 0.25
    assert missed <= 0.05 * len(records), f"{missed} missed periods in {len(records)} scans"
    # The log holds every scan, outage included, and the events of the episode.
    assert summary.dropped == 0 and len(summary.files) == 1 and is_finished(summary.files[0])
    logged = [m.data for m in iter_messages(summary.files[0], topics=["/scan"])]
    assert [m["scan"] for m in logged] == list(range(len(records)))
    assert all(m["x"]["comm_ok"] is False for m in logged[first_bad:first_good])
    kinds = [
        (m.data["kind"], m.data.get("mode"), m.data.get("alarm")) for m in iter_messages(summary.files[0], "/events")
    ]
    assert ("mode_change", "failsafe", None) in kinds and ("mode_change", "auto", None) in kinds
    assert ("alarm_raised", None, "failsafe") in kinds and ("alarm_cleared", None, "failsafe") in kinds
    assert ("comm_error", None, None) in kinds and ("comm_restored", None, None) in kinds


# -- faults of the link, through the proxy ------------------------------------------------------------------------
@dataclass(frozen=True)
class LinkFault:
    name: str
    apply: Callable[[FaultProxy], None]
    qualities: frozenset[str]  # tag qualities the bad scans may show
    must_show: str  # ... of which this one at least once
    link_stays_up: bool = False  # an exception response is an answer: no reconnect needed


def reset_and_refuse(proxy: FaultProxy) -> None:
    """Every connection reset, and new ones closed at once: a device that accepts TCP with nothing behind it."""
    proxy.refuse(True)
    proxy.drop()


LINK_FAULTS = [
    LinkFault("delay_past_timeout", lambda p: p.delay(1.0), frozenset({"timeout", "comm_error"}), "timeout"),
    LinkFault("half_open", lambda p: p.half_open(), frozenset({"timeout", "comm_error"}), "timeout"),
    LinkFault("exception_responses", lambda p: p.exception(4), frozenset({"exception"}), "exception", True),
    # Random PDU bytes: undecodable (comm error), or by chance an exception response (function code >= 0x80).
    LinkFault(
        "garbled_responses", lambda p: p.corrupt("garbage"), frozenset({"comm_error", "exception"}), "comm_error"
    ),
    LinkFault("foreign_transaction_ids", lambda p: p.corrupt("tid"), frozenset({"timeout", "comm_error"}), "timeout"),
    LinkFault("truncated_responses", lambda p: p.corrupt("truncate"), frozenset({"timeout", "comm_error"}), "timeout"),
    LinkFault("connections_reset_and_refused", reset_and_refuse, frozenset({"comm_error"}), "comm_error"),
]


@pytest.mark.parametrize("fault", LINK_FAULTS, ids=[f.name for f in LINK_FAULTS])
def test_link_fault_failsafe_quality_reconnect_and_bumpless_return(
    fault: LinkFault, make_emulator: EmulatorFactory, tmp_path: Path, rigs: list[Rig]
) -> None:
    emu = make_emulator(lockstep=True, seed=11)
    with FaultProxy(emu.port, seed=3) as proxy:
        rig = Rig.start(rig_config(proxy.port, tmp_path))
        rigs.append(rig)
        rig.scan(100)
        assert all(r["mode"] == "auto" for r in rig.records)
        healthy_steps = emu.call(lambda: emu.server.device.counters.steps)
        reconnects = rig.svc.io.links["emulator"].stats.reconnects
        fault.apply(proxy)
        first_bad = rig.scan_until(lambda r: not r["x"]["comm_ok"], 5)
        tripped = rig.scan_until(lambda r: r["mode"] == "failsafe", 2 * COMM_LOSS_SCANS)
        rig.scan(5)
        bad = rig.records[first_bad:]
        assert tripped - first_bad == COMM_LOSS_SCANS - 1  # the comm_loss_scans-th consecutive bad scan
        assert all(not r["x"]["comm_ok"] and r["x"]["ph"] is None for r in bad)
        qualities = {tag["q"] for r in bad for tag in r["tags"].values()}
        assert qualities <= fault.qualities and fault.must_show in qualities, qualities
        for r in rig.records[tripped:]:
            assert r["mode"] == "failsafe" and (r["acid_valve"], r["base_valve"]) == (0.0, 0.0)
            assert {"failsafe", "comm_loss"} <= set(r["alarms"])

        proxy.refuse(False)
        proxy.forward()
        first_good = rig.scan_until(lambda r: r["x"]["comm_ok"], 40)
        back = rig.scan_until(lambda r: r["mode"] == "auto", 2 * RECOVER_SCANS)
        assert back - first_good == RECOVER_SCANS - 1
        assert (rig.records[back]["acid_valve"], rig.records[back]["base_valve"]) == (0.0, 0.0)  # bumpless
        rig.scan(50)
        assert all(r["mode"] == "auto" and r["x"]["comm_ok"] for r in rig.records[back:])
        assert rig.records[-1]["base_valve"] > 0.0  # the loops act again from the safe outputs
        link = rig.svc.io.links["emulator"]
        assert (link.stats.reconnects == reconnects) if fault.link_stays_up else (link.stats.reconnects > reconnects)
        # In lockstep the plant advanced once per scan whose write went through, never during the outage.
        written = sum(r["write_ok"] for r in rig.records)
        assert emu.call(lambda: emu.server.device.counters.steps) == written > healthy_steps

    logged = rig.logged()
    assert [m["scan"] for m in logged] == list(range(len(rig.records)))
    assert [m["mode"] for m in logged] == [r["mode"] for r in rig.records]
    assert proxy.threads_alive == 0


def test_half_open_link_in_real_time_overruns_are_counted_not_run_back_to_back(
    make_emulator: EmulatorFactory, tmp_path: Path
) -> None:
    """Real time, shipped timeout (0.5 s, five periods): scans that wait for a dead link overrun; the missed periods
    are counted and skipped, FAILSAFE still comes on the comm_loss_scans-th bad scan, and the clock's accounting
    (scan time = (scan + missed) periods) holds throughout."""
    period = 0.1
    emu = make_emulator(lockstep=False, seed=12)
    with FaultProxy(emu.port) as proxy:
        cfg = controller_config(
            proxy.port,
            tmp_path,
            scan={"clock": "realtime", "period_s": period},
            safety={"comm_loss_scans": COMM_LOSS_SCANS, "recover_scans": RECOVER_SCANS},
        )
        timeout = cfg.devices[0].timeout_s
        svc, worker, records, wall = start_in_background(cfg)
        try:
            wait_for_auto(records, "no AUTO scans")
            proxy.half_open()
            faulted_at = time.monotonic()
            while records[-1]["mode"] != "failsafe":
                assert time.monotonic() < faulted_at + 20, "no FAILSAFE"
                time.sleep(0.05)
            failsafe_after_s = time.monotonic() - faulted_at
            time.sleep(1.0)
            proxy.forward()
            deadline = time.monotonic() + 20
            while not (records[-1]["mode"] == "auto" and wall[-1] > faulted_at + failsafe_after_s + 1.0):
                assert time.monotonic() < deadline, f"no return to AUTO; last {summary_of(records[-1])}"
                time.sleep(0.05)
        finally:
            svc.stop_event.set()
            worker.join(10)
            svc.stop()
    first_bad = next(i for i, w in enumerate(wall) if w > faulted_at and not records[i]["x"]["comm_ok"])
    tripped = next(i for i in range(first_bad, len(records)) if records[i]["mode"] == "failsafe")
    assert tripped - first_bad == COMM_LOSS_SCANS - 1
    assert all(not r["x"]["comm_ok"] for r in records[first_bad : tripped + 1])
    # A scan that waited for the dead link took the timeout; the next one skipped the periods it missed.
    waited = [i for i in range(first_bad, tripped + 1) if records[i]["exec_ms"] >= 0.9 * timeout * 1000]
    assert waited and all(records[i + 1]["missed"] >= int(0.9 * timeout / period) - 1 for i in waited)
    assert failsafe_after_s < COMM_LOSS_SCANS * (timeout + period) + 1.0
    # One timeout per scan at most: a link lost in the read is not asked again for the write, even if it is back.
    assert max(r["exec_ms"] for r in records) < 1.5 * timeout * 1000
    missed = 0
    for k, r in enumerate(records):
        missed += r["missed"]
        assert r["scan"] == k and round(r["t"] / period) == k + missed
    assert abs((wall[-1] - wall[0]) - (records[-1]["t"] - records[0]["t"])) < 0.25
    assert records[-1]["overruns"] >= len(waited)


def _answers(client: ModbusTcpClient) -> bool:
    try:
        return not client.read_input_registers(0, count=2, device_id=1).isError()
    except (ModbusException, OSError):  # a refused connection: reset, or closed before an answer
        return False


def test_proxy_threads_are_bounded_and_stop(make_emulator: EmulatorFactory) -> None:
    """The proxy itself: a connection limit, and no thread left once closed (so a failing test cannot leak)."""
    emu = make_emulator(lockstep=True)
    before = threading.active_count()
    proxy = FaultProxy(emu.port, max_connections=3)
    proxy.start()
    clients = [ModbusTcpClient("127.0.0.1", port=proxy.port, timeout=1, retries=0) for _ in range(5)]
    try:
        for c in clients:
            c.connect()  # type: ignore[no-untyped-call]
        answered = sum(_answers(c) for c in clients)
        assert answered == 3 and proxy.stats.refused == 2
    finally:
        for c in clients:
            c.close()  # type: ignore[no-untyped-call]
        proxy.close()
    assert proxy.threads_alive == 0
    time.sleep(0.1)
    assert threading.active_count() <= before
