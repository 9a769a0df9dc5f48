"""The operator interface over real TCP: a pymodbus client against the service's operator port (port 0)."""

from __future__ import annotations

import itertools
import json
import math
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from pymodbus.client import ModbusTcpClient
from pymodbus.constants import ExcCodes

from phplc.log.reader import iter_messages
from phplc.ops.operator import (
    ALARM_BITS,
    REQUEST_AUTO,
    REQUEST_MANUAL,
    REQUEST_RESET,
    OperatorInterface,
    Register,
    input_values,
    register_map,
)
from phplc.ops.service import Service
from plant_emulator.devices.server import ThreadedEmulator

from .conftest import ROOT, EmulatorFactory, controller_config

INPUT = {r.name: r for r in register_map() if r.table == "input"}
HOLDING = {r.name: r for r in register_map() if r.table == "holding"}
INPUT_COUNT = max(r.address + r.count for r in INPUT.values())


def f32(v: float) -> float:
    return float(struct.unpack(">f", struct.pack(">f", v))[0])


@dataclass
class Rig:
    emu: ThreadedEmulator
    svc: Service
    client: ModbusTcpClient
    records: list[dict[str, Any]]
    stopped: bool = False

    @property
    def operator(self) -> OperatorInterface:
        assert self.svc.operator is not None
        return self.svc.operator

    def stop(self) -> Any:
        self.stopped = True
        return self.svc.stop()

    def scan(self, n: int = 1) -> dict[str, Any]:
        assert self.svc.engine is not None
        for _ in range(n):
            self.svc.engine.scan_once()
        return self.records[-1]

    def read_inputs(self) -> dict[str, float]:
        rr = self.client.read_input_registers(0, count=INPUT_COUNT, device_id=1)
        assert not rr.isError(), rr
        return {r.name: r.decode(rr.registers[r.address : r.address + r.count]) for r in INPUT.values()}

    def read_holding(self) -> dict[str, float]:
        end = max(r.address + r.count for r in HOLDING.values())
        rr = self.client.read_holding_registers(0, count=end, device_id=1)
        assert not rr.isError(), rr
        return {r.name: r.decode(rr.registers[r.address : r.address + r.count]) for r in HOLDING.values()}

    def write(self, **values: float) -> Any:
        """One write request covering the named holding registers (they must be contiguous)."""
        regs = sorted((HOLDING[name] for name in values), key=lambda r: r.address)
        words: list[int] = []
        for r in regs:
            assert r.address == regs[0].address + len(words), "not contiguous"
            words += r.encode(values[r.name])
        return self.client.write_registers(regs[0].address, words, device_id=1)


def refused(rr: Any, code: ExcCodes) -> bool:
    return bool(rr.isError()) and rr.exception_code == code


@pytest.fixture
def rig(make_emulator: EmulatorFactory, tmp_path: Path) -> Iterator[Rig]:
    emu = make_emulator(lockstep=True, seed=2)
    cfg = controller_config(
        emu.port,
        tmp_path,
        operator={"enabled": True, "port": 0},
        setpoint={"rate_limit_per_s": 0.5},  # 0.05 pH per 0.1 s scan
        safety={"comm_loss_scans": 3, "recover_scans": 5},
    )
    svc = Service(cfg)
    engine = svc.start()
    records: list[dict[str, Any]] = []
    engine.on_scan = records.append
    assert svc.operator is not None and svc.operator.port > 0
    client = ModbusTcpClient("127.0.0.1", port=svc.operator.port, timeout=2, retries=0)
    assert client.connect()
    rig = Rig(emu, svc, client, records)
    yield rig
    client.close()
    if not rig.stopped:
        svc.stop()


def test_off_by_default_and_loopback_by_default(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    emu = make_emulator(lockstep=True)
    cfg = controller_config(emu.port, tmp_path)
    assert not cfg.operator.enabled and cfg.operator.host == "127.0.0.1"
    svc = Service(cfg)
    svc.start()
    try:
        assert svc.operator is None
        assert not any(t.name == "operator" for t in threading.enumerate())
    finally:
        svc.stop()


def test_status_reads_match_the_engines_last_record(rig: Rig) -> None:
    rr = rig.client.read_input_registers(0, count=2, device_id=1)
    assert refused(rr, ExcCodes.DEVICE_BUSY)  # nothing to report before the first scan
    rec = rig.scan(40)
    got = rig.read_inputs()
    lat = sorted(r["lat_ms"] for r in rig.records)
    exe = sorted(r["exec_ms"] for r in rig.records)
    expected = input_values(rec, lat[math.ceil(0.99 * len(lat)) - 1], exe[math.ceil(0.99 * len(exe)) - 1])
    for name, reg in INPUT.items():
        want = expected[name]
        if reg.type == "float32":
            assert got[name] == f32(want), name
        else:
            assert got[name] == pytest.approx(round(want / reg.scale) * reg.scale), name
    assert got["scan_number"] == 39 and got["mode"] == 1 and got["status"] == 0b011
    assert got["ph"] == f32(rec["x"]["ph"]) and got["exec_p99"] > 0
    assert got["plant_time"] == pytest.approx(3.9)
    # Holding registers read back what is in force.
    held = rig.read_holding()
    assert held == {
        "setpoint": f32(rec["sp_target"]),
        "acid_valve_manual": f32(rec["acid_valve"]),
        "base_valve_manual": f32(rec["base_valve"]),
        "mode_request": 1,
    }


def test_setpoint_write_reaches_the_scan_through_the_rate_limit(rig: Rig) -> None:
    rig.scan(5)
    assert not rig.write(setpoint=8.0).isError()
    rec = rig.scan()
    assert rec["x"]["sp_override"] == 8.0 and rec["sp_target"] == 8.0
    assert rec["sp"] == pytest.approx(7.05)
    ramp = [rig.scan()["sp"] for _ in range(25)]
    assert ramp[17] < 7.99 and ramp[18] == pytest.approx(8.0) and ramp[-1] == 8.0  # 0.05 per scan: 20 scans
    assert rig.read_inputs()["setpoint"] == 8.0 and rig.read_holding()["setpoint"] == 8.0
    # Outside setpoint.min–max (2–12) or not a number: refused, and nothing reaches the scan.
    for bad in (12.5, 1.0, math.nan, math.inf):
        assert refused(rig.write(setpoint=bad), ExcCodes.ILLEGAL_VALUE), bad
    rec = rig.scan()
    assert rec["x"]["sp_override"] is None and rec["sp_target"] == 8.0
    assert rig.operator.counters.rejected == 4 and "outside 2.0–12.0" in rig.operator.counters.rejections[0]


def test_unmapped_split_and_unsupported_requests_are_refused(rig: Rig) -> None:
    rig.scan(3)
    c = rig.client
    assert refused(c.write_registers(100, [0, 0], device_id=1), ExcCodes.ILLEGAL_ADDRESS)  # unmapped
    assert refused(c.write_register(8, 1, device_id=1), ExcCodes.ILLEGAL_ADDRESS)  # input-only data: not holding
    assert refused(c.write_register(1, 0, device_id=1), ExcCodes.ILLEGAL_ADDRESS)  # half of the setpoint float
    assert refused(c.write_registers(6, [1, 0], device_id=1), ExcCodes.ILLEGAL_ADDRESS)  # past mode_request
    assert refused(c.read_input_registers(30, count=2, device_id=1), ExcCodes.ILLEGAL_ADDRESS)  # past the map
    assert refused(c.write_coil(0, True, device_id=1), ExcCodes.ILLEGAL_FUNCTION)
    assert refused(rig.write(mode_request=0), ExcCodes.ILLEGAL_VALUE)
    assert refused(rig.write(mode_request=REQUEST_RESET), ExcCodes.ILLEGAL_VALUE)  # not in FAILSAFE
    assert rig.operator.counters.rejected == 8 and rig.operator.counters.writes == 0
    rec = rig.scan()
    assert rec["x"]["op"] is None and rec["x"]["sp_override"] is None and rec["mode"] == "auto"


def test_manual_valves_only_in_manual_reach_the_valves_and_are_recorded(rig: Rig) -> None:
    rig.scan(20)
    device = rig.emu.server.device
    assert refused(rig.write(acid_valve_manual=42.0), ExcCodes.ILLEGAL_VALUE)  # AUTO: refused
    assert not rig.write(mode_request=REQUEST_MANUAL).isError()
    held = rig.scan()
    assert held["mode"] == "manual" and rig.read_inputs()["mode"] == 2
    assert not rig.write(acid_valve_manual=42.0, base_valve_manual=17.5).isError()
    rec = rig.scan()
    assert (rec["acid_valve"], rec["base_valve"]) == (42.0, 17.5)
    assert rig.emu.call(lambda: device.holding_value("acid_valve_cmd")) == 42.0  # the emulator's valve command
    assert rig.emu.call(lambda: device.holding_value("base_valve_cmd")) == 17.5
    assert refused(rig.write(base_valve_manual=150.0), ExcCodes.ILLEGAL_VALUE)
    assert rig.scan(3)["acid_valve"] == 42.0  # held in MANUAL
    assert not rig.write(mode_request=REQUEST_AUTO).isError()
    assert rig.scan()["mode"] == "auto"
    # From AUTO, valves written together with a MANUAL request apply on top of the hold, in the same scan.
    assert not rig.write(acid_valve_manual=10.0, base_valve_manual=20.0, mode_request=REQUEST_MANUAL).isError()
    rec = rig.scan()
    assert rec["mode"] == "manual" and (rec["acid_valve"], rec["base_valve"]) == (10.0, 20.0)
    summary = rig.stop()
    events = [m.data for m in iter_messages(summary.files[0], topics=["/events"])]
    writes = [e for e in events if e["kind"] == "operator_write"]
    assert [{k: v for k, v in e.items() if k not in ("t", "kind")} for e in writes] == [
        {"mode": "auto", "mode_request": "manual"},
        {"mode": "manual", "acid_valve_manual": 42.0, "base_valve_manual": 17.5},
        {"mode": "manual", "mode_request": "auto"},
        {"mode": "auto", "acid_valve_manual": 10.0, "base_valve_manual": 20.0, "mode_request": "manual"},
    ]
    requests = [e for e in events if e["kind"] == "operator_request"]
    assert len(requests) == 4 and requests[1]["acid_valve"] == 42.0  # and each was taken by a scan


def test_failsafe_reset_returns_to_auto_when_the_safety_block_allows(rig: Rig, make_emulator: EmulatorFactory) -> None:
    rig.scan(10)
    assert not rig.write(mode_request=REQUEST_MANUAL).isError()
    assert rig.scan()["mode"] == "manual"
    port = rig.emu.port
    rig.emu.stop()
    deadline = time.monotonic() + 20
    while rig.scan()["mode"] != "failsafe":
        assert time.monotonic() < deadline
    inputs = rig.read_inputs()  # the interface keeps serving while the plant is unreachable
    alarms = rig.records[-1]["alarms"]
    assert "failsafe" in alarms and "comm_loss" in alarms
    assert inputs["mode"] == 3 and inputs["alarms"] == sum(1 << ALARM_BITS.index(a) for a in alarms)
    assert refused(rig.write(acid_valve_manual=5.0), ExcCodes.ILLEGAL_VALUE)  # not in FAILSAFE
    assert not rig.write(mode_request=REQUEST_RESET).isError()
    rig.scan()
    assert rig.records[-1]["mode"] == "failsafe"  # a reset does not cut the recovery short
    make_emulator(lockstep=True, seed=2, port=port)
    while rig.records[-1]["mode"] == "failsafe":
        assert time.monotonic() < deadline, "no return from FAILSAFE"
        rig.scan()
    good = [r for r in rig.records[-6:-1] if r["x"]["comm_ok"]]
    assert len(good) >= 4  # recover_scans = 5 good scans before the return
    assert rig.records[-1]["mode"] == "auto"  # without the reset it would have returned to MANUAL


def test_the_scan_never_waits_for_the_operator_interface(rig: Rig) -> None:
    rig.scan(2)
    stalled_until = threading.Event()

    def stall() -> None:
        time.sleep(2.0)
        stalled_until.set()

    blocker = threading.Thread(target=rig.operator.call, args=(stall,), daemon=True)
    blocker.start()
    time.sleep(0.1)  # the server's loop is now blocked
    rig.scan(50)
    assert not stalled_until.is_set()  # 50 scans done while the interface could not answer anything
    blocker.join(10)
    assert rig.read_inputs()["scan_number"] == 51  # and it serves the latest record afterwards


def test_registers_json_cli() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "phplc.cli", "registers", "--json", "--config", str(ROOT / "config" / "emulator.toml")],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    regs = {(r["table"], r["name"]): r for r in doc["registers"]}
    assert doc["word_order"] == "big" and doc["unit_id"] == 1
    sp = regs[("holding", "setpoint")]
    assert (sp["address"], sp["count"], sp["type"], sp["units"], sp["access"]) == (0, 2, "float32", "pH", "rw")
    assert "accepted 2.0–12.0" in sp["description"]
    assert regs[("input", "acid_flow")]["units"] == "L/min" and regs[("input", "mode")]["type"] == "uint16"
    assert {r["access"] for r in doc["registers"] if r["table"] == "input"} == {"r"}
    assert {k for k, _ in regs} == {"input", "holding"}
    # No two registers of a table overlap, and the input table has no gaps (one read gets everything).
    for table in ("input", "holding"):
        spans = sorted((r["address"], r["address"] + r["count"]) for r in doc["registers"] if r["table"] == table)
        assert all(a[1] == b[0] for a, b in itertools.pairwise(spans)), table


def test_register_encoding_round_trips() -> None:
    for reg in register_map():
        for v in (0.0, 1.0, 7.25, 100.0):
            assert reg.decode(reg.encode(v)) == pytest.approx(v, abs=reg.scale / 2), reg.name
    counter = Register("n", "input", 0, "uint32", "1", "", wraps=True)
    assert counter.decode(counter.encode(2**32 + 5)) == 5
    saturating = Register("n", "input", 0, "uint16", "1", "")
    assert saturating.decode(saturating.encode(70000)) == 65535 and saturating.decode(saturating.encode(-3)) == 0
