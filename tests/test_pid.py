"""Tests for the PID function block and the tuning rules (paper §5, Table 2)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from phplc.control.pid import Pid, PidGains, PidMode, PidOutput, PidState, tyreus_luyben, ziegler_nichols

INF = math.inf


def _plant_run(
    pid: Pid, setpoint: float, seconds: float, dt: float = 0.1, gain: float = 0.05, tau: float = 20.0
) -> tuple[float, list[PidOutput]]:
    """Close the loop around a first-order plant ``tau·y' = −y + gain·u`` (exact discretisation)."""
    a = math.exp(-dt / tau)
    y = 0.0
    outs = []
    for _ in range(round(seconds / dt)):
        o = pid.step(setpoint, y, dt)
        outs.append(o)
        y = a * y + (1.0 - a) * gain * o.output
    return y, outs


# --- tuning rules ------------------------------------------------------------------------------------------


def test_ziegler_nichols_matches_table_2() -> None:
    ku, pu = 18.0, 33.0
    assert ziegler_nichols(ku, pu, "P") == PidGains(9.0, 0.0, 0.0)
    pi = ziegler_nichols(ku, pu, "PI")
    assert pi.kp == pytest.approx(8.1) and pi.ki == pytest.approx(1.2 * 8.1 / 33.0) and pi.kd == 0.0
    pid = ziegler_nichols(ku, pu, "PID")
    assert pid.kp == pytest.approx(10.8)
    assert pid.ki == pytest.approx(2.0 * 10.8 / 33.0)
    assert pid.kd == pytest.approx(10.8 * 33.0 / 8.0)
    # The paper quotes Ki = 0.65 and Kd = 44.5 (truncated from 0.6545… and 44.55).
    assert math.floor(pid.ki * 100) / 100 == 0.65 and math.floor(pid.kd * 10) / 10 == 44.5
    default = Pid()
    assert (default.kp, default.ki, default.kd) == (10.8, 0.65, 44.5)


def test_tyreus_luyben() -> None:
    pi = tyreus_luyben(18.0, 33.0, "PI")
    assert pi.kp == pytest.approx(18.0 / 3.2) and pi.ki == pytest.approx(18.0 / 3.2 / 72.6) and pi.kd == 0.0
    pid = tyreus_luyben(18.0, 33.0, "PID")
    assert pid.kp == pytest.approx(18.0 / 2.2)
    assert pid.ki == pytest.approx(18.0 / 2.2 / 72.6)
    assert pid.kd == pytest.approx(18.0 / 2.2 * 33.0 / 6.3)
    # More conservative than Ziegler–Nichols, which is the point of it.
    zn = ziegler_nichols(18.0, 33.0, "PID")
    assert pid.kp < zn.kp and pid.ki < zn.ki


def test_tuning_rule_validation() -> None:
    with pytest.raises(ValueError, match="Ku"):
        ziegler_nichols(0.0, 33.0)
    with pytest.raises(ValueError, match="Pu"):
        tyreus_luyben(18.0, math.nan)
    with pytest.raises(ValueError, match="kind"):
        ziegler_nichols(18.0, 33.0, "PD")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="kind"):
        tyreus_luyben(18.0, 33.0, "P")  # type: ignore[arg-type]


# --- construction ------------------------------------------------------------------------------------------


def test_constructor_validation() -> None:
    with pytest.raises(ValueError, match=r"lo=5.0, hi=5.0"):
        Pid(output_limits=(5.0, 5.0))
    with pytest.raises(ValueError, match=r"lo=10.0, hi=0.0"):
        Pid(output_limits=(10.0, 0.0))
    for kwargs in ({"kp": -1.0}, {"ki": -0.1}, {"kd": -1.0}, {"kp": math.nan}):
        with pytest.raises(ValueError, match="gain"):
            Pid(**kwargs)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="kd > 0 needs kp > 0"):
        Pid(kp=0.0, ki=0.0, kd=1.0)
    with pytest.raises(ValueError, match="tracking_time"):
        Pid(kp=0.0, ki=1.0, kd=0.0)
    with pytest.raises(ValueError, match="rate_limit"):
        Pid(rate_limit=0.0)
    with pytest.raises(ValueError, match="filter_n"):
        Pid(filter_n=0.0)
    with pytest.raises(ValueError, match="tracking_time"):
        Pid(tracking_time=-1.0)


def test_default_tracking_time() -> None:
    ti, td = 10.8 / 0.65, 44.5 / 10.8
    assert Pid().tracking_time == pytest.approx(math.sqrt(ti * td))
    assert Pid(kd=0.0).tracking_time == pytest.approx(ti)
    assert Pid(ki=0.0).tracking_time == INF


@pytest.mark.parametrize("bad", [0.0, -0.1, math.nan, INF])
def test_bad_dt_raises(bad: float) -> None:
    with pytest.raises(ValueError, match="dt"):
        Pid().step(1.0, 0.0, bad)


def test_non_finite_signals_raise_and_leave_state_alone() -> None:
    pid = Pid()
    pid.step(5.0, 1.0, 0.1)
    before = pid.state
    for r, y in ((math.nan, 1.0), (5.0, INF), (-INF, 1.0)):
        with pytest.raises(ValueError, match="finite"):
            pid.step(r, y, 0.1)
    assert pid.state == before


# --- behaviour ----------------------------------------------------------------------------------------------


def test_p_only_step_response() -> None:
    pid = Pid(kp=2.0, ki=0.0, kd=0.0, output_limits=(-INF, INF))
    o = pid.step(1.0, 0.0, 0.1)
    assert (o.output, o.p, o.i, o.d, o.saturated) == (2.0, 2.0, 0.0, 0.0, False)
    assert pid.step(1.0, 0.25, 0.1).output == 1.5
    weighted = Pid(kp=2.0, ki=0.0, kd=0.0, setpoint_weight=0.5, output_limits=(-INF, INF))
    assert weighted.step(1.0, 0.0, 0.1).output == 1.0


def test_integral_removes_offset_on_first_order_plant() -> None:
    y_pi, _ = _plant_run(Pid(kp=10.8, ki=0.65, kd=0.0), 2.0, 600.0)
    assert y_pi == pytest.approx(2.0, abs=1e-3)
    # P only leaves the textbook offset r/(1 + Kp·K).
    y_p, _ = _plant_run(Pid(kp=10.8, ki=0.0, kd=0.0), 2.0, 600.0)
    assert y_p == pytest.approx(2.0 * 10.8 * 0.05 / (1.0 + 10.8 * 0.05), abs=1e-3)
    assert 2.0 - y_p > 0.5


def test_default_pid_settles_on_plant() -> None:
    y, outs = _plant_run(Pid(), 3.0, 900.0)
    assert y == pytest.approx(3.0, abs=1e-3)
    assert all(0.0 <= o.output <= 100.0 for o in outs)


def _time_to_leave_saturation(pid: Pid) -> float:
    """Setpoint 8 (unreachable: plant tops out at 5) for 300 s, then 2: seconds until the output is < 100."""
    dt, tau, gain = 0.1, 20.0, 0.05
    a = math.exp(-dt / tau)
    y = 0.0
    for k in range(9000):
        t = k * dt
        o = pid.step(8.0 if t < 300.0 else 2.0, y, dt)
        if t < 300.0:
            assert t < 20.0 or o.output == 100.0  # saturated once the start-up transient is over
        elif o.output < 100.0:
            return t - 300.0
        y = a * y + (1.0 - a) * gain * o.output
    return INF


def test_anti_windup_back_calculation() -> None:
    with_aw = _time_to_leave_saturation(Pid())
    without = _time_to_leave_saturation(Pid(tracking_time=INF))
    assert with_aw <= 1.0
    assert without > 100.0  # the wound-up integral holds the valve open for minutes
    # Saturated with a constant error e, back-calculation settles where Ki·e = (u − u_sat)/Tt: the excess
    # over the limit stays bounded at Ki·e·Tt instead of growing with time.
    pid = Pid(kd=0.0)
    for _ in range(3000):
        o = pid.step(8.0, 0.0, 0.1)
    assert o.saturated and o.output == 100.0
    assert o.p + o.i - 100.0 == pytest.approx(0.65 * 8.0 * pid.tracking_time, rel=1e-6)


def _time_down(pid: Pid) -> float:
    """A flow loop on a valve lagging 40 s, settled at 52 %, its setpoint cut to 4 % (a share loop's bang): the time
    until the flow is within 1 % of the setpoint."""
    dt, tau, stem = 0.1, 40.0, 52.0
    pid.track(52.0)
    for k in range(9000):
        o = pid.step(52.0 if k < 100 else 4.0, stem, dt)
        stem += (o.output - stem) * dt / tau
        if k >= 100 and stem < 5.0:
            return (k - 100) * dt
    return INF


def test_reset_feedback_does_not_wind_the_other_way() -> None:
    """Held at the low limit by a large negative P, back-calculation (Tt = sqrt(Ti·Td) < Ti) winds I up towards
    u_sat − P, so the output leaves the limit long before the flow arrives and the approach crawls; reset feedback
    keeps I at the limit (Ti·I' = u_sat − D − I): the valve stays shut until P lets go, as fast as the lag allows."""
    kw = {"kp": 8.07, "ki": 0.1104, "kd": 42.57, "filter_n": 2.0}  # the pilot's relay-tested flow loop
    fastest = 40.0 * math.log(52.0 / 5.0)  # the valve shut all the way
    back = _time_down(Pid(**kw))  # type: ignore[arg-type]
    reset = _time_down(Pid(**kw, anti_windup="reset_feedback"))  # type: ignore[arg-type]
    assert reset <= 1.02 * fastest and back > 2.0 * fastest
    unsat = Pid(kp=8.0, ki=0.11, kd=0.0, anti_windup="reset_feedback")
    same = Pid(kp=8.0, ki=0.11, kd=0.0)
    for pid in (unsat, same):
        pid.track(50.0)
    for k in range(200):  # within the limits the two are the same PI
        a, b = unsat.step(51.0, 50.0 + 0.001 * k, 0.1), same.step(51.0, 50.0 + 0.001 * k, 0.1)
        assert a.output == b.output
    with pytest.raises(ValueError, match="anti_windup"):
        Pid(anti_windup="clamp")  # type: ignore[arg-type]


def test_back_calculation_stable_for_large_dt() -> None:
    pid = Pid(kd=0.0, tracking_time=0.01)
    integrals = [pid.step(20.0, 0.0, 10.0).i for _ in range(50)]
    assert all(math.isfinite(i) for i in integrals)
    assert integrals[-1] == pytest.approx(100.0 - 10.8 * 20.0 + 0.65 * 20.0 * 0.01, rel=1e-3)
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(integrals))  # no oscillation


def test_output_limits_and_rate_limit() -> None:
    pid = Pid(output_limits=(0.0, 100.0))
    hi = pid.step(100.0, 0.0, 0.1)
    assert hi.output == 100.0 and hi.saturated
    lo = Pid(output_limits=(0.0, 100.0)).step(0.0, 100.0, 0.1)
    assert lo.output == 0.0 and lo.saturated
    limited = Pid(rate_limit=5.0, initial_output=20.0)
    prev = 20.0
    for k in range(100):
        o = limited.step(60.0 if k < 50 else 0.0, 10.0, 0.1)
        assert abs(o.output - prev) <= 5.0 * 0.1 + 1e-12
        prev = o.output
    assert o.saturated


def test_derivative_on_measurement_has_no_setpoint_kick() -> None:
    pid = Pid(output_limits=(-INF, INF))
    pid.step(0.0, 0.0, 0.1)
    assert pid.step(1.0, 0.0, 0.1).d == 0.0
    kick = Pid(derivative_setpoint_weight=1.0, output_limits=(-INF, INF))
    kick.step(0.0, 0.0, 0.1)
    d = kick.step(1.0, 0.0, 0.1).d
    tf = 44.5 / (10.8 * 10.0)
    assert d == pytest.approx(44.5 / (tf + 0.1))
    # A measurement step does act through D (with the opposite sign).
    assert pid.step(1.0, 0.5, 0.1).d < 0.0


def test_first_scan_has_no_derivative_kick() -> None:
    assert Pid().step(0.0, 7.0, 0.1).d == 0.0


def test_derivative_filter_attenuates_noise() -> None:
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 0.05, 2000)
    dt = 0.1
    pid = Pid(output_limits=(-INF, INF))
    d = np.array([pid.step(5.0, 5.0 + n, dt).d for n in noise])[10:]
    raw = -44.5 * np.diff(noise)[9:] / dt  # unfiltered derivative of the same measurement
    assert np.std(d) < 0.2 * np.std(raw)
    # The filter bounds the high-frequency gain at Kp·N: one sample of noise moves D by at most Kp·N·|Δy|.
    assert np.max(np.abs(np.diff(d))) <= 10.8 * 10.0 * np.max(np.abs(np.diff(noise))) * 2.0


def test_bumpless_manual_to_auto() -> None:
    pid = Pid(rate_limit=5.0)
    y = 1.0
    for _ in range(20):
        pid.step(3.0, y, 0.1)
    pid.set_mode(PidMode.MANUAL)
    pid.set_manual(30.0)
    outs = [pid.step(3.0, y, 0.1) for _ in range(100)]
    assert outs[-1].output == 30.0
    assert all(abs(b.output - a.output) <= 0.5 + 1e-12 for a, b in itertools.pairwise(outs))
    pid.set_mode(PidMode.AUTO)
    first = pid.step(3.0, y, 0.1)
    assert first.output == 30.0
    assert first.p + first.i + first.d == pytest.approx(30.0)
    second = pid.step(3.0, y, 0.1)
    assert abs(second.output - 30.0) <= 0.65 * 2.0 * 0.1 + 1e-9  # only the integral moves, by Ki·e·dt


def test_bumpless_auto_to_manual() -> None:
    pid = Pid()
    for _ in range(10):
        last = pid.step(3.0, 2.5, 0.1).output
    pid.set_mode(PidMode.MANUAL)
    assert pid.manual_value == last
    assert pid.step(3.0, 1.0, 0.1).output == last  # measurement moves, output holds
    assert pid.mode is PidMode.MANUAL


def test_manual_value_is_clamped() -> None:
    pid = Pid()
    pid.set_mode(PidMode.MANUAL)
    pid.set_manual(150.0)
    o = pid.step(0.0, 0.0, 0.1)
    assert o.output == 100.0 and o.saturated
    with pytest.raises(ValueError):
        pid.set_manual(math.nan)


def test_track_makes_override_bumpless() -> None:
    pid = Pid()
    for _ in range(20):
        pid.step(5.0, 4.0, 0.1)
    for _ in range(5):  # failsafe overrides the valve to 0 for a while
        pid.step(5.0, 4.0, 0.1)
        pid.track(0.0)
    assert pid.last_output == 0.0
    released = pid.step(5.0, 4.0, 0.1)
    assert released.output == 0.0
    assert abs(pid.step(5.0, 4.0, 0.1).output) <= 0.65 * 0.1 + 1e-9
    pid.track(-50.0)
    assert pid.last_output == 0.0  # clamped into the limits
    with pytest.raises(ValueError):
        pid.track(math.inf)


def test_state_snapshot_replays_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    pid = Pid(rate_limit=20.0)
    inputs = [(float(rng.uniform(0, 10)), float(rng.uniform(0, 10)), float(rng.uniform(0.05, 0.2))) for _ in range(200)]
    for r, y, dt in inputs[:100]:
        pid.step(r, y, dt)
    snap = pid.state
    assert isinstance(snap, PidState) and dataclasses.replace(snap) == snap
    first = [pid.step(r, y, dt) for r, y, dt in inputs[100:]]
    other = Pid(rate_limit=20.0)
    other.state = snap
    second = [other.step(r, y, dt) for r, y, dt in inputs[100:]]
    assert first == second
    with pytest.raises(ValueError, match="outside limits"):
        other.state = dataclasses.replace(snap, last_output=150.0)
    with pytest.raises(ValueError, match="finite"):
        other.state = dataclasses.replace(snap, integral=math.nan)


_finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
_action = st.sampled_from(["step", "step", "step", "manual", "auto", "track", "set_manual"])


@settings(max_examples=60, deadline=None)
@given(
    kp=st.floats(0.01, 100.0),
    ki=st.floats(0.0, 10.0),
    kd=st.floats(0.0, 100.0),
    lo=st.floats(-1e3, 1e3),
    width=st.floats(1e-3, 1e3),
    rate=st.one_of(st.none(), st.floats(1e-3, 1e3)),
    ops=st.lists(st.tuples(_action, _finite, _finite, st.floats(1e-3, 10.0)), min_size=1, max_size=40),
)
def test_output_finite_and_within_limits(
    kp: float,
    ki: float,
    kd: float,
    lo: float,
    width: float,
    rate: float | None,
    ops: list[tuple[str, float, float, float]],
) -> None:
    hi = lo + width
    pid = Pid(kp, ki, kd, output_limits=(lo, hi), rate_limit=rate)
    prev = pid.last_output
    for action, a, b, dt in ops:
        if action == "manual":
            pid.set_mode(PidMode.MANUAL)
        elif action == "auto":
            pid.set_mode(PidMode.AUTO)
        elif action == "track":
            pid.track(a)
            prev = pid.last_output
        elif action == "set_manual":
            pid.set_manual(a)
        o = pid.step(a, b, dt)
        for v in (o.output, o.p, o.i, o.d):
            assert math.isfinite(v)
        assert lo <= o.output <= hi
        if rate is not None:
            assert abs(o.output - prev) <= rate * dt * (1.0 + 1e-9) + 1e-9 * max(1.0, abs(prev))
        prev = o.output
