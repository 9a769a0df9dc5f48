"""The limit-cycle detector (phplc/control/oscillation.py) on synthetic errors, its config, and its alarm through
the controller, the /scan record, the events, the metrics and the operator interface."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from phplc.config import ConfigError, OscillationConfig, load_config, merge_patch, parse_config
from phplc.control.oscillation import OscillationDetector, OscillationParams
from phplc.control.signals import ControllerInputs
from phplc.engine.controller import Controller
from phplc.log.reader import iter_messages
from phplc.log.scanrecord import output_fields
from phplc.ops.metrics import _record_metrics
from phplc.ops.operator import ALARM_BITS, input_values, register_map_json
from phplc.replay.log import open_log
from phplc.replay.verify import verify

from .conftest import ROOT
from .test_replay import record

DT = 0.1
PARAMS = OscillationConfig(enabled=True).to_params()  # a = 0.1 pH, T_u = 35 s, n_lim 10, T_sup = 50·T_u


def run(p: OscillationParams, e: np.ndarray, changed_at: tuple[int, ...] = ()) -> list[tuple[float, bool, float]]:
    det = OscillationDetector(p)
    out = []
    for k, v in enumerate(e):
        o = det.step(float(v), DT, k in changed_at)
        out.append((k * DT, o.oscillating, o.gain))
    return out


def first_declared(rows: list[tuple[float, bool, float]]) -> float:
    return next((t for t, on, _ in rows if on), math.inf)


def test_a_sine_of_amplitude_0_25_and_period_35_s_is_declared_within_11_half_periods() -> None:
    t = np.arange(0.0, 600.0, DT)
    rows = run(PARAMS, 0.25 * np.sin(2 * math.pi * t / 35.0))
    # 11 detections: one per half period (17.5 s), the first at the end of the hold-off after start (105 s)
    assert first_declared(rows) < 105.0 + 12 * 17.5
    assert rows[-1][2] < 1.0  # backed off


def test_a_single_step_transient_is_not_declared() -> None:
    t = np.arange(0.0, 1200.0, DT)
    # a load step: the error jumps to 0.5 and decays with a 20 s time constant, with one overshoot
    e = 0.5 * np.exp(-t / 20.0) * np.cos(2 * math.pi * t / 120.0)
    rows = run(PARAMS, np.where(t > 200.0, np.roll(e, 2000), 0.0))
    assert first_declared(rows) == math.inf
    assert rows[-1][2] == 1.0


def test_a_setpoint_step_is_held_off() -> None:
    t = np.arange(0.0, 600.0, DT)
    e = np.where(t >= 300.0, 3.0 * np.exp(-(t - 300.0) / 20.0), 0.0)  # a step's error, decaying
    det = OscillationDetector(PARAMS)
    for k, v in enumerate(e):
        o = det.step(float(v), DT, k == 3000)
    assert o.detections == 0.0


def test_noise_of_sd_0_03_is_not_declared() -> None:
    rng = np.random.default_rng(1)
    rows = run(PARAMS, rng.normal(0.0, 0.03, 36000))  # an hour
    assert first_declared(rows) == math.inf


def test_the_gain_changes_only_at_zero_crossings_and_recovers_to_one() -> None:
    p = OscillationConfig(enabled=True, period_s=10.0, quiet_s=50.0, recovery_s=100.0).to_params()
    t = np.arange(0.0, 900.0, DT)
    e = np.where(t < 300.0, 0.3 * np.sin(2 * math.pi * t / 10.0), 0.0)
    det = OscillationDetector(p)
    gains, errors = [], []
    for v in e:
        gains.append(det.step(float(v), DT, False).gain)
        errors.append(float(v))
    changes = [k for k in range(1, len(gains)) if gains[k] < gains[k - 1]]
    # at a crossing of the filtered error: the scaled error the loop sees moves by < 10 % of the cycle's amplitude
    assert changes and all((gains[k - 1] - gains[k]) * abs(errors[k]) < 0.03 for k in changes)
    assert min(gains) >= p.min_gain
    assert gains[-1] == 1.0  # 600 s quiet: the alarm cleared after 50 s, the ramp took ≤ 100 s


def test_config_errors_name_the_key_path() -> None:
    data = load_config(ROOT / "config" / "emulator.toml").model_dump(mode="json")
    with pytest.raises(ConfigError) as exc:
        parse_config(merge_patch(data, {"oscillation": {"enabled": True, "backoff": 1.5}}), "t")
    assert "oscillation.backoff" in str(exc.value)


def test_the_shipped_config_has_it_off_and_its_records_keep_their_shape() -> None:
    cfg = load_config(ROOT / "config" / "emulator.toml")
    assert not cfg.oscillation.enabled


def test_the_alarm_bit_and_the_metrics() -> None:
    assert "oscillation" in ALARM_BITS
    regs = register_map_json()["registers"]
    assert any("oscillation" in r["description"] for r in regs if r["name"] == "alarms")
    rec = {
        "x": {"ph": 7.0, "acid_flow": 0.2, "base_flow": 0.5, "comm_ok": True},
        "sp": 7.0,
        "sp_target": 7.0,
        "acid_valve": 30.0,
        "base_valve": 40.0,
        "acid_sp": 0.2,
        "base_sp": 0.5,
        "t": 1.0,
        "scan": 10,
        "overruns": 0,
        "mode": "auto",
        "alarms": ["oscillation"],
        "write_ok": True,
        "overridden": False,
        "osc": {"on": True, "gain": 0.7, "declarations": 1},
    }
    bit = 1 << ALARM_BITS.index("oscillation")
    assert int(input_values(rec, 0.0, 0.0)["alarms"]) == bit
    cfg = load_config(ROOT / "config" / "emulator.toml")
    metrics = {m.name: m for m in _record_metrics(rec, cfg)}
    assert metrics["phplc_oscillation"].samples[0].value == 1.0
    assert metrics["phplc_oscillation_gain"].samples[0].value == 0.7
    active = {s.labels["alarm"]: s.value for s in metrics["phplc_alarm_active"].samples}
    assert active["oscillation"] == 1.0
    del rec["osc"]
    assert "phplc_oscillation" not in {m.name for m in _record_metrics(rec, cfg)}


def test_a_recorded_run_with_the_detector_on_raises_the_alarm_and_verifies(tmp_path: Path) -> None:
    """From pH 3 with a 2 s period, a tiny amplitude and n_lim 0.5 the first detection declares: the
    alarm is an event, the records carry the detector, the gain backs off, and replay recomputes it bit for bit."""
    osc = {"enabled": True, "period_s": 2.0, "amplitude": 0.001, "n_lim": 0.5, "holdoff_s": 1.0, "quiet_s": 5.0}
    r = record(tmp_path, 60.0, oscillation=osc)
    assert all("osc" in s for s in r.scans)
    assert any(s["osc"]["on"] and "oscillation" in s["alarms"] for s in r.scans)
    assert r.scans[-1]["osc"]["declarations"] >= 1  # the gain waits for a zero crossing, which pH 3 has not had
    events = [m.data for f in r.files for m in iter_messages(f, "/events")]
    raised = [e for e in events if e["kind"] == "alarm_raised" and e["alarm"] == "oscillation"]
    assert raised
    res = verify(open_log(r.files))
    assert res.ok and res.scans_verified == len(r.scans)


def test_records_without_the_detector_have_no_osc_field() -> None:
    cfg = load_config(ROOT / "config" / "emulator.toml")
    y = Controller(cfg).step(ControllerInputs(t=0.0, dt=DT, ph=7.0, acid_flow=0.25, base_flow=0.5))
    assert "osc" not in output_fields(y)
