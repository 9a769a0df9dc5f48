"""The online buffer estimate (phplc/control/buffer.py): exact on the emulator's chemistry, silent where it cannot
tell, bumpless in the strategy, and what it does for experiment 1 with the belief 50 % off."""

from __future__ import annotations

import math

import pytest

from phplc.config import ConfigError, load_config, parse_config
from phplc.control.buffer import BufferEstimationParams, BufferEstimator, SettledPoint
from phplc.control.strategy import ProcessInputs, Strategy
from plant_emulator.devices.config import load_config as load_plant
from plant_emulator.devices.config import resolve_plant
from plant_emulator.plants.params import PlantParams

from .conftest import EMULATOR_TOML

C1 = C2 = 0.052  # mol/L, config/plants/pilot.toml
CO2 = 0.019  # mol per mol NaOH, config/plants/pilot.toml
K1, K2 = 1000.0, 0.012
DT = 0.1
PARAMS = BufferEstimationParams(
    enabled=True, band_ph=0.2, settle_s=60.0, window_s=120.0, min_sensitivity=0.2, low=0.25, high=4.0
)


def settled(ph: float, co2: float = CO2) -> SettledPoint:
    """Where the emulator's chemistry settles at ``ph``: the base share whose feed mix is at ``ph``, by bisection
    (the pilot's feeds, its NaOH carrying ``co2`` per mol)."""
    params = load_plant(resolve_plant("pilot")).plant
    assert isinstance(params, PlantParams)
    params = params.model_copy(update={"base_line": params.base_line.model_copy(update={"impurities": {"co2": co2}})})
    chem = params.acidbase()
    acid, base = params.feed_state("acid"), params.feed_state("base")
    lo, hi = 0.3, 0.9
    for _ in range(100):
        s = 0.5 * (lo + hi)
        mix_ph = chem.ph(tuple(a + s * (b - a) for a, b in zip(acid, base, strict=True)))
        lo, hi = (s, hi) if mix_ph < ph else (lo, s)
    return SettledPoint(setpoint=ph, ph=ph, share=0.5 * (lo + hi), excess_per_share=C2 + 2 * C1, acid_feed=C1)


@pytest.mark.parametrize("belief", [CO2 * 0.5, CO2, CO2 * 1.5])
@pytest.mark.parametrize(("a", "b"), [(7.0, 10.0), (10.0, 7.0), (6.0, 9.0)])
def test_two_exact_points_give_the_buffer_whatever_the_belief(belief: float, a: float, b: float) -> None:
    est = BufferEstimator(PARAMS, belief, K1, K2)
    assert est.estimate(settled(a), settled(b)) == pytest.approx(CO2, rel=1e-6)


def test_points_too_alike_say_nothing_and_the_estimate_is_clamped() -> None:
    est = BufferEstimator(PARAMS, CO2, K1, K2)
    assert est.estimate(settled(7.0), settled(8.5)) is None  # the carbonate's uptake differs by 0.17 < 0.2
    assert est.estimate(settled(7.0), settled(10.0, co2=10 * CO2)) == pytest.approx(4.0 * CO2)  # high clamp
    assert est.estimate(settled(7.0), settled(10.0, co2=0.0)) == pytest.approx(0.25 * CO2)  # low clamp


def test_a_point_needs_the_ph_settled_then_a_full_window() -> None:
    est = BufferEstimator(PARAMS, CO2, K1, K2)
    a, b = settled(7.0), settled(10.0)

    def hold(q: SettledPoint, seconds: float, ph: float | None = None) -> list[float]:
        out = []
        for _ in range(round(seconds / DT)):
            c = est.step(q.ph if ph is None else ph, q.setpoint, q.share, q.excess_per_share, q.acid_feed, DT)
            if c is not None:
                out.append(c)
        return out

    assert hold(a, 200.0) == [] and est.latest is not None  # one point at 7, nothing to compare it with
    assert hold(b, 100.0) == [] and est.latest is None  # at 10: still settling
    assert hold(b, 10.0, ph=9.7) == []  # outside the band: starts over
    assert hold(b, 179.0) == []  # 60 s settle + 119 s of window
    (c,) = hold(b, 2.0)
    assert c == pytest.approx(CO2, rel=1e-6)
    assert hold(b, 1.0, ph=math.nan) == []  # a bad reading restarts too


def strategy(enabled: bool, kind: str = "hybrid") -> Strategy:
    data = load_config(EMULATOR_TOML).model_dump(mode="json")
    data["strategy"]["kind"] = kind
    data["strategy"]["buffer_estimation"]["enabled"] = enabled
    data["strategy"]["hybrid"]["base_carbonate_per_naoh"] = 0.5 * CO2
    return Strategy(parse_config(data, "t").strategy_params())


@pytest.mark.parametrize(("kind", "tol"), [("hybrid", 1e-12), ("model", 1e-5)])
def test_the_strategy_takes_the_estimate_bumplessly(kind: str, tol: float) -> None:
    """Settled at 7, then at 10 (the flows measured at the settled shares), beside a twin without the estimate:
    the two are the same scan for scan until the estimate arrives; on that scan the share is the twin's (the
    trim, or the model's disturbance estimate, takes up the change); from then on the characterizer uses it."""
    on, off = strategy(True, kind), strategy(False, kind)
    total, k = 0.75, 0
    for q, seconds in ((settled(7.0), 200.0), (settled(10.0), 400.0)):
        x = ProcessInputs(
            q.ph, (1 - q.share) * total, q.share * total, acid_valve_position=25.0, base_valve_position=50.0
        )
        for _ in range(round(seconds / DT)):
            a, b = on.step(x, q.setpoint, DT), off.step(x, q.setpoint, DT)
            if a.co2_per_naoh != 0.5 * CO2:
                assert a.co2_per_naoh == pytest.approx(CO2, rel=0.02)
                assert a.base_share == pytest.approx(b.base_share, abs=tol)  # bumpless
                assert on.co2_per_naoh == a.co2_per_naoh and math.isnan(b.co2_per_naoh)  # off: nothing recorded
                return
            assert a.base_share == b.base_share
            k += 1
    pytest.fail(f"no estimate in {k} scans")


@pytest.mark.parametrize("bad", [{"low": 1.5}, {"high": 0.5}, {"window_s": 0.0}])
def test_config_errors_name_the_key(bad: dict[str, float]) -> None:
    data = load_config(EMULATOR_TOML).model_dump(mode="json")
    data["strategy"]["buffer_estimation"].update(bad)
    with pytest.raises(ConfigError) as err:
        parse_config(data, "t")
    assert "strategy.buffer_estimation" in str(err.value)
