"""The paper's flow-loop facts, and the tests that tie the model's valve and meter dynamics to them.

Naseer & Khan (§5) tuned each flow loop by hand: with P-only control, the gain that sustains a
constant-amplitude oscillation is G = 18 at period P = 33 s, whence Ziegler–Nichols PID gains Kp = 10.8, Ki =
0.65, Kd = 44.5 (Table 2). Gain units here: % valve command per % of the flow transmitter's range.

The model's actuator lags, dead time, backlash and transmitter lag were chosen so that an Åström–Hägglund
relay test of either loop reproduces that ultimate point (``relay_test``); ``calibrate_line`` is the fit that
chose them, and ``p_only_test`` is the cross-check the paper itself did. Only these plant facts are
calibrated: nothing here looks at pH responses or at how any controller performs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .feedline import FeedLine
from .instruments import TransmitterRange
from .params import LineParams, PlantParams
from .valves import steady_state_command

__all__ = [
    "PAPER_PU_S",
    "PAPER_ULTIMATE_GAIN",
    "POnlyResult",
    "RelayResult",
    "calibrate_line",
    "p_only_test",
    "relay_test",
    "with_line_dynamics",
]

PAPER_ULTIMATE_GAIN = 18.0
"""Ultimate gain of each flow loop, % valve per % flow range (paper §5)."""
PAPER_PU_S = 33.0
"""Ultimate period of each flow loop, s (paper §5)."""

LineName = Literal["acid", "base"]


@dataclass(frozen=True, slots=True)
class RelayResult:
    """Outcome of a relay-feedback test of one flow loop.

    ``ku = 4·d/(π·a)`` with d the relay amplitude and a the amplitude of the measured flow's fundamental over
    the analysed cycles (the describing-function estimate; the fundamental is immune to transmitter noise,
    unlike peaks). ``pu_s`` is the mean of the analysed periods, each between upward zero crossings of the
    error.
    """

    line: str
    ku: float
    pu_s: float
    amplitude_pct: float
    relay_amplitude_pct: float
    hysteresis_pct: float
    bias_pct: float
    cycles: int
    periods_s: tuple[float, ...]
    peak_to_peak_pct: float


@dataclass(frozen=True, slots=True)
class POnlyResult:
    """Outcome of a P-only closed-loop run: is the oscillation at this gain sustained, and at what period."""

    line: str
    gain: float
    period_s: float
    early_amplitude_pct: float
    late_amplitude_pct: float
    cycles: int

    @property
    def growth_ratio(self) -> float:
        """Late over early oscillation amplitude: ≈ 1 sustained, < 1 decaying, > 1 growing."""
        return self.late_amplitude_pct / self.early_amplitude_pct if self.early_amplitude_pct > 0 else math.inf


def _upward_crossings(t: np.ndarray, e: np.ndarray, arm: float) -> list[float]:
    """Times where e crosses 0 upwards (linearly interpolated), each counted only after e went below −arm.

    The arming threshold keeps transmitter noise near zero from producing extra crossings.
    """
    out: list[float] = []
    armed = False
    for k in range(1, len(e)):
        if e[k] < -arm:
            armed = True
        elif armed and e[k - 1] <= 0.0 < e[k]:
            frac = -e[k - 1] / (e[k] - e[k - 1])
            out.append(float(t[k - 1] + frac * (t[k] - t[k - 1])))
            armed = False
    return out


def _fundamental_amplitude(t: np.ndarray, y: np.ndarray, t0: float, t1: float, cycles: int) -> float:
    """Amplitude of y's component at frequency cycles/(t1 − t0) over [t0, t1) (equally spaced samples)."""
    sel = (t >= t0) & (t < t1)
    ts, ys = t[sel], y[sel]
    w = 2.0 * math.pi * cycles / (t1 - t0)
    ys = ys - ys.mean()
    a = 2.0 * float(np.mean(ys * np.cos(w * ts)))
    b = 2.0 * float(np.mean(ys * np.sin(w * ts)))
    return math.hypot(a, b)


def _setup(
    params: PlantParams, line: LineName, setpoint_pct: float, seed: int
) -> tuple[LineParams, FeedLine, TransmitterRange, float, np.random.Generator]:
    lp = params.line(line)
    ft = lp.flow_transmitter
    rng_range = TransmitterRange(ft.range_low_lpm, ft.range_high_lpm)
    sp_flow = rng_range.low + setpoint_pct / 100.0 * rng_range.span
    bias = steady_state_command(lp, sp_flow / lp.pump.max_flow_lpm)
    fl = FeedLine(lp, initial_command_pct=bias)
    return lp, fl, rng_range, bias, np.random.Generator(np.random.PCG64(seed))


def relay_test(
    params: PlantParams,
    line: LineName,
    *,
    setpoint_pct: float = 50.0,
    amplitude_pct: float | None = None,
    hysteresis_pct: float = 0.05,
    duration_s: float = 900.0,
    dt: float = 0.1,
    seed: int = 0,
    discard_cycles: int = 3,
    max_cycles: int = 10,
) -> RelayResult:
    """Åström–Hägglund relay test of one flow loop of the model, as a PLC would run it every ``dt`` s.

    The line starts settled at the bias command (the command whose settled flow is the setpoint); each scan
    reads the measured flow (transmitter lag, noise, saturation) in % of range, and the relay sets the
    command to bias ± ``amplitude_pct`` (default 40 %, less if the bias is nearer an end of travel) by the
    sign of the error, switching only once the error passes ∓``hysteresis_pct``. The first
    ``discard_cycles`` periods are transient; up to ``max_cycles`` of the last periods are analysed.

    Hysteresis buys noise immunity at a price: the loop then oscillates where the process phase is
    −180° + asin(ε/a), not −180°, which biases Ku low and Pu high. On this plant's steep high-order dynamics
    that bias is large (ε/a ≈ 0.07 already costs ~10 % of Ku), so the default keeps ε/a ≈ 0.02 with a wide
    relay (d = 40 %, a ≈ 2.8 %) and ε = 0.05 % = 2.5 σ of the default transmitter noise: Ku reads ~3 % low.
    """
    lp, fl, rng_range, bias, rng = _setup(params, line, setpoint_pct, seed)
    d = min(40.0, bias, 100.0 - bias) if amplitude_pct is None else amplitude_pct
    if not (d > 0.0 and d <= bias and bias + d <= 100.0):
        raise ValueError(f"relay bias {bias:.1f} % ± amplitude {d} % leaves the 0–100 % valve range")
    n = round(duration_s / dt)
    t = np.arange(n) * dt
    y = np.empty(n)
    e = np.empty(n)
    z = rng.standard_normal(n)
    state = 1.0
    sub = params.simulation.max_substep_s
    for k in range(n):
        yk = rng_range.percent(rng_range.clamp(fl.healthy_reading(float(z[k]), dt)))
        ek = setpoint_pct - yk
        if ek > hysteresis_pct:
            state = 1.0
        elif ek < -hysteresis_pct:
            state = -1.0
        y[k] = yk
        e[k] = ek
        fl.valve.set_command(bias + state * d)
        fl.step(dt, sub)
    noise_pct = 100.0 * lp.flow_transmitter.noise_sd_lpm / rng_range.span
    crossings = _upward_crossings(t, e, max(hysteresis_pct, 3.0 * noise_pct))
    periods = np.diff(crossings)
    usable = periods[discard_cycles:][-max_cycles:]
    if len(usable) < 2:
        raise RuntimeError(
            f"relay test of the {line} line gave {len(periods)} periods in {duration_s} s; "
            f"need {discard_cycles + 2}: lengthen duration_s"
        )
    m = len(usable)
    t1 = crossings[-1]
    t0 = t1 - float(np.sum(usable))
    a = _fundamental_amplitude(t, y, t0, t1, m)
    sel = (t >= t0) & (t < t1)
    return RelayResult(
        line=line,
        ku=4.0 * d / (math.pi * a),
        pu_s=float(np.mean(usable)),
        amplitude_pct=a,
        relay_amplitude_pct=d,
        hysteresis_pct=hysteresis_pct,
        bias_pct=bias,
        cycles=m,
        periods_s=tuple(float(p) for p in usable),
        peak_to_peak_pct=float(np.max(y[sel]) - np.min(y[sel])),
    )


def p_only_test(
    params: PlantParams,
    line: LineName,
    gain: float,
    *,
    setpoint_pct: float = 50.0,
    kick_pct: float = 2.0,
    duration_s: float = 1500.0,
    dt: float = 0.1,
    seed: int = 0,
) -> POnlyResult:
    """P-only loop at ``gain`` (the paper's own procedure): u = bias + gain·e, started by a setpoint kick.

    The line starts settled at the old setpoint (setpoint − ``kick_pct``); the oscillation's fundamental
    amplitude over the third and fourth periods ("early") is compared with that over the last four ("late").
    """
    lp, fl, rng_range, bias, rng = _setup(params, line, setpoint_pct - kick_pct, seed)
    bias = steady_state_command(lp, (rng_range.low + setpoint_pct / 100.0 * rng_range.span) / lp.pump.max_flow_lpm)
    n = round(duration_s / dt)
    t = np.arange(n) * dt
    y = np.empty(n)
    e = np.empty(n)
    z = rng.standard_normal(n)
    sub = params.simulation.max_substep_s
    for k in range(n):
        yk = rng_range.percent(rng_range.clamp(fl.healthy_reading(float(z[k]), dt)))
        ek = setpoint_pct - yk
        y[k] = yk
        e[k] = ek
        fl.valve.set_command(min(100.0, max(0.0, bias + gain * ek)))
        fl.step(dt, sub)
    noise_pct = 100.0 * lp.flow_transmitter.noise_sd_lpm / rng_range.span
    crossings = _upward_crossings(t, e, 3.0 * noise_pct + 1e-9)
    if len(crossings) < 8:
        # Decayed into the noise (or never oscillated): report what little there is.
        return POnlyResult(line, gain, math.nan, 0.0, 0.0, max(0, len(crossings) - 1))
    early = _fundamental_amplitude(t, y, crossings[2], crossings[4], 2)
    late = _fundamental_amplitude(t, y, crossings[-5], crossings[-1], 4)
    periods = np.diff(crossings)[-4:]
    return POnlyResult(line, gain, float(np.mean(periods)), early, late, len(crossings) - 1)


def with_line_dynamics(
    params: PlantParams, line: LineName, *, tau_open_s: float, transport_delay_s: float
) -> PlantParams:
    """``params`` with one line's opening lag (closing lag keeps its ratio to it) and dead time replaced."""
    lp = params.line(line)
    ratio = lp.valve.tau_close_s / lp.valve.tau_open_s
    valve = lp.valve.model_copy(update={"tau_open_s": tau_open_s, "tau_close_s": tau_open_s * ratio})
    new_line = lp.model_copy(update={"valve": valve, "transport_delay_s": transport_delay_s})
    return params.model_copy(update={f"{line}_line": new_line})


def calibrate_line(
    params: PlantParams,
    line: LineName,
    *,
    target_ku: float = PAPER_ULTIMATE_GAIN,
    target_pu_s: float = PAPER_PU_S,
    iterations: int = 12,
    tolerance: float = 0.01,
) -> tuple[PlantParams, RelayResult]:
    """Fit the line's actuator lag scale and dead time so its ultimate point is (target_ku, target_pu_s).

    Held fixed: the backlash (set by Fig. 6), the transmitter lag, the opening/closing lag ratio and the
    stroke limit. Newton's method on (ln τ_open, ln θ) → (ln Ku, ln Pu) with finite-difference Jacobians. The
    measurement is the relay test in its unbiased limit: noise-free model, hysteresis 0.001 % (see
    `relay_test` on the hysteresis bias), so the fit targets the plant's own ultimate point, which is what the
    paper's P-only procedure found. Returns the fitted parameters and the relay result at them.
    """
    lp = params.line(line)
    ft_quiet = lp.flow_transmitter.model_copy(update={"noise_sd_lpm": 0.0})
    quiet = params.model_copy(update={f"{line}_line": lp.model_copy(update={"flow_transmitter": ft_quiet})})
    x = np.array([math.log(lp.valve.tau_open_s), math.log(max(lp.transport_delay_s, 0.1))])
    goal = np.log([target_ku, target_pu_s])

    def evaluate(xv: np.ndarray) -> tuple[np.ndarray, RelayResult, PlantParams]:
        p = with_line_dynamics(quiet, line, tau_open_s=math.exp(xv[0]), transport_delay_s=math.exp(xv[1]))
        r = relay_test(p, line, hysteresis_pct=1e-3, duration_s=1200.0)
        return np.log([r.ku, r.pu_s]), r, p

    fx, result, fitted = evaluate(x)
    for _ in range(iterations):
        if np.max(np.abs(fx - goal)) < tolerance:
            break
        jac = np.empty((2, 2))
        for j in range(2):
            dx = np.zeros(2)
            dx[j] = 0.03
            jac[:, j] = (evaluate(x + dx)[0] - fx) / 0.03
        step = np.linalg.solve(jac, goal - fx)
        step = np.clip(step, -0.5, 0.5)
        x = x + step
        fx, result, fitted = evaluate(x)
    noisy = with_line_dynamics(
        params,
        line,
        tau_open_s=fitted.line(line).valve.tau_open_s,
        transport_delay_s=fitted.line(line).transport_delay_s,
    )
    return noisy, result
