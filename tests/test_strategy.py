"""Strategy and controller: characterizer and feedforward against the emulator's models, holding, anti-windup,
bumpless return from FAILSAFE, bit-for-bit determinism, and output limits for any input."""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from phplc.config import Config, load_config, merge_patch, parse_config
from phplc.control.feedforward import Feedforward, kohlrausch_concentration
from phplc.control.outer import HybridParams, ShareLoop
from phplc.control.safety import Mode, OperatorRequest
from phplc.control.strategy import ProcessInputs, Strategy, StrategyOutput
from phplc.control.titration import excess_base, titration_slope
from phplc.engine.controller import Controller, ControllerInputs, ControllerOutputs
from phplc.strategy_config import FeedforwardConfig, HybridConfig
from plant_emulator.chemistry import chemistry
from plant_emulator.plants.instruments import (
    LIMITING_MOLAR_CONDUCTIVITY,
    Electrolyte,
    concentration_from_conductivity,
    conductivity_mscm,
    default_kohlrausch_k,
)
from plant_emulator.plants.params import AcidConductivityMeterParams, BaseConductivityMeterParams, PlantParams
from plant_emulator.plants.plant import Plant

from .conftest import PILOT_IDEAL_TOML, ROOT

BASE = load_config(PILOT_IDEAL_TOML).model_dump(mode="json")  # the paper's controller as published
KINDS = ("hybrid", "fuzzy", "pid")
NAN = math.nan
DT = 0.1
FF_CELLS = FeedforwardConfig().to_params()
METER_K: dict[Electrolyte, float] = {
    "h2so4": AcidConductivityMeterParams().kohlrausch_k,
    "naoh": BaseConductivityMeterParams().kohlrausch_k,
}


def config(**sections: Any) -> Config:
    """config/pilot-ideal.toml (the paper's controller) with ``sections`` merged in; a 201-point fuzzy table (the
    properties tested here do not depend on the table's resolution, and the default 2001 points cost ~0.4 s)."""
    data = copy.deepcopy(BASE)
    data["fuzzy"]["table_points"] = 201
    merge_patch(data, sections)
    return parse_config(data, "test")


_BUILT: dict[str, Controller] = {}


def controller(kind: str = "hybrid") -> Controller:
    """A fresh controller (feedforward enabled): built once per kind, handed out as deep copies."""
    if kind not in _BUILT:
        _BUILT[kind] = Controller(config(strategy={"kind": kind, "feedforward": {"enabled": True}}))
    return copy.deepcopy(_BUILT[kind])


def strategy(kind: str = "hybrid") -> Strategy:
    """A fresh strategy; without conductivity readings its feedforward stays out of the way."""
    return controller(kind).strategy


def kappa(c: float, electrolyte: Electrolyte) -> float:
    """What the emulator's conductivity meter reads for a feed of ``c`` mol/L (noise-free)."""
    return conductivity_mscm(c, electrolyte, kohlrausch_k=METER_K[electrolyte])


# --- the characterizer against the emulator's chemistry --------------------------------------------------------


@pytest.mark.parametrize(("c1", "c2"), [(0.052, 0.052), (0.03, 0.07), (0.1, 0.04)])
def test_characterizer_error_is_exactly_the_sulfate_buffering(c1: float, c2: float) -> None:
    """excess_base(pH) vs the true excess base β − 2α of a feed mix, pH from the emulator's chemistry.

    The strong acid–base characterizer misses only what sulfate buffers (HSO4⁻ and a trace of H2SO4), so its
    error is [HSO4⁻] + 2[H2SO4]; above pH 9 that is negligible, below pH 6 it is not (see the docstring).
    """
    k1, k2 = chemistry.K1_DEFAULT, chemistry.K2_DEFAULT
    checked_alkaline = checked_acid = 0
    for s in np.linspace(0.05, 0.95, 181):
        alpha, beta = (1.0 - s) * c1, s * c2
        ph = chemistry.ph(alpha, beta)
        x_true = beta - 2.0 * alpha
        h = 10.0**-ph
        d = h * h + k1 * h + k1 * k2
        buffered = alpha * (k1 * h + 2.0 * h * h) / d  # [HSO4⁻] + 2[H2SO4]
        err = excess_base(ph) - x_true
        assert err == pytest.approx(buffered, rel=1e-6, abs=1e-9 * abs(x_true) + 1e-17)
        if ph >= 9.0:
            checked_alkaline += 1
            assert abs(err) <= 2e-4 * abs(x_true)
        if ph <= 6.0:
            checked_acid += 1
            assert 0.0 < err <= alpha / (k2 + h) * h * 1.001  # never more than the sulfate can buffer
    assert checked_alkaline > 20 and checked_acid > 20


def test_titration_slope_is_the_derivative_of_the_characterizer() -> None:
    e = 0.156
    for ph in np.linspace(1.0, 13.0, 49):
        h = 1e-5
        numeric = (excess_base(ph + h) - excess_base(ph - h)) / (2 * h) / e
        assert titration_slope(ph, e) == pytest.approx(numeric, rel=1e-6)
    assert titration_slope(7.0, e) == pytest.approx(math.log(10.0) * 2e-7 / e, rel=1e-12)
    assert excess_base(7.0) == 0.0 and excess_base(3.0) == pytest.approx(-1e-3 + 1e-11, rel=1e-12)


@pytest.mark.parametrize(("c1", "c2"), [(0.052, 0.052), (0.03, 0.07), (0.1, 0.04)])
def test_characterizer_given_the_sulfate_is_exact(c1: float, c2: float) -> None:
    """With the tank's sulfate α, excess_base(pH, α) is β − 2α itself, from pH 1.5 to 12.5."""
    for s in np.linspace(0.05, 0.95, 181):
        alpha, beta = (1.0 - s) * c1, s * c2
        ph = chemistry.ph(alpha, beta)
        x_true = beta - 2.0 * alpha
        assert excess_base(ph, alpha) == pytest.approx(x_true, rel=1e-9, abs=1e-15)


def test_titration_slope_with_sulfate_is_the_derivative_of_the_characterizer() -> None:
    e, alpha = 0.156, 0.0173
    for ph in np.linspace(1.0, 13.0, 49):
        h = 1e-6
        numeric = (excess_base(ph + h, alpha) - excess_base(ph - h, alpha)) / (2 * h) / e
        assert titration_slope(ph, e, alpha) == pytest.approx(numeric, rel=1e-6)


# --- conductivity feedforward -----------------------------------------------------------------------------------


@pytest.mark.parametrize(("electrolyte", "cell"), [("h2so4", FF_CELLS.acid_cell), ("naoh", FF_CELLS.base_cell)])
def test_kohlrausch_inverts_the_emulators_conductivity(electrolyte: Electrolyte, cell: Any) -> None:
    # The default cells are the emulator's model: same Λ0, and the meters' K (the Onsager slope rounded to 0.1).
    assert cell.lambda0 == LIMITING_MOLAR_CONDUCTIVITY[electrolyte]
    assert cell.kohlrausch_k == METER_K[electrolyte] == round(default_kohlrausch_k(electrolyte), 1)
    for c in np.geomspace(0.001, 0.2, 80):
        k = kappa(float(c), electrolyte)
        got = kohlrausch_concentration(cell, k)
        assert got == pytest.approx(c, rel=1e-9)
        reference = concentration_from_conductivity(k, electrolyte, kohlrausch_k=cell.kohlrausch_k)
        assert got == pytest.approx(reference, rel=1e-12)
    # instruments.conductivity_mscm's own default K is the unrounded slope: inverting it with the config's
    # rounded cell is off by the rounding, ~1e-4 (the plant's meters use the rounded values, as above).
    k = conductivity_mscm(0.1, electrolyte)
    assert kohlrausch_concentration(cell, k) == pytest.approx(0.1, rel=2e-4)


@pytest.mark.parametrize("cell", [FF_CELLS.acid_cell, FF_CELLS.base_cell])
def test_kohlrausch_unusable_readings(cell: Any) -> None:
    assert kohlrausch_concentration(cell, 0.0) == 0.0  # water
    for bad in (NAN, math.inf, -math.inf, -1e-3):
        assert math.isnan(kohlrausch_concentration(cell, bad))
    s_peak = 2.0 * cell.lambda0 / (3.0 * cell.kohlrausch_k)
    peak = s_peak * s_peak * (cell.lambda0 - cell.kohlrausch_k * s_peak)
    for k in np.linspace(1.001 * peak, 20.0 * peak, 40):  # beyond the model's maximum: no concentration fits
        assert math.isnan(kohlrausch_concentration(cell, float(k)))
    tiny = kohlrausch_concentration(cell, 1e-40)
    assert tiny == pytest.approx(1e-40 / cell.lambda0, rel=1e-12)


@pytest.mark.parametrize(("c1", "c2"), [(0.052, 0.052), (0.03, 0.07), (0.1, 0.02), (0.001, 0.2)])
def test_feedforward_share_is_stoichiometric(c1: float, c2: float) -> None:
    ff = Feedforward(FeedforwardConfig(enabled=True).to_params())
    e1, e2, share = ff.step(kappa(c1, "h2so4"), kappa(c2, "naoh"), DT)
    assert e1 == pytest.approx(c1, rel=1e-9) and e2 == pytest.approx(c2, rel=1e-9)
    assert share == pytest.approx(2 * c1 / (2 * c1 + c2), rel=1e-9)
    # At that share the mix is at equivalence, β = 2α, in the emulator's chemistry.
    alpha, beta = (1 - share) * c1, share * c2
    assert beta == pytest.approx(2 * alpha, rel=1e-8)
    assert chemistry.ph(alpha, beta) == pytest.approx(chemistry.equivalence_ph(alpha), abs=0.05)


def test_feedforward_filters_and_holds_through_bad_readings() -> None:
    cfg = FeedforwardConfig(enabled=True, filter_s=5.0).to_params()
    ff = Feedforward(cfg)
    ff.step(kappa(0.05, "h2so4"), kappa(0.05, "naoh"), DT)
    c1, c2, share = ff.step(kappa(0.06, "h2so4"), kappa(0.05, "naoh"), DT)
    k = 1.0 - math.exp(-DT / 5.0)
    assert c1 == pytest.approx(0.05 + k * 0.01, rel=1e-9) and c2 == pytest.approx(0.05, rel=1e-9)
    assert share == pytest.approx(2 * c1 / (2 * c1 + c2), rel=1e-12)
    held = ff.step(NAN, -1.0, DT)
    assert held == (c1, c2, share)
    empty = Feedforward(cfg)
    assert all(math.isnan(v) for v in empty.step(NAN, kappa(0.05, "naoh"), DT)[::2])  # acid unknown: no share
    assert empty.step(0.0, kappa(0.05, "naoh"), DT)[2] == 0.0  # an acid tank of water needs no base


def test_feedforward_batch_gate_keeps_noise_out_and_lets_a_new_batch_in() -> None:
    """With ``step_threshold``: a noisy cell moves the held estimate far less than the filtered one, and a new
    batch (+5 %) is taken within the filter's time, not the slow one's."""
    rng = np.random.default_rng(7)
    gated = Feedforward(FeedforwardConfig(enabled=True, filter_s=1.0, step_threshold=0.003).to_params())
    plain = Feedforward(FeedforwardConfig(enabled=True, filter_s=1.0).to_params())
    base = kappa(0.052, "naoh")
    moves = {id(gated): 0.0, id(plain): 0.0}
    last: dict[int, float] = {}
    for _ in range(3000):
        acid = kappa(0.052, "h2so4") + rng.normal(0.0, 0.05)  # the emulator's cell noise, mS/cm
        for ff in (gated, plain):
            share = ff.step(acid, base, DT)[2]
            moves[id(ff)] += abs(share - last.get(id(ff), share))
            last[id(ff)] = share
    assert moves[id(gated)] < 0.1 * moves[id(plain)]
    steps = [gated.step(kappa(0.052 * 1.05, "h2so4"), base, DT)[0] for _ in range(50)]  # a 5 % stronger batch
    assert steps[-1] == pytest.approx(0.052 * 1.05, rel=0.01)  # taken within 5 s (settle_s alone: 20 s)


@pytest.mark.parametrize("plant", ["pilot", "acetic", "phosphate", "unbuffered"])
def test_feedforward_with_a_reference_follows_another_batchs_curve(plant: str) -> None:
    """With a reference (a lab curve's share at the setpoint, the cells' estimates then), a feed 20 % stronger or
    weaker moves the share to where that batch's own lab curve puts pH 7, on every chemistry of the commissioned set
    (the base/acid ratio scales with the acid's strength); H2SO4's stoichiometry does so only on the pilot."""
    from phplc.tools.commission import read_lab_curve

    cfg = load_config(ROOT / "config" / "emulator.toml")

    def share_at_7(path: Path) -> float:
        return read_lab_curve(path, 100.0, cfg).curve.share_at(7.0)

    s_ref = share_at_7(ROOT / "docs" / "plants" / f"lab-titration-{plant}.csv")
    # what the cells' H2SO4/NaOH calibration reads (any proportional reading will do): the pilot's feeds, or less
    c1, c2 = (0.052, 0.052) if plant == "pilot" else (0.01, 0.1)
    ffc = FeedforwardConfig(
        enabled=True, filter_s=0.01, reference_share=s_ref, reference_acid_mol_l=c1, reference_base_mol_l=c2
    )
    for batch, factor in (("stronger", 1.2), ("weaker", 0.8)):
        ff = Feedforward(ffc.to_params())
        for _ in range(20):
            _, _, share = ff.step(kappa(c1 * factor, "h2so4"), kappa(c2, "naoh"), DT)
        truth = share_at_7(ROOT / "config" / "commissioned" / "lab" / f"{plant}-batch-{batch}.csv")
        assert share == pytest.approx(truth, abs=1e-4)
        formula = 2 * c1 * factor / (2 * c1 * factor + c2) - 2 * c1 / (2 * c1 + c2)  # the stoichiometry's move
        off = abs(formula - (truth - s_ref)) / abs(truth - s_ref)
        assert off < 0.05 if plant == "pilot" else off > 0.2
    at_ref = Feedforward(ffc.to_params()).step(kappa(c1, "h2so4"), kappa(c2, "naoh"), DT)[2]
    assert at_ref == pytest.approx(s_ref, rel=1e-9)


def test_a_feedforward_reference_needs_all_three_keys() -> None:
    with pytest.raises(ValueError, match="reference_share, reference_acid_mol_l and reference_base_mol_l go together"):
        FeedforwardConfig(enabled=True, reference_share=0.5, reference_acid_mol_l=0.01)


def test_strategy_uses_the_feedforward_share_and_concentrations() -> None:
    s = strategy("hybrid")
    h = s.hybrid
    c1, c2 = 0.04, 0.06
    out = s.step(ProcessInputs(7.0, 0.25, 0.5, kappa(c1, "h2so4"), kappa(c2, "naoh")), 7.0, DT)
    assert out.feedforward_share == pytest.approx(2 * c1 / (2 * c1 + c2), rel=1e-9)
    assert out.acid_conc_est == pytest.approx(c1, rel=1e-9) and out.base_conc_est == pytest.approx(c2, rel=1e-9)
    # At the setpoint the share is the one whose mix of these feeds is at pH 7 (the characterizer knows sulfate's
    # buffering: the stoichiometric share gives pH 7.19 here).
    assert out.base_share == pytest.approx(out.feedforward_share, abs=2e-6)
    assert chemistry.ph((1 - out.base_share) * c1, out.base_share * c2) == pytest.approx(7.0, abs=0.005)
    assert chemistry.ph((1 - out.feedforward_share) * c1, out.feedforward_share * c2) > 7.15
    assert out.base_flow_sp == pytest.approx(out.base_share * h.total_flow, rel=1e-12)
    rich = s.step(ProcessInputs(7.0, 0.25, 0.5, kappa(0.2, "h2so4"), kappa(0.001, "naoh")), 7.0, 1e3)
    assert rich.feedforward_share == h.share_max  # clamped


# --- holding, anti-windup, bumpless transfer --------------------------------------------------------------------


def follow(s: Strategy, ph: float, n: int, setpoint: float = 7.0, **kw: float) -> list[StrategyOutput]:
    """n scans at ``ph`` with the flows meeting last scan's setpoints (so the trim is free to integrate)."""
    outs = []
    f = s.hybrid.total_flow
    for _ in range(n):
        share = s._share
        outs.append(s.step(ProcessInputs(ph, (1 - share) * f, share * f, **kw), setpoint, DT))
    return outs


@pytest.mark.parametrize("kind", KINDS)
def test_nan_ph_holds_the_share(kind: str) -> None:
    s = strategy(kind)
    before = follow(s, 6.6, 30)[-1]
    f = s.hybrid.total_flow
    held = [s.step(ProcessInputs(NAN, (1 - before.base_share) * f, before.base_share * f), 7.0, DT) for _ in range(20)]
    for h in held:
        assert h.holding and h.base_share == before.base_share and math.isnan(h.fuzzy_output) and h.ph_pid is None
        if kind == "fuzzy":
            assert (h.acid_valve, h.base_valve) == (before.acid_valve, before.base_valve)
        else:
            assert h.base_flow_sp == before.base_flow_sp and h.acid_flow_sp == before.acid_flow_sp
    resumed = follow(s, 6.6, 1)[0]
    assert not resumed.holding
    assert resumed.base_share == pytest.approx(before.base_share, abs=1e-4)  # continues, no jump


@pytest.mark.parametrize("kind", ["hybrid", "pid"])
def test_nan_flow_holds_that_valve_only(kind: str) -> None:
    s = strategy(kind)
    before = follow(s, 7.0, 20)[-1]
    outs = [s.step(ProcessInputs(7.0, NAN, 0.5 - 0.001 * i), 7.0, DT) for i in range(10)]
    for o in outs:
        assert o.holding and o.acid_pid is None and o.acid_valve == before.acid_valve
        assert o.base_pid is not None
    assert len({o.base_valve for o in outs}) == len(outs)  # the base loop keeps acting
    outs = [s.step(ProcessInputs(7.0, 0.25, NAN), 7.0, DT) for _ in range(5)]
    assert all(o.base_valve == outs[0].base_valve and o.acid_pid is not None for o in outs)


@pytest.mark.parametrize("excursion", [12.7, 1.5, 14.0, 0.0])
def test_trim_is_not_dragged_along_by_a_saturated_proportional_path(excursion: float) -> None:
    """A visit far from the setpoint saturates the share through the P path; back at the setpoint the share
    must be where it was, not held at the opposite limit by a trim the clamp pushed to cancel P."""
    s = strategy("hybrid")
    at_sp = follow(s, 7.0, 10)[-1]
    far = follow(s, excursion, 200)
    limit = s.hybrid.share_min if excursion > 7 else s.hybrid.share_max
    assert all(o.base_share == limit for o in far)
    back = follow(s, 7.0, 3)
    assert back[0].base_share == pytest.approx(at_sp.base_share, abs=1e-9)


def test_trim_stops_integrating_at_the_share_limit() -> None:
    h = HybridConfig(trim_rate=1e4).to_params()  # fast enough to reach the limit within a few hundred scans
    loop = ShareLoop(h)
    base, e = h.initial_base_share, h.excess_per_share
    shares = [loop.step(100.0, 6.5, 7.0, base, e, DT, hold=False) for _ in range(500)]
    at_max = [x for x in shares if x == pytest.approx(h.share_max, abs=1e-12)]
    assert shares == sorted(shares) and max(shares) <= h.share_max and len(at_max) > 100
    p = (h.proportional_gain * (excess_base(7.0) - excess_base(6.5)) + excess_base(7.0)) / e
    assert loop.trim == pytest.approx(h.share_max - base - p, rel=1e-12)  # stopped where the share saturated
    assert loop.step(0.0, 7.0, 7.0, base, e, DT, hold=False) <= h.share_max
    # Integrating back down starts at once: no wound-up excess to remove first.
    down = [loop.step(-100.0, 7.5, 7.0, base, e, DT, hold=False) for _ in range(3)]
    assert down == sorted(down, reverse=True) and down[-1] < down[0]
    held = loop.trim
    assert loop.step(100.0, 6.5, 7.0, base, e, DT, hold=True) < h.share_max and loop.trim == held


def test_the_trim_is_fast_only_on_a_departure_beyond_trim_fast_error() -> None:
    """A load change — the pH leaving trim_fast_error after it had settled inside for trim_arm_s — is integrated at
    trim_fast_rate; near the setpoint (the noise) and on the approach after a setpoint change, at trim_rate."""
    slow, fast = HybridConfig().to_params(), HybridConfig(trim_fast_rate=0.7, trim_fast_error=0.2).to_params()
    base = slow.initial_base_share

    def moved(h: HybridParams, phs: list[float], u: float, setpoint: float = 7.0) -> float:
        loop = ShareLoop(h)
        loop._armed, loop._setpoint = True, setpoint
        for ph in phs[:-1]:
            loop.step(0.0, ph, setpoint, base, h.excess_per_share, DT, hold=False)
        before = loop.trim
        loop.step(u, phs[-1], setpoint, base, h.excess_per_share, DT, hold=False)
        return loop.trim - before

    settled = [7.0] * (round(slow.trim_arm_s / DT) + 1)
    for ph, u in ((6.5, 60.0), (7.4, -30.0)):  # settled at 7, then beyond 0.2: 14× the slow rate
        assert moved(fast, [*settled, ph], u) == pytest.approx(14.0 * moved(slow, [*settled, ph], u), rel=1e-12)
        assert moved(fast, [*settled[:-10], ph], u) == moved(slow, [ph], u)  # not settled for long enough: slow
    assert moved(fast, [*settled, 6.9], 10.0) == moved(slow, [*settled, 6.9], 10.0) != 0.0  # inside: slow


@pytest.mark.parametrize("kind", KINDS)
def test_no_windup_while_the_operator_has_the_valves(kind: str) -> None:
    c = controller(kind)
    f = c.cfg.strategy.hybrid.total_flow
    share = c.strategy._share

    def scan(k: int, op: OperatorRequest | None = None) -> ControllerOutputs:
        x = ControllerInputs(t=k * DT, dt=DT, ph=6.5, acid_flow=(1 - share) * f, base_flow=share * f, operator=op)
        return c.step(x)

    for k in range(50):
        share = scan(k).strategy.base_share
    entered = scan(50, OperatorRequest(mode=Mode.MANUAL, manual_acid_valve=30.0, manual_base_valve=60.0))
    outs = [scan(k) for k in range(51, 3051)]
    assert all(o.safety.mode is Mode.MANUAL and (o.acid_valve, o.base_valve) == (30.0, 60.0) for o in outs)
    assert all(o.strategy.base_share == entered.strategy.base_share for o in outs)  # not integrated
    if kind != "fuzzy":  # the flow PIDs follow the manual valves, ready for a bumpless return
        assert (outs[-1].strategy.acid_valve, outs[-1].strategy.base_valve) == (30.0, 60.0)
    auto = scan(3051, OperatorRequest(mode=Mode.AUTO))
    assert auto.safety.mode is Mode.AUTO
    if kind != "fuzzy":
        assert (auto.acid_valve, auto.base_valve) == (30.0, 60.0)
    assert auto.strategy.base_share == pytest.approx(entered.strategy.base_share, abs=1e-3)


def _plant_inputs(p: Plant, k: int, bad: bool) -> ControllerInputs:
    s = p.snapshot()
    return ControllerInputs(
        t=k * DT,
        dt=DT,
        ph=NAN if bad else s.ph,
        acid_flow=NAN if bad else s.acid_flow_lpm,
        base_flow=NAN if bad else s.base_flow_lpm,
        acid_valve_position=NAN if bad else s.acid_valve_position_pct,
        base_valve_position=NAN if bad else s.base_valve_position_pct,
        comm_ok=not bad,
    )


@pytest.mark.parametrize("kind", ["hybrid", "pid"])
def test_bumpless_return_from_failsafe(kind: str) -> None:
    """Closed loop on the emulator's plant: 30 scans of lost communication, FAILSAFE, recovery."""
    cfg = config(strategy={"kind": kind}, safety={"safe_acid_valve": 10.0, "safe_base_valve": 20.0})
    c = Controller(cfg)
    p = Plant(PlantParams.default(), seed=5)
    outs: list[ControllerOutputs] = []
    for k in range(400):
        y = c.step(_plant_inputs(p, k, bad=300 <= k < 330))
        outs.append(y)
        p.command_valve("acid", y.acid_valve)
        p.command_valve("base", y.base_valve)
        p.step(DT)
    modes = [o.safety.mode for o in outs]
    assert modes[:304] == [Mode.AUTO] * 304 and modes[304] is Mode.FAILSAFE  # the 5th bad scan
    first_auto = modes.index(Mode.AUTO, 304)
    assert first_auto == 339  # 10 good scans after the outage
    assert all((o.acid_valve, o.base_valve) == (10.0, 20.0) for o in outs[304:first_auto])
    assert all(o.safety.overridden for o in outs[304:first_auto])  # the strategy kept being told
    first = outs[first_auto]
    assert (first.acid_valve, first.base_valve) == (10.0, 20.0)  # exactly, not the strategy's own idea
    assert not first.safety.overridden
    # Then the PIDs move the valves from there, as fast as they move them in normal operation (the paper's
    # Kd = 44.5 s makes that up to ~10 %/scan on flow noise), not in one jump back to where they were.
    normal = max(abs(b.base_valve - a.base_valve) for a, b in itertools.pairwise(outs[100:300]))
    after = [abs(b.base_valve - a.base_valve) for a, b in itertools.pairwise(outs[339:371])]
    assert max(after) <= max(normal, 15.0)


# --- determinism ------------------------------------------------------------------------------------------------


def bits(y: ControllerOutputs | StrategyOutput) -> tuple[Any, ...]:
    """Every field of the outputs, nested ones too, floats as their 8 bytes (NaN == NaN, 0.0 != -0.0)."""

    def conv(v: Any) -> Any:
        if isinstance(v, float):
            return struct.pack("<d", v)
        if isinstance(v, tuple):
            return tuple(conv(u) for u in v)
        return v

    return tuple(conv(v) for v in dataclasses.astuple(y))


def random_inputs(rng: np.random.Generator, k: int) -> ControllerInputs:
    def maybe_nan(v: float, p: float = 0.05) -> float:
        return NAN if rng.random() < p else v

    outage = 150 <= k < 160 or 300 <= k < 303  # one outage long enough for FAILSAFE, one too short
    op = None
    r = rng.random()
    if r < 0.01:
        op = OperatorRequest(mode=Mode.MANUAL, manual_acid_valve=float(rng.uniform(-10, 110)))
    elif r < 0.02:
        op = OperatorRequest(mode=Mode.AUTO)
    elif r < 0.03:
        op = OperatorRequest(manual_base_valve=float(rng.uniform(0, 100)))
    return ControllerInputs(
        t=k * DT,
        dt=DT,
        ph=NAN if outage else maybe_nan(float(7.0 + 2.0 * rng.standard_normal())),
        acid_flow=NAN if outage else maybe_nan(float(rng.uniform(-0.05, 1.1))),
        base_flow=NAN if outage else maybe_nan(float(rng.uniform(-0.05, 1.1))),
        acid_conductivity=maybe_nan(float(kappa(0.052, "h2so4") + rng.normal(0, 0.5))),
        base_conductivity=maybe_nan(float(kappa(0.052, "naoh") + rng.normal(0, 0.5))),
        acid_valve_position=maybe_nan(float(rng.uniform(0, 100))),
        base_valve_position=maybe_nan(float(rng.uniform(0, 100))),
        comm_ok=not outage,
        setpoint_override=float(rng.uniform(4, 10)) if rng.random() < 0.01 else None,
        operator=op,
    )


@pytest.mark.parametrize("kind", KINDS)
def test_two_controllers_fed_the_same_inputs_agree_bit_for_bit(kind: str) -> None:
    a, b = Controller(config(strategy={"kind": kind, "feedforward": {"enabled": True}})), controller(kind)
    rng = np.random.default_rng(20240611)
    modes = set()
    holding = 0
    for k in range(400):
        x = random_inputs(rng, k)
        ya, yb = a.step(x), b.step(x)
        assert bits(ya) == bits(yb), k
        modes.add(ya.safety.mode)
        holding += ya.strategy.holding
    assert modes == {Mode.AUTO, Mode.MANUAL, Mode.FAILSAFE} and holding > 20  # the sequence exercised it all


# --- any input: outputs finite and within limits ----------------------------------------------------------------

f32 = st.floats(width=32)  # everything a float32 or scaled integer register can decode to, NaN and ±inf included
process = st.builds(ProcessInputs, f32 | st.floats(0, 14), f32 | st.floats(-0.05, 1.1), f32 | st.floats(0, 1), f32, f32)


def check_strategy_output(s: Strategy, o: StrategyOutput) -> None:
    h = s.hybrid
    for v in (o.acid_valve, o.base_valve):
        assert math.isfinite(v) and 0.0 <= v <= 100.0
    lo, hi = s.outer.share_limits
    assert lo <= o.base_share <= hi
    if s.kind == "fuzzy":
        assert math.isnan(o.acid_flow_sp) and math.isnan(o.base_flow_sp)
    else:
        assert o.acid_flow_sp == (1.0 - o.base_share) * h.total_flow and o.base_flow_sp == o.base_share * h.total_flow
    assert math.isnan(o.feedforward_share) or h.share_min <= o.feedforward_share <= h.share_max
    assert math.isnan(o.fuzzy_output) or -100.0 <= o.fuzzy_output <= 100.0
    for c in (o.acid_conc_est, o.base_conc_est):
        assert math.isnan(c) or (math.isfinite(c) and c >= 0.0)


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=40, deadline=None)
@given(
    seq=st.lists(
        st.tuples(process, st.none() | st.tuples(st.floats(0, 100), st.floats(0, 100))), min_size=1, max_size=40
    ),
    setpoint=st.floats(2.0, 12.0),
)
def test_strategy_outputs_within_limits_for_any_input(
    kind: str, seq: list[tuple[ProcessInputs, tuple[float, float] | None]], setpoint: float
) -> None:
    s = strategy(kind)
    for x, applied in seq:
        check_strategy_output(s, s.step(x, setpoint, DT, applied))


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=30, deadline=None)
@given(
    seq=st.lists(
        st.tuples(
            process,
            f32,
            f32,
            st.booleans(),
            st.none() | st.floats(-1e3, 1e3),
            st.none() | st.builds(OperatorRequest, st.sampled_from([None, Mode.AUTO, Mode.MANUAL]), f32, f32),
        ),
        min_size=1,
        max_size=40,
    )
)
def test_controller_outputs_within_limits_for_any_input(kind: str, seq: list[tuple[Any, ...]]) -> None:
    c = controller(kind)
    for k, (x, pos_a, pos_b, comm_ok, sp, op) in enumerate(seq):
        y = c.step(
            ControllerInputs(
                k * DT, DT, x.ph, x.acid_flow, x.base_flow, x.acid_conductivity, x.base_conductivity, pos_a, pos_b,
                comm_ok, sp, op,
            )
        )  # fmt: skip
        check_strategy_output(c.strategy, y.strategy)
        for v in (y.acid_valve, y.base_valve):
            assert math.isfinite(v) and 0.0 <= v <= 100.0
        assert math.isfinite(y.setpoint.value) and c.cfg.setpoint.min <= y.setpoint.value <= c.cfg.setpoint.max


@pytest.mark.parametrize("kind", KINDS)
def test_a_garbled_but_finite_ph_acts_as_the_end_of_the_scale(kind: str) -> None:
    """A float32 register read with the wrong word order, say, on a tag without valid limits: no overflow."""
    s = strategy(kind)
    for ph in (3.4e38, -3.4e38, 1e300, -1e308, 1e308, 400.0, -400.0):
        check_strategy_output(s, s.step(ProcessInputs(ph, 0.25, 0.5), 7.0, DT))
    high, at_14 = strategy(kind), strategy(kind)
    for _ in range(50):
        a, b = follow(high, 1e30, 1)[0], follow(at_14, 14.0, 1)[0]
        assert bits(a) == bits(b)
    assert a.base_share < s.hybrid.initial_base_share
