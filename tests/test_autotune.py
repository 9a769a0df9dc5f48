"""Relay autotuning: the pure relay and analysis on a simulated FOPDT process, then the experiment on the emulator."""

from __future__ import annotations

import csv
import json
import math
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from phplc.config import load_config, parse_config
from phplc.control.pid import tyreus_luyben, ziegler_nichols
from phplc.control.relay import Relay, RelayState
from phplc.tools.autotune import AutotuneError, AutotuneSettings, run_autotune
from phplc.tools.relay_analysis import RelayNotSettled, analyze_relay, toml_snippet, tunings
from plant_emulator.devices.server import ThreadedEmulator
from plant_emulator.plants.faults import SensorFault

from .conftest import EMULATOR_TOML, ROOT, EmulatorFactory, controller_config

PAPER_KU = 18.0
PAPER_PU = 33.0
SAFE = {"safe_acid_valve": 5.0, "safe_base_valve": 7.0}


# --- the relay block --------------------------------------------------------------------------------------------


def test_relay_switches_only_outside_the_hysteresis_band() -> None:
    r = Relay(50.0, bias_pct=40.0, amplitude_pct=10.0, hysteresis_pct=0.5)
    assert r.step(50.0, 0.1) == 50.0  # starts high
    assert r.step(50.4, 0.1) == 50.0  # e = −0.4: inside the band, stays high
    assert r.step(50.6, 0.1) == 30.0  # e = −0.6: low
    assert r.switches == 1 and r.state.last_switch_t == pytest.approx(0.3)
    assert r.step(49.6, 0.1) == 30.0  # e = +0.4: still low
    assert r.step(50.0, 0.1) == 30.0
    assert r.step(49.4, 0.1) == 50.0  # e = +0.6: high again
    assert r.switches == 2 and r.state.t == pytest.approx(0.6)


def test_relay_state_round_trip_replays_the_same_outputs() -> None:
    rng = np.random.default_rng(4)
    pv = (50.0 + rng.normal(0.0, 1.0, 400)).tolist()
    a = Relay(50.0, hysteresis_pct=0.3)
    first = [a.step(p, 0.1) for p in pv[:200]]
    saved = a.state
    rest = [a.step(p, 0.1) for p in pv[200:]]
    b = Relay(50.0, hysteresis_pct=0.3)
    b.state = saved
    assert [b.step(p, 0.1) for p in pv[200:]] == rest
    assert set(first + rest) == {10.0, 90.0} and a.switches > 10
    assert isinstance(saved, RelayState)


def test_relay_rejects_bad_inputs_and_a_clipped_swing() -> None:
    with pytest.raises(ValueError, match="leaves the output range"):
        Relay(50.0, bias_pct=70.0, amplitude_pct=40.0)
    with pytest.raises(ValueError, match="leaves the output range"):
        Relay(50.0, bias_pct=50.0, amplitude_pct=40.0, output_limits=(15.0, 100.0))
    r = Relay(50.0)
    with pytest.raises(ValueError, match="PV must be finite"):
        r.step(math.nan, 0.1)
    with pytest.raises(ValueError, match="dt"):
        r.step(50.0, 0.0)


# --- the analysis on a simulated FOPDT process ------------------------------------------------------------------


def fopdt_relay(
    k: float, tau: float, theta: float, d: float, eps: float, *, dt: float = 0.01, duration: float = 250.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The relay block closing the loop on K·e^(−θs)/(τs + 1), exact zero-order-hold discretisation."""
    relay = Relay(0.0, bias_pct=0.0, amplitude_pct=d, hysteresis_pct=eps, output_limits=(-math.inf, math.inf))
    n = round(duration / dt)
    delay = round(theta / dt)
    dec = math.exp(-dt / tau)
    t = np.arange(n) * dt
    y = np.empty(n)
    u = np.empty(n)
    yk = 0.0
    for i in range(n):
        y[i] = yk
        u[i] = relay.step(yk, dt)
        u_del = u[i - delay] if i >= delay else 0.0
        yk = dec * yk + k * (1.0 - dec) * u_del
    return t, y, u


def fopdt_ultimate(k: float, tau: float, theta: float) -> tuple[float, float]:
    """The exact ultimate point: θω + atan(τω) = π, Ku = √(1 + (τω)²)/K."""
    lo, hi = 1e-9, math.pi / theta
    for _ in range(200):
        w = 0.5 * (lo + hi)
        lo, hi = (w, hi) if theta * w + math.atan(tau * w) < math.pi else (lo, w)
    return math.sqrt(1.0 + (tau * w) ** 2) / k, 2.0 * math.pi / w


def fopdt_limit_cycle(k: float, tau: float, theta: float, d: float, eps: float) -> tuple[float, float]:
    """The exact relay limit cycle of the FOPDT (period, peak): the PV is exponential arcs, solvable in closed form.

    After a switch at PV = ε (error −ε) the PV keeps rising for θ, to A = Kd − (Kd − ε)·e^(−θ/τ), then falls towards
    −Kd and reaches −ε after τ·ln((A + Kd)/(Kd − ε)); the cycle is symmetric.
    """
    kd = k * d
    peak = kd - (kd - eps) * math.exp(-theta / tau)
    half = theta + tau * math.log((peak + kd) / (kd - eps))
    return 2.0 * half, peak


K, TAU, THETA, D = 2.0, 10.0, 5.0, 10.0


def test_fopdt_relay_analysis_matches_the_exact_limit_cycle() -> None:
    t, y, u = fopdt_relay(K, TAU, THETA, D, 0.0)
    r = analyze_relay(t, y, u, relay_amplitude_pct=D)
    period, peak = fopdt_limit_cycle(K, TAU, THETA, D, 0.0)
    # The scan adds up to one dt of latency per switch: the period is exact to ~2·dt.
    assert r.pu_s == pytest.approx(period, abs=0.03)
    assert r.peak_amplitude_pct == pytest.approx(peak, rel=0.005)
    assert r.ku_peak == pytest.approx(4 * D / (math.pi * peak), rel=0.005)
    # The output's fundamental is |G(jω)|·4d/π exactly, so the fundamental estimate is 1/|G| at the cycle's ω.
    w = 2 * math.pi / r.pu_s
    assert r.ku_fundamental == pytest.approx(math.sqrt(1 + (TAU * w) ** 2) / K, rel=0.005)
    assert r.ku == r.ku_fundamental and r.estimator == "fundamental"
    assert r.period_spread < 0.01 and r.amplitude_spread < 0.01 and r.high_fraction == pytest.approx(0.5, abs=0.01)
    assert r.cycles == 4 and r.discarded_cycles >= 2


def test_fopdt_relay_finds_the_analytic_ultimate_point() -> None:
    ku, pu = fopdt_ultimate(K, TAU, THETA)
    t, y, u = fopdt_relay(K, TAU, THETA, D, 0.0)
    r = analyze_relay(t, y, u, relay_amplitude_pct=D)
    # The describing function is an approximation (harmonics shift the cycle off −180°): a few % here.
    assert r.ku == pytest.approx(ku, rel=0.04)
    assert r.pu_s == pytest.approx(pu, rel=0.04)
    # The peak reading treats a non-sinusoidal PV as a sine: ~15 % low on this FOPDT. Why it is not the default.
    assert r.ku_peak < 0.9 * ku
    peak = analyze_relay(t, y, u, relay_amplitude_pct=D, estimator="peak")
    assert peak.ku == peak.ku_peak and peak.amplitude_pct == peak.peak_amplitude_pct


def test_hysteresis_lowers_ku_and_lengthens_pu_as_documented() -> None:
    eps = 0.5
    t0, y0, u0 = fopdt_relay(K, TAU, THETA, D, 0.0)
    t1, y1, u1 = fopdt_relay(K, TAU, THETA, D, eps)
    ideal = analyze_relay(t0, y0, u0, relay_amplitude_pct=D)
    hyst = analyze_relay(t1, y1, u1, relay_amplitude_pct=D, hysteresis_pct=eps)
    period, peak = fopdt_limit_cycle(K, TAU, THETA, D, eps)
    assert hyst.pu_s == pytest.approx(period, abs=0.03)
    assert hyst.peak_amplitude_pct == pytest.approx(peak, rel=0.005)
    assert hyst.ku < ideal.ku and hyst.pu_s > ideal.pu_s
    assert hyst.hysteresis_phase_deg == pytest.approx(math.degrees(math.asin(eps / hyst.amplitude_pct)))


def square_and_sine(
    period: float, amp: float, lag: float, *, growth: float = 1.0, chirp: float = 0.0, dt: float = 0.05, n_cyc: int = 9
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A relay output (±10 about 50) and a PV lagging it by ``lag`` of a cycle: a sine, optionally growing/chirping."""
    t = np.arange(round(n_cyc * period / dt)) * dt
    phase = 2 * np.pi * (t / period + 0.5 * chirp * (t / period) ** 2)
    u = np.where(np.sin(phase) >= 0, 60.0, 40.0)
    pv = 50.0 + amp * growth ** (t / period) * np.sin(phase - 2 * np.pi * lag)
    return t, pv, u


@settings(max_examples=25, deadline=None)
@given(
    period=st.floats(5.0, 60.0),
    amp=st.floats(0.5, 10.0),
    lag=st.floats(0.0, 0.45),
)
def test_analysis_of_a_clean_sine_cycle(period: float, amp: float, lag: float) -> None:
    t, pv, u = square_and_sine(period, amp, lag)
    r = analyze_relay(t, pv, u, relay_amplitude_pct=10.0)
    assert r.pu_s == pytest.approx(period, abs=0.06)
    assert r.fundamental_amplitude_pct == pytest.approx(amp, rel=0.01)
    assert r.peak_amplitude_pct == pytest.approx(amp, rel=0.01)
    assert r.ku == pytest.approx(40.0 / (math.pi * amp), rel=0.01)


def test_a_growing_oscillation_is_rejected() -> None:
    t, pv, u = square_and_sine(30.0, 2.0, 0.25, growth=1.1)
    with pytest.raises(RelayNotSettled, match=r"did not settle.*amplitudes"):
        analyze_relay(t, pv, u, relay_amplitude_pct=10.0)
    # Accepted only when the spread allowed covers it: the check is what rejects it.
    analyze_relay(t, pv, u, relay_amplitude_pct=10.0, max_amplitude_spread=0.5)


def test_a_drifting_period_is_rejected() -> None:
    t, pv, u = square_and_sine(30.0, 2.0, 0.25, chirp=0.03)
    with pytest.raises(RelayNotSettled, match=r"did not settle.*periods"):
        analyze_relay(t, pv, u, relay_amplitude_pct=10.0)


def test_too_few_cycles_are_rejected() -> None:
    t, pv, u = square_and_sine(30.0, 2.0, 0.25, n_cyc=5)
    with pytest.raises(RelayNotSettled, match="full relay cycles recorded"):
        analyze_relay(t, pv, u, relay_amplitude_pct=10.0)
    r = analyze_relay(t, pv, u, relay_amplitude_pct=10.0, discard_cycles=0, cycles=3)
    assert r.cycles == 3


def test_tunings_and_toml_snippet() -> None:
    g = tunings(18.0, 33.0)
    assert g["zn-pid"] == ziegler_nichols(18.0, 33.0, "PID")
    assert g["zn-pid"].kp == pytest.approx(10.8) and g["zn-pid"].ki == pytest.approx(0.65, abs=0.01)
    assert g["zn-p"] == ziegler_nichols(18.0, 33.0, "P") and g["zn-pi"] == ziegler_nichols(18.0, 33.0, "PI")
    assert g["tl-pi"] == tyreus_luyben(18.0, 33.0, "PI") and g["tl-pid"] == tyreus_luyben(18.0, 33.0, "PID")
    snippet = toml_snippet("base", g["tl-pid"], rule="tl-pid", ku=18.0, pu=33.0)
    assert "Tyreus–Luyben PID" in snippet
    cfg = merged_config(snippet)
    assert cfg.flow_loops.base.kp == pytest.approx(g["tl-pid"].kp, rel=1e-3)
    assert cfg.flow_loops.base.kd == pytest.approx(g["tl-pid"].kd, rel=1e-3)


def merged_config(snippet: str) -> Any:
    """The shipped emulator config with a snippet's tables merged in, validated."""
    data = load_config(EMULATOR_TOML).model_dump(mode="json")
    for loop, gains in tomllib.loads(snippet)["flow_loops"].items():
        data["flow_loops"][loop].update(gains)
    return parse_config(data, "merged")


# --- on the emulator --------------------------------------------------------------------------------------------


def holding(emu: ThreadedEmulator, name: str) -> float:
    device = emu.server.device
    return emu.call(lambda: device.holding_value(name))


def assert_valves_safe(emu: ThreadedEmulator) -> None:
    assert holding(emu, "acid_valve_cmd") == SAFE["safe_acid_valve"]
    assert holding(emu, "base_valve_cmd") == SAFE["safe_base_valve"]


def test_emulator_acid_loop_gives_the_papers_ultimate_point(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    emu = make_emulator(lockstep=True, seed=11)
    cfg = controller_config(emu.port, tmp_path, safety=SAFE)
    messages: list[str] = []
    r = run_autotune(cfg, AutotuneSettings(loop="acid"), progress=messages.append)
    a = r.analysis
    assert a.ku == pytest.approx(PAPER_KU, rel=0.12), a
    assert a.pu_s == pytest.approx(PAPER_PU, rel=0.12), a
    assert a.cycles == 4 and a.period_spread <= 0.05 and a.amplitude_spread <= 0.05
    assert a.hysteresis_phase_deg < 2.0 and 0.4 < a.high_fraction < 0.6
    assert r.gains["zn-pid"] == ziegler_nichols(a.ku, a.pu_s, "PID")
    assert r.clock == "lockstep" and r.hold_pct == 0.0 and r.duration_s <= 1200.0
    assert any("settled" in m for m in messages)
    assert r.safe_outputs_written
    assert_valves_safe(emu)


def autotune_cli(config: Path, *args: str, **kw: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "phplc.cli.autotune", "--config", str(config), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        **kw,
    )


def write_config(tmp_path: Path, port: int) -> Path:
    text = EMULATOR_TOML.read_text()
    text = text.replace("port = 5020", f"port = {port}")
    text = text.replace("safe_acid_valve = 0.0", "safe_acid_valve = 5.0")
    text = text.replace("safe_base_valve = 0.0", "safe_base_valve = 7.0")
    path = tmp_path / "phplc.toml"
    path.write_text(text)
    assert load_config(path).safety.safe_base_valve == 7.0
    return path


def test_cli_base_loop_json(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    emu = make_emulator(lockstep=True, seed=12)
    config = write_config(tmp_path, emu.port)
    samples = tmp_path / "relay.csv"
    out = autotune_cli(config, "--loop", "base", "--json", "--hold", "20", "--record", str(samples))
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)  # stdout is the result only; logs and progress go to stderr
    assert res["loop"] == "base" and res["clock"] == "lockstep"
    assert res["ku"] == pytest.approx(PAPER_KU, rel=0.12), res["analysis"]
    assert res["pu_s"] == pytest.approx(PAPER_PU, rel=0.12), res["analysis"]
    assert res["hold_pct"] == 20.0 and "holding acid_valve_cmd at 20.0 %" in out.stderr
    assert res["gains"]["tl-pi"]["kp"] == pytest.approx(res["ku"] / 3.2)
    cfg = merged_config(res["toml"])
    assert cfg.flow_loops.base.kp == pytest.approx(0.6 * res["ku"], rel=1e-3)
    with samples.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == res["samples"] and {r["phase"] for r in rows} == {"settle", "relay"}
    relay_u = {float(r["valve_pct"]) for r in rows if r["phase"] == "relay"}
    assert relay_u == {10.0, 90.0}
    assert res["safe_outputs_written"]
    assert_valves_safe(emu)


def test_bad_flow_quality_aborts_with_safe_outputs(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    emu = make_emulator(lockstep=True, seed=13)
    cfg = controller_config(emu.port, tmp_path, safety=SAFE)
    plant = emu.server.device.plant

    def inject(msg: str) -> None:  # a dead 4–20 mA loop on FT200 as the test starts
        emu.call(lambda: plant.set_sensor_fault("acid_flow", SensorFault.DEAD))

    with pytest.raises(AutotuneError, match=r"bad flow reading \(acid_flow quality out_of_range\)") as info:
        run_autotune(cfg, AutotuneSettings(loop="acid"), progress=inject)
    assert info.value.safe_outputs_written is True
    assert_valves_safe(emu)


def test_a_flow_that_does_not_settle_in_time_aborts(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    emu = make_emulator(lockstep=True, seed=14)
    cfg = controller_config(emu.port, tmp_path, safety=SAFE)
    with pytest.raises(AutotuneError, match="did not settle within 20 s") as info:
        run_autotune(cfg, AutotuneSettings(loop="base", settle_max_s=20.0))
    assert info.value.safe_outputs_written is True
    assert_valves_safe(emu)


def test_cli_realtime_sigint_leaves_the_valves_safe(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    emu = make_emulator(lockstep=False, seed=15)
    config = write_config(tmp_path, emu.port)
    proc = subprocess.Popen(
        [sys.executable, "-m", "phplc.cli.autotune", "--config", str(config), "--loop", "acid", "--clock", "realtime"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    deadline = time.monotonic() + 30
    seen: list[str] = []
    while not any("waiting for the flow" in line for line in seen):
        assert proc.poll() is None and time.monotonic() < deadline, seen
        seen.append(proc.stderr.readline())
    time.sleep(0.5)
    assert holding(emu, "acid_valve_cmd") == 50.0  # the test is under way at the bias
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 1
    assert "interrupted (valves set safe)" in stderr and stdout == ""
    assert_valves_safe(emu)


def test_settings_are_checked_before_the_plant_is_touched(tmp_path: Path) -> None:
    cfg = controller_config(1, tmp_path)  # nothing listens on port 1: any I/O attempt would fail differently
    with pytest.raises(ValueError, match="leaves the output range"):
        run_autotune(cfg, AutotuneSettings(loop="acid", bias_pct=80.0))
    with pytest.raises(AutotuneError, match="unknown tuning rule"):
        run_autotune(cfg, AutotuneSettings(loop="acid", rule="cohen-coon"))
    with pytest.raises(AutotuneError, match="outside 0–100"):
        run_autotune(cfg, AutotuneSettings(loop="base", hold_pct=120.0))


def test_cli_config_error_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[plant]\nname = ""\n')
    out = autotune_cli(bad, "--loop", "acid")
    assert out.returncode == 2 and "bad.toml" in out.stderr
