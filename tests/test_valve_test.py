"""The valve test of ``phplc commission`` (phplc/tools/valve_test.py): the block against the emulator's own valve
model in process (play, resolution and lags measured), its refusals, and the command over Modbus TCP writing each
valve's compensation, on the pilot's valves and on config/plants/retrofit.toml's two different ones."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

import pytest

from phplc.config import load_config
from phplc.tools.valve_test import ValveSignature, ValveTest, ValveTestError, ValveTestSettings
from plant_emulator.plants.params import ValveParams, load_plant_params
from plant_emulator.plants.valves import Valve

from .conftest import ROOT, EmulatorFactory
from .test_commission import PILOT_CURVE, assert_valves_where_found, base_file, commission, set_valves

SCAN_S = 0.1


DEFAULTS = ValveTestSettings()


def run_test(
    valve: Valve, point: float = 40.0, noise_sd: float = 0.0, settings: ValveTestSettings = DEFAULTS
) -> ValveSignature:
    """The block in a loop with the emulator's valve, read every scan (its sub-steps as the emulator's), bounded."""
    test, rng, t = ValveTest("acid", point, settings), random.Random(3), 0.0
    for _ in range(round(settings.max_duration_s() / SCAN_S)):
        valve.set_command(test.step(t, valve.position_pct + rng.gauss(0.0, noise_sd)))
        valve.advance(0.05)
        valve.advance(0.05)
        t += SCAN_S
        if test.done:
            break
    assert test.result is not None, test.phase
    return test.result


@pytest.mark.parametrize(("play", "resolution"), [(2.5, 0.4), (0.2, 0.1), (2.0, 1.0), (5.0, 0.4), (8.0, 0.5)])
def test_play_resolution_and_lags_are_measured(play: float, resolution: float) -> None:
    valve = Valve(ValveParams(deadband_pct=play, resolution_pct=resolution, tau_open_s=48.1, tau_close_s=38.5))
    sig = run_test(valve)
    assert sig.resolution_pct == pytest.approx(resolution, abs=0.005)
    # the emulator's play spans the stroke (command 0–100 % through a stretched play): its b exactly, and the
    # centred play the compensator takes without spans_stroke, in command units: (b + r)/(1 + b/100) − r
    assert sig.backlash_pct(spans_stroke=True) == pytest.approx(play, abs=0.02)
    centred = (play + resolution) / (1.0 + play / 100.0) - resolution
    assert sig.backlash_pct(spans_stroke=False) == pytest.approx(centred, abs=0.02)
    assert sig.tau_open_s == pytest.approx(48.1, rel=0.01) and sig.tau_close_s == pytest.approx(38.5, rel=0.01)
    assert sig.duration_s < ValveTestSettings().max_duration_s()


def test_a_valve_without_stick_slip_reads_below_the_threshold() -> None:
    sig = run_test(Valve(ValveParams(deadband_pct=0.0, resolution_pct=0.0)))
    assert sig.resolution_pct <= 2.0 * sig.detect_pct and sig.backlash_pct(False) < 0.02


def test_a_noisy_readback_still_gives_the_play() -> None:
    """A readback noise of 0.01 % (25 times the emulator's float32 grain): the threshold follows the noise, and the
    pilot's valve still reads within 0.15 % of play and 0.05 % of resolution."""
    sig = run_test(Valve(ValveParams(deadband_pct=2.5, resolution_pct=0.4)), noise_sd=0.01)
    assert 0.005 < sig.noise_sd_pct < 0.02
    assert sig.backlash_pct(True) == pytest.approx(2.5, abs=0.15)
    assert sig.resolution_pct == pytest.approx(0.4, abs=0.05)


def test_a_stuck_valve_is_refused() -> None:
    valve = Valve(ValveParams())
    valve.stuck = True
    with pytest.raises(ValveTestError, match="acid valve: a 16 % step down moved the stem by 0 %: it is stuck"):
        run_test(valve)


def test_a_play_beyond_the_reversal_is_refused() -> None:
    settings = ValveTestSettings(approach_pct=8.0, max_reversal_pct=6.0)
    with pytest.raises(ValveTestError, match=r"reversed by 6 % .* the stem has not moved: its play is larger"):
        run_test(Valve(ValveParams(deadband_pct=7.0, resolution_pct=0.4)), settings=settings)


def test_a_stem_that_never_settles_is_refused() -> None:
    settings = ValveTestSettings(settle_max_s=60.0)
    with pytest.raises(ValveTestError, match="did not settle within 60 s"):
        run_test(Valve(ValveParams(tau_open_s=500.0, tau_close_s=500.0)), settings=settings)


def test_a_bad_reading_is_an_error_and_the_test_point_is_kept_inside_the_stroke() -> None:
    test = ValveTest("base", 2.0)
    assert test.point == pytest.approx(20.0)  # room for the steps below and the reversal
    with pytest.raises(ValueError, match="base valve: the stem position reading is not a number"):
        test.step(0.0, math.nan)


# --- over Modbus, through the command ---------------------------------------------------------------------------------


def commissioned_valves(stdout: str) -> dict[str, float]:
    return {s["key"]: s["value"] for s in json.loads(stdout)["settings"] if s["key"].startswith("valves.")}


def test_commission_measures_the_pilots_valves(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    emu = make_emulator(lockstep=True, seed=31)
    base = base_file(tmp_path, emu.port)
    set_valves(load_config(base))
    out = tmp_path / "tuned.toml"
    res = commission(base, "--titration", str(PILOT_CURVE), "--out", str(out), "--json", timeout_s=240.0)
    assert res.returncode == 0, res.stderr[-3000:]
    assert_valves_where_found(emu)
    got = commissioned_valves(res.stdout)
    centred = (2.5 + 0.4) / 1.025 - 0.4  # the emulator's 2.5 % play as a centred play (spans_stroke false)
    for loop in ("acid", "base"):
        assert got[f"valves.{loop}.backlash_pct"] == pytest.approx(centred, abs=0.02)
        assert got[f"valves.{loop}.min_step_pct"] == pytest.approx(0.4)
        assert got[f"valves.{loop}.actuator_open_s"] == pytest.approx(48.1, rel=0.01)
    tuned = load_config(out)
    assert tuned.valves.acid.backlash_pct == got["valves.acid.backlash_pct"]
    assert "# commissioned: valve test around" in out.read_text()
    doc = json.loads(res.stdout)["valve_test"]
    assert set(doc) == {"acid", "base"} and doc["base"]["jump_up_pct"] == pytest.approx(0.4, abs=0.01)


def test_commission_measures_valves_it_has_never_seen(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    """config/plants/retrofit.toml: a globe valve (0.2 % play, 0.1 % resolution) on the acid, a ball valve (2.0 %,
    1.0 %) on the base, neither the base config's 2.5 % / 0.4 %."""
    params = load_plant_params(ROOT / "config" / "plants" / "retrofit.toml")
    emu = make_emulator(lockstep=True, seed=32, params=params)
    base = base_file(tmp_path, emu.port)
    out = tmp_path / "tuned.toml"
    curve = ROOT / "docs" / "plants" / "lab-titration-retrofit.csv"
    res = commission(base, "--titration", str(curve), "--out", str(out), "--json", timeout_s=240.0)
    assert res.returncode == 0, res.stderr[-3000:]
    got = commissioned_valves(res.stdout)
    for loop, play, resolution in (("acid", 0.2, 0.1), ("base", 2.0, 1.0)):
        centred = (play + resolution) / (1.0 + play / 100.0) - resolution
        assert got[f"valves.{loop}.backlash_pct"] == pytest.approx(centred, abs=0.02)
        assert got[f"valves.{loop}.min_step_pct"] == pytest.approx(resolution)


def test_no_valve_test_keeps_the_base_compensation(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    emu = make_emulator(lockstep=True, seed=33)
    base = base_file(tmp_path, emu.port)
    set_valves(load_config(base))
    out = tmp_path / "tuned.toml"
    args = ("--titration", str(PILOT_CURVE), "--out", str(out), "--json", "--no-valve-test", "--tank-test", "0")
    res = commission(base, *args)
    assert res.returncode == 0, res.stderr[-3000:]
    assert commissioned_valves(res.stdout) == {} and json.loads(res.stdout)["valve_test"] == {}
    assert load_config(out).valves == load_config(base).valves


def test_a_valve_unfit_to_throttle_is_refused_and_the_valves_put_back(
    make_emulator: EmulatorFactory, tmp_path: Path
) -> None:
    """An acid valve with 15 % play: its relay test still cycles, the valve test's 16 % step hardly moves it."""
    params = load_plant_params(ROOT / "config" / "plants" / "pilot.toml")
    valve = params.acid_line.valve.model_copy(update={"deadband_pct": 15.0})
    params = params.model_copy(update={"acid_line": params.acid_line.model_copy(update={"valve": valve})})
    emu = make_emulator(lockstep=True, seed=34, params=params)
    base = base_file(tmp_path, emu.port)
    set_valves(load_config(base))
    out = tmp_path / "tuned.toml"
    res = commission(base, "--titration", str(PILOT_CURVE), "--out", str(out), "--tank-test", "0", timeout_s=240.0)
    assert res.returncode == 1, res.stdout + res.stderr[-3000:]
    assert "valve test, acid valve: a 16 % step down moved the stem by" in res.stderr
    assert "(valves put back)" in res.stderr and not out.exists()
    assert_valves_where_found(emu)
