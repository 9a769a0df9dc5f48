"""Backlash compensation against the emulator's own valve model, its bumpless hand-over, and its config."""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from phplc.config import ConfigError, load_config, parse_config
from phplc.control.backlash import BacklashCompensator
from phplc.control.strategy import ProcessInputs, Strategy
from plant_emulator.plants.params import ValveParams
from plant_emulator.plants.valves import Valve

from .conftest import EMULATOR_TOML, PILOT_IDEAL_TOML

PLAY = 2.5  # % of stroke, config/plants/pilot.toml
# The emulator stretches the command by (100 + b)/100 so that 0 and 100 still close and open fully: in command units
# its play is b/(1 + b/100).
PLAY_IN_COMMAND_UNITS = PLAY / (1.0 + PLAY / 100.0)

# Reversals both larger and smaller than the play; 50 and 53 are each reached from above and from below.
WALK = [50.0, 55.0, 53.0, 50.0, 45.0, 50.0, 53.0, 51.5, 53.0, 60.0, 50.0, 40.0, 50.0]


def stem_targets(commands: list[float], width: float) -> list[tuple[float, float]]:
    """(desired command, where the emulator's play leaves the stem's target) along ``commands``."""
    valve = Valve(ValveParams(deadband_pct=PLAY), command_pct=commands[0])
    comp = BacklashCompensator(width, initial=commands[0])
    out = []
    for c in commands:
        valve.set_command(comp.step(c))
        out.append((c, valve.target_pct))
    return out


def hysteresis(pairs: list[tuple[float, float]]) -> float:
    """Largest spread of stem targets reached at one desired command (from above and from below)."""
    by_command: dict[float, list[float]] = {}
    for c, t in pairs[1:]:
        by_command.setdefault(c, []).append(t)
    return max(max(ts) - min(ts) for ts in by_command.values())


def test_without_compensation_the_play_makes_the_stem_hysteretic() -> None:
    assert hysteresis(stem_targets(WALK, 0.0)) == pytest.approx(PLAY, rel=0.03)


def test_exact_compensation_removes_the_hysteresis() -> None:
    pairs = stem_targets(WALK, PLAY_IN_COMMAND_UNITS)
    assert hysteresis(pairs) < 1e-9
    # and the stem then follows the command one to one, up to the emulator's fixed stretch
    slope = (pairs[2][1] - pairs[1][1]) / (pairs[2][0] - pairs[1][0])
    assert all(abs((t1 - t0) - slope * (c1 - c0)) < 1e-9 for (c0, t0), (c1, t1) in itertools.pairwise(pairs[1:]))


@pytest.mark.parametrize("error", [-0.2, 0.2])
def test_a_wrong_width_leaves_only_the_difference(error: float) -> None:
    width = PLAY_IN_COMMAND_UNITS * (1.0 + error)
    assert hysteresis(stem_targets(WALK, width)) == pytest.approx(abs(error) * PLAY, rel=0.05)


def test_the_first_move_takes_up_half_the_play_and_reversals_jump_the_whole_play() -> None:
    comp = BacklashCompensator(2.0, initial=50.0)
    assert comp.direction == 0.0 and comp.step(50.0) == 50.0  # a settled valve sits mid-gap
    assert comp.step(51.0) == 52.0 and comp.direction == 1.0
    assert comp.step(51.5) == 52.5
    assert comp.step(51.4) == 50.4 and comp.direction == -1.0
    assert comp.step(51.4) == 50.4  # no move, no change


def test_reversals_smaller_than_min_reversal_are_left_to_the_play() -> None:
    comp = BacklashCompensator(2.0, min_reversal=0.5, initial=50.0)
    comp.step(51.0)
    assert comp.step(50.7) == pytest.approx(51.7) and comp.direction == 1.0  # 0.3 back: still rising side
    assert comp.step(51.2) == pytest.approx(52.2) and comp.direction == 1.0
    assert comp.step(50.6) == pytest.approx(49.6) and comp.direction == -1.0  # 0.6 back: reversed


def test_a_small_reversal_that_lasts_is_compensated_and_noise_is_not() -> None:
    """Under min_reversal a reversal of at least small_reversal reaches the stem once it has lasted small_reversal_s;
    one that flips back sooner, or is smaller, stays in the play."""
    comp = BacklashCompensator(2.0, min_reversal=1.0, small_reversal=0.01, small_reversal_s=2.0, initial=50.0)
    comp.step(52.0, 0.1)
    for _ in range(19):  # 1.9 s on the far side: still the rising side
        assert comp.step(51.95, 0.1) == pytest.approx(52.95) and comp.direction == 1.0
    assert comp.step(51.95, 0.1) == pytest.approx(50.95) and comp.direction == -1.0  # 2 s: a correction
    for k in range(100):  # noise: back across every few scans, never 2 s on one side
        comp.step(51.95 + (0.02 if k % 10 < 5 else 0.0), 0.1)
    assert comp.direction == -1.0
    for _ in range(100):  # 0.005 back: below small_reversal, however long
        assert comp.step(51.955, 0.1) == pytest.approx(50.955) and comp.direction == -1.0


def test_a_small_first_move_that_lasts_chooses_its_side() -> None:
    comp = BacklashCompensator(2.0, min_reversal=1.0, small_reversal=0.01, small_reversal_s=1.0, initial=50.0)
    for _ in range(9):
        assert comp.step(50.05, 0.1) == 50.05 and comp.direction == 0.0
    assert comp.step(50.05, 0.1) == pytest.approx(51.05) and comp.direction == 1.0


def test_spans_stroke_makes_the_stem_the_command_in_both_directions() -> None:
    """Against the emulator's valve, whose command spans the stroke plus the play: the stem's target is the command
    itself, from a settled valve's first move on, on every reversal, however small."""
    walk = [*WALK, 50.01, 50.0, 50.003, 49.9995, 50.0, 25.0, 25.001]
    valve = Valve(ValveParams(deadband_pct=PLAY, resolution_pct=0.0), position_pct=walk[0])
    comp = BacklashCompensator(PLAY, spans_stroke=True, initial=walk[0])
    for c in walk:
        valve.set_command(comp.step(c))
        assert valve.target_pct == pytest.approx(c, abs=1e-9)


def test_without_spans_stroke_the_first_move_jumps_and_the_directions_disagree() -> None:
    """What spans_stroke removes, measured on the same valve. With the play in command units the centred inverse
    agrees in both directions but maps a command c to the stem (1 + b/100)·c − b/2, so a settled valve away from
    50 % jumps on its first move (0.6 % at the acid valve's 25 %); with the play in stem units the two directions
    also land b²/100 apart."""
    valve = Valve(ValveParams(deadband_pct=PLAY, resolution_pct=0.0), position_pct=25.0)
    comp = BacklashCompensator(PLAY_IN_COMMAND_UNITS, initial=25.0)
    valve.set_command(comp.step(24.99))
    assert valve.target_pct == pytest.approx((1.0 + PLAY / 100.0) * 24.99 - PLAY / 2.0, abs=1e-9)
    assert 25.0 - valve.target_pct > 0.6
    valve = Valve(ValveParams(deadband_pct=PLAY, resolution_pct=0.0), position_pct=50.0)
    comp = BacklashCompensator(PLAY, initial=50.0)
    valve.set_command(comp.step(52.0))
    rising = valve.target_pct
    valve.set_command(comp.step(55.0))
    valve.set_command(comp.step(52.0))  # the same command, reached falling
    assert abs(valve.target_pct - rising) == pytest.approx(PLAY * PLAY / 100.0, rel=1e-9)


def test_moves_smaller_than_min_step_are_held_until_they_add_up() -> None:
    comp = BacklashCompensator(0.0, min_step=0.4, initial=50.0)
    assert [comp.step(c) for c in (50.1, 50.3, 49.7, 50.45, 50.5, 50.2)] == [50.0, 50.0, 50.0, 50.45, 50.45, 50.45]
    assert comp.step(0.2) == 0.2 and comp.step(0.0) == 0.0  # a move to shut is never held back
    assert comp.step(100.0) == 100.0 and comp.step(99.9) == 100.0


def test_min_step_at_the_valves_resolution_keeps_the_stem_where_every_move_would() -> None:
    """Against the emulator's stick-slip valve: the held commands leave the stem within the resolution of where
    writing every move leaves it, at a fraction of the command travel."""
    res = 0.4
    walk = [50.0 + 3.0 * math.sin(k / 40.0) + 0.3 * math.sin(k * 1.7) for k in range(2000)]
    stems: dict[float, list[float]] = {}
    travel: dict[float, float] = {}
    for step in (0.0, res):
        valve = Valve(ValveParams(deadband_pct=0.0, resolution_pct=res), command_pct=walk[0])
        comp = BacklashCompensator(0.0, min_step=step, initial=walk[0])
        written, stems[step] = [], []
        for c in walk:
            written.append(comp.step(c))
            valve.set_command(written[-1])
            stems[step].append(valve.target_pct)
        travel[step] = sum(abs(b - a) for a, b in itertools.pairwise(written))
    assert max(abs(a - b) for a, b in zip(stems[res], stems[0.0], strict=True)) <= res + 1e-9
    assert travel[res] < 0.6 * travel[0.0]


def test_output_stays_within_limits() -> None:
    comp = BacklashCompensator(5.0, initial=1.0)
    assert comp.step(0.0) == 0.0  # falling: −2.5, clamped
    assert comp.step(99.0) == 100.0  # rising: 101.5, clamped
    assert comp.step(1.0) == 0.0


def test_zero_width_is_the_identity() -> None:
    comp = BacklashCompensator(0.0, initial=10.0)
    assert [comp.step(c) for c in WALK] == WALK


@settings(max_examples=200, deadline=None)
@given(
    width=st.floats(0.0, 10.0),
    min_step=st.sampled_from([0.0, 0.4]),
    spans_stroke=st.booleans(),
    history=st.lists(st.floats(0.0, 100.0), min_size=1, max_size=20),
    written=st.floats(0.0, 100.0),
)
def test_track_returns_the_command_that_writes_what_was_written(
    width: float, min_step: float, spans_stroke: bool, history: list[float], written: float
) -> None:
    comp = BacklashCompensator(width, min_step=min_step, spans_stroke=spans_stroke, initial=history[0])
    for c in history:
        comp.step(c)
    equivalent = comp.track(written)
    assert comp.step(equivalent) == pytest.approx(written, abs=1e-9)


@pytest.mark.parametrize(
    "bad",
    [
        {"backlash_pct": -1.0},
        {"backlash_pct": 60.0},
        {"min_reversal_pct": -0.1},
        {"min_step_pct": -0.1},
        {"small_reversal_pct": -0.1},
        {"small_reversal_s": -1.0},
        {"servo_s": -1.0},
        {"servo_deadband_pct": -1.0},
        {"actuator_close_s": 0.0},
    ],
)
def test_config_errors_name_the_key(bad: dict[str, float]) -> None:
    data = load_config(EMULATOR_TOML).model_dump(mode="json")
    data["valves"]["base"].update(bad)
    with pytest.raises(ConfigError) as err:
        parse_config(data, "t")
    assert f"valves.base.{next(iter(bad))}" in str(err.value)


def test_a_servo_without_the_actuators_lag_is_refused_naming_the_valve() -> None:
    data = load_config(EMULATOR_TOML).model_dump(mode="json")
    data["valves"]["acid"]["servo_s"] = 2.0
    with pytest.raises(ConfigError) as err:
        parse_config(data, "t")
    assert "valves.acid" in str(err.value) and "actuator_open_s" in str(err.value)


def test_the_strategy_writes_compensated_commands_and_records_the_loops_own() -> None:
    data = load_config(PILOT_IDEAL_TOML).model_dump(mode="json")  # no anti-chatter threshold: every move compensated
    assert data["valves"]["acid"]["backlash_pct"] == PLAY  # the shipped emulator config compensates
    data["valves"]["acid"]["backlash_pct"] = 4.0
    s = Strategy(parse_config(data, "t").strategy_params())
    x = ProcessInputs(ph=7.0, acid_flow=0.10, base_flow=0.6)  # acid below its setpoint (0.25), base above (0.5)
    first = s.step(x, 7.0, 0.1)
    assert first.acid_pid is not None and first.acid_valve == first.acid_pid.output  # start: bumpless, no move yet
    out = s.step(x, 7.0, 0.1)
    assert out.acid_pid is not None and out.base_pid is not None
    assert out.acid_pid.output > first.acid_pid.output and out.base_pid.output < first.base_valve
    assert out.acid_valve == pytest.approx(out.acid_pid.output + 2.0)  # rising: half the 4 % play added
    assert out.base_valve == pytest.approx(out.base_pid.output - 1.25)  # falling: half the 2.5 % play taken off
