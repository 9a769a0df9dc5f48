"""The henson-seborg benchmark plant: its plant file, its steady state, and the device over real Modbus TCP."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest
from pydantic import BaseModel
from pymodbus.client import ModbusTcpClient
from pymodbus.constants import ExcCodes
from scipy.optimize import brentq

from plant_emulator.devices.config import load_config, resolve_plant
from plant_emulator.devices.hosting import make_plant, register_map
from plant_emulator.devices.registers import HS_MAP, RegisterMap, RegisterSpec, Table
from plant_emulator.devices.server import EmulatorDevice, EmulatorServer, ThreadedEmulator
from plant_emulator.plants.faults import Scenario, load_scenario
from plant_emulator.plants.henson_seborg import HensonSeborgParams, HensonSeborgPlant, steady_state
from plant_emulator.plants.params import PlantParams
from plant_emulator.plants.plant import Plant
from plant_emulator.tools.process import EmulatorProcess

from .conftest import ROOT

HS_TOML = ROOT / "config" / "plants" / "henson-seborg.toml"
NOMINAL_Q = (16.6, 0.55, 15.55)  # Henson & Seborg 1994, ml/s (q3 printed 15.6: see the plant file)
STREAMS = ((3.0e-3, 0.0), (-3.0e-2, 3.0e-2), (-3.05e-3, 5.0e-5))  # (Wa, Wb) of HNO3, NaHCO3, NaOH
PK1, PK2 = 6.35, 10.25


# -- an independent steady state: the paper's equations written out -----------------------------------------
def paper_ph(wa: float, wb: float) -> float:
    """Henson & Seborg's charge balance, Wa + 10^(pH−14) − 10^(−pH) + Wb·(1 + 2·10^(pH−pK2)) /
    (1 + 10^(pK1−pH) + 10^(pH−pK2)) = 0, solved for pH by brentq."""

    def g(ph: float) -> float:
        return (
            wa
            + 10 ** (ph - 14)
            - 10 ** (-ph)
            + wb * (1 + 2 * 10 ** (ph - PK2)) / (1 + 10 ** (PK1 - ph) + 10 ** (ph - PK2))
        )

    return float(brentq(g, 0.0, 14.0, xtol=1e-12))


def paper_steady_state(q: tuple[float, float, float]) -> tuple[float, float]:
    """(h, pH) with dh/dt = 0 and dWi/dt = 0: Cv·(h + z)^n = Σq, Wi = Σ qj·Wij / Σq."""
    total = sum(q)
    h = (total / 4.59) ** (1 / 0.607) - 11.5
    wa = sum(qi * s[0] for qi, s in zip(q, STREAMS, strict=True)) / total
    wb = sum(qi * s[1] for qi, s in zip(q, STREAMS, strict=True)) / total
    return h, paper_ph(wa, wb)


# -- the plant file -------------------------------------------------------------------------------------------
def _walk(model: BaseModel, path: str = "") -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    for name, field in type(model).model_fields.items():
        value = getattr(model, name)
        key = f"{path}.{name}" if path else name
        out += _walk(value, key) if isinstance(value, BaseModel) else [(key, field)]
    return out


def test_plant_file_equals_the_defaults_and_names_its_model() -> None:
    assert resolve_plant("henson-seborg") == HS_TOML
    cfg = load_config(HS_TOML)
    assert cfg.model == "henson-seborg"
    assert cfg.plant == HensonSeborgParams.default()
    assert tomllib.loads(HS_TOML.read_text())["model"] == "henson-seborg"


def test_every_value_has_a_source_note_and_the_file_carries_it() -> None:
    text = HS_TOML.read_text(encoding="utf-8")
    flat = " ".join(line.lstrip("# ").strip() for line in text.splitlines() if line.startswith("#"))
    for key, field in _walk(HensonSeborgParams.default()):
        desc = field.description  # type: ignore[attr-defined]
        assert desc, f"{key} has no description"
        assert desc.startswith(("Henson & Seborg 1994", "assumed:")), key
        assert " ".join(desc.split()) in flat, f"{key}: its note is missing from {HS_TOML.name}"


def test_nominal_steady_state_numbers() -> None:
    ss = steady_state(HensonSeborgParams.default())
    h, ph = paper_steady_state(NOMINAL_Q)
    assert ss.level_cm == pytest.approx(13.900096, abs=1e-6)
    assert ss.level_cm == pytest.approx(h, abs=1e-9)
    assert ss.wa == pytest.approx(-4.320336e-4, rel=1e-6)
    assert ss.wb == pytest.approx(5.283639e-4, rel=1e-6)
    assert ss.ph == pytest.approx(7.000173, abs=1e-6)
    assert ss.ph == pytest.approx(ph, abs=1e-9)
    # The printed q3 = 15.6 is 15.55 rounded: 15.55 reproduces the printed Wa4 = −4.32e-4, Wb4 = 5.28e-4 and pH 7,
    # while 15.6 itself would sit at pH 7.026.
    h6, ph6 = paper_steady_state((16.6, 0.55, 15.6))
    assert ph6 == pytest.approx(7.0258, abs=1e-3) and h6 == pytest.approx(13.964, abs=0.01)
    assert ss.wa == pytest.approx(-4.32e-4, rel=2e-3) and ss.wb == pytest.approx(5.28e-4, rel=2e-3)


def test_model_is_a_true_steady_state_and_converges_to_the_paper_solve() -> None:
    plant = HensonSeborgPlant(HensonSeborgParams.default(), seed=1)
    ss = plant.nominal
    for _ in range(10_000):
        plant.step(0.1)
    assert abs(plant.level_cm - ss.level_cm) < 1e-9 and abs(plant.true_ph - ss.ph) < 1e-9
    plant.set_flow("base", 14.0)
    for _ in range(400):
        plant.step(15.0)  # 6000 s: ≈ 23 level time constants (n·Σq/((h + z)·A) ≈ 1/260 s); also long steps
    h, ph = paper_steady_state((16.6, 0.55, 14.0))
    assert plant.level_cm == pytest.approx(h, abs=1e-6) and plant.true_ph == pytest.approx(ph, abs=1e-6)


def test_substep_length_barely_changes_the_trajectory() -> None:
    params = HensonSeborgParams.default()
    coarse = HensonSeborgPlant(params, seed=1)
    fine = HensonSeborgPlant(
        params.model_copy(update={"simulation": params.simulation.model_copy(update={"max_substep_s": 0.005})}),
        seed=1,
    )
    for p in (coarse, fine):
        p.set_flow("base", 18.0)
        p.set_flow("acid", 12.0)
    for _ in range(600):
        coarse.step(0.1)
        fine.step(0.1)
        assert abs(coarse.true_ph - fine.true_ph) < 1e-8 and abs(coarse.level_cm - fine.level_cm) < 1e-9


def test_flow_noise_is_stated_after_the_damping() -> None:
    plant = HensonSeborgPlant(HensonSeborgParams.default(), seed=3)
    readings = []
    for _ in range(20_000):
        plant.step(0.1)
        readings.append(plant.input_values()["acid_flow"])
    mean = sum(readings) / len(readings)
    sd = math.sqrt(sum((r - mean) ** 2 for r in readings) / (len(readings) - 1))
    assert mean == pytest.approx(16.6, abs=0.01)
    assert sd == pytest.approx(HensonSeborgParams.default().flow_transmitter.noise_sd_ml_s, rel=0.1)


def test_scenarios_are_checked_against_the_model(tmp_path: Path) -> None:
    flow = Scenario.model_validate({"event": [{"at_s": 1.0, "action": "flow", "stream": "acid", "ml_s": 12.0}]})
    pilot_event = Scenario.model_validate({"event": [{"at_s": 1.0, "action": "pump_trip", "line": "acid"}]})
    with pytest.raises(ValueError, match="not a henson-seborg event"):
        HensonSeborgPlant(HensonSeborgParams.default(), seed=1, scenario=pilot_event)
    with pytest.raises(ValueError, match="henson-seborg plant"):
        Plant(PlantParams.default(), seed=1, scenario=flow)
    f = tmp_path / "s.toml"
    f.write_text('[[event]]\nat_s = 1.0\naction = "flow"\nstream = "base"\nml_s = 1.0\n')
    with pytest.raises(ValueError, match="stream"):
        load_scenario(f)  # q3 is the manipulated input, not a scenario disturbance


# -- over Modbus TCP ------------------------------------------------------------------------------------------
@pytest.fixture
def hs_emulator() -> Iterator[ThreadedEmulator]:
    scenario = Scenario.model_validate(
        {
            "name": "disturbances",
            "event": [
                {"at_s": 5.0, "action": "flow", "stream": "acid", "ml_s": 14.0},
                {"at_s": 10.0, "action": "flow", "stream": "buffer", "ml_s": 1.1},
            ],
        }
    )
    config = load_config(HS_TOML)
    plant = make_plant(config, seed=1)
    device = EmulatorDevice(plant, register_map(config), lockstep=True, step_dt_s=0.1, scenarios=[scenario])
    emu = ThreadedEmulator(EmulatorServer(device, host="127.0.0.1", port=0))
    emu.start()
    yield emu
    emu.stop()


def _client(port: int) -> ModbusTcpClient:
    c = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
    assert c.connect()
    return c


def _runs(regmap: RegisterMap, table: Table) -> list[list[RegisterSpec]]:
    """The table's tags in runs of contiguous addresses (the map has gaps, as a real I/O image does)."""
    runs: list[list[RegisterSpec]] = []
    for s in sorted(regmap.table(table), key=lambda s: s.address):
        if runs and runs[-1][-1].address + runs[-1][-1].count == s.address:
            runs[-1].append(s)
        else:
            runs.append([s])
    return runs


def _read(c: ModbusTcpClient, regmap: RegisterMap, table: Table = Table.INPUT) -> dict[str, float]:
    """Every tag of ``table``, one request per contiguous run."""
    out: dict[str, float] = {}
    for run in _runs(regmap, table):
        start, n = run[0].address, run[-1].address + run[-1].count - run[0].address
        fn = c.read_input_registers if table is Table.INPUT else c.read_holding_registers
        rr = fn(start, count=n, device_id=1)
        assert not rr.isError(), rr
        for s in run:
            out[s.name] = s.decode(rr.registers[s.address - start : s.address - start + s.count])
    return out


def _write(c: ModbusTcpClient, regmap: RegisterMap, **values: float) -> object:
    specs = sorted((regmap.by_name[k] for k in values), key=lambda s: s.address)
    regs: list[int] = []
    for s in specs:
        assert s.address == specs[0].address + len(regs), "contiguous tags only"
        regs += s.encode(values[s.name])
    return c.write_registers(specs[0].address, regs, device_id=1)


def _advance(c: ModbusTcpClient, regmap: RegisterMap, seconds: float, per_write: int = 100) -> dict[str, float]:
    """Lockstep ``seconds`` of 0.1 s steps, ``per_write`` per request; returns the inputs after each request."""
    step = int(_read(c, regmap, Table.HOLDING)["step"])
    x: dict[str, float] = {}
    for _ in range(round(seconds / (0.1 * per_write))):
        step = (step + per_write) % 65536
        assert not _write(c, regmap, step=step).isError()
        x = _read(c, regmap)
    return x


def test_holds_the_nominal_steady_state_for_1000_s(hs_emulator: ThreadedEmulator) -> None:
    regmap = hs_emulator.server.device.regmap
    ss = steady_state(HensonSeborgParams.default())
    c = _client(hs_emulator.port)
    deadline = time.monotonic() + 120.0
    try:
        ph: list[float] = []
        step = 0
        for _ in range(1000):  # 1000 requests of 10 steps of 0.1 s = 1000 s
            assert time.monotonic() < deadline
            step += 10
            assert not _write(c, regmap, base_flow_cmd=15.55, step=step).isError()
            x = _read(c, regmap)
            assert abs(x["true_ph"] - 7.0) <= 0.02 and abs(x["true_ph"] - ss.ph) < 1e-5
            assert abs(x["true_level"] - 14.0) <= 0.1 and abs(x["level"] - ss.level_cm) <= 0.1  # noise sd 0.02
            ph.append(x["ph"])
        assert x["plant_time"] == pytest.approx(1000.0, abs=1e-6) and x["step_count"] == 10_000
        assert sum(ph) / len(ph) == pytest.approx(ss.ph, abs=0.02)
        assert max(abs(p - ss.ph) for p in ph) < 0.06  # pH reading noise sd 0.01
    finally:
        c.close()


def test_a_q3_step_moves_ph_to_the_independent_steady_state(hs_emulator: ThreadedEmulator) -> None:
    regmap = hs_emulator.server.device.regmap
    c = _client(hs_emulator.port)
    try:
        assert not _write(c, regmap, base_flow_cmd=16.2).isError()
        assert _read(c, regmap, Table.HOLDING)["base_flow_cmd"] == pytest.approx(16.2, abs=1e-5)
        x = _advance(c, regmap, 4000.0, per_write=1000)  # ≈ 15 level time constants
        q3 = float(regmap.by_name["base_flow_cmd"].decode(regmap.by_name["base_flow_cmd"].encode(16.2)))
        h, ph = paper_steady_state((16.6, 0.55, q3))
        assert ph > 7.3  # the step climbs the steep part of the titration curve
        assert x["true_ph"] == pytest.approx(ph, abs=0.02) and x["ph"] == pytest.approx(ph, abs=0.06)
        assert x["true_level"] == pytest.approx(h, abs=0.01)
        assert x["base_flow"] == pytest.approx(q3, abs=0.3)
    finally:
        c.close()


def test_disturbance_registers_and_scenario_events(hs_emulator: ThreadedEmulator) -> None:
    regmap = hs_emulator.server.device.regmap
    c = _client(hs_emulator.port)
    try:
        hold = _read(c, regmap, Table.HOLDING)
        assert hold["acid_flow_cmd"] == pytest.approx(16.6, abs=1e-5)
        assert hold["buffer_flow_cmd"] == pytest.approx(0.55, abs=1e-6)
        assert hold["base_flow_cmd"] == pytest.approx(15.55, abs=1e-5) and hold["step_dt"] == 100
        assert not _write(c, regmap, acid_flow_cmd=18.0, buffer_flow_cmd=0.3).isError()
        x = _advance(c, regmap, 20.0, per_write=50)
        assert x["acid_flow"] == pytest.approx(18.0, abs=0.3) and x["buffer_flow"] == pytest.approx(0.3, abs=0.3)
        plant = hs_emulator.server.device.plant
        assert isinstance(plant, HensonSeborgPlant)
        assert hs_emulator.call(lambda: plant.flow("acid")) == pytest.approx(18.0, abs=1e-5)
        # scenario 1 from now (t = 20 s): its events at 5 s and 10 s are past, so both apply at the next sub-step
        t0 = x["plant_time"]
        assert not _write(c, regmap, scenario_select=1).isError()
        x = _advance(c, regmap, 0.1, per_write=1)
        assert int(x["status"]) & (1 << 4) and x["plant_time"] == pytest.approx(t0 + 0.1, abs=1e-6)
        hold = _read(c, regmap, Table.HOLDING)
        assert hold["acid_flow_cmd"] == pytest.approx(14.0, abs=1e-5)  # reads back the flow in effect
        assert hold["buffer_flow_cmd"] == pytest.approx(1.1, abs=1e-5)
        assert hs_emulator.call(lambda: plant.scenario_pending) == 0
    finally:
        c.close()


@pytest.mark.parametrize(
    ("label", "address", "registers", "code", "reason"),
    [
        ("negative flow", 2, [0xBF80, 0x0000], ExcCodes.ILLEGAL_VALUE, "below minimum"),  # −1.0
        ("NaN flow", 10, [0x7FC0, 0x0000], ExcCodes.ILLEGAL_VALUE, "not finite"),
        ("flow above range", 12, [0x42CA, 0x0000], ExcCodes.ILLEGAL_VALUE, "above maximum"),  # 101.0
        ("unmapped (no acid valve)", 0, [0, 0], ExcCodes.ILLEGAL_ADDRESS, "refused by the server"),
        ("half a float", 3, [0], ExcCodes.ILLEGAL_ADDRESS, "splits base_flow_cmd"),
        ("no such scenario", 44, [2], ExcCodes.ILLEGAL_VALUE, "only 1 scenario"),
    ],
)
def test_bad_writes_are_refused_with_a_modbus_exception_and_change_nothing(
    hs_emulator: ThreadedEmulator, label: str, address: int, registers: list[int], code: ExcCodes, reason: str
) -> None:
    regmap = hs_emulator.server.device.regmap
    c = _client(hs_emulator.port)
    try:
        before = _read(c, regmap, Table.HOLDING)
        rr = c.write_registers(address, registers, device_id=1)
        assert rr.isError() and rr.exception_code == code, label
        assert reason in hs_emulator.server.device.counters.last_rejection
        assert _read(c, regmap, Table.HOLDING) == before
        plant = hs_emulator.server.device.plant
        assert isinstance(plant, HensonSeborgPlant)
        assert hs_emulator.call(lambda: (plant.flow("acid"), plant.flow("buffer"), plant.flow("base"))) == (
            pytest.approx(16.6),
            pytest.approx(0.55),
            pytest.approx(15.55),
        )
    finally:
        c.close()


def test_registers_cli_prints_the_henson_seborg_map() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "plant_emulator.cli", "registers", "--plant", "henson-seborg", "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
        check=True,
    ).stdout
    regs = {r["name"]: r for r in json.loads(out)["registers"]}
    assert set(regs) == {s.name for s in HS_MAP} | {s.name + "_mirror" for s in HS_MAP if s.table is Table.INPUT}
    assert (regs["base_flow_cmd"]["table"], regs["base_flow_cmd"]["address"], regs["base_flow_cmd"]["type"]) == (
        "holding",
        2,
        "float32",
    )
    for name in ("ph", "acid_flow", "base_flow", "plant_time", "step_count", "status", "true_ph"):
        pilot = RegisterMap.build().by_name[name]
        assert (regs[name]["address"], regs[name]["type"]) == (pilot.address, pilot.dtype.value), name
    for name in ("step", "step_dt", "scenario_select"):
        assert regs[name]["address"] == RegisterMap.build().by_name[name].address, name
    relay = subprocess.run(
        [sys.executable, "-m", "plant_emulator.cli", "relay-test", "--plant", "henson-seborg"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert relay.returncode == 2 and "pilot plants only" in relay.stderr


def test_serve_cli_lockstep_over_tcp() -> None:
    with EmulatorProcess("--plant", "henson-seborg", "--lockstep", "--seed", "2") as emu:
        regmap = register_map(load_config(HS_TOML))
        c = _client(emu.port)
        try:
            x = _read(c, regmap)
            assert x["true_ph"] == pytest.approx(7.0002, abs=1e-3) and x["step_count"] == 0
            assert not _write(c, regmap, base_flow_cmd=15.0, step=5).isError()
            x = _read(c, regmap)
            assert x["plant_time"] == pytest.approx(0.5, abs=1e-6) and x["step_count"] == 5
            assert x["true_ph"] < 7.0002
        finally:
            c.close()


# -- phplc against it -----------------------------------------------------------------------------------------
def test_phplc_without_an_acid_output_runs_lockstep_scans_against_it(
    hs_emulator: ThreadedEmulator, tmp_path: Path
) -> None:
    from phplc.config import load_config as load_controller_config
    from phplc.config import merge_patch, parse_config
    from phplc.ops.service import Service

    data = load_controller_config(ROOT / "config" / "henson-seborg.toml").model_dump(mode="json")
    assert data["bindings"]["acid_valve"] is None
    merge_patch(data, {"record": {"directory": str(tmp_path / "logs")}})
    data["devices"][0]["port"] = hs_emulator.port
    cfg = parse_config(data, "henson-seborg-test")
    svc = Service(cfg)
    engine = svc.start()
    records: list[dict[str, object]] = []
    engine.on_scan = records.append
    device = hs_emulator.server.device
    plant = device.plant
    assert isinstance(plant, HensonSeborgPlant)
    try:
        svc.run(5.0)
        assert len(records) == 50
        assert device.counters.steps == 50 and device.counters.rejected == 0
        last = records[-1]
        assert last["mode"] == "auto" and not last["alarms"]
        base = float(last["base_valve"])  # type: ignore[arg-type]
        assert 0.0 < base < 100.0
        assert hs_emulator.call(lambda: plant.flow("base")) == pytest.approx(base * 0.312, rel=1e-6)
        assert hs_emulator.call(lambda: plant.flow("acid")) == pytest.approx(16.6)  # the acid output: not written
    finally:
        svc.stop()
    assert hs_emulator.call(lambda: plant.flow("base")) == 0.0  # shutdown: safe_base_valve
    assert hs_emulator.call(lambda: plant.flow("acid")) == pytest.approx(16.6)
