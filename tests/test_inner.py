"""Inner-loop structures, the buffered characterizer, bumpless start and trim arming: pure blocks, no I/O."""

from __future__ import annotations

import math
from typing import Any

import pytest

from phplc.config import Config, load_config, merge_patch, parse_config
from phplc.control.inner import CascadeInner, DirectInner, LeadLag, TrimInner, ValveFeedforward
from phplc.control.pid import Pid
from phplc.control.strategy import ProcessInputs, Strategy
from phplc.control.titration import excess_base, titration_slope
from plant_emulator.devices.config import load_config as load_plant
from plant_emulator.devices.config import resolve_plant
from plant_emulator.plants.params import PlantParams

from .conftest import EMULATOR_TOML, PILOT_IDEAL_TOML

FF = ValveFeedforward(100.0, 100.0)


def config(base: Any = EMULATOR_TOML, **patch: Any) -> Config:
    data = load_config(base).model_dump(mode="json")
    return parse_config(merge_patch(data, patch), "test")


def test_direct_is_the_valve_characteristic_and_ignores_the_meters() -> None:
    inner = DirectInner(FF)
    out = inner.step(0.25, 0.5, math.nan, 123.0, 0.1)
    assert (out.acid_valve, out.base_valve) == (25.0, 50.0) and not out.holding
    assert inner.step(2.0, -1.0, 0.0, 0.0, 0.1).acid_valve == 100.0
    assert inner.valves == (100.0, 0.0)


def test_trim_starts_from_the_tracked_valves_and_integrates_slowly() -> None:
    trims = [Pid(0.0, 1.0 / 300.0, 0.0, output_limits=(-25.0, 25.0), tracking_time=300.0) for _ in range(2)]
    inner = TrimInner(FF, trims[0], trims[1], 1.0, 1.0)
    inner.track(24.74, 50.26)  # stem readbacks at start
    first = inner.step(0.25, 0.5, 0.25, 0.5, 0.1)
    assert (first.acid_valve, first.base_valve) == pytest.approx((24.74, 50.26), abs=1e-9)  # bumpless
    # A flow 1 % of range short for 60 s moves the valve by ~0.2 %: the meters' noise stays out of the valves.
    out = first
    for _ in range(600):
        out = inner.step(0.25, 0.5, 0.24, 0.5, 0.1)
    assert out.acid_valve - first.acid_valve == pytest.approx(60.0 / 300.0, rel=0.02)
    assert out.base_valve == pytest.approx(first.base_valve, abs=1e-9)
    # A setpoint move reaches the valve at once through the feedforward.
    moved = inner.step(0.30, 0.45, 0.24, 0.5, 0.1)
    assert moved.acid_valve - out.acid_valve == pytest.approx(5.0, abs=0.01)
    assert inner.step(0.3, 0.45, math.nan, 0.45, 0.1).holding


def test_cascade_is_the_papers_pid_loops() -> None:
    a, b = Pid(10.8, 0.65, 44.5, initial_output=25.0), Pid(10.8, 0.65, 44.5, initial_output=50.0)
    for p in (a, b):
        p.track(p.last_output)
    inner = CascadeInner(a, b, 1.0, 1.0)
    out = inner.step(0.25, 0.5, 0.25, 0.5, 0.1)
    assert (out.acid_valve, out.base_valve) == pytest.approx((25.0, 50.0))
    out = inner.step(0.26, 0.5, 0.25, 0.5, 0.1)
    assert out.acid_valve == pytest.approx(25.0 + 10.8 * 1.0 + 0.65 * 1.0 * 0.1, rel=1e-6)
    assert out.acid_pid is not None and out.acid_pid.output == out.acid_valve


def test_lead_lag_cancels_a_first_order_lag() -> None:
    """A command through LeadLag(τ, τf) and then a lag τ reaches a step τ sooner: it follows the lag τf only."""
    tau, tau_f, dt = 48.0, 5.0, 0.1
    lead = LeadLag(tau, tau_f)
    lead.reset(0.0)
    y = 0.0
    trace = []
    for _ in range(round(60.0 / dt)):
        c = lead.step(1.0, dt)
        y = c + (y - c) * math.exp(-dt / tau)
        trace.append(y)
    # after 3 τf the lagged output is within ~5 % of the step, where the lag alone would be at 1 − e^(−15/48) ≈ 27 %
    assert trace[round(15.0 / dt) - 1] == pytest.approx(1.0 - math.exp(-3.0), abs=0.03)
    assert LeadLag(0.0, 1.0).step(0.7, dt) == 0.7


def test_buffered_characterizer_is_the_emulators_chemistry() -> None:
    """excess_base(pH, α, carbonate) = β − 2α of the pilot's real feed mix (sulfate and the NaOH's CO2)."""
    params = load_plant(resolve_plant("pilot")).plant
    assert isinstance(params, PlantParams)
    chem = params.acidbase()
    acid, base = params.feed_state("acid"), params.feed_state("base")
    c1 = params.acid_line.feed_concentration_mol_l
    c2 = params.base_line.feed_concentration_mol_l
    co2 = params.base_line.impurities["co2"]
    for share in (0.5, 0.66, 0.669, 0.6701, 0.671, 0.68, 0.7, 0.8):
        mix = tuple(a + share * (b - a) for a, b in zip(acid, base, strict=True))
        ph = chem.ph(mix)
        alpha, beta = (1.0 - share) * c1, share * c2
        got = excess_base(ph, alpha, carbonate=share * c2 * co2)
        assert got == pytest.approx(beta - 2.0 * alpha, abs=1e-12), share
    e = c2 + 2.0 * c1
    for ph in (4.0, 6.35, 7.0, 8.3, 10.0, 11.0):
        h = 1e-6
        numeric = (excess_base(ph + h, 0.0173, carbonate=6.6e-4) - excess_base(ph - h, 0.0173, carbonate=6.6e-4)) / (
            2 * h * e
        )
        assert titration_slope(ph, e, 0.0173, carbonate=6.6e-4) == pytest.approx(numeric, rel=1e-6)


def test_bumpless_start_continues_from_the_plant_as_it_is() -> None:
    strategy = Strategy(config().strategy_params())
    x = ProcessInputs(7.0, 0.2474, 0.5026, acid_valve_position=24.74, base_valve_position=50.26)
    out = strategy.step(x, 7.0, 0.1)
    assert out.base_share == pytest.approx(0.5026 / 0.75, rel=1e-12)  # the measured share, not initial_base_share
    assert (out.acid_valve, out.base_valve) == pytest.approx((24.74, 50.26), abs=0.05)
    # Without the option (the paper's controller, and logs recorded before it): from the configured operating point.
    old = Strategy(config(PILOT_IDEAL_TOML).strategy_params()).step(x, 7.0, 0.1)
    assert old.base_share == pytest.approx(2.0 / 3.0, abs=1e-3)


def test_the_trim_arms_only_once_the_error_has_settled() -> None:
    cfg = config(strategy={"hybrid": {"trim_arm_s": 30.0}})
    strategy = Strategy(cfg.strategy_params())
    x = ProcessInputs(7.5, 0.25, 0.5, acid_valve_position=25.0, base_valve_position=50.0)
    for _ in range(250):  # 25 s inside the band: not yet armed, the trim holds
        strategy.step(x, 7.0, 0.1)
    before = strategy.outer.loop.trim
    assert not strategy.outer.loop._armed
    for _ in range(100):
        strategy.step(x, 7.0, 0.1)
    assert strategy.outer.loop._armed and strategy.outer.loop.trim < before  # pH high: the trim takes base away
    # Passing through the band on the way (an excursion) does not arm it.
    fresh = Strategy(cfg.strategy_params())
    for ph in [9.0] * 50 + [7.5] * 50 + [9.0] * 50:
        fresh.step(ProcessInputs(ph, 0.25, 0.5, acid_valve_position=25.0, base_valve_position=50.0), 7.0, 0.1)
    assert not fresh.outer.loop._armed


@pytest.mark.parametrize("structure", ["pid", "trim"])
def test_the_flow_structures_hand_back_bumplessly_after_an_override(structure: str) -> None:
    strategy = Strategy(config(flow_loops={"structure": structure}).strategy_params())
    x = ProcessInputs(7.0, 0.25, 0.5, acid_valve_position=25.0, base_valve_position=50.0)
    strategy.step(x, 7.0, 0.1)
    out = strategy.step(x, 7.0, 0.1, applied=(0.0, 0.0))  # safety wrote the safe positions
    assert out.acid_valve == pytest.approx(0.0, abs=1.5) and out.base_valve == pytest.approx(0.0, abs=1.5)


def test_direct_returns_to_its_characteristic_after_an_override() -> None:
    """``direct`` has no state of its own: once safety hands back, the valves are the share's again."""
    strategy = Strategy(config(flow_loops={"structure": "direct"}).strategy_params())
    x = ProcessInputs(7.0, 0.25, 0.5, acid_valve_position=25.0, base_valve_position=50.0)
    first = strategy.step(x, 7.0, 0.1)
    out = strategy.step(x, 7.0, 0.1, applied=(0.0, 0.0))
    assert out.base_share == pytest.approx(first.base_share, abs=1e-3)
    assert out.acid_valve == pytest.approx(100.0 * 0.75 * (1.0 - out.base_share), abs=1.5)
