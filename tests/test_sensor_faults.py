"""Bad values from good links: the emulator's sensor faults (NaN, out of range, frozen, dead loop, spikes), ±inf
rewritten into a float32 by the proxy, a stuck valve; and the control program as a whole under arbitrary inputs.

A value with bad quality must reach the program as NaN, be recorded with its quality, trip FAILSAFE after
``comm_loss_scans`` consecutive bad scans when the strategy needs it, and let go after ``recover_scans`` good ones.
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from phplc.control.safety import Mode, OperatorRequest
from phplc.engine.controller import IMPLAUSIBLE, Controller, ControllerInputs
from phplc.log.recorder import encode_json
from phplc.log.scanrecord import output_fields
from plant_emulator.plants.faults import SensorFault
from plant_emulator.plants.params import PlantParams

from .conftest import EmulatorFactory, controller_config
from .faultproxy import FaultProxy
from .test_fault_tolerance import COMM_LOSS_SCANS, RECOVER_SCANS, FaultRegisters, Rig, rig_config

# The plant at its operating point (pH 7, valves where the flows are 0.25 + 0.5 L/min), as the experiments start.
AT_OPERATING_POINT = PlantParams.model_validate(
    {"tank": {"initial_ph": 7.0}, "acid_line": {"initial_valve_pct": 25.0}, "base_line": {"initial_valve_pct": 50.0}}
)
STALE_SCANS = 30


@dataclass(frozen=True)
class SensorCase:
    name: str
    sensor: str  # emulator sensor = phplc role
    mode: SensorFault
    value: float
    quality: str
    alarm: str


SENSOR_CASES = [
    SensorCase("ph_nan", "ph", SensorFault.NAN, 0.0, "not_finite", "bad_ph"),
    # A bias far beyond the span: the transmitter saturates (NAMUR NE 43) at 14.44 / −0.18 pH, outside 0–14.
    SensorCase("ph_over_range", "ph", SensorFault.BIAS, 1e6, "out_of_range", "bad_ph"),
    SensorCase("ph_under_range", "ph", SensorFault.BIAS, -1e6, "out_of_range", "bad_ph"),
    SensorCase("ph_frozen", "ph", SensorFault.FREEZE, 0.0, "stale", "bad_ph"),
    SensorCase("acid_flow_nan", "acid_flow", SensorFault.NAN, 0.0, "not_finite", "bad_acid_flow"),
    # Open 4–20 mA loop: 0 mA reads range low − 25 % of span, −0.25 L/min, below valid_min −0.05.
    SensorCase("base_flow_dead", "base_flow", SensorFault.DEAD, 0.0, "out_of_range", "bad_base_flow"),
]


def assert_failsafe_then_recovery(rig: Rig, first_bad: int, role: str, quality: str, alarm: str) -> None:
    """FAILSAFE on the comm_loss_scans-th bad scan, with safe outputs and the alarms, the value recorded as bad."""
    bad = rig.records[first_bad:]
    assert all(r["tags"][role]["q"] == quality and r["x"][role] is None for r in bad)
    modes = [r["mode"] for r in bad]
    assert modes[: COMM_LOSS_SCANS - 1] == ["auto"] * (COMM_LOSS_SCANS - 1) and modes[COMM_LOSS_SCANS - 1] == "failsafe"
    assert all(alarm in r["alarms"] for r in bad)
    for r in bad[COMM_LOSS_SCANS - 1 :]:
        assert (
            r["mode"] == "failsafe" and (r["acid_valve"], r["base_valve"]) == (0.0, 0.0) and "failsafe" in r["alarms"]
        )
        assert r["x"]["comm_ok"]  # the link is fine: only the value is bad


def assert_recovers(rig: Rig, role: str, alarm: str) -> None:
    first_good = rig.scan_until(lambda r: r["tags"][role]["q"] == "good", 5)
    back = rig.scan_until(lambda r: r["mode"] == "auto", 2 * RECOVER_SCANS)
    assert back - first_good == RECOVER_SCANS - 1
    assert (rig.records[back]["acid_valve"], rig.records[back]["base_valve"]) == (0.0, 0.0)  # bumpless
    assert alarm not in rig.records[back]["alarms"] and "failsafe" not in rig.records[back]["alarms"]
    rig.scan(20)
    assert all(r["mode"] == "auto" for r in rig.records[back:])


@pytest.mark.parametrize("case", SENSOR_CASES, ids=[c.name for c in SENSOR_CASES])
def test_sensor_fault_is_bad_quality_then_failsafe_then_recovery(
    case: SensorCase, make_emulator: EmulatorFactory, tmp_path: Path
) -> None:
    emu = make_emulator(lockstep=True, seed=21)
    rig = Rig.start(rig_config(emu.port, tmp_path, timeout_s=0.5, stale_scans={"ph": STALE_SCANS}))
    faults = FaultRegisters(emu.port)
    try:
        rig.scan(100)
        assert all(r["mode"] == "auto" and r["tags"][case.sensor]["q"] == "good" for r in rig.records)
        faulted_at = len(rig.records)
        faults.sensor(case.sensor, case.mode, case.value)
        wait = STALE_SCANS + 5 if case.mode is SensorFault.FREEZE else 3
        first_bad = rig.scan_until(lambda r: r["tags"][case.sensor]["q"] != "good", wait)
        if case.mode is SensorFault.FREEZE:  # bit-identical for stale_scans scans, then stale
            assert STALE_SCANS - 1 <= first_bad - faulted_at <= STALE_SCANS + 2
            frozen = {tuple(r["tags"]["ph"]["raw"]) for r in rig.records[faulted_at + 1 :]}
            assert len(frozen) == 1
        rig.scan(COMM_LOSS_SCANS + 5)
        assert_failsafe_then_recovery(rig, first_bad, case.sensor, case.quality, case.alarm)
        if case.quality == "out_of_range":  # the decoded value is kept in the record, for diagnosis
            assert all(r["tags"][case.sensor]["v"] is not None for r in rig.records[first_bad:])
        faults.clear()
        assert_recovers(rig, case.sensor, case.alarm)
    finally:
        faults.close()
        rig.stop()
    logged = rig.logged()
    assert [m["scan"] for m in logged] == list(range(len(rig.records)))
    assert [m["tags"][case.sensor]["q"] for m in logged] == [r["tags"][case.sensor]["q"] for r in rig.records]


@pytest.mark.parametrize(
    ("role", "address", "value", "alarm"),
    [
        ("ph", 0, math.inf, "bad_ph"),
        ("ph", 0, -math.inf, "bad_ph"),
        ("acid_flow", 2, math.inf, "bad_acid_flow"),
        ("base_flow", 4, -math.inf, "bad_base_flow"),
    ],
    ids=["ph+inf", "ph-inf", "acid_flow+inf", "base_flow-inf"],
)
def test_infinite_float32_is_not_finite_quality_then_failsafe(
    role: str, address: int, value: float, alarm: str, make_emulator: EmulatorFactory, tmp_path: Path
) -> None:
    """±inf cannot come from the emulator (its faults saturate like a transmitter): the proxy writes it in."""
    emu = make_emulator(lockstep=True, seed=22)
    with FaultProxy(emu.port) as proxy:
        rig = Rig.start(rig_config(proxy.port, tmp_path, read_write_multiple=False))  # the proxy rewrites FC 4
        try:
            rig.scan(50)
            proxy.rewrite_float(address, value)
            first_bad = rig.scan_until(lambda r: r["tags"][role]["q"] != "good", 2)
            rig.scan(COMM_LOSS_SCANS + 3)
            assert_failsafe_then_recovery(rig, first_bad, role, "not_finite", alarm)
            assert proxy.stats.rewritten >= COMM_LOSS_SCANS
            proxy.forward()
            assert_recovers(rig, role, alarm)
        finally:
            rig.stop()


def test_out_of_range_spikes_are_rejected_scan_by_scan_without_a_trip(
    make_emulator: EmulatorFactory, tmp_path: Path
) -> None:
    """Occasional ±20 pH spikes saturate the transmitter: each is one bad scan, which holds the share; no FAILSAFE."""
    emu = make_emulator(lockstep=True, seed=23)
    rig = Rig.start(rig_config(emu.port, tmp_path))
    faults = FaultRegisters(emu.port)
    try:
        rig.scan(50)
        faults.sensor("ph", SensorFault.SPIKE, 20.0)
        start = len(rig.records)
        rig.scan(1500)  # 150 s at 0.1 spikes/s
    finally:
        faults.close()
        rig.stop()
    recs = rig.records[start:]
    spikes = [k for k, r in enumerate(recs) if r["tags"]["ph"]["q"] != "good"]
    assert 5 <= len(spikes) <= 40, len(spikes)
    assert all(recs[k]["tags"]["ph"]["q"] == "out_of_range" for k in spikes)
    assert all(recs[k]["tags"]["ph"]["v"] in (pytest.approx(14.4375), pytest.approx(-0.175)) for k in spikes)
    assert all(r["mode"] == "auto" for r in recs)  # isolated bad scans never reach comm_loss_scans in a row
    for k in spikes:
        if k > 0:
            assert recs[k]["share"] == recs[k - 1]["share"]  # a bad pH freezes the share
            assert recs[k]["holding"] and "bad_ph" in recs[k]["alarms"]
    assert all(0.0 <= r[v] <= 100.0 for r in recs for v in ("acid_valve", "base_valve"))


def test_bad_conductivity_does_not_trip_and_the_feedforward_holds(
    make_emulator: EmulatorFactory, tmp_path: Path
) -> None:
    """The conductivities only feed the feedforward: a NaN cell is recorded as bad, the estimate holds, no trip."""
    emu = make_emulator(lockstep=True, seed=24, params=AT_OPERATING_POINT)
    rig = Rig.start(rig_config(emu.port, tmp_path, strategy={"feedforward": {"enabled": True}}))
    faults = FaultRegisters(emu.port)
    try:
        rig.scan(300)
        faults.sensor("acid_conductivity", SensorFault.NAN)
        first_bad = rig.scan_until(lambda r: r["tags"]["acid_conductivity"]["q"] != "good", 3)
        rig.scan(200)
    finally:
        faults.close()
        rig.stop()
    bad = rig.records[first_bad:]
    assert all(r["tags"]["acid_conductivity"]["q"] == "not_finite" and r["mode"] == "auto" for r in bad)
    held = {r["conc"]["acid"] for r in bad}  # the acid estimate holds its last value; the base one goes on filtering
    assert held == {rig.records[first_bad - 1]["conc"]["acid"]} and None not in held
    assert all(r["ff_share"] is not None for r in bad)


@pytest.mark.parametrize("stuck", [True, False], ids=["stuck", "healthy_control"])
def test_stuck_valve_is_alarmed_from_command_feedback_discrepancy(
    stuck: bool, make_emulator: EmulatorFactory, tmp_path: Path
) -> None:
    """The operator opens CV200 by 15 %: a stuck stem raises acid_valve_discrepancy after valve_discrepancy_s, a
    free one does not."""
    emu = make_emulator(lockstep=True, seed=25, params=AT_OPERATING_POINT)
    rig = Rig.start(rig_config(emu.port, tmp_path))
    faults = FaultRegisters(emu.port)
    try:
        rig.scan(100)
        if stuck:
            faults.write(acid_valve_stuck=1.0)
        position = rig.scan()["x"]["acid_valve_position"]  # where the stem is (and, if stuck, stays)
        rig.engine.inbox.post(mode=Mode.MANUAL, acid_valve=position + 15.0)
        moved = len(rig.records)
        rig.scan(int(rig.svc.cfg.safety.valve_discrepancy_s / 0.1) + 150)
    finally:
        faults.close()
        rig.stop()
    after = rig.records[moved:]
    assert all(r["mode"] == "manual" and r["acid_valve"] == pytest.approx(position + 15.0) for r in after)
    raised = [k for k, r in enumerate(after) if "acid_valve_discrepancy" in r["alarms"]]
    cfg = rig.svc.cfg.safety
    if stuck:
        assert all(r["x"]["acid_valve_position"] == pytest.approx(position, abs=1e-3) for r in after)
        # Raised once the >10 % discrepancy has lasted valve_discrepancy_s, and held from then on.
        assert raised and raised[0] == pytest.approx(cfg.valve_discrepancy_s / 0.1, abs=2)
        assert raised == list(range(raised[0], len(after)))
        assert "base_valve_discrepancy" not in after[-1]["alarms"]
    else:
        # The free stem follows (first-order lag of 48 s: ~60 % of the way in 45 s), within 10 % after ~20 s.
        assert position + 7.0 < after[-1]["x"]["acid_valve_position"] < position + 15.0
        assert raised == []
    events = [m["alarm"] for m in rig.logged("/events") if m["kind"] == "alarm_raised"]
    assert ("acid_valve_discrepancy" in events) is stuck


# -- the control program as a whole, under arbitrary inputs -------------------------------------------------------
@functools.cache
def pristine_program(kind: str, feedforward: bool) -> Controller:
    """Built once per variant (building the fuzzy lookup table takes ~0.5 s); each example runs a deep copy."""
    cfg = controller_config(
        5020, Path("/nonexistent"), strategy={"kind": kind, "feedforward": {"enabled": feedforward}}
    )
    return Controller(cfg)


ANY_FLOAT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 7.0, 14.0, 1e308, -1e308, 5e-324]),
    st.floats(-1.0, 15.0),  # plausible readings, so the program also runs its normal paths
)
OPERATOR = st.one_of(
    st.none(),
    st.builds(
        OperatorRequest,
        st.sampled_from([None, Mode.AUTO, Mode.MANUAL]),
        st.one_of(st.none(), ANY_FLOAT),
        st.one_of(st.none(), ANY_FLOAT),
    ),
)
SCAN = st.tuples(
    st.tuples(*[ANY_FLOAT] * 7),  # ph, flows, conductivities, valve positions
    st.booleans(),  # comm_ok
    st.one_of(st.none(), st.floats(-1e6, 1e6)),  # operator setpoint (finite: the operator interface refuses others)
    OPERATOR,
)


@settings(max_examples=80, deadline=None)
@given(
    kind=st.sampled_from(["hybrid", "fuzzy", "pid"]),
    feedforward=st.booleans(),
    scans=st.lists(SCAN, min_size=1, max_size=80),
)
def test_program_outputs_are_finite_valves_within_0_100_whatever_the_inputs(
    kind: str, feedforward: bool, scans: list[Any]
) -> None:
    pristine = pristine_program(kind, feedforward)
    cfg = pristine.cfg
    program, twin = copy.deepcopy(pristine), copy.deepcopy(pristine)
    dt = cfg.scan.period_s
    safe = (cfg.safety.safe_acid_valve, cfg.safety.safe_base_valve)
    unhealthy_run = 0
    for k, (values, comm_ok, sp, op) in enumerate(scans):
        ph_in, acid_in, base_in, acid_k, base_k, acid_pos, base_pos = values
        x = ControllerInputs(
            k * dt,
            dt,
            ph_in,
            acid_in,
            base_in,
            acid_k,
            base_k,
            acid_pos,
            base_pos,
            comm_ok,
            setpoint_override=sp,
            operator=op,
        )
        y = program.step(x)
        for v in (y.acid_valve, y.base_valve):
            assert math.isfinite(v) and 0.0 <= v <= 100.0, (k, x, y.safety)
        assert y.safety.mode in (Mode.AUTO, Mode.MANUAL, Mode.FAILSAFE)
        ph, acid_flow, base_flow = (abs(v) < IMPLAUSIBLE for v in values[:3])  # False for NaN, ±inf, garbage
        healthy = comm_ok and ph and (kind == "fuzzy" or (acid_flow and base_flow))
        unhealthy_run = 0 if healthy else unhealthy_run + 1
        if unhealthy_run >= cfg.safety.comm_loss_scans:
            assert y.safety.mode is Mode.FAILSAFE and (y.acid_valve, y.base_valve) == safe
        if not ph:
            assert "bad_ph" in y.safety.alarms
        # What is recorded serialises (non-finite as null), and the program is deterministic: replay re-runs it.
        recorded = encode_json(output_fields(y))
        assert recorded == encode_json(output_fields(twin.step(x)))
