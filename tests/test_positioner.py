"""The stem servo against the emulator's own actuator model: a set response time instead of the actuator's lag."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from phplc.config import load_config, parse_config
from phplc.control.backlash import BacklashCompensator
from phplc.control.positioner import StemServo, make_servo
from phplc.control.strategy import ProcessInputs, Strategy
from plant_emulator.plants.params import ValveParams
from plant_emulator.plants.valves import Valve

from .conftest import PILOT_IDEAL_TOML

DT = 0.1
OPEN_S, CLOSE_S = 48.1, 38.5  # config/plants/pilot*.toml


def time_to(fraction: float, start: float, wanted: float, servo: StemServo | None, play: float = 0.0) -> float:
    """Seconds until the emulator's valve has covered ``fraction`` of a move from ``start`` to ``wanted``."""
    valve = Valve(
        ValveParams(deadband_pct=play, resolution_pct=0.0, tau_open_s=OPEN_S, tau_close_s=CLOSE_S),
        position_pct=start,
    )
    comp = BacklashCompensator(play, spans_stroke=True, initial=start)
    for k in range(20_000):
        y = valve.position_pct
        if abs(y - start) >= fraction * abs(wanted - start):
            return k * DT
        command = wanted if servo is None else servo.step(wanted, y)
        valve.set_command(comp.step(command, DT))
        valve.advance(DT)
    return math.inf


@pytest.mark.parametrize(("start", "wanted"), [(50.0, 50.5), (50.0, 49.5), (25.0, 25.002)])
def test_the_servo_moves_the_stem_in_its_response_time_not_the_actuators(start: float, wanted: float) -> None:
    """63 % of a move in ~2 s with the servo at 2 s, against the actuator's own 48 s (opening) or 38.5 s (closing);
    through the valve's 2.5 % play just as without it."""
    servo = StemServo(2.0, OPEN_S, CLOSE_S)
    lag = OPEN_S if wanted > start else CLOSE_S
    assert time_to(0.632, start, wanted, None) == pytest.approx(lag, abs=0.2)
    for play in (0.0, 2.5):
        assert time_to(0.632, start, wanted, servo, play) == pytest.approx(2.0, abs=0.25)
        assert time_to(0.99, start, wanted, servo, play) == pytest.approx(2.0 * math.log(100.0), abs=0.5)


def test_without_a_readback_the_servo_passes_the_wanted_position() -> None:
    servo = StemServo(2.0, OPEN_S, CLOSE_S)
    assert servo.step(40.0, math.nan) == 40.0 and servo.track(40.0, math.nan) == 40.0


def test_within_the_deadband_the_wanted_position_is_written_as_it_is() -> None:
    servo = StemServo(2.0, OPEN_S, CLOSE_S, deadband=1e-4)
    assert servo.step(50.00005, 50.0) == 50.00005
    assert servo.step(50.001, 50.0) == pytest.approx(50.0 + OPEN_S / 2.0 * 0.001)
    assert servo.step(49.999, 50.0) == pytest.approx(50.0 - CLOSE_S / 2.0 * 0.001)


@settings(max_examples=200, deadline=None)
@given(wanted=st.floats(0.0, 100.0), readback=st.floats(0.0, 100.0), deadband=st.sampled_from([0.0, 1e-4]))
def test_track_returns_the_wanted_position_behind_a_command(wanted: float, readback: float, deadband: float) -> None:
    servo = StemServo(2.0, OPEN_S, CLOSE_S, deadband=deadband)
    command = servo.step(wanted, readback)
    assert servo.track(command, readback) == pytest.approx(wanted, abs=1e-9)


def test_the_config_builds_it_only_when_asked() -> None:
    cfg = parse_config(load_config(PILOT_IDEAL_TOML).model_dump(mode="json"), "t")
    assert make_servo(cfg.valves.acid.to_params()) is None  # the paper's controller: no servo
    data = load_config(PILOT_IDEAL_TOML).model_dump(mode="json")
    data["valves"]["acid"] |= {"servo_s": 4.0, "actuator_open_s": 40.0}
    servo = make_servo(parse_config(data, "t").valves.acid.to_params())
    assert servo is not None and servo.open_gain == servo.close_gain == 10.0  # closing lag defaults to opening's


def test_the_strategy_servos_its_valves_from_the_readbacks() -> None:
    """The written command is the servo's, from the stem readbacks; after an override the loops continue from the
    wanted positions behind what was written, so handing back does not move the valves."""
    data = load_config(PILOT_IDEAL_TOML).model_dump(mode="json")
    valve = {"servo_s": 2.0, "actuator_open_s": OPEN_S, "actuator_close_s": CLOSE_S, "min_reversal_pct": 1.0}
    data["valves"] = {"acid": {**data["valves"]["acid"], **valve}, "base": {**data["valves"]["base"], **valve}}
    s = Strategy(parse_config(data, "t").strategy_params())
    x = ProcessInputs(ph=7.0, acid_flow=0.25, base_flow=0.5, acid_valve_position=25.0, base_valve_position=50.0)
    first = s.step(x, 7.0, DT)  # bumpless start: the wanted positions are the readbacks, nothing to amplify
    assert abs(first.acid_valve - 25.0) <= 1.25 + 1e-9 and abs(first.base_valve - 50.0) <= 1.25 + 1e-9
    moved = s.step(
        ProcessInputs(ph=7.0, acid_flow=0.2499, base_flow=0.5, acid_valve_position=25.0, base_valve_position=50.0),
        7.0,
        DT,
    )
    assert moved.acid_pid is not None
    wanted = moved.acid_pid.output
    assert wanted > 25.0  # the flow loop opens the acid valve; the servo writes its amplified command
    assert moved.acid_valve == pytest.approx(25.0 + OPEN_S / 2.0 * (wanted - 25.0) + 1.25)
    x = ProcessInputs(ph=7.0, acid_flow=0.25, base_flow=0.5, acid_valve_position=28.0, base_valve_position=45.0)
    held = s.step(x, 7.0, DT, applied=(30.0, 40.0))  # safety wrote 30/40 last scan; the stems are on their way
    again = s.step(x, 7.0, DT)
    for out in (held, again):
        assert out.acid_valve == pytest.approx(30.0, abs=0.5) and out.base_valve == pytest.approx(40.0, abs=0.5)
