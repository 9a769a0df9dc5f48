"""The emulator as a Modbus TCP device: register map round trip, lockstep, determinism, rejected writes."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymodbus.client import ModbusTcpClient
from pymodbus.constants import ExcCodes

from plant_emulator.devices.registers import (
    DEFAULT_MAP,
    STATUS_WATCHDOG,
    DType,
    ModbusMapSettings,
    RegisterMap,
    Table,
    TagEncoding,
)

from .conftest import ROOT, EmulatorFactory, wait_for_port_file


def client(port: int) -> ModbusTcpClient:
    c = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
    assert c.connect()
    return c


def read_inputs(c: ModbusTcpClient, regmap: RegisterMap) -> dict[str, float]:
    n = regmap.extent(Table.INPUT)
    rr = c.read_input_registers(0, count=n, device_id=1)
    assert not rr.isError(), rr
    return {s.name: s.decode(rr.registers[s.address : s.address + s.count]) for s in regmap.table(Table.INPUT)}


def f32(x: float) -> float:
    return float(struct.unpack(">f", struct.pack(">f", x))[0])


def write(c: ModbusTcpClient, regmap: RegisterMap, **values: float) -> object:
    specs = sorted((regmap.by_name[k] for k in values), key=lambda s: s.address)
    start = specs[0].address
    regs: list[int] = []
    for s in specs:
        assert s.address == start + len(regs), "test helper writes contiguous tags only"
        regs += s.encode(values[s.name])
    return c.write_registers(start, regs, device_id=1)


def test_input_map_round_trip_over_tcp(make_emulator: EmulatorFactory) -> None:
    emu = make_emulator(lockstep=True)
    regmap = emu.server.device.regmap
    c = client(emu.port)
    try:
        assert not write(c, regmap, acid_valve_cmd=30.0, base_valve_cmd=55.5, step=3).isError()
        got = read_inputs(c, regmap)
        snap = emu.call(emu.server.device.plant.snapshot)
        assert got["ph"] == f32(snap.ph)
        assert got["acid_flow"] == f32(snap.acid_flow_lpm)
        assert got["base_flow"] == f32(snap.base_flow_lpm)
        assert got["acid_conductivity"] == f32(snap.acid_conductivity_mscm)
        assert got["base_conductivity"] == f32(snap.base_conductivity_mscm)
        assert got["acid_valve_position"] == f32(snap.acid_valve_position_pct)
        assert got["true_ph"] == f32(snap.true_ph)
        assert got["plant_time"] == pytest.approx(0.3, abs=1e-9)
        assert got["step_count"] == 3
        assert emu.call(lambda: emu.server.device.plant.valve_command("base")) == f32(55.5)
        rr = c.read_holding_registers(0, count=6, device_id=1)
        assert not rr.isError()
        assert regmap.by_name["base_valve_cmd"].decode(rr.registers[2:4]) == f32(55.5)
        assert rr.registers[5] == 100  # step_dt in ms
    finally:
        c.close()


@pytest.mark.parametrize("word_order", ["big", "little"])
def test_encodings_and_word_order(make_emulator: EmulatorFactory, word_order: str) -> None:
    settings = ModbusMapSettings(
        word_order=word_order,  # type: ignore[arg-type]
        encodings={
            "ph": TagEncoding(type=DType.INT16, scale=0.001),
            "acid_flow": TagEncoding(type=DType.UINT16, scale=1.0 / 27648, offset=0.0),
        },
    )
    emu = make_emulator(modbus=settings)
    regmap = emu.server.device.regmap
    assert regmap.by_name["ph"].dtype is DType.INT16
    c = client(emu.port)
    try:
        write(c, regmap, acid_valve_cmd=40.0, base_valve_cmd=60.0, step=10)
        got = read_inputs(c, regmap)
        snap = emu.call(emu.server.device.plant.snapshot)
        assert got["ph"] == pytest.approx(snap.ph, abs=0.0005 + 1e-12)
        assert got["acid_flow"] == pytest.approx(snap.acid_flow_lpm, abs=0.5 / 27648 + 1e-12)
        assert got["base_flow"] == f32(snap.base_flow_lpm)  # float32 in the chosen word order
        raw = c.read_input_registers(4, count=2, device_id=1).registers
        hi, lo = (raw[0], raw[1]) if word_order == "big" else (raw[1], raw[0])
        assert struct.unpack(">f", struct.pack(">HH", hi, lo))[0] == f32(snap.base_flow_lpm)
    finally:
        c.close()


@pytest.mark.parametrize("word_order", ["big", "little"])
def test_encode_image_is_each_specs_encoding(word_order: str) -> None:
    """The image the emulator serves (one pymodbus conversion per encoding group) holds, at every tag's address,
    exactly that tag's own ``encode``: floats, scaled integers saturating at both ends and NaN as the raw minimum,
    in either word order; a tag without a value reads 0, as does every unmapped address."""
    regmap = RegisterMap.build(
        ModbusMapSettings(
            word_order=word_order,  # type: ignore[arg-type]
            encodings={
                "ph": TagEncoding(type=DType.INT16, scale=0.001),
                "acid_flow": TagEncoding(type=DType.UINT16, scale=1.0 / 27648),
                "base_flow": TagEncoding(type=DType.INT32, scale=0.01, offset=-5.0),
            },
        )
    )
    specs = regmap.table(Table.INPUT)
    cases = [math.nan, -1e12, 1e12, 0.0, -2.5, 7.123456789, 123456.7]
    for k in range(len(cases)):
        values = {s.name: cases[(k + j) % len(cases)] for j, s in enumerate(specs) if s.name != "status"}
        image = regmap.encode_image(Table.INPUT, values)
        expected = [0] * regmap.extent(Table.INPUT)
        for spec in specs:
            if spec.name in values:
                expected[spec.address : spec.address + spec.count] = spec.encode(values[spec.name])
        assert image == expected
        assert image[regmap.by_name["status"].address] == 0  # no value given: 0, as unmapped addresses


def trace(make_emulator: EmulatorFactory, seed: int, steps: int = 40) -> list[list[int]]:
    emu = make_emulator(lockstep=True, seed=seed)
    regmap = emu.server.device.regmap
    c = client(emu.port)
    out = []
    try:
        for k in range(steps):
            cmd = 20.0 + 30.0 * math.sin(k / 7.0) ** 2
            assert not write(c, regmap, acid_valve_cmd=cmd, base_valve_cmd=100 - cmd, step=(k + 1) % 65536).isError()
            out.append(list(c.read_input_registers(0, count=regmap.extent(Table.INPUT), device_id=1).registers))
    finally:
        c.close()
    return out


def test_lockstep_determinism(make_emulator: EmulatorFactory) -> None:
    a = trace(make_emulator, seed=7)
    b = trace(make_emulator, seed=7)
    c = trace(make_emulator, seed=8)
    assert a == b
    assert a != c
    times = [RegisterMap.build().by_name["plant_time"].decode(r[14:16]) for r in a]
    assert times == pytest.approx([0.1 * (k + 1) for k in range(40)], abs=1e-9)


def test_step_register_semantics(make_emulator: EmulatorFactory) -> None:
    emu = make_emulator(lockstep=True, step_dt_s=0.25)
    regmap = emu.server.device.regmap
    c = client(emu.port)
    try:
        assert not c.write_register(4, 5, device_id=1).isError()  # 0 -> 5: five steps
        got = read_inputs(c, regmap)
        assert got["step_count"] == 5 and got["plant_time"] == pytest.approx(1.25)
        assert not c.write_register(5, 500, device_id=1).isError()  # step_dt 500 ms
        assert not c.write_register(4, 6, device_id=1).isError()
        got = read_inputs(c, regmap)
        assert got["step_count"] == 6 and got["plant_time"] == pytest.approx(1.75)
        assert not c.write_register(4, 6, device_id=1).isError()  # same value: no step
        assert read_inputs(c, regmap)["step_count"] == 6
        rr = c.write_register(4, 6 + 5000, device_id=1)  # more than MAX_STEPS_PER_WRITE
        assert rr.isError() and rr.exception_code == ExcCodes.ILLEGAL_VALUE
        assert read_inputs(c, regmap)["step_count"] == 6
    finally:
        c.close()


def read_holding(c: ModbusTcpClient, regmap: RegisterMap, *names: str) -> dict[str, float]:
    out = {}
    for name in names:
        spec = regmap.by_name[name]
        rr = c.read_holding_registers(spec.address, count=spec.count, device_id=1)
        assert not rr.isError(), rr
        out[name] = spec.decode(rr.registers)
    return out


def test_output_watchdog_closes_the_valves_when_commands_stop_lockstep(make_emulator: EmulatorFactory) -> None:
    """Plant time since the last valve-command write ≥ output_watchdog: both valves close until the next command."""
    emu = make_emulator(lockstep=True, step_dt_s=0.1)
    dev, regmap = emu.server.device, emu.server.device.regmap
    c = client(emu.port)
    try:
        assert not write(c, regmap, output_watchdog=1000).isError()  # 1 s; 0 (the default) is off
        assert not write(c, regmap, acid_valve_cmd=40.0, base_valve_cmd=60.0).isError()
        for k in range(1, 31):  # a master that writes its commands with every step never trips it (3 s)
            assert not write(c, regmap, acid_valve_cmd=40.0, base_valve_cmd=60.0, step=k).isError()
        assert not int(read_inputs(c, regmap)["status"]) & STATUS_WATCHDOG
        assert not write(c, regmap, step=38).isError()  # last command at 2.9 s, now 3.8 s: still holding
        assert read_holding(c, regmap, "acid_valve_cmd", "base_valve_cmd") == {
            "acid_valve_cmd": 40.0,
            "base_valve_cmd": 60.0,
        }
        assert not write(c, regmap, step=39).isError()  # 1.0 s without a command: tripped
        assert read_holding(c, regmap, "acid_valve_cmd", "base_valve_cmd") == {
            "acid_valve_cmd": 0.0,
            "base_valve_cmd": 0.0,
        }
        assert int(read_inputs(c, regmap)["status"]) & STATUS_WATCHDOG
        assert (dev.plant.valve_command("acid"), dev.plant.valve_command("base")) == (0.0, 0.0)
        assert not write(c, regmap, step=60).isError()  # stays closed
        assert dev.plant.valve_command("base") == 0.0
        assert not write(c, regmap, acid_valve_cmd=30.0, base_valve_cmd=35.0).isError()  # the master is back
        assert not int(read_inputs(c, regmap)["status"]) & STATUS_WATCHDOG
        assert (dev.plant.valve_command("acid"), dev.plant.valve_command("base")) == (30.0, 35.0)
    finally:
        c.close()


def test_output_watchdog_in_real_time_after_the_master_vanishes(make_emulator: EmulatorFactory) -> None:
    """The master writes, then its connection is gone without a word (kill -9): the valves close on their own."""
    emu = make_emulator(lockstep=False, output_watchdog_s=0.5)
    regmap = emu.server.device.regmap
    c = client(emu.port)
    assert not write(c, regmap, acid_valve_cmd=40.0, base_valve_cmd=60.0).isError()
    written = time.monotonic()
    c.close()
    c = client(emu.port)  # an observer, not a master: reads do not feed the watchdog
    try:
        deadline = written + 10.0
        while not int(read_inputs(c, regmap)["status"]) & STATUS_WATCHDOG:
            assert time.monotonic() < deadline, "watchdog never tripped"
            time.sleep(0.05)
        assert time.monotonic() - written >= 0.45
        assert read_holding(c, regmap, "acid_valve_cmd", "base_valve_cmd") == {
            "acid_valve_cmd": 0.0,
            "base_valve_cmd": 0.0,
        }
    finally:
        c.close()


def test_rejected_writes_change_nothing_and_server_keeps_answering(make_emulator: EmulatorFactory) -> None:
    emu = make_emulator(lockstep=False)
    regmap = emu.server.device.regmap
    plant = emu.server.device.plant
    c = client(emu.port)
    try:
        assert not write(c, regmap, acid_valve_cmd=12.5).isError()
        cases = [
            (lambda: write(c, regmap, acid_valve_cmd=150.0), ExcCodes.ILLEGAL_VALUE),
            (lambda: write(c, regmap, acid_valve_cmd=-1.0), ExcCodes.ILLEGAL_VALUE),
            (lambda: c.write_registers(0, [0x7FC0, 0], device_id=1), ExcCodes.ILLEGAL_VALUE),  # NaN
            (lambda: c.write_register(1, 0, device_id=1), ExcCodes.ILLEGAL_ADDRESS),  # half a float
            (lambda: c.write_register(7, 1, device_id=1), ExcCodes.ILLEGAL_ADDRESS),  # unmapped
            (lambda: c.write_register(500, 1, device_id=1), ExcCodes.ILLEGAL_ADDRESS),  # beyond the map
            (lambda: c.write_register(4, 1, device_id=1), ExcCodes.ILLEGAL_VALUE),  # step in real time
            (lambda: c.write_register(44, 9, device_id=1), ExcCodes.ILLEGAL_VALUE),  # no such scenario
            (lambda: c.write_coil(0, True, device_id=1), ExcCodes.ILLEGAL_FUNCTION),
            (lambda: c.read_input_registers(21, count=5, device_id=1), ExcCodes.ILLEGAL_ADDRESS),
        ]
        for k, (call, code) in enumerate(cases):
            rr = call()
            assert rr.isError(), f"case {k} was accepted"
            assert rr.exception_code == code, f"case {k}: {rr}"
        # Combined write with one bad value: nothing of it takes effect.
        regs = regmap.by_name["acid_valve_cmd"].encode(50.0) + regmap.by_name["base_valve_cmd"].encode(101.0)
        assert c.write_registers(0, regs, device_id=1).isError()
        assert emu.call(lambda: plant.valve_command("acid")) == 12.5
        assert emu.server.device.counters.rejected == len(cases) + 1
        assert not c.read_input_registers(0, count=4, device_id=1).isError()
    finally:
        c.close()


def test_fault_registers_reach_the_plant(make_emulator: EmulatorFactory) -> None:
    emu = make_emulator(lockstep=True)
    regmap = emu.server.device.regmap
    plant = emu.server.device.plant
    c = client(emu.port)
    try:
        assert not write(c, regmap, ph_fault_mode=4, ph_fault_value=0.0).isError()  # NaN
        assert not c.write_register(4, 1, device_id=1).isError()
        assert math.isnan(read_inputs(c, regmap)["ph"])
        assert read_inputs(c, regmap)["fault_bits"] != 0
        assert not write(c, regmap, acid_pump_trip=1).isError()
        assert not write(c, regmap, acid_feed_conc=0.0624).isError()
        assert emu.call(lambda: plant.feed_concentration("acid")) == f32(0.0624)
        assert not write(c, regmap, clear_faults=1).isError()
        rr = c.read_holding_registers(45, count=1, device_id=1)
        assert rr.registers == [0]
        assert not c.write_register(4, 2, device_id=1).isError()
        got = read_inputs(c, regmap)
        assert math.isfinite(got["ph"]) and got["fault_bits"] == 0
    finally:
        c.close()


def test_malformed_frames_and_dropped_clients_do_not_stop_the_server(make_emulator: EmulatorFactory) -> None:
    emu = make_emulator(lockstep=True)
    for payload in (
        b"\x00\x01\x00\x00\x00\x06\x01\x63\x00\x00\x00\x01",
        b"garbage" * 50,
        b"\x00\x01\x00\x00\xff\xff",
    ):
        with socket.create_connection(("127.0.0.1", emu.port), timeout=2) as s:
            s.sendall(payload)
            s.settimeout(0.3)
            with contextlib.suppress(TimeoutError):
                s.recv(256)
    s = socket.create_connection(("127.0.0.1", emu.port), timeout=2)
    s.close()  # dropped without a request
    c = client(emu.port)
    try:
        assert not c.read_input_registers(0, count=2, device_id=1).isError()
    finally:
        c.close()


def test_registers_json_cli_lists_the_map() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "plant_emulator.cli", "registers", "--json"],
        check=True,
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    ).stdout
    doc = json.loads(out)
    names = [r["name"] for r in doc["registers"]]
    inputs = [s.name for s in DEFAULT_MAP if s.table is Table.INPUT]
    assert names == [s.name for s in DEFAULT_MAP] + [n + "_mirror" for n in inputs]
    ph = doc["registers"][0]
    assert ph == {**ph, "table": "input", "address": 0, "count": 2, "type": "float32", "access": "r"}


def test_serve_cli_lockstep_and_sigterm(tmp_path: Path) -> None:
    port_file = tmp_path / "port"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "plant_emulator.cli",
            "serve",
            "--lockstep",
            "--port",
            "0",
            "--port-file",
            str(port_file),
            "--set",
            "server.output_watchdog_s=0.5",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        c = client(wait_for_port_file(proc, port_file))
        try:
            assert not c.write_register(4, 10, device_id=1).isError()
            rr = c.read_input_registers(16, count=2, device_id=1)
            assert RegisterMap.build().by_name["step_count"].decode(rr.registers) == 10
            assert c.read_holding_registers(46, count=1, device_id=1).registers == [500]  # --set reached the device
        finally:
            c.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    assert b"emulator_listening" in (proc.stderr.read() if proc.stderr else b"")


def test_a_plant_started_at_its_operating_point_publishes_consistent_registers_and_stays(
    make_emulator: EmulatorFactory,
) -> None:
    """Over Modbus TCP: the command registers are the plant's own, the stems and flows read the operating point,
    and writing the position readbacks back as commands for 30 s changes neither the stems nor the true pH."""
    from plant_emulator.plants.params import PlantParams
    from plant_emulator.plants.valves import settled_command

    params = PlantParams.model_validate(
        PlantParams.default().model_dump() | {"operating_point": {"ph": 7.0, "total_flow_lpm": 0.75}}
    )
    resolved = params.resolved()
    pa, pb = resolved.acid_line.initial_valve_pct, resolved.base_line.initial_valve_pct
    emu = make_emulator(lockstep=True, params=params)
    regmap = emu.server.device.regmap
    c = client(emu.port)
    try:
        held = read_holding(c, regmap, "acid_valve_cmd", "base_valve_cmd")
        assert held["acid_valve_cmd"] == f32(settled_command(params.acid_line.valve, pa))
        assert held["base_valve_cmd"] == f32(settled_command(params.base_line.valve, pb))
        x = read_inputs(c, regmap)
        assert (x["acid_valve_position"], x["base_valve_position"]) == (f32(pa), f32(pb))
        assert (x["acid_flow"], x["base_flow"]) == (f32(pa / 100.0), f32(pb / 100.0))
        assert x["true_ph"] == f32(7.0)
        for k in range(300):
            cmds = {"acid_valve_cmd": x["acid_valve_position"], "base_valve_cmd": x["base_valve_position"]}
            assert not write(c, regmap, **cmds, step=(k + 1) % 65536).isError()
            x = read_inputs(c, regmap)
            assert (x["acid_valve_position"], x["base_valve_position"]) == (f32(pa), f32(pb))
            assert abs(x["true_ph"] - 7.0) < 1e-5
    finally:
        c.close()
