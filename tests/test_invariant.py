"""The ``model`` strategy's observer and law (phplc/control/invariant.py), against exact mixing and a simulated tank.

The simulated tank below is the same reaction-invariant chemistry (sulfate and carbonate) mixed exactly, with an
electrode lag: enough to show the observer's properties without the emulator's valves and meters, which the
closed-loop tests and ``make control-study`` add.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from phplc.control.invariant import InvariantObserver, ph_at_excess
from phplc.control.titration import excess_base
from phplc.strategy_config import ModelConfig

K1, K2 = 1e3, 0.012
C1, C2, CO2 = 0.052, 0.052, 0.019  # H2SO4, NaOH, CO2 per NaOH: the pilot's feeds
PARAMS = ModelConfig().to_params()  # the pilot: 2.5 L, flows in L/min
TOTAL = 0.75  # L/min


def feeds(c1: float = C1, c2: float = C2, co2: float = CO2) -> tuple[float, float, float]:
    return (c1, c2, co2)


@settings(max_examples=300, deadline=None)
@given(
    st.floats(0.5, 13.5),
    st.floats(0.0, 0.05),
    st.floats(0.0, 0.005),
    st.floats(0.0, 14.0),
)
def test_ph_at_excess_inverts_the_characterizer(ph: float, sulfate: float, carbonate: float, guess: float) -> None:
    x = excess_base(ph, sulfate, K1, K2, carbonate)
    got = ph_at_excess(x, sulfate, carbonate, K1, K2, guess)
    assert excess_base(got, sulfate, K1, K2, carbonate) == pytest.approx(x, rel=1e-9, abs=1e-13)
    assert got == pytest.approx(ph, abs=1e-6)


def test_prediction_is_the_exact_mixing_of_a_stirred_tank() -> None:
    """Acid alone into the tank for 100 s: every invariant relaxes to the feed's with time constant V/F."""
    obs = InvariantObserver(PARAMS, K1, K2)
    share = 2 * C1 / (2 * C1 + C2)
    alpha0, carb0 = (1 - share) * C1, share * C2 * CO2
    obs.start(7.0, alpha0, carb0)
    x0 = obs.x
    for _ in range(1000):
        obs.predict((0.3, 0.0), feeds(), 0.1)
    k = math.exp(-0.3 / 60.0 * 100.0 / PARAMS.tank_volume)
    assert obs.x == pytest.approx(-2 * C1 + (x0 + 2 * C1) * k, rel=1e-12)
    assert obs.alpha == pytest.approx(C1 + (alpha0 - C1) * k, rel=1e-12)
    assert obs.carbonate == pytest.approx(carb0 * k, rel=1e-12)
    assert obs.model_ph == pytest.approx(ph_at_excess(obs.x, obs.alpha, obs.carbonate, K1, K2), abs=1e-9)


def test_a_bad_flow_reading_holds_the_mixing() -> None:
    obs = InvariantObserver(PARAMS, K1, K2)
    obs.start(7.0, 0.017, 6.6e-4)
    before = (obs.x, obs.alpha, obs.carbonate)
    obs.predict((math.nan, 0.5), feeds(), 0.1)
    assert (obs.x, obs.alpha, obs.carbonate) == before


class Tank:
    """The true tank: invariants mixed exactly, pH from them, a first-order electrode; the flows are delivered as
    commanded (no valves)."""

    def __init__(self, ph: float, c1: float, c2: float, co2: float) -> None:
        self.c1, self.c2, self.co2 = c1, c2, co2
        s = 2 * c1 / (2 * c1 + c2)
        self.alpha, self.carb = (1 - s) * c1, s * c2 * co2
        self.x = excess_base(ph, self.alpha, K1, K2, self.carb)
        self.ph = self.reading = ph

    def step(self, share: float, dt: float) -> tuple[float, float]:
        f1, f2 = (1 - share) * TOTAL, share * TOTAL
        k = math.exp(-TOTAL / 60.0 * dt / PARAMS.tank_volume)
        x_in, a_in, c_in = (
            (f2 * self.c2 - 2 * f1 * self.c1) / TOTAL,
            f1 * self.c1 / TOTAL,
            f2 * self.c2 * self.co2 / TOTAL,
        )
        self.x = x_in + (self.x - x_in) * k
        self.alpha = a_in + (self.alpha - a_in) * k
        self.carb = c_in + (self.carb - c_in) * k
        self.ph = ph_at_excess(self.x, self.alpha, self.carb, K1, K2, self.ph)
        self.reading = self.ph + (self.reading - self.ph) * math.exp(-dt / PARAMS.electrode_tau_s)
        return f1, f2


def started(tank: Tank, believed: tuple[float, float, float]) -> InvariantObserver:
    obs = InvariantObserver(PARAMS, K1, K2)
    s = 2 * believed[0] / (2 * believed[0] + believed[1])
    obs.start(tank.reading, (1 - s) * believed[0], s * believed[1] * believed[2])
    return obs


def closed_loop(
    tank: Tank, obs: InvariantObserver, setpoint: float, seconds: float, believed: tuple[float, float, float]
) -> list[float]:
    share, readings = obs.share_for(setpoint, TOTAL, believed), []
    for _ in range(round(seconds / 0.1)):
        flows = tank.step(share, 0.1)
        obs.predict(flows, believed, 0.1)
        obs.correct(tank.reading, 0.1)
        share = min(max(obs.share_for(setpoint, TOTAL, believed), 0.05), 0.95)
        readings.append(tank.reading)
    return readings


@pytest.mark.parametrize(
    "believed",
    [feeds(), feeds(c1=C1 * 1.02, c2=C2 * 0.98), feeds(co2=CO2 * 0.5), feeds(co2=CO2 * 1.5)],
    ids=["exact", "feeds ±2 %", "carbonate −50 %", "carbonate +50 %"],
)
def test_a_wrong_belief_costs_dynamics_never_offset(believed: tuple[float, float, float]) -> None:
    """From pH 7 to 9 and back with the feeds and the buffer believed wrong: the disturbance estimate takes up the
    difference, so the pH ends at each setpoint. Slowly at 9, where the curve is flat in excess base and an
    innovation in pH says little about it (0.03 off after 900 s with the feeds 2 % off); fast at 7."""
    tank = Tank(7.0, C1, C2, CO2)
    obs = started(tank, believed)
    up = closed_loop(tank, obs, 9.0, 1800.0, believed)
    assert abs(up[-1] - 9.0) < 0.01
    down = closed_loop(tank, obs, 7.0, 900.0, believed)
    assert max(abs(r - 7.0) for r in down[-6000:]) < 0.02  # from 300 s after the step on


def test_no_windup_while_the_share_reaches_no_valve() -> None:
    """The observer follows the delivered flows, not its own output: 300 s of valves held elsewhere (as a safety
    override would) leave the disturbance estimate where it was, and the law's first share is the model's."""
    tank = Tank(7.0, C1, C2, CO2)
    obs = InvariantObserver(PARAMS, K1, K2)
    obs.start(7.0, tank.alpha, tank.carb)
    for _ in range(3000):  # the valves held at a share far too high: the pH runs up
        flows = tank.step(0.8, 0.1)
        obs.predict(flows, feeds(), 0.1)
        obs.correct(tank.reading, 0.1)
    assert tank.reading > 10.5
    assert abs(obs.d) < 1e-7  # mol/L/s: nothing learned from the override (the model was right)
    assert obs.share_for(7.0, TOTAL, feeds()) < 0.05  # and the law asks for all the acid it can get
