"""The flow loops reproduce the paper's ultimate point (§5: G = 18, P = 33 s) on the default parameters."""

from __future__ import annotations

import pytest

from phplc.control.pid import ziegler_nichols
from plant_emulator.plants.calibration import (
    PAPER_PU_S,
    PAPER_ULTIMATE_GAIN,
    calibrate_line,
    p_only_test,
    relay_test,
    with_line_dynamics,
)
from plant_emulator.plants.params import PlantParams


@pytest.mark.parametrize(("line", "seed"), [("acid", 0), ("base", 1)])
def test_relay_test_gives_the_papers_ultimate_point(line: str, seed: int) -> None:
    r = relay_test(PlantParams.default(), line, seed=seed)  # type: ignore[arg-type]
    assert r.cycles >= 8
    assert 0.9 * PAPER_ULTIMATE_GAIN <= r.ku <= 1.1 * PAPER_ULTIMATE_GAIN, r
    assert 0.9 * PAPER_PU_S <= r.pu_s <= 1.1 * PAPER_PU_S, r
    assert max(r.periods_s) - min(r.periods_s) < 0.05 * r.pu_s  # a clean limit cycle, not noise


def test_p_only_loop_at_ku_sustains_its_oscillation() -> None:
    """The paper's own procedure: below Ku the P loop settles, at Ku it keeps oscillating, at period ≈ Pu."""
    params = PlantParams.default()
    ku = relay_test(params, "acid").ku
    below = p_only_test(params, "acid", 0.85 * ku)
    at = p_only_test(params, "acid", ku)
    above = p_only_test(params, "acid", 1.15 * ku)
    assert below.growth_ratio < 0.7
    assert 0.8 < at.growth_ratio < 1.25
    assert above.growth_ratio > 0.95 and above.late_amplitude_pct > 2.0 * below.late_amplitude_pct
    assert at.period_s == pytest.approx(PAPER_PU_S, rel=0.1)


def test_relay_result_depends_on_the_dynamics() -> None:
    """Guards the calibration: faster valves raise Ku and shorten Pu well outside the tolerance."""
    fast = with_line_dynamics(PlantParams.default(), "acid", tau_open_s=20.0, transport_delay_s=1.0)
    r = relay_test(fast, "acid")
    assert r.ku > 1.1 * PAPER_ULTIMATE_GAIN or r.pu_s < 0.9 * PAPER_PU_S


def test_calibration_recovers_the_shipped_values_from_a_wrong_start() -> None:
    shipped = PlantParams.default()
    wrong = with_line_dynamics(shipped, "base", tau_open_s=35.0, transport_delay_s=2.0)
    fitted, result = calibrate_line(wrong, "base")
    assert result.ku == pytest.approx(PAPER_ULTIMATE_GAIN, rel=0.02)
    assert result.pu_s == pytest.approx(PAPER_PU_S, rel=0.02)
    v, sv = fitted.base_line.valve, shipped.base_line.valve
    assert v.tau_open_s == pytest.approx(sv.tau_open_s, rel=0.03)
    assert v.tau_close_s / v.tau_open_s == pytest.approx(sv.tau_close_s / sv.tau_open_s, rel=1e-6)
    assert fitted.base_line.transport_delay_s == pytest.approx(shipped.base_line.transport_delay_s, abs=0.15)
    assert fitted.base_line.flow_transmitter == shipped.base_line.flow_transmitter  # noise restored


def test_ziegler_nichols_of_the_papers_ultimate_point_gives_its_gains() -> None:
    """The paper's plant facts through the controller's one Ziegler–Nichols rule give Table 2."""
    g = ziegler_nichols(PAPER_ULTIMATE_GAIN, PAPER_PU_S, "PID")
    assert g.kp == pytest.approx(10.8)
    assert g.ki == pytest.approx(0.65, abs=0.005)
    assert g.kd == pytest.approx(44.5, abs=0.1)
    assert ziegler_nichols(PAPER_ULTIMATE_GAIN, PAPER_PU_S, "PI").kp == pytest.approx(8.1)
    assert ziegler_nichols(PAPER_ULTIMATE_GAIN, PAPER_PU_S, "P").ki == 0.0


def test_relay_amplitude_must_fit_the_valve_range() -> None:
    with pytest.raises(ValueError, match="valve range"):
        relay_test(PlantParams.default(), "acid", setpoint_pct=80.0, amplitude_pct=30.0)
    r = relay_test(PlantParams.default(), "acid", setpoint_pct=80.0, seed=3)
    assert r.relay_amplitude_pct == pytest.approx(100.0 - r.bias_pct)
