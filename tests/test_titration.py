"""Titration curves, band widths and the Fig. 5 criterion; the plants over Modbus TCP against an independent solve."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymodbus.client import ModbusTcpClient

from plant_emulator.chemistry.titration import fig5_criterion, region_times, share_at_ph
from plant_emulator.devices.config import load_config, resolve_plant
from plant_emulator.devices.registers import RegisterMap, Table
from plant_emulator.plants.params import PILOT_CO2_PER_NAOH, PlantParams
from plant_emulator.tools import titrate
from plant_emulator.tools.process import EmulatorProcess

from .conftest import ROOT
from .test_acidbase import reference_ph


def plant(name: str) -> PlantParams:
    return load_config(resolve_plant(name)).plant


def test_pilot_ideal_band_is_the_papers_equations_and_pilot_is_buffered() -> None:
    ideal = titrate.pilot_streams(plant("pilot-ideal"))
    pilot = titrate.pilot_streams(plant("pilot"))
    # eqs. 1–10: pH 7 ± 0.2 is 2.1e-6 of base share wide (the finding of issue 3)
    assert titrate.band_width(ideal, 6.8, 7.2) == pytest.approx(2.106e-6, rel=1e-3)
    # with the Fig. 5 carbonate the band is a few hundred times wider
    assert titrate.band_width(pilot, 6.8, 7.2) > 200 * titrate.band_width(ideal, 6.8, 7.2)
    for streams in (ideal, pilot):
        s = share_at_ph(streams, 7.0)
        assert streams.ph_at_share(s) == pytest.approx(7.0, abs=1e-9)
        assert streams.ph_at_share(s) == pytest.approx(reference_ph(streams.chemistry, streams.mix(s)), abs=1e-9)


def test_region_times_interpolate_crossings() -> None:
    t = [0.0, 1.0, 2.0, 3.0]
    ph = [3.0, 5.0, 9.0, 13.0]
    times = region_times(t, ph)
    assert times.of(3.0, 4.0) == pytest.approx(0.5)
    assert times.of(4.0, 6.0) == pytest.approx(1.25 - 0.5)
    assert times.of(6.0, 8.0) == pytest.approx(0.5)
    assert math.isnan(region_times([0.0, 1.0], [3.0, 5.0]).of(6.0, 8.0))


def test_fig5_holds_on_pilot_and_fails_on_pilot_ideal_in_process() -> None:
    runs = {name: titrate.run_fig5(plant(name)) for name in ("pilot", "pilot-ideal")}
    pilot = region_times(runs["pilot"].t_s, runs["pilot"].true_ph)
    ideal = region_times(runs["pilot-ideal"].t_s, runs["pilot-ideal"].true_ph)
    assert fig5_criterion(pilot)
    assert not fig5_criterion(ideal)
    # the paper's other words hold on both: 3–4 and 10–12 are slow, 4–6 fast
    for times in (pilot, ideal):
        assert times.of(3.0, 4.0) > times.of(4.0, 6.0)
        assert times.of(10.0, 12.0) > times.of(8.0, 10.0)


def test_the_shipped_carbonate_is_what_the_written_criterion_selects() -> None:
    """The figure comes from the procedure, not from a controller: re-running it reproduces the shipped value,
    and one grid step less fails the criterion."""
    params = plant("pilot")
    assert params.base_line.impurities == {"co2": PILOT_CO2_PER_NAOH}
    assert titrate.fig5_carbonate(titrate.with_base_co2(params, 0.0)) == PILOT_CO2_PER_NAOH
    below = titrate.run_fig5(titrate.with_base_co2(params, PILOT_CO2_PER_NAOH - titrate.FIG5_CO2_GRID))
    assert not fig5_criterion(region_times(below.t_s, below.true_ph))


def test_titrate_cli_writes_json_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "titr"
    cmd = [sys.executable, "-m", "plant_emulator.cli", "titrate", "--plant", "pilot", "--plant", "pilot-ideal"]
    proc = subprocess.run(
        [*cmd, "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    reports = json.loads(proc.stdout)
    assert [r["plant"] for r in reports] == ["pilot", "pilot-ideal"]
    assert reports[0]["fig5"]["criterion_true_ph"] and not reports[1]["fig5"]["criterion_true_ph"]
    assert json.loads((out / "titration.json").read_text()) == reports
    for name in ("titration.png", "fig5.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _read(c: ModbusTcpClient, regmap: RegisterMap) -> dict[str, float]:
    rr = c.read_input_registers(0, count=regmap.extent(Table.INPUT), device_id=1)
    assert not rr.isError(), rr
    return {s.name: s.decode(rr.registers[s.address : s.address + s.count]) for s in regmap.table(Table.INPUT)}


def _step(c: ModbusTcpClient, regmap: RegisterMap, counter: int) -> None:
    spec = regmap.by_name["step"]
    assert not c.write_registers(spec.address, spec.encode(counter % 65536), device_id=1).isError()


@pytest.mark.parametrize(("name", "holds"), [("pilot", True), ("pilot-ideal", False)])
def test_fig5_over_modbus_tcp(name: str, holds: bool) -> None:
    """The Fig. 5 experiment against ``plant-emulator serve --plant NAME``, read over Modbus TCP: the tank at
    pH 3, acid shut, base valve settled at 10 % from t = 0."""
    regmap = RegisterMap.build(load_config(resolve_plant(name)).modbus)
    args = ["--plant", name, "--lockstep", "--step-dt", "0.5", "--set", "acid_line.initial_valve_pct=0"]
    args += ["--set", f"base_line.initial_valve_pct={titrate.FIG5_BASE_VALVE_PCT}"]
    with EmulatorProcess(*args) as emu:
        c = ModbusTcpClient("127.0.0.1", port=emu.port, timeout=5, retries=0)
        assert c.connect()
        try:
            t, true_ph, ph = [], [], []
            deadline = time.monotonic() + 120
            for k in range(1, 3001):  # 1500 s of plant time at most
                _step(c, regmap, k)
                x = _read(c, regmap)
                t.append(x["plant_time"])
                true_ph.append(x["true_ph"])
                ph.append(x["ph"])
                if x["true_ph"] >= 12.0 or time.monotonic() > deadline:
                    break
        finally:
            c.close()
    assert true_ph[-1] >= 12.0
    times = region_times(t, true_ph)
    assert all(math.isfinite(s) for s in times.seconds), times
    assert fig5_criterion(times) is holds
    assert len(ph) == len(t)
    print(name, times.as_json())


@pytest.mark.parametrize("name", ["pilot", "pilot-ideal"])
@pytest.mark.parametrize(("acid_pct", "base_pct"), [(30.0, 50.0), (30.0, 70.0), (33.0, 67.0)])
def test_steady_chemistry_over_modbus_matches_an_independent_solve(name: str, acid_pct: float, base_pct: float) -> None:
    """Constant valves for 12 residence times, then the emulator's true pH against a 50-digit solve of the mix
    its own stem readbacks deliver (linear valves, 1 L/min pumps)."""
    config = load_config(resolve_plant(name))
    params = config.plant
    regmap = RegisterMap.build(config.modbus)
    with EmulatorProcess("--plant", name, "--lockstep", "--step-dt", "1.0") as emu:
        c = ModbusTcpClient("127.0.0.1", port=emu.port, timeout=5, retries=0)
        assert c.connect()
        try:
            cmd = regmap.by_name["acid_valve_cmd"]
            regs = cmd.encode(acid_pct) + regmap.by_name["base_valve_cmd"].encode(base_pct)
            assert not c.write_registers(cmd.address, regs, device_id=1).isError()
            counter = 0
            for _ in range(2):  # 2 × 1000 s; the mixer's residence time is ~150 s
                counter += 1000
                _step(c, regmap, counter)
            x = _read(c, regmap)
        finally:
            c.close()
    chem = params.acidbase()
    f1 = params.acid_line.pump.max_flow_lpm * x["acid_valve_position"] / 100.0
    f2 = params.base_line.pump.max_flow_lpm * x["base_valve_position"] / 100.0
    acid, base = params.feed_state("acid"), params.feed_state("base")
    mix = tuple((f1 * a + f2 * b) / (f1 + f2) for a, b in zip(acid, base, strict=True))
    expected = reference_ph(chem, mix)
    # float32 registers carry ~7 digits: the stems' rounding moves the share by ~1e-7
    slope = 0.02 / (
        share_at_ph(titrate.pilot_streams(params), min(expected, 11.0) + 0.01)
        - share_at_ph(titrate.pilot_streams(params), min(expected, 11.0) - 0.01)
    )
    assert x["true_ph"] == pytest.approx(expected, abs=max(2e-5, 3e-7 * slope))
