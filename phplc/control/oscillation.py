"""Limit-cycle detection and the pH loop's gain back-off. A pure function block, one ``step`` per scan.

Detection is Hägglund's oscillation detector (T. Hägglund, "A control-loop performance monitor", Control
Engineering Practice 3(11), 1995, 1543–1551): the integral of |e| between two zero crossings of the control error
is a load disturbance when it exceeds IAE_lim = 2·a/ω_u, the IAE of a half period of a sine of amplitude a at the
loop's ultimate frequency ω_u = 2π/T_u. Detections are counted with exponential forgetting (time constant T_sup,
the supervision time); more than n_lim of them is an oscillation. A single load change or setpoint step gives one
or two detections, a limit cycle one every half period, so it is declared after about n_lim half periods.

The error is low-pass filtered first (``filter_s``): measurement noise would otherwise cross zero every few scans
and split each half period's integral into slivers.

Setpoint changes are not loads: for ``holdoff_s`` after one (a ramp counts as one change per scan) nothing is
integrated or counted, so a step's transient is not taken for a cycle.

The answer (``gain``) multiplies the pH loop's error by a factor: ×``backoff`` on each declaration (down to
``min_gain``), after which the count starts afresh, so a cycle that survives one back-off is declared again; once
no detection has been seen for ``quiet_s`` the alarm clears and the factor ramps back to 1 over ``recovery_s``
(for the full span min_gain → 1). A back-off takes effect at the next zero crossing of the error, where the scaled
error equals the error, so the loop's output does not jump (bumpless); the recovery ramp is slow enough to be
bumpless on its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .perscan import per_scan


@dataclass(frozen=True, slots=True)
class OscillationParams:
    """The detector and its answer (``phplc.config.OscillationConfig.to_params``, where each field is documented)."""

    amplitude: float  # a, pH: the largest cycle amplitude accepted
    filter_s: float  # s: the first-order filter on the error, against noise crossings
    period_s: float  # T_u, s: the expected (ultimate) period, ω_u = 2π/T_u
    estimate_period: bool  # follow the period of the detected half periods (bounded to ½–2× period_s)
    n_lim: float  # more detections than this within the supervision time: an oscillation
    supervision_s: float  # T_sup, s: the forgetting time constant of the detection count
    holdoff_s: float  # s after a setpoint change without detection
    backoff: float  # the gain factor is multiplied by this on each declaration
    min_gain: float  # … but not below this
    quiet_s: float  # s without a detection before the alarm clears and the gain recovers
    recovery_s: float  # s for the gain to ramp from min_gain back to 1


@per_scan
class OscillationOutput:
    oscillating: bool  # the alarm: declared, and detections not yet quiet for quiet_s
    detections: float  # the forgetting count of load detections
    declarations: int  # since start
    half_period_s: float  # the last completed half period (NaN: none yet)
    amplitude: float  # peak |e| of the last half period that was a detection (NaN: none yet)
    period_s: float  # the period the IAE limit is computed from
    gain: float  # the factor on the pH loop's error this scan


class OscillationDetector:
    """Hägglund's detector and the gain back-off (module docstring); NaN errors are skipped (state held)."""

    __slots__ = (
        "_declared",
        "_detected",
        "_ef",
        "_holdoff",
        "_iae",
        "_peak",
        "_pending",
        "_quiet",
        "_sign",
        "_since_cross",
        "amplitude",
        "count",
        "declarations",
        "gain",
        "half_period",
        "p",
        "period",
    )

    def __init__(self, p: OscillationParams) -> None:
        self.p = p
        self.period = p.period_s
        self.count = 0.0
        self.declarations = 0
        self.gain = 1.0
        self.half_period = math.nan
        self.amplitude = math.nan
        self._pending = 1.0  # the gain a declaration asked for, applied at the next zero crossing
        self._ef = math.nan  # the filtered error
        self._sign = 0  # the error's sign since the last crossing (0: none yet)
        self._iae = 0.0
        self._peak = 0.0
        self._since_cross = 0.0
        self._detected = False  # this half period already counted
        self._holdoff = 0.0  # s of hold-off left
        self._quiet = math.inf  # s since the last detection
        self._declared = False

    def _limit(self) -> float:
        return 2.0 * self.p.amplitude * self.period / (2.0 * math.pi)  # 2a/ω_u

    def step(self, e: float, dt: float, setpoint_changed: bool) -> OscillationOutput:
        p = self.p
        if math.isfinite(e):
            self._detect(e, dt, setpoint_changed)
            if self._declared and self._quiet >= p.quiet_s:
                self._declared = False
            if self._quiet >= p.quiet_s and self.gain < 1.0:
                self.gain = min(1.0, self.gain + (1.0 - p.min_gain) * dt / p.recovery_s)
                self._pending = self.gain
        return OscillationOutput(
            self._declared,
            self.count,
            self.declarations,
            self.half_period,
            self.amplitude,
            self.period,
            self.gain,
        )

    def _detect(self, e: float, dt: float, setpoint_changed: bool) -> None:
        p = self.p
        self.count *= math.exp(-dt / p.supervision_s)
        self._quiet += dt
        if setpoint_changed:
            self._holdoff = p.holdoff_s
        ef = self._ef
        self._ef = e = e if ef != ef else ef + (e - ef) * dt / (p.filter_s + dt)  # ef != ef: NaN, the first scan
        sign = 1 if e > 0.0 else -1
        if sign != self._sign:  # a zero crossing (or the first scan)
            if self._sign != 0:
                self.half_period = self._since_cross
                if self._detected:
                    self.amplitude = self._peak
                self.gain = self._pending  # bumpless: the error is (about) zero here
            self._sign = sign
            self._iae = self._peak = self._since_cross = 0.0
            self._detected = False
        self._since_cross += dt
        if self._holdoff > 0.0:
            self._holdoff -= dt
            self._iae = 0.0
            return
        a = abs(e)
        self._iae += a * dt
        self._peak = max(self._peak, a)
        if not self._detected and self._iae > self._limit():
            self._detected = True
            self._on_detection()

    def _on_detection(self) -> None:
        p = self.p
        self.count += 1.0
        self._quiet = 0.0
        self.amplitude = self._peak
        if p.estimate_period and math.isfinite(self.half_period):
            # The half period of a cycle, smoothed; bounded so that one long transient cannot disable detection.
            est = 0.7 * self.period + 0.3 * 2.0 * self.half_period
            self.period = min(max(est, 0.5 * p.period_s), 2.0 * p.period_s)
        if self.count > p.n_lim:
            self.count = 0.0
            self.declarations += 1
            self._declared = True
            self._pending = max(self._pending * p.backoff, p.min_gain)
