"""The feed-tank conductivity of any recipe (chemistry.conductivity) and pilot plants on other acids and bases.

The ion model is checked three ways: its tables against the reagent table (the strong ions carry each reagent's
wa, each system's species its charges), its speciation against electroneutrality, and its readings against
tabulated conductivities (CRC) and against the shipped pilot's calibrated H2SO4/NaOH meters, which it
reproduces under the same assumption (fully dissociated H2SO4, pure NaOH) and departs from where the plant's
own chemistry says the calibrated law is wrong (HSO4⁻ association, the base feed's carbonate).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymodbus.client import ModbusTcpClient

from plant_emulator.chemistry import acidbase, conductivity, reagents
from plant_emulator.chemistry.conductivity import (
    IONS,
    STRONG_IONS,
    SYSTEM_SPECIES,
    ion_concentrations,
    recipe_conductivity_mscm,
)
from plant_emulator.devices.registers import RegisterMap, Table
from plant_emulator.plants.instruments import conductivity_mscm
from plant_emulator.plants.params import PlantParams, load_plant_params
from plant_emulator.plants.plant import Plant

from .conftest import ROOT, EmulatorFactory, wait_for_port_file

PILOT_TOML = ROOT / "config" / "plants" / "pilot.toml"
FEED_RANGE = np.geomspace(0.005, 0.2, 12)
"""Feed strengths the deviation is measured over: a tenth to four times the paper's 0.052 M."""
ACIDS = ("hcl", "hno3", "ch3cooh", "h3po4", "nh4cl")
BASES = ("naoh", "koh")


def test_strong_ions_carry_each_reagents_wa_and_species_their_charges() -> None:
    assert set(STRONG_IONS) == set(reagents.REAGENTS)
    for name, reagent in reagents.REAGENTS.items():
        anion_charge = -sum(IONS[ion].charge * n for ion, n in STRONG_IONS[name].items())
        assert anion_charge == reagent.wa, name
    assert set(SYSTEM_SPECIES) == set(acidbase.SYSTEMS)
    for name, system in acidbase.SYSTEMS.items():
        species = SYSTEM_SPECIES[name]
        assert len(species) == system.protons + 1
        for k, ion in enumerate(species):
            charge = system.charge - k
            assert (ion is None) == (charge == 0), (name, k)
            if ion is not None:
                assert IONS[ion].charge == charge, (name, ion)


@pytest.mark.parametrize(
    "recipe",
    [
        {"h2so4": 0.052},
        {"naoh": 0.052, "co2": 0.001},
        {"h3po4": 0.05},
        {"nh4cl": 0.05},
        {"ch3cooh": 0.02},
        {"koh": 0.01, "nahco3": 0.005},
        {"hcl": 0.001, "na2hpo4": 0.002},
    ],
)
def test_speciation_is_electroneutral(recipe: dict[str, float]) -> None:
    chem = reagents.chemistry_for([recipe], kw=1e-14)
    ions = ion_concentrations(recipe, chem)
    net = math.fsum(IONS[name].charge * c for name, c in ions.items())
    scale = math.fsum(abs(IONS[name].charge) * c for name, c in ions.items())
    assert abs(net) <= 1e-9 * scale


def test_ion_model_reads_tabulated_conductivities() -> None:
    """CRC Handbook molar conductivities at 25 °C: HCl 412.0 (0.01 M) and 399.1 (0.05 M) S·cm²/mol; acetic
    acid 16.37 at 0.00984 M (MacInnes & Shedlovsky 1932). The limiting law reads low as c grows."""
    strong = acidbase.AcidBase(())
    assert recipe_conductivity_mscm({"hcl": 0.01}, strong) / 0.01 == pytest.approx(412.0, rel=0.01)
    assert recipe_conductivity_mscm({"hcl": 0.05}, strong) / 0.05 == pytest.approx(399.1, rel=0.03)
    acetic = acidbase.AcidBase((acidbase.SYSTEMS["acetate"],))
    c = 0.009842
    assert recipe_conductivity_mscm({"ch3cooh": c}, acetic) / c == pytest.approx(16.37, rel=0.05)
    # Infinite dilution: the onsager=(0, 0) sum is Kohlrausch's Λ° = λ°(H⁺) + λ°(Cl⁻).
    assert conductivity.ion_conductivity_mscm({"H+": 1e-3, "Cl-": 1e-3}, onsager=(0.0, 0.0)) == pytest.approx(0.4259)


def _deviation(recipe_of: str, chem: acidbase.AcidBase, electrolyte: str, k: float, co2: float = 0.0) -> float:
    """The ion model's largest relative departure from the calibrated law over the feed range, signed."""
    out = []
    for c in FEED_RANGE.tolist():
        recipe = {recipe_of: c} | ({"co2": co2 * c} if co2 else {})
        calibrated = conductivity_mscm(c, electrolyte, kohlrausch_k=k)  # type: ignore[arg-type]
        out.append(recipe_conductivity_mscm(recipe, chem) / calibrated - 1.0)
    return max(out, key=abs)


def test_general_model_against_the_calibrated_pilot_meters_over_the_feed_range() -> None:
    """Same assumptions, same readings: fully dissociated H2SO4 and pure NaOH within 1 % (measured: 0.06 %,
    0.3 %, λ° rounding). With the pilot's own chemistry the readings move: K2 = 0.012 leaves most sulfate as
    HSO4⁻ at these strengths (−21 % at 5 mM to −46 % at 0.1 M; real sulfuric acid reads low against the
    calibrated law too), and the base feed's 1.9 % CO2 turns OH⁻ into CO3²⁻ (−2.2 % to −2.4 %)."""
    pilot = PlantParams.default()
    acid_k = pilot.acid_conductivity_meter.kohlrausch_k
    base_k = pilot.base_conductivity_meter.kohlrausch_k
    dissociated = acidbase.AcidBase((acidbase.WeakAcid("sulfate", (1e10, 1e10)),))
    assert abs(_deviation("h2so4", dissociated, "h2so4", acid_k)) < 0.001
    assert abs(_deviation("naoh", acidbase.AcidBase(()), "naoh", base_k)) < 0.005
    chem = pilot.acidbase()
    assert -0.47 < _deviation("h2so4", chem, "h2so4", acid_k) < -0.40
    co2 = pilot.base_line.impurities["co2"]
    assert -0.03 < _deviation("naoh", chem, "naoh", base_k, co2) < -0.02


def test_shipped_pilots_keep_their_calibrated_meters() -> None:
    for name in ("pilot", "pilot-ideal"):
        params = load_plant_params(PILOT_TOML.parent / f"{name}.toml")
        plant = Plant(params, seed=1)
        s = plant.snapshot()
        assert s.acid_conductivity_mscm == conductivity_mscm(
            0.052, "h2so4", kohlrausch_k=params.acid_conductivity_meter.kohlrausch_k
        )
        assert s.base_conductivity_mscm == conductivity_mscm(
            0.052, "naoh", kohlrausch_k=params.base_conductivity_meter.kohlrausch_k
        )


def plant_file(tmp_path: Path, acid: str, base: str) -> Path:
    """The pilot's file with other feeds, started settled at pH 7 (the pilot's pH 3 start is below what a weak
    acid's tank can reach)."""
    text = PILOT_TOML.read_text(encoding="utf-8")
    assert text.count('reagent = "h2so4"') == 1 and text.count('reagent = "naoh"') == 1
    text = text.replace('reagent = "h2so4"', f'reagent = "{acid}"').replace('reagent = "naoh"', f'reagent = "{base}"')
    text = text.replace("initial_ph = 3.0", "initial_ph = 7.0")
    text += "\n[operating_point]\nph = 7.0\ntotal_flow_lpm = 0.75\n"
    path = tmp_path / f"pilot-{acid}-{base}.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize("acid", ACIDS)
def test_a_pilot_on_any_recipe_loads_steps_and_reads_plausibly(tmp_path: Path, acid: str, base: str) -> None:
    params = load_plant_params(plant_file(tmp_path, acid, base)).resolved()
    plant = Plant(params, seed=3)
    chem = params.acidbase()
    for _ in range(300):
        plant.step(0.2)
    s = plant.snapshot()
    assert s.true_ph == pytest.approx(7.0, abs=0.5)
    true_acid = recipe_conductivity_mscm(params.acid_line.recipe(), chem)
    true_base = recipe_conductivity_mscm(params.base_line.recipe(), chem)
    # Plausible: a 0.052 M feed conducts between acetic acid's ~0.35 and HCl's ~20 mS/cm, KOH above NaOH.
    assert 0.2 < true_acid < 25.0 and 10.0 < true_base < 15.0
    for reading, true in ((s.acid_conductivity_mscm, true_acid), (s.base_conductivity_mscm, true_base)):
        assert math.isfinite(reading)
        assert reading == pytest.approx(true, abs=0.3)  # the meter noise is 0.05 mS/cm


@pytest.mark.parametrize("acid", ACIDS)
def test_the_emulator_serves_a_pilot_on_any_recipe(make_emulator: EmulatorFactory, tmp_path: Path, acid: str) -> None:
    params = load_plant_params(plant_file(tmp_path, acid, "koh")).resolved()
    emu = make_emulator(params=params)
    regmap = RegisterMap.build()
    c = ModbusTcpClient("127.0.0.1", port=emu.port, timeout=2, retries=0)
    assert c.connect()
    try:
        assert not c.write_register(regmap.by_name["step"].address, 50, device_id=1).isError()
        n = regmap.extent(Table.INPUT)
        rr = c.read_input_registers(0, count=n, device_id=1)
        assert not rr.isError(), rr
        values = {s.name: s.decode(rr.registers[s.address : s.address + s.count]) for s in regmap.table(Table.INPUT)}
    finally:
        c.close()
    want = recipe_conductivity_mscm(params.acid_line.recipe(), params.acidbase())
    assert values["acid_conductivity"] == pytest.approx(want, abs=0.3)
    assert values["ph"] == pytest.approx(7.0, abs=0.5)


def test_plant_emulator_serve_takes_such_a_plant_file(tmp_path: Path) -> None:
    path = plant_file(tmp_path, "hcl", "koh")
    port_file = tmp_path / "port"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "plant_emulator.cli",
            "serve",
            "--plant",
            str(path),
            "--lockstep",
            "--port",
            "0",
            "--port-file",
            str(port_file),
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        port = wait_for_port_file(proc, port_file)
        regmap = RegisterMap.build()
        spec = regmap.by_name["acid_conductivity"]
        c = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
        assert c.connect()
        try:
            rr = c.read_input_registers(spec.address, count=spec.count, device_id=1)
            assert not rr.isError(), rr
            kappa = spec.decode(rr.registers)
        finally:
            c.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    assert kappa == pytest.approx(recipe_conductivity_mscm({"hcl": 0.052}, acidbase.AcidBase(())), rel=0.01)
