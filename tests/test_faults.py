"""Faults and scenarios: each sensor fault mode, actuator faults, fault bits, scenario files and timing."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from plant_emulator.plants.faults import (
    FAULT_BITS,
    SENSORS,
    SPIKE_RATE_PER_S,
    Scenario,
    ScenarioError,
    SensorFault,
    fault_bit,
    load_scenario,
)
from plant_emulator.plants.params import PlantParams
from plant_emulator.plants.plant import Plant, PlantSnapshot

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "config" / "scenarios"

READING = {
    "ph": "ph",
    "acid_flow": "acid_flow_lpm",
    "base_flow": "base_flow_lpm",
    "acid_conductivity": "acid_conductivity_mscm",
    "base_conductivity": "base_conductivity_mscm",
}


def _running_plant(seed: int = 5) -> Plant:
    plant = Plant(PlantParams.default(), seed=seed)
    plant.command_valve("acid", 30.0)
    plant.command_valve("base", 60.0)
    for _ in range(600):
        plant.step(0.5)
    return plant


def _pair(sensor: str, mode: SensorFault, value: float, steps: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Readings of one sensor from a healthy plant and from a same-seed twin with the fault set."""
    healthy, faulty = _running_plant(), _running_plant()
    faulty.set_sensor_fault(sensor, mode, value)
    a, b = [], []
    for _ in range(steps):
        healthy.step(0.1)
        faulty.step(0.1)
        a.append(getattr(healthy.snapshot(), READING[sensor]))
        b.append(getattr(faulty.snapshot(), READING[sensor]))
    return np.array(a), np.array(b)


@pytest.mark.parametrize("sensor", SENSORS)
def test_bias_adds_its_value(sensor: str) -> None:
    a, b = _pair(sensor, SensorFault.BIAS, 0.02)
    np.testing.assert_allclose(b - a, 0.02, rtol=1e-6, atol=1e-12)


def test_noise_adds_gaussian_noise_of_the_given_sd() -> None:
    a, b = _pair("ph", SensorFault.NOISE, 0.2, steps=2000)
    extra = b - a
    assert extra.mean() == pytest.approx(0.0, abs=0.02)
    assert extra.std() == pytest.approx(0.2, rel=0.08)


def test_freeze_holds_the_last_reading() -> None:
    plant = _running_plant()
    plant.command_valve("acid", 60.0)
    plant.step(0.1)
    frozen = plant.snapshot().acid_flow_lpm
    plant.set_sensor_fault("acid_flow", SensorFault.FREEZE)
    for _ in range(300):
        plant.step(0.1)
        assert plant.snapshot().acid_flow_lpm == frozen
    assert plant.snapshot().true_acid_flow_lpm > frozen + 0.05
    plant.clear_faults()
    plant.step(0.1)
    assert plant.snapshot().acid_flow_lpm != frozen


@pytest.mark.parametrize(
    ("sensor", "dead"),
    [("ph", -3.5), ("acid_flow", -0.25), ("base_flow", -0.25), ("acid_conductivity", -25.0)],
)
def test_nan_and_dead_transmitters(sensor: str, dead: float) -> None:
    plant = _running_plant()
    plant.set_sensor_fault(sensor, SensorFault.NAN)
    plant.step(0.1)
    assert math.isnan(getattr(plant.snapshot(), READING[sensor]))
    plant.set_sensor_fault(sensor, SensorFault.DEAD)
    plant.step(0.1)
    assert getattr(plant.snapshot(), READING[sensor]) == dead


def test_spikes_are_occasional_of_the_given_size_and_seeded() -> None:
    steps = 4000
    a, b = _pair("base_flow", SensorFault.SPIKE, 0.1, steps=steps)
    diff = b - a
    spikes = np.abs(diff) > 1e-12
    n = int(spikes.sum())
    expected = steps * (1.0 - math.exp(-SPIKE_RATE_PER_S * 0.1))
    assert abs(n - expected) < 4.0 * math.sqrt(expected)
    np.testing.assert_allclose(np.abs(diff[spikes]), 0.1, rtol=1e-9)
    assert (diff[spikes] > 0).any() and (diff[spikes] < 0).any()
    _, again = _pair("base_flow", SensorFault.SPIKE, 0.1, steps=steps)
    np.testing.assert_array_equal(b, again)


def test_a_fault_does_not_change_other_readings() -> None:
    healthy, faulty = _running_plant(), _running_plant()
    faulty.set_sensor_fault("ph", SensorFault.NOISE, 0.5)
    faulty.set_sensor_fault("acid_flow", SensorFault.SPIKE, 0.2)
    for _ in range(100):
        healthy.step(0.1)
        faulty.step(0.1)
        h, f = healthy.snapshot(), faulty.snapshot()
        assert (h.base_flow_lpm, h.acid_conductivity_mscm, h.true_ph) == (
            f.base_flow_lpm,
            f.acid_conductivity_mscm,
            f.true_ph,
        )


def test_stuck_valve_holds_its_stem() -> None:
    plant = _running_plant()
    stem = plant.snapshot().acid_valve_position_pct
    plant.set_valve_stuck("acid", True)
    plant.command_valve("acid", 90.0)
    for _ in range(100):
        plant.step(1.0)
    assert plant.snapshot().acid_valve_position_pct == stem
    plant.set_valve_stuck("acid", False)
    plant.step(10.0)
    assert plant.snapshot().acid_valve_position_pct > stem + 1.0


def test_pump_trip_stops_the_flow() -> None:
    plant = _running_plant()
    plant.set_pump_trip("base", True)
    plant.step(0.1)
    assert not plant.snapshot().base_pump_running
    plant.step(10.0)
    s = plant.snapshot()
    assert s.true_base_flow_lpm == 0.0
    # Dead time, then the transmitter's 10 s lag: still on its way down.
    assert 0.1 < s.base_flow_lpm < 0.6 * math.exp(-(10.0 - 2.9) / 10.0) + 0.01
    plant.step(120.0)
    assert abs(plant.snapshot().base_flow_lpm) < 0.002
    assert plant.snapshot().base_valve_position_pct > 50.0  # the valve itself is untouched


def test_feed_concentration_moves_the_meter_and_the_tank() -> None:
    plant = _running_plant()
    before = plant.snapshot()
    plant.set_feed_concentration("acid", 0.07)
    assert plant.feed_concentration("acid") == 0.07
    for _ in range(300):
        plant.step(10.0)
    after = plant.snapshot()
    assert after.acid_conductivity_mscm > before.acid_conductivity_mscm + 10.0
    f1, f2 = after.true_acid_flow_lpm, after.true_base_flow_lpm
    assert after.alpha == pytest.approx(f1 * 0.07 / (f1 + f2), rel=1e-6)
    with pytest.raises(ValueError):
        plant.set_feed_concentration("acid", 5.0)
    with pytest.raises(ValueError):
        plant.set_feed_concentration("acid", math.nan)


def test_fault_bits_one_per_fault_and_clear() -> None:
    assert [b for b, _, _ in FAULT_BITS] == list(range(len(FAULT_BITS)))
    plant = _running_plant()
    assert plant.fault_bits == 0
    actions: list[tuple[Callable[[], None], str]] = [
        (lambda: plant.set_sensor_fault("ph", SensorFault.BIAS, 0.1), "ph_sensor"),
        (lambda: plant.set_sensor_fault("base_conductivity", 5), "base_conductivity_sensor"),
        (lambda: plant.set_valve_stuck("base", True), "base_valve_stuck"),
        (lambda: plant.set_pump_trip("acid", True), "acid_pump_trip"),
        (lambda: plant.set_feed_concentration("base", 0.04), "base_feed_off_nominal"),
    ]
    expected = 0
    for act, name in actions:
        act()
        expected |= fault_bit(name)
        assert plant.fault_bits == expected
        assert plant.snapshot().fault_bits == expected
    plant.clear_faults()
    assert plant.fault_bits == 0
    assert plant.feed_concentration("base") == 0.052
    plant.step(0.1)
    s = plant.snapshot()
    assert s.fault_bits == 0 and s.acid_pump_running and math.isfinite(s.base_conductivity_mscm)


@pytest.mark.parametrize(
    ("sensor", "mode", "value"),
    [
        ("temperature", 1, 0.0),
        ("ph", 7, 0.0),
        ("ph", SensorFault.BIAS, math.nan),
        ("ph", SensorFault.NOISE, -1),
    ],
)
def test_bad_fault_requests_are_refused(sensor: str, mode: int, value: float) -> None:
    plant = _running_plant()
    with pytest.raises(ValueError):
        plant.set_sensor_fault(sensor, mode, value)
    assert plant.fault_bits == 0


# -- scenarios -----------------------------------------------------------------------------------------------


def test_shipped_disturbance_scenario_steps_the_acid_feed_on_time() -> None:
    scenario = load_scenario(SCENARIOS / "disturbance.toml")
    plant = Plant(PlantParams.default(), seed=1, scenario=scenario)
    seen: list[tuple[float, float]] = []
    while plant.time_s < 1000.0:
        plant.step(0.1)
        seen.append((plant.time_s, plant.snapshot().acid_feed_mol_l))
    changes = [(t, c) for (_, c0), (t, c) in itertools.pairwise(seen) if c != c0]
    assert [round(c, 6) for _, c in changes] == [0.0624, 0.0416]
    assert changes[0][0] == pytest.approx(300.0, abs=0.11)
    assert changes[1][0] == pytest.approx(900.0, abs=0.11)
    assert plant.scenario_pending == 0


def test_shipped_fault_demo_runs_and_ends_clear() -> None:
    scenario = load_scenario(SCENARIOS / "fault_demo.toml")
    plant = Plant(PlantParams.default(), seed=2, scenario=scenario)
    plant.command_valve("acid", 30.0)
    plant.command_valve("base", 60.0)
    bits_seen = 0
    while plant.time_s < 1000.0:
        plant.step(1.0)
        bits_seen |= plant.fault_bits
    assert bits_seen & fault_bit("ph_sensor")
    assert bits_seen & fault_bit("base_valve_stuck")
    assert bits_seen & fault_bit("acid_pump_trip")
    assert plant.fault_bits == 0
    assert plant.scenario_pending == 0


def _scenario(events: list[dict[str, object]]) -> Scenario:
    return Scenario.model_validate({"event": events})


def test_event_applies_at_the_substep_where_it_falls() -> None:
    """One 1 s step with a feed change at +0.12 s equals 0.05 s steps with the change made at +0.10 s."""
    params = PlantParams.default()
    prelude = 20.0  # let acid reach the tank first, so the change shows in α
    change = {"at_s": prelude + 0.12, "action": "feed_concentration", "line": "acid", "mol_l": 0.09}

    def started(scenario: Scenario | None = None) -> Plant:
        plant = Plant(params, seed=0, scenario=scenario)
        plant.command_valve("acid", 80.0)
        plant.step(prelude)
        return plant

    scripted = started(_scenario([change]))
    scripted.step(1.0)
    alphas = []
    for change_at in (2, 3):  # sub-step [+0.10, +0.15) holds +0.12; [+0.15, +0.20) does not
        manual = started()
        for k in range(20):
            if k == change_at:
                manual.set_feed_concentration("acid", 0.09)
            manual.step(0.05)
        alphas.append(manual.snapshot().alpha)
    assert scripted.snapshot().alpha == pytest.approx(alphas[0], rel=1e-12)
    assert scripted.snapshot().alpha != pytest.approx(alphas[1], rel=1e-9)


def test_events_apply_exactly_once_even_when_past_due() -> None:
    plant = Plant(PlantParams.default(), seed=0)
    plant.step(50.0)
    plant.start_scenario(
        _scenario(
            [
                {"at_s": 10.0, "action": "sensor_fault", "sensor": "ph", "mode": "bias", "value": 1.0},
                {"at_s": 60.0, "action": "clear_faults"},
            ]
        )
    )
    assert plant.scenario_pending == 2
    plant.step(0.1)
    assert plant.fault_bits == fault_bit("ph_sensor") and plant.scenario_pending == 1
    plant.clear_faults()
    plant.step(5.0)
    assert plant.fault_bits == 0  # the past-due bias is not re-applied
    plant.step(10.0)
    assert plant.scenario_pending == 0


def test_feed_steps_are_relative_to_nominal_and_checked_up_front() -> None:
    plant = Plant(PlantParams.default(), seed=0)
    plant.start_scenario(
        _scenario(
            [
                {"at_s": 1.0, "action": "feed_step_percent", "line": "base", "percent": 50.0},
                {"at_s": 2.0, "action": "feed_step_percent", "line": "base", "percent": 50.0},
            ]
        )
    )
    plant.step(3.0)
    assert plant.feed_concentration("base") == pytest.approx(0.078)
    strong = PlantParams.default()
    strong = strong.model_copy(
        update={"acid_line": strong.acid_line.model_copy(update={"feed_concentration_mol_l": 0.2})}
    )
    plant = Plant(strong, seed=0)
    too_much = _scenario([{"at_s": 1.0, "action": "feed_step_percent", "line": "acid", "percent": 500.0}])
    with pytest.raises(ValueError, match="feed concentration"):
        plant.start_scenario(too_much)
    assert plant.scenario_pending == 0


def test_scenario_file_errors_name_the_key_path_and_file(tmp_path: Path) -> None:
    f = tmp_path / "bad_scenario.toml"
    f.write_text(
        "[[event]]\nat_s = -1.0\naction = 'clear_faults'\n\n"
        "[[event]]\nat_s = 5.0\naction = 'sensor_fault'\nsensor = 'ph'\nmode = 'wobble'\n\n"
        "[[event]]\nat_s = 6.0\naction = 'explode'\n\n"
        "[[event]]\nat_s = 7.0\naction = 'pump_trip'\n",
        encoding="utf-8",
    )
    with pytest.raises(ScenarioError) as info:
        load_scenario(f)
    msg = str(info.value)
    assert "bad_scenario.toml" in msg
    assert "event[0].clear_faults.at_s: Input should be greater than or equal to 0" in msg
    assert "event[1].sensor_fault.mode" in msg and "wobble" in msg
    assert "event[2]" in msg and "explode" in msg
    assert "event[3].pump_trip.line: Field required" in msg


def test_scenario_modes_by_name_or_number_and_sorted() -> None:
    s = _scenario(
        [
            {"at_s": 9.0, "action": "sensor_fault", "sensor": "ph", "mode": 6, "value": 0.3},
            {"at_s": 1.0, "action": "sensor_fault", "sensor": "ph", "mode": "Freeze"},
        ]
    )
    assert [e.at_s for e in s.events] == [1.0, 9.0]
    assert [e.mode for e in s.events] == [SensorFault.FREEZE, SensorFault.SPIKE]  # type: ignore[union-attr]


def test_snapshot_type() -> None:
    assert isinstance(_running_plant().snapshot(), PlantSnapshot)


def test_pump_and_supply_head_drift_linearly_until_changed_and_clear_resets_them() -> None:
    params = PlantParams.default()
    plant = Plant(params, seed=0)
    plant.start_scenario(
        _scenario(
            [
                {"at_s": 10.0, "action": "pump_drift", "line": "acid", "percent_per_hour": -36.0},
                {"at_s": 10.0, "action": "supply_head_drift", "line": "base", "percent_per_hour": -36.0},
                {"at_s": 110.0, "action": "pump_drift", "line": "acid", "percent_per_hour": 0.0},
            ]
        )
    )
    assert plant.pump_capacity("acid") == plant.pump_capacity("base") == params.acid_line.pump.max_flow_lpm
    plant.step(110.0)  # 100 s of drift at 0.01 %/s
    assert plant.pump_capacity("acid") == pytest.approx(0.99, abs=1e-5)
    assert plant.pump_capacity("base") == pytest.approx(math.sqrt(0.99), abs=1e-5)
    plant.step(100.0)  # the acid drift stopped where it had got to; the head keeps falling
    assert plant.pump_capacity("acid") == pytest.approx(0.99, abs=1e-5)
    assert plant.pump_capacity("base") == pytest.approx(math.sqrt(0.98), abs=1e-5)
    plant.command_valve("acid", 100.0)
    plant.step(600.0)
    assert plant.snapshot().true_acid_flow_lpm == pytest.approx(0.99, abs=1e-5)
    plant.clear_faults()
    plant.step(10.0)
    assert plant.pump_capacity("acid") == plant.pump_capacity("base") == 1.0


def test_drift_events_are_validated_with_key_paths(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[[event]]\nat_s = 1.0\naction = "pump_drift"\nline = "acid"\npercent_per_hour = 500.0\n')
    with pytest.raises(ScenarioError) as err:
        load_scenario(bad)
    assert "event.0.pump_drift.percent_per_hour" in str(err.value) or "event[0].pump_drift.percent_per_hour" in str(
        err.value
    )
    with pytest.raises(ValueError, match="finite"):
        Plant(PlantParams.default(), seed=0).set_pump_drift("acid", math.nan)
