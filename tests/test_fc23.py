"""One Modbus transaction per lockstep scan: FC 23 (read/write multiple registers) against the emulator's holding
mirror of its input registers, checked with an independent client (pyModbusTCP), and phplc's use of it: chosen
only when the inputs fit one read block and the outputs one write block, the same records as two transactions,
and a device without FC 23 falling back (logged once)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog
from pymodbus.constants import ExcCodes
from pyModbusTCP.client import ModbusClient

from phplc.config import Config, Device, Tag, load_config
from phplc.io.modbus_server import Request
from phplc.io.tags import coalesce, read_write_plan, write_plan
from phplc.ops.service import Service
from plant_emulator.devices.config import load_config as load_emulator_config
from plant_emulator.devices.config import resolve_plant
from plant_emulator.devices.hosting import make_plant, register_map
from plant_emulator.devices.registers import INPUT_MIRROR_BASE, MIRROR_SUFFIX, RegisterMap, Table
from plant_emulator.devices.server import EmulatorDevice, EmulatorServer, ThreadedEmulator

from .conftest import ROOT, EmulatorFactory, controller_config

WALL_FIELDS = ("lat_ms", "exec_ms", "missed", "overruns")


def fc23_client(port: int) -> ModbusClient:
    c = ModbusClient(host="127.0.0.1", port=port, unit_id=1, timeout=2.0, auto_open=True)
    assert c.open()
    return c


def decode_mirror(regmap: RegisterMap, regs: list[int]) -> dict[str, float]:
    """Every input register of the map, decoded from a read of the whole mirror."""
    return {s.name: s.decode(regs[s.address : s.address + s.count]) for s in regmap.table(Table.INPUT)}


@pytest.fixture
def hs_emulator() -> Iterator[ThreadedEmulator]:
    config = load_emulator_config(resolve_plant("henson-seborg"))
    device = EmulatorDevice(make_plant(config, seed=1), register_map(config), lockstep=True, step_dt_s=0.1)
    emu = ThreadedEmulator(EmulatorServer(device, host="127.0.0.1", port=0))
    emu.start()
    yield emu
    emu.stop()


# -- the emulator ------------------------------------------------------------------------------------------------
def test_fc23_writes_then_steps_then_reads_the_stepped_pilot(make_emulator: EmulatorFactory) -> None:
    emu = make_emulator(lockstep=True, seed=3)
    device = emu.server.device
    regmap = device.regmap
    at, n = regmap.mirror()
    assert at == INPUT_MIRROR_BASE and n == regmap.extent(Table.INPUT)
    c = fc23_client(emu.port)
    try:
        before = decode_mirror(regmap, c.read_holding_registers(at, n))
        assert before["step_count"] == 0 and before["plant_time"] == 0.0
        assert c.read_holding_registers(at, n) == c.read_input_registers(0, n)  # FC 3 of the mirror = FC 4
        regs = [
            *regmap.by_name["acid_valve_cmd"].encode(37.5),
            *regmap.by_name["base_valve_cmd"].encode(61.25),
            *regmap.by_name["step"].encode(1),
        ]
        got = c.write_read_multiple_registers(0, regs, at, n)
        assert got is not None, c.last_except_as_txt
        after = decode_mirror(regmap, got)
        # The write came first (the valves took the commands), then the step, then the read (of the stepped plant).
        assert emu.call(lambda: device.plant.valve_command("acid")) == 37.5
        assert emu.call(lambda: device.plant.valve_command("base")) == 61.25
        assert after["step_count"] == 1 and after["plant_time"] == pytest.approx(0.1)
        assert got == emu.call(device.input_image)
        assert got == c.read_input_registers(0, n)
    finally:
        c.close()


def test_fc23_on_the_hosted_henson_seborg_plant(hs_emulator: ThreadedEmulator) -> None:
    device = hs_emulator.server.device
    regmap = device.regmap
    at, _ = regmap.mirror()
    n = 10  # ph, the three flows and the level: the map's gaps are refused in the mirror as in the input table
    c = fc23_client(hs_emulator.port)
    try:
        q3 = regmap.by_name["base_flow_cmd"]
        step = regmap.by_name["step"]
        assert (q3.address + q3.count, step.address) == (4, 4)  # one write block: q3, then the step
        assert c.read_holding_registers(at + 10, 4) is None and c.last_except == ExcCodes.ILLEGAL_ADDRESS
        got = c.write_read_multiple_registers(q3.address, [*q3.encode(20.0), *step.encode(5)], at, n)
        assert got is not None, c.last_except_as_txt
        assert got == hs_emulator.call(device.input_image)[:n] == c.read_input_registers(0, n)
        clock = regmap.by_name["plant_time" + MIRROR_SUFFIX]
        assert clock.decode(c.read_holding_registers(clock.address, 2)) == pytest.approx(0.5)
        assert hs_emulator.call(lambda: device.holding_value("base_flow_cmd")) == 20.0
        assert hs_emulator.call(lambda: device.counters.steps) == 5
    finally:
        c.close()


def test_a_write_to_the_mirror_is_refused_and_changes_nothing(make_emulator: EmulatorFactory) -> None:
    emu = make_emulator(lockstep=True)
    device = emu.server.device
    regmap = device.regmap
    at, n = regmap.mirror()
    ph = regmap.by_name["ph" + MIRROR_SUFFIX]
    assert (ph.table, ph.address, ph.mirror_of, ph.writable) == (Table.HOLDING, at, "ph", False)
    c = fc23_client(emu.port)
    try:
        image = c.read_input_registers(0, n)
        assert not c.write_multiple_registers(ph.address, ph.encode(7.0))
        assert c.last_except == ExcCodes.ILLEGAL_ADDRESS
        # FC 23 whose write reaches the mirror: refused before anything is written or stepped
        cmd = regmap.by_name["acid_valve_cmd"]
        assert c.write_read_multiple_registers(at, ph.encode(7.0), at, n) is None
        assert c.last_except == ExcCodes.ILLEGAL_ADDRESS
        assert c.write_read_multiple_registers(cmd.address, cmd.encode(50.0), at, n) is not None  # no step in it
        assert c.read_input_registers(0, n) == image
        assert emu.call(lambda: device.counters.steps) == 0
    finally:
        c.close()
    assert "read-only" in device.counters.rejections[0]


# -- the plan ----------------------------------------------------------------------------------------------------
def _tag(name: str, table: str, address: int, device: str = "d") -> Tag:
    return Tag(name=name, device=device, table=table, address=address)  # type: ignore[arg-type]


def test_fc23_is_planned_only_when_inputs_and_outputs_each_fit_one_block() -> None:
    dev = Device(name="d", read_write_multiple=True, input_mirror=100)
    inputs = [_tag("ph", "input", 0), _tag("flow", "input", 2)]
    outputs = {"cmd": _tag("cmd", "holding", 0), "step": _tag("step", "holding", 2)}
    w = write_plan(outputs, outputs)
    plan = read_write_plan(dev, coalesce(inputs), w)
    assert plan is not None and (plan.read_at, plan.read.count, plan.write.start, plan.write.count) == (100, 4, 0, 4)
    # off by default (a real PLC may not implement FC 23)
    assert read_write_plan(Device(name="d"), coalesce(inputs), w) is None
    # input-table tags need the mirror; holding-table inputs are read where they are
    assert read_write_plan(Device(name="d", read_write_multiple=True), coalesce(inputs), w) is None
    held = [_tag("ph", "holding", 40), _tag("flow", "holding", 42)]
    plan = read_write_plan(Device(name="d", read_write_multiple=True), coalesce(held), w)
    assert plan is not None and plan.read_at == 40
    # two read blocks (a gap), or two write blocks: today's transactions
    assert read_write_plan(dev, coalesce([*inputs, _tag("lvl", "input", 10)]), w) is None
    split = {**outputs, "step": _tag("step", "holding", 8)}
    assert read_write_plan(dev, coalesce(inputs), write_plan(split, split)) is None
    # outputs on another device than the inputs
    other = {"cmd": _tag("cmd", "holding", 0, device="e")}
    assert read_write_plan(dev, coalesce(inputs), write_plan(other, other)) is None
    # a mirror past the last register
    assert read_write_plan(Device(name="d", read_write_multiple=True, input_mirror=65534), coalesce(inputs), w) is None


def test_the_key_is_validated_with_its_path(tmp_path: Path) -> None:
    from phplc.config import ConfigError, parse_config

    data = load_config(ROOT / "config" / "emulator.toml").model_dump(mode="json")
    data["devices"][0]["read_write_multiple"] = "yes"
    with pytest.raises(ConfigError, match=r"devices\.0\.read_write_multiple"):
        parse_config(data, "t")
    assert not load_config(ROOT / "config" / "plc-example.toml").devices[0].read_write_multiple


# -- phplc over TCP ----------------------------------------------------------------------------------------------
def _run(cfg: Config, scans: int) -> tuple[list[dict[str, Any]], int]:
    """``scans`` lockstep scans; the records and the link's requests during them."""
    svc = Service(cfg)
    engine = svc.start()
    records: list[dict[str, Any]] = []
    engine.on_scan = records.append
    before = engine.link_status()["emulator"][0].requests
    try:
        svc.run(scans * cfg.scan.period_s)
        requests = engine.link_status()["emulator"][0].requests - before
    finally:
        svc.stop()
    return [{k: v for k, v in r.items() if k not in WALL_FIELDS} for r in records], requests


def _same(a: object, b: object) -> bool:
    """Equal, NaN included (a missing value is NaN in both)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def test_one_transaction_per_scan_and_the_same_records_as_two(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    scans = 40
    fc23 = controller_config(make_emulator(lockstep=True, seed=5).port, tmp_path / "a")
    assert fc23.devices[0].read_write_multiple
    port = make_emulator(lockstep=True, seed=5).port
    device = {**fc23.devices[0].model_dump(mode="json"), "read_write_multiple": False, "port": port}
    two = controller_config(port, tmp_path / "b", devices=[device])
    rec_a, req_a = _run(fc23, scans)
    rec_b, req_b = _run(two, scans)
    assert len(rec_a) == len(rec_b) == scans
    assert req_a == scans + 1  # the first scan's read, then one FC 23 per scan
    assert req_b == 2 * scans
    assert all(r["mode"] == "auto" and r["x"]["comm_ok"] and r["write_ok"] for r in rec_a)
    for a, b in zip(rec_a, rec_b, strict=True):
        assert _same(a, b), (a, b)


def test_a_device_without_fc23_falls_back_logged_once(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    emu = make_emulator(lockstep=True, seed=5)
    device = emu.server.device
    served = device.register_device()

    def no_fc23(request: Request) -> ExcCodes | None:
        if request.function_code == 23:
            assert device.refusals is not None
            return device.refusals.refuse(ExcCodes.ILLEGAL_FUNCTION, "FC 23 not implemented here")
        return served.answer(request)

    emu.stop()  # serve the same device again, through the refusing callback
    device.register_device = lambda: dataclasses.replace(served, answer=no_fc23)  # type: ignore[method-assign]
    again = ThreadedEmulator(EmulatorServer(device, host="127.0.0.1", port=0))
    again.start()
    try:
        scans = 30
        with structlog.testing.capture_logs() as logs:
            records, requests = _run(controller_config(again.port, tmp_path), scans)
    finally:
        again.stop()
    warnings = [e for e in logs if e["event"] == "read_write_multiple_unsupported"]
    assert len(warnings) == 1 and warnings[0]["log_level"] == "warning"
    assert device.counters.rejections == ["FC 23 not implemented here"]  # asked once
    assert len(records) == scans and device.counters.steps == scans
    assert requests == 2 * scans + 1  # the refused FC 23, then today's read and write
    assert all(r["x"]["comm_ok"] and r["write_ok"] for r in records)
    assert records[-1]["mode"] == "auto"
