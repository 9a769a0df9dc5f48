"""The characterizer from a lab titration curve (phplc/control/curve.py, ``strategy.characterizer``): the
interpolation, the CSV's validation through the config and ``phplc check-config``, and the loop on the pilot."""

from __future__ import annotations

import math
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from phplc.cli.main import main
from phplc.config import Config, ConfigError, load_config, merge_patch, parse_config
from phplc.control.curve import TitrationCurve, titration_curve
from phplc.control.invariant import CurveObserver
from phplc.control.signals import ControllerInputs
from phplc.control.strategy import ProcessInputs, Strategy
from phplc.engine.controller import Controller
from phplc.strategy_config import ModelConfig
from plant_emulator.chemistry.titration import TitrationStreams
from plant_emulator.plants.params import PlantParams
from plant_emulator.plants.plant import Plant

ROOT = Path(__file__).resolve().parent.parent
PILOT_IDEAL_TOML = ROOT / "config" / "pilot-ideal.toml"  # no buffer estimation: a curve may replace the formula
EMULATOR_TOML = ROOT / "config" / "emulator.toml"
SAMPLE_ML = 50.0
C = 0.05  # mol/L: the strong acid sample and the strong base titrant


def strong_ph(base_ml: float) -> float:
    """pH of 50 ml of 0.05 M HCl after ``base_ml`` of 0.05 M NaOH (charge balance, Kw 1e-14)."""
    d = C * (SAMPLE_ML - base_ml) / (SAMPLE_ML + base_ml)  # excess strong acid, mol/L
    return -math.log10((d + math.sqrt(d * d + 4e-14)) / 2.0)


def strong_points() -> list[tuple[float, float]]:
    """A lab's run: 2 ml additions, 0.2 ml around the equivalence point (50 ml), up to 20× the sample."""
    mls = sorted({*np.arange(0.0, 40.0, 2.0), *np.arange(40.0, 60.0, 0.2), *np.arange(60.0, 1001.0, 20.0)})
    return [(round(float(m), 3), strong_ph(round(float(m), 3))) for m in mls]


def write_csv(path: Path, points: list[tuple[float, float]], header: str = "base_ml,ph") -> Path:
    path.write_text("# 50 ml sample, 0.05 M NaOH\n" + header + "\n" + "".join(f"{m},{p:.5f}\n" for m, p in points))
    return path


def curve_of(points: list[tuple[float, float]]) -> TitrationCurve:
    return titration_curve([m / (SAMPLE_ML + m) for m, _ in points], [p for _, p in points])


# --- the interpolation ------------------------------------------------------------------------------------------


def test_the_curve_passes_through_its_points_and_inverts_there() -> None:
    pts = strong_points()
    c = curve_of(pts)
    for s, ph in zip(c.shares, c.phs, strict=True):
        assert c.ph_at(s) == pytest.approx(ph, abs=1e-12)
        assert c.share_at(ph) == pytest.approx(s, abs=1e-12)


def test_the_curve_is_monotone_and_its_slope_positive() -> None:
    c = curve_of(strong_points())
    shares = np.linspace(c.shares[0] - 0.05, c.shares[-1] + 0.05, 20001)  # beyond the ends too
    phs = [c.ph_at(float(s)) for s in shares]
    assert all(b > a for a, b in pairwise(phs))
    grid = np.linspace(0.5, 13.5, 2601)
    back = [c.share_at(float(p)) for p in grid]
    assert all(b > a for a, b in pairwise(back))
    assert all(c.dshare_dph(float(p)) > 0.0 for p in grid)


@settings(max_examples=300, deadline=None)
@given(st.floats(0.0, 1.0))
def test_share_at_is_the_inverse_of_ph_at_and_its_slope_the_derivative(u: float) -> None:
    c = curve_of(strong_points())
    s = c.shares[0] + u * (c.shares[-1] - c.shares[0])
    ph = c.ph_at(s)
    assert c.share_at(ph) == pytest.approx(s, abs=1e-10)
    h = 1e-6
    numeric = (c.share_at(ph + h) - c.share_at(ph - h)) / (2 * h)
    assert c.dshare_dph(ph) == pytest.approx(numeric, rel=1e-3, abs=1e-9)


def test_the_curve_matches_the_analytic_strong_acid_strong_base_titration() -> None:
    """Share at pH 7 is the stoichiometric 50/(50 + 50) = 0.5 to within one 0.2 ml addition (2·10⁻³ ml of share
    per 0.2 ml: 0.2·50/100²), and between the points the cubic follows the chemistry on the flanks."""
    c = curve_of(strong_points())
    assert c.share_at(7.0) == pytest.approx(0.5, abs=0.2 * SAMPLE_ML / 100.0**2)
    assert c.equivalence_share == pytest.approx(0.5, abs=0.2 * SAMPLE_ML / 100.0**2)
    for ml in (5.0, 21.0, 45.1, 55.1, 90.0, 410.0):
        assert c.ph_at(ml / (SAMPLE_ML + ml)) == pytest.approx(strong_ph(ml), abs=0.02)


def test_titration_curve_refuses_points_that_do_not_rise() -> None:
    with pytest.raises(ValueError, match="rise strictly"):
        titration_curve([0.1, 0.2, 0.3], [3.0, 3.0, 4.0])
    with pytest.raises(ValueError, match="at least two"):
        titration_curve([0.1], [3.0])


# --- the config and its validation ------------------------------------------------------------------------------


def config_file(tmp_path: Path, csv: str = "lab.csv", extra: str = "", base: Path = PILOT_IDEAL_TOML) -> Path:
    """``base`` with a ``[strategy.characterizer]`` on ``csv`` (relative: beside the config)."""
    path = tmp_path / "plc.toml"
    table = f'\n[strategy.characterizer]\ntitration = "{csv}"\nsample_ml = {SAMPLE_ML}\n{extra}'
    path.write_text(base.read_text(encoding="utf-8") + table, encoding="utf-8")
    return path


def problems(path: Path) -> list[str]:
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    return exc.value.problems


def test_the_csv_is_read_relative_to_the_config_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sub = tmp_path / "plant"
    sub.mkdir()
    write_csv(sub / "lab.csv", strong_points())
    monkeypatch.chdir(tmp_path)  # not where the CSV is
    cfg = load_config(config_file(sub))
    curve = cfg.strategy_params().curve
    assert curve is not None and len(curve.phs) == len(strong_points())
    # The loaded config carries the points: a recorded config re-runs without the file.
    (sub / "lab.csv").unlink()
    again = parse_config(cfg.model_dump(mode="json"), "recorded")
    assert again.strategy_params().curve == curve


def test_without_a_titration_the_formula_stays(tmp_path: Path) -> None:
    cfg = load_config(PILOT_IDEAL_TOML)
    assert cfg.strategy.characterizer.titration is None and cfg.strategy_params().curve is None


def test_a_missing_file_names_the_path_and_the_key(tmp_path: Path) -> None:
    (p,) = problems(config_file(tmp_path, "nowhere.csv"))
    assert p.startswith("strategy.characterizer.titration: ")
    assert str(tmp_path / "nowhere.csv") in p and "cannot read" in p


def _lines(points: list[tuple[float, float]]) -> list[str]:
    return [f"{m},{p:.5f}" for m, p in points]


@pytest.mark.parametrize(
    ("edit", "line", "reason"),
    [
        (lambda ls: ["ml,pH", *ls[1:]], 2, "the header must be 'base_ml,ph'"),
        (lambda ls: [ls[0], "1.0,abc", *ls[1:]], 3, "not a number"),
        (lambda ls: [ls[0], "1.0,2.0,3.0", *ls[1:]], 3, "need two numbers"),
        (lambda ls: [ls[0], "-1.0,1.0", *ls[1:]], 3, "base_ml must be a finite volume"),
        (lambda ls: [*ls[:3], "3.0,15.0", *ls[3:]], 5, "pH must be within 0–14"),
        (lambda ls: [*ls[:3], ls[2].split(",")[0] + ",9.0", *ls[3:]], 5, "base_ml 2 does not rise above 2"),
        (lambda ls: [*ls[:3], "3.0," + ls[2].split(",")[1], *ls[3:]], 5, "does not rise above"),
        (lambda ls: [*ls[:3], "3.0,1.0", *ls[3:]], 5, "pH 1 does not rise above"),
    ],
    ids=["header", "not a number", "three fields", "negative volume", "pH range", "volume", "flat pH", "falling pH"],
)
def test_every_csv_error_names_the_file_and_the_line(tmp_path: Path, edit: Any, line: int, reason: str) -> None:
    lines = edit(["base_ml,ph", *_lines(strong_points())])
    (tmp_path / "lab.csv").write_text("# comment\n" + "\n".join(lines) + "\n")
    found = problems(config_file(tmp_path))
    where = f"strategy.characterizer.titration: {tmp_path / 'lab.csv'}:{line}: "
    assert any(p.startswith(where) and reason in p for p in found), found


def test_too_few_points(tmp_path: Path) -> None:
    write_csv(tmp_path / "lab.csv", strong_points()[::20])  # 9 points
    (p,) = problems(config_file(tmp_path))
    assert p == f"strategy.characterizer.titration: {tmp_path / 'lab.csv'}: 9 points; a curve needs at least 10"


def test_the_setpoint_limits_must_lie_inside_the_curve(tmp_path: Path) -> None:
    write_csv(tmp_path / "lab.csv", [pt for pt in strong_points() if 3.0 <= pt[1] <= 11.0])
    (p,) = problems(config_file(tmp_path))
    assert p.startswith("strategy.characterizer.titration: lab.csv: the curve's pH 3.")
    assert "does not cover the setpoint limits setpoint.min–max 2–12" in p


def test_sample_ml_is_required(tmp_path: Path) -> None:
    write_csv(tmp_path / "lab.csv", strong_points())
    path = tmp_path / "plc.toml"
    path.write_text(PILOT_IDEAL_TOML.read_text() + '\n[strategy.characterizer]\ntitration = "lab.csv"\n')
    (p,) = problems(path)
    assert p.startswith("strategy.characterizer.sample_ml: required")


def test_the_online_buffer_estimate_is_refused_with_a_curve(tmp_path: Path) -> None:
    """The estimate learns the formula's CO2 figure; a curve already holds the buffer (docs/strategy.md)."""
    write_csv(tmp_path / "lab.csv", strong_points())
    assert "enabled = true" in EMULATOR_TOML.read_text().split("[strategy.buffer_estimation]")[1][:40]
    (p,) = problems(config_file(tmp_path, base=EMULATOR_TOML))
    assert p.startswith("strategy.buffer_estimation.enabled: not with strategy.characterizer.titration")


def test_check_config_through_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_csv(tmp_path / "lab.csv", strong_points())
    assert main(["check-config", str(config_file(tmp_path))]) == 0
    out = capsys.readouterr().out
    assert f"characterizer: titration lab.csv, {len(strong_points())} points on 50 ml, pH 1.30103–12.6" in out
    write_csv(tmp_path / "lab.csv", [(0.0, 2.0), (1.0, 1.5)])
    with pytest.raises(SystemExit) as exc:
        main(["check-config", str(config_file(tmp_path))])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"plc.toml: strategy.characterizer.titration: {tmp_path / 'lab.csv'}:4: pH 1.5 does not rise" in err


# --- the loops on a curve ---------------------------------------------------------------------------------------


def curve_config(tmp_path: Path, points: list[tuple[float, float]], **sections: Any) -> Config:
    write_csv(tmp_path / "lab.csv", points)
    data = load_config(config_file(tmp_path)).model_dump(mode="json")
    return parse_config(merge_patch(data, sections), "t")


def test_the_share_loop_asks_the_curves_share_at_the_setpoint(tmp_path: Path) -> None:
    """Without feedforward, at zero error and with no trim yet, the hybrid's share is the curve's at the setpoint
    (the curve's share less initial_base_share, added to the base: initial_base_share)."""
    pts = strong_points()
    for sp in (5.0, 7.0, 9.0):
        cfg = curve_config(tmp_path, pts, setpoint={"value": sp}, strategy={"hybrid": {"bumpless_start": False}})
        s = Strategy(cfg.strategy_params())
        out = s.step(ProcessInputs(sp, 0.3, 0.3), sp, 0.1)
        curve = cfg.strategy_params().curve
        assert curve is not None
        assert out.base_share == pytest.approx(curve.share_at(sp), abs=1e-12)


def pilot_points(step_ph: float = 0.25) -> list[tuple[float, float]]:
    """The pilot's lab curve: 50 ml of its acid feed titrated with its base feed (the plant's own chemistry,
    carbonate included), read at every ``step_ph`` as an autotitrator's dynamic dosing would."""
    params = PlantParams.default()
    streams = TitrationStreams(params.acidbase(), params.feed_state("acid"), params.feed_state("base"))

    def share_at(ph: float) -> float:
        lo, hi = 0.0, 0.99
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if streams.ph_at_share(mid) < ph else (lo, mid)
        return 0.5 * (lo + hi)

    top = streams.ph_at_share(0.9)
    out = []
    for ph in np.arange(1.25, top, step_ph):
        s = share_at(float(ph))
        ml = round(SAMPLE_ML * s / (1.0 - s), 3)
        out.append((ml, streams.ph_at_share(ml / (SAMPLE_ML + ml))))
    return out


def run_pilot(cfg: Config, seed: int) -> dict[str, float]:
    """The pilot plant in process, settled at pH 7: a step to 9 at 300 s and back to 7 at 900 s, 1500 s."""
    data = PlantParams.default().model_dump()
    data["operating_point"] = {"ph": 7.0, "total_flow_lpm": 0.75}
    plant = Plant(PlantParams.model_validate(data), seed=seed)
    c = Controller(cfg)
    dt = cfg.scan.period_s
    errors = []
    for k in range(round(1500.0 / dt)):
        s = plant.snapshot()
        y = c.step(
            ControllerInputs(
                k * dt,
                dt,
                s.ph,
                s.acid_flow_lpm,
                s.base_flow_lpm,
                s.acid_conductivity_mscm,
                s.base_conductivity_mscm,
                s.acid_valve_position_pct,
                s.base_valve_position_pct,
            )
        )
        plant.command_valve("acid", y.acid_valve)
        plant.command_valve("base", y.base_valve)
        plant.step(dt)
        sp = 9.0 if 300.0 <= k * dt < 900.0 else 7.0
        errors.append(plant.snapshot().ph - sp)
    e = np.abs(np.array(errors))
    n = round(1.0 / dt)
    return {
        "iae": float(e.sum() * dt),
        "held": float(max(e[: 300 * n].max(), e[600 * n : 900 * n].max(), e[1200 * n :].max())),
    }


@pytest.mark.parametrize("kind", ["hybrid", "model"])
def test_on_the_pilot_a_lab_curve_holds_the_setpoint_as_well_as_the_formula(kind: str, tmp_path: Path) -> None:
    """config/emulator.toml (feedforward on) on the pilot plant, 7 → 9 → 7, seeds 3 and 4: with the lab curve of the
    pilot's own feeds in place of the sulfate–carbonate formula (and its online buffer estimate, which a curve
    refuses), the summed IAE is no worse than the formula's by more than 5 % and the worst error on the held
    stretches (the first 300 s, and the last 300 s at each setpoint after a step) within 0.03 of the formula's (the
    meters' noise: it moves by more than that between seeds). Measured, formula / curve: hybrid IAE 289.7 / 284.8,
    worst held 0.211 / 0.235; model IAE 348.0 / 340.8, worst held 0.271 / 0.260."""
    patch = {
        "strategy": {"kind": kind},
        "setpoint": {"schedule": [{"at_s": 300.0, "ph": 9.0}, {"at_s": 900.0, "ph": 7.0}]},
    }
    formula_cfg = parse_config(merge_patch(load_config(EMULATOR_TOML).model_dump(mode="json"), patch), "formula")
    write_csv(tmp_path / "lab.csv", pilot_points())
    curve_data = formula_cfg.model_dump(mode="json")
    curve_data["strategy"]["characterizer"] = {"titration": "lab.csv", "sample_ml": SAMPLE_ML}
    curve_data["strategy"]["buffer_estimation"]["enabled"] = False
    curve_cfg = parse_config(curve_data, "curve", tmp_path)
    assert curve_cfg.strategy_params().curve is not None
    formula = [run_pilot(formula_cfg, seed) for seed in (3, 4)]
    curve = [run_pilot(curve_cfg, seed) for seed in (3, 4)]
    f_iae, c_iae = sum(r["iae"] for r in formula), sum(r["iae"] for r in curve)
    print(kind, "IAE", round(f_iae, 1), round(c_iae, 1), "held", [round(r["held"], 3) for r in formula + curve])
    assert c_iae <= 1.05 * f_iae
    assert max(r["held"] for r in curve) <= max(r["held"] for r in formula) + 0.03


def test_the_curve_observer_mixes_the_tanks_base_share_exactly() -> None:
    """Acid alone for 100 s: the tank's base share relaxes to 0 with time constant V/F, its pH the curve's."""
    p = ModelConfig().to_params()
    c = curve_of(strong_points())
    obs = CurveObserver(p, c)
    obs.start(7.0, 0.0, 0.0)
    s0 = obs.x
    assert s0 == pytest.approx(c.share_at(7.0))
    for _ in range(1000):
        obs.predict((0.3, 0.0), (0.0, 0.0, 0.0), 0.1)
    assert obs.x == pytest.approx(s0 * math.exp(-0.3 / 60.0 * 100.0 / p.tank_volume), rel=1e-12)
    assert obs.model_ph == pytest.approx(c.ph_at(obs.x), abs=1e-12)
    # The law at the settled setpoint asks for the curve's share there.
    obs.start(9.0, 0.0, 0.0)
    assert obs.share_for(9.0, 0.75, (0.0, 0.0, 0.0)) == pytest.approx(c.share_at(9.0), abs=1e-12)
