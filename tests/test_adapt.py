"""The lab curve's online correction (phplc/control/adapt.py, ``strategy.characterizer.adapt``): the block alone,
the loops' bumpless re-base, the config, the state file (phplc/ops/adaptstate.py), and end to end over Modbus TCP
against the emulator in lockstep: learn, stop, restart from the state file, ``phplc replay --verify``."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from itertools import pairwise
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from phplc.adapt_config import AdaptConfig
from phplc.config import Config, ConfigError, load_config, merge_patch, parse_config
from phplc.control.adapt import AdaptParams, CurveAdapter
from phplc.control.curve import TitrationCurve
from phplc.control.signals import ControllerInputs
from phplc.control.strategy import Strategy
from phplc.engine.controller import Controller
from phplc.log.reader import iter_messages
from phplc.ops import adaptstate
from phplc.ops.service import Service
from plant_emulator.plants.params import PlantParams
from plant_emulator.plants.plant import Plant
from plant_emulator.tools.process import EmulatorProcess

from .conftest import EmulatorFactory
from .test_metrics import scrape, value

ROOT = Path(__file__).resolve().parent.parent
EMULATOR_TOML = ROOT / "config" / "emulator.toml"
LAB_CSV = ROOT / "docs" / "plants" / "lab-titration-pilot.csv"  # 100 ml of the pilot's acid feed, its base feed
WEAK = 0.8  # the plant's base feed against the lab's


def curve_config(tmp_path: Path | None = None, **adapt: Any) -> Config:
    """config/emulator.toml on the pilot's lab curve (its buffer estimate off: a curve refuses it), adapt on."""
    data = load_config(EMULATOR_TOML).model_dump(mode="json")
    patch: dict[str, Any] = {
        "strategy": {
            "buffer_estimation": {"enabled": False},
            "characterizer": {"titration": str(LAB_CSV), "sample_ml": 100.0, "adapt": {"enabled": True, **adapt}},
        },
    }
    if tmp_path is not None:
        patch["record"] = {"directory": str(tmp_path / "logs")}
    return parse_config(merge_patch(data, patch), "adapt-test")


def lab_curve() -> TitrationCurve:
    curve = curve_config().strategy_params().curve
    assert curve is not None
    return curve


LAB = lab_curve()


def params(**kw: Any) -> AdaptParams:
    base: dict[str, Any] = {
        "bin_width_ph": 0.5,
        "max_shift": 0.05,
        "band_ph": 0.2,
        "share_band": 0.005,
        "window_s": 100.0,
        "min_weight": 0.2,
    }
    return AdaptParams(**{**base, **kw})


def weak_share(lab: TitrationCurve, ph: float) -> float:
    """The plant's share at ``ph`` with its base feed ``WEAK`` × the lab's: the reagent ratio r = s/(1 − s) / WEAK."""
    r = lab.share_at(ph) / (1.0 - lab.share_at(ph)) / WEAK
    return r / (1.0 + r)


def settle(a: CurveAdapter, ph: float, share: float, seconds: float, dt: float = 0.5, sp: float | None = None) -> int:
    """Feed the adapter a plant settled at (share, ph) for ``seconds``; the scans on which it learnt."""
    learnt = 0
    for _ in range(round(seconds / dt)):
        learnt += a.step(ph, ph if sp is None else sp, share, share, dt) is not None
    return learnt


# --- the block alone --------------------------------------------------------------------------------------------


def test_a_settled_point_is_learnt_after_the_window_and_moves_the_curve_to_the_plant() -> None:
    lab = lab_curve()
    a = CurveAdapter(params(), lab)
    assert a.curve is lab and a.output.points == 0
    target = weak_share(lab, 7.0)
    assert settle(a, 7.0, target, 99.5) == 0  # not yet a window
    assert a.output.settled_s == pytest.approx(99.5)
    assert settle(a, 7.0, target, 0.5) == 1
    assert a.output.learnt and a.output.points == 1 and a.output.bins_ph == (7.0,)
    assert a.curve.share_at(7.0) == pytest.approx(target, abs=1e-9)  # the first point sets its bin
    assert a.output.shift[0] == pytest.approx(target - lab.share_at(7.0), abs=1e-9)
    # A strength error scales the ratio alike at every pH: one bin corrects the curve elsewhere too.
    for ph in (4.0, 10.0, 11.5):
        assert a.curve.share_at(ph) == pytest.approx(weak_share(lab, ph), abs=2e-3)


def test_settling_restarts_on_a_pH_off_the_band_a_moving_share_a_bad_reading_or_a_setpoint_change() -> None:
    lab = lab_curve()
    s = weak_share(lab, 7.0)
    for disturb in (
        lambda a: a.step(7.25, 7.0, s, s, 0.5),  # pH outside band_ph
        lambda a: [a.step(7.0, 7.0, s, s + 0.008, 0.5) for _ in range(20)],  # the share moved: past share_band
        lambda a: a.step(7.0, 7.0, math.nan, s, 0.5),  # the measured share not usable (override, flows off)
        lambda a: a.step(math.nan, 7.0, s, s, 0.5),  # bad pH
        lambda a: a.step(7.0, 7.2, s, s, 0.5),  # a new setpoint
    ):
        a = CurveAdapter(params(), lab)
        settle(a, 7.0, s, 80.0)
        disturb(a)
        assert a.output.settled_s <= 10.0
        assert settle(a, 7.0, s, 95.0, sp=a._setpoint) == 0  # the window starts again
    a = CurveAdapter(params(), lab)  # a share whose noise is past share_band but its trend within does not
    for k in range(200):
        a.step(7.0, 7.0, s, s + 0.02 * (k % 2), 0.5)
    assert a.output.points == 1


def test_points_average_in_their_bin_with_a_forgetting_floor() -> None:
    lab = lab_curve()
    a = CurveAdapter(params(min_weight=0.25), lab)
    s1, s2 = weak_share(lab, 7.0), lab.share_at(7.0) + 0.01
    settle(a, 7.0, s1, 100.0)
    settle(a, 7.0, s2, 100.0)  # second point: weight 1/2
    lr = [math.log(s / (1 - s)) - math.log(lab.share_at(7.0) / (1 - lab.share_at(7.0))) for s in (s1, s2)]
    assert a.log_k[a._bin(7.0) or 0] == pytest.approx(0.5 * (lr[0] + lr[1]), abs=1e-12)
    for _ in range(30):  # the newest point keeps weighing at least min_weight: the bin follows the plant
        settle(a, 7.0, s2, 100.0)
    assert a.curve.share_at(7.0) == pytest.approx(s2, abs=1e-5)  # 0.75 ** 30 of the first difference
    assert a.output.points == 32


def test_the_bound_holds_and_the_curve_stays_monotone() -> None:
    lab = lab_curve()
    a = CurveAdapter(params(max_shift=0.02), lab)
    settle(a, 7.0, 0.95, 100.0)  # far off: held at the bound
    settle(a, 10.0, lab.share_at(10.0) - 0.3, 100.0)  # and the other way, next to it: a steep fall of k
    settle(a, 4.0, lab.share_at(4.0) + 0.3, 100.0)
    c = a.curve
    assert a.output.points == 3
    for s_lab, s in zip(lab.shares, c.shares, strict=True):
        assert abs(s - s_lab) <= 0.02 + 1e-12
    for ph in a.output.bins_ph:
        assert abs(c.share_at(ph) - lab.share_at(ph)) <= 0.02 + 1e-9
    assert a.curve.share_at(7.0) == pytest.approx(lab.share_at(7.0) + 0.02, abs=1e-5)  # the knots' PCHIP
    assert all(b > a_ for a_, b in pairwise(c.shares))
    grid = [1.5 + 0.01 * k for k in range(1050)]
    back = [c.share_at(ph) for ph in grid]
    assert all(b > a_ for a_, b in pairwise(back))  # invertible: share rises with pH
    assert all(c.ph_at(s) == pytest.approx(ph, abs=1e-6) for s, ph in zip(back[::50], grid[::50], strict=True))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(2.0, 12.0), st.floats(0.01, 0.99)), min_size=1, max_size=8), st.floats(0.005, 0.2))
def test_any_points_leave_a_bounded_monotone_curve(points: list[tuple[float, float]], bound: float) -> None:
    lab = LAB
    a = CurveAdapter(params(max_shift=bound, window_s=1.0), lab)
    for ph, share in points:
        a._learn(ph, share)
    c = a.curve
    assert all(abs(s - s_lab) <= bound + 1e-12 for s, s_lab in zip(c.shares, lab.shares, strict=True))
    assert all(b > a_ for a_, b in pairwise(c.shares))
    back = [c.share_at(1.5 + 0.05 * k) for k in range(220)]
    assert all(b > a_ for a_, b in pairwise(back))


def test_a_point_off_the_lab_curve_is_not_learnt() -> None:
    lab = lab_curve()
    a = CurveAdapter(params(), lab)
    assert settle(a, 13.5, 0.9, 100.0) == 0  # beyond the lab's last pH
    assert a.output.points == 0 and a.curve is lab


def test_a_start_state_is_the_curve_at_start_and_a_bin_off_the_grid_is_refused() -> None:
    lab = lab_curve()
    a = CurveAdapter(params(), lab)
    settle(a, 7.0, weak_share(lab, 7.0), 100.0)
    b = CurveAdapter(params(start=tuple(zip(*(a.state.centres, a.state.log_ratio, a.state.points), strict=True))), lab)
    assert b.curve.shares == a.curve.shares and b.output.points == 1 and b.output.shift == a.output.shift
    with pytest.raises(ValueError, match="no bin at pH 30"):
        CurveAdapter(params(start=((30.0, 0.1, 1),)), lab)


# --- the loops: bumpless -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["hybrid", "model"])
def test_the_share_does_not_jump_when_a_point_is_learnt(kind: str) -> None:
    """The pilot in process, its base feed 20 % weaker than the lab's, settled at pH 7: on the scan the curve moves
    by 0.047 of share the loop's share moves by no more than it does from scan to scan anyway (the loop re-bases on
    the new curve), and the pH stays in the band."""
    data = curve_config(window_residence=0.5).model_dump(mode="json")
    data["strategy"]["kind"] = kind
    data["strategy"]["feedforward"]["enabled"] = False  # on, the conductivity meters see the weak base themselves
    cfg = parse_config(data, "t")
    plant_data = PlantParams.default().model_dump()
    plant_data["operating_point"] = {"ph": 7.0, "total_flow_lpm": 0.75}
    plant_data["base_line"]["feed_concentration_mol_l"] = 0.052 * WEAK
    plant = Plant(PlantParams.model_validate(plant_data), seed=2)
    c = Controller(cfg)
    lab = cfg.strategy_params().curve
    adapter = c.strategy.adapt
    assert lab is not None and adapter is not None
    dt, shares, phs, learnt_at = cfg.scan.period_s, [], [], []
    for k in range(round(400.0 / dt)):
        p = plant.snapshot()
        y = c.step(
            ControllerInputs(
                k * dt,
                dt,
                p.ph,
                p.acid_flow_lpm,
                p.base_flow_lpm,
                p.acid_conductivity_mscm,
                p.base_conductivity_mscm,
                p.acid_valve_position_pct,
                p.base_valve_position_pct,
            )
        )
        plant.command_valve("acid", y.acid_valve)
        plant.command_valve("base", y.base_valve)
        plant.step(dt)
        shares.append(y.strategy.base_share)
        phs.append(p.ph)
        if y.strategy.adapt is not None and y.strategy.adapt.learnt:
            learnt_at.append(k)
            if len(learnt_at) == 2:
                break
    assert learnt_at, "nothing learnt"
    shift = adapter.curve.share_at(7.0) - lab.share_at(7.0)
    assert shift == pytest.approx(weak_share(lab, 7.0) - lab.share_at(7.0), abs=0.004)  # 0.047
    for k in learnt_at:
        steps = [abs(b - a) for a, b in pairwise(shares[k - 100 : k])]
        assert abs(shares[k] - shares[k - 1]) <= max(steps) + 1e-9
    assert max(abs(ph - 7.0) for ph in phs[learnt_at[0] :]) < 0.2


def test_config_validation() -> None:
    assert not AdaptConfig().enabled  # off by default
    data = load_config(EMULATOR_TOML).model_dump(mode="json")
    bad = merge_patch(data, {"strategy": {"characterizer": {"adapt": {"enabled": True}}}})
    with pytest.raises(ConfigError, match=r"strategy\.characterizer\.adapt\.enabled: needs a titration curve"):
        parse_config(bad, "t")
    for key, setting, msg in (
        ("max_shift", 0.0, "max_shift"),
        ("bin_width_ph", -1.0, "bin_width_ph"),
        ("window_residence", 0.1, "window_residence"),
        ("start", [[7.25, 0.1, 1]], r"start\.0"),
        ("unknown_key", 1, "unknown_key"),
    ):
        with pytest.raises(ConfigError, match=rf"strategy\.characterizer\.adapt\.{msg}"):
            curve_config(**{key: setting})
    pid = curve_config().model_dump(mode="json")
    pid["strategy"]["kind"] = "pid"
    with pytest.raises(ConfigError, match="pid kind has no characterizer"):
        parse_config(pid, "t")


def test_check_config_validates_the_keys(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from phplc.cli.main import main

    text = EMULATOR_TOML.read_text().replace("enabled = true\nband_ph = 0.2", "enabled = false\nband_ph = 0.2")
    text += f'\n[strategy.characterizer]\ntitration = "{LAB_CSV}"\nsample_ml = 100.0\n'
    (tmp_path / "ok.toml").write_text(text + "[strategy.characterizer.adapt]\nenabled = true\nmax_shift = 0.04\n")
    assert main(["check-config", str(tmp_path / "ok.toml")]) == 0
    out = capsys.readouterr().out
    assert "adaptation on: 0.5 pH bins, within 0.04 of the lab's share, settled 200 s" in out  # 2.5 L / 0.75 L/min
    assert "logs/pilot.adapt.json" in out
    (tmp_path / "bad.toml").write_text(text + "[strategy.characterizer.adapt]\nenabled = true\nmax_shift = -1\n")
    with pytest.raises(SystemExit):
        main(["check-config", str(tmp_path / "bad.toml")])
    assert "strategy.characterizer.adapt.max_shift" in capsys.readouterr().err


# --- the state file ------------------------------------------------------------------------------------------------


def learnt_adapter(cfg: Config) -> CurveAdapter:
    s = Strategy(cfg.strategy_params())
    assert s.adapt is not None
    settle(s.adapt, 7.0, weak_share(s.adapt.lab, 7.0), 1000.0)
    return s.adapt


def test_the_state_file_is_written_atomically_and_reloaded(tmp_path: Path) -> None:
    cfg = curve_config(tmp_path)
    a = Strategy(cfg.strategy_params()).adapt
    assert a is not None
    path = adaptstate.state_path(tmp_path, cfg.plant.name)
    store = adaptstate.AdaptStore(a, path, adaptstate.config_fingerprint(cfg), 3600.0)
    store.on_scan({})
    assert store.writes == 0  # nothing learnt yet
    settle(a, 7.0, weak_share(a.lab, 7.0), 1000.0)
    store.on_scan({})
    assert store.writes == 1 and path.exists() and not list(tmp_path.glob(".*.tmp"))
    settle(a, 7.0, weak_share(a.lab, 7.0), 200.0)
    store.on_scan({})
    assert store.writes == 1  # rate-limited
    store.close()
    assert store.writes == 2  # at stop, what was not yet written
    store.close()
    assert store.writes == 2
    loaded = adaptstate.load(cfg, tmp_path)
    assert loaded.reason is None and loaded.points == a.output.points
    assert loaded.cfg.strategy.characterizer.adapt.start is not None
    b = Strategy(loaded.cfg.strategy_params()).adapt
    assert b is not None and b.curve.shares == a.curve.shares
    # The recorded config carries the start, so a controller built from it starts on the learnt curve.
    again = parse_config(json.loads(loaded.cfg.canonical_json()), "recorded")
    c = Strategy(again.strategy_params()).adapt
    assert c is not None and c.curve.shares == a.curve.shares


def test_a_state_file_that_cannot_be_written_is_reported_and_control_goes_on(tmp_path: Path) -> None:
    cfg = curve_config(tmp_path)
    a = Strategy(cfg.strategy_params()).adapt
    assert a is not None
    (tmp_path / "file").write_text("")
    store = adaptstate.AdaptStore(a, tmp_path / "file" / "pilot.adapt.json", "fp", 0.0)  # its directory is a file
    settle(a, 7.0, weak_share(a.lab, 7.0), 1000.0)
    store.on_scan({})
    assert store.writes == 0 and store.failure is not None and "pilot.adapt.json" in store.failure


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (None, "absent"),
        ("{not json", "corrupt"),
        ('{"format": "phplc.adapt/1", "bins": [[7.0, "x", 1]]}', "corrupt"),
        ('{"format": "other"}', "corrupt"),
        ("FINGERPRINT", "another config"),
        ("OFFGRID", "corrupt"),
    ],
)
def test_an_absent_corrupt_or_foreign_state_leaves_the_configured_curve(
    tmp_path: Path, content: str | None, reason: str
) -> None:
    cfg = curve_config(tmp_path)
    path = adaptstate.state_path(tmp_path, cfg.plant.name)
    if content == "FINGERPRINT":  # learnt with another bound
        other = curve_config(tmp_path, max_shift=0.03)
        adaptstate.write(path, learnt_adapter(other).state, adaptstate.config_fingerprint(other))
    elif content == "OFFGRID":
        doc = {"format": adaptstate.FORMAT, "fingerprint": adaptstate.config_fingerprint(cfg), "bins": [[40, 0, 1]]}
        path.write_text(json.dumps(doc))
    elif content is not None:
        path.write_text(content)
    loaded = adaptstate.load(cfg, tmp_path)
    assert loaded.cfg is cfg and loaded.points == 0
    assert loaded.reason is not None and loaded.reason.startswith(reason)


# --- end to end: the emulator over Modbus TCP, lockstep -------------------------------------------------------------


def run_cli(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "phplc.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def test_learnt_on_the_plant_kept_across_a_restart_bumplessly_and_replayed(tmp_path: Path) -> None:
    """The pilot with its base feed 20 % weaker than the lab curve's, settled at pH 7, feedforward off: the controller
    (phplc run, lockstep) learns the curve, stops (the state file written at stop), and a second run on the same state
    directory starts on the learnt curve: its first scans' valve commands continue the first run's last ones, and
    both logs verify bit for bit."""
    base = 0.052 * WEAK
    emu = EmulatorProcess(
        "--lockstep",
        "--seed",
        "5",
        "--set",
        f"base_line.feed_concentration_mol_l={base}",
        "--set",
        "operating_point.ph=7.0",
        "--set",
        "operating_point.total_flow_lpm=0.75",
    )
    try:
        text = EMULATOR_TOML.read_text().replace("port = 5020", f"port = {emu.port}")
        text = text.replace("enabled = true\nband_ph = 0.2", "enabled = false\nband_ph = 0.2")  # buffer estimate
        ff = "[strategy.feedforward]\nenabled = "  # off: the curve alone answers for the weak base
        text = text.replace(ff + "true", ff + "false")
        assert f"port = {emu.port}" in text and "enabled = false\nband_ph = 0.2" in text and ff + "false" in text
        text += f'\n[strategy.characterizer]\ntitration = "{LAB_CSV}"\nsample_ml = 100.0\n'
        text += "[strategy.characterizer.adapt]\nenabled = true\nwindow_residence = 0.5\n"
        toml = tmp_path / "plc.toml"
        toml.write_text(text)
        logs = tmp_path / "logs"
        first = run_cli("run", "--config", str(toml), "--duration", "400", "--log-dir", str(logs))
        assert first.returncode == 0, first.stderr
        assert '"reason": "absent: no state file yet"' in first.stderr
        state = json.loads((logs / "pilot.adapt.json").read_text())
        assert state["points"] >= 1 and state["bins"][0][0] == 7.0
        (log1,) = sorted(logs.glob("pilot-*.mcap"))
        scans1 = [m.data for m in iter_messages(log1, topics=["/scan"])]
        shift = scans1[-1]["adapt"]["shift"][0]
        assert shift == pytest.approx(0.047, abs=0.004)  # 0.714 (plant) − 0.667 (lab) at pH 7
        second = run_cli("run", "--config", str(toml), "--duration", "20", "--log-dir", str(logs))
        assert second.returncode == 0, second.stderr
        assert '"event": "adapt_state_loaded"' in second.stderr
        log2 = next(p for p in sorted(logs.glob("pilot-*.mcap")) if p != log1)
        scans2 = [m.data for m in iter_messages(log2, topics=["/scan"])]
        assert scans2[0]["adapt"]["points"] == scans1[-1]["adapt"]["points"]
        assert scans2[0]["adapt"]["shift"] == scans1[-1]["adapt"]["shift"]
        # No bump: the share continues where it was, the stems do not move (the commands start from the stems'
        # readbacks, the bumpless start), the commands move over the first scans no more than they did before the
        # stop (the backlash compensator's kicks), and the pH stays in its band.
        assert abs(scans2[0]["share"] - scans1[-1]["share"]) <= 2e-3
        for key in ("acid_valve", "base_valve"):
            stem = f"{key}_position"
            assert abs(scans2[0]["x"][stem] - scans1[-1]["x"][stem]) <= 0.2, stem

            def spread(rows: list[dict[str, Any]], k: str = key) -> float:
                return max(r[k] for r in rows) - min(r[k] for r in rows)

            assert spread(scans2[:50]) <= spread(scans1[-50:]) + 0.5, key  # % of stroke
        assert all(abs(r["x"]["ph"] - 7.0) <= 0.2 for r in scans2)
        for log in (log1, log2):
            out = run_cli("replay", str(log), "--verify", "--json")
            assert out.returncode == 0, out.stdout + out.stderr
            assert json.loads(out.stdout)["ok"] is True
    finally:
        emu.close()


def test_the_learnt_curve_is_in_the_metrics_and_the_events(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    """A service started on a state file (lockstep, over Modbus TCP): the event says what was loaded, and the
    metrics endpoint serves the points and each learnt bin's shift as the /scan record has them."""
    emu = make_emulator(lockstep=True)
    data = curve_config(tmp_path).model_dump(mode="json")
    data["devices"][0]["port"] = emu.port
    data["metrics"] = {"enabled": True, "port": 0}
    cfg = parse_config(data, "t")
    state_dir = tmp_path / "logs"
    learnt = learnt_adapter(cfg)
    n = learnt.output.points
    assert n >= 2
    adaptstate.write(adaptstate.state_path(state_dir, cfg.plant.name), learnt.state, adaptstate.config_fingerprint(cfg))
    svc = Service(cfg)
    svc.start()
    try:
        assert svc.metrics is not None and svc.cfg.strategy.characterizer.adapt.start is not None
        svc.run(5.0)
        rec = svc.engine.last_record if svc.engine is not None else None
        assert rec is not None and rec["adapt"]["points"] == n and rec["adapt"]["bins_ph"] == [7.0]
        samples = scrape(svc.metrics.port)
        assert value(samples, "phplc_adapt_points") == n
        assert (
            value(samples, "phplc_adapt_shift", ph="7") == rec["adapt"]["shift"][0] == pytest.approx(0.0474, abs=1e-3)
        )
    finally:
        result = svc.stop()
    events = [m.data for m in iter_messages(result.files[-1], topics=["/events"])]
    assert {"kind": "adapt_state_loaded", "points": n}.items() <= next(
        e for e in events if e["kind"].startswith("adapt_state")
    ).items()
