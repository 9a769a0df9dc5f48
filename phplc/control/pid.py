"""PID function block for the acid and base flow loops (paper §5, Table 2), plus tuning rules.

Ideal parallel (non-interacting) form with setpoint weighting::

    u = Kp·(b·r − y) + I + D
    I' = Ki·(r − y) + (u_sat − u)/Tt            back-calculation anti-windup
    Tf·D' + D = Kd·d/dt(c·r − y),  Tf = Td/N, Td = Kd/Kp

or, with ``anti_windup="reset_feedback"``, while the output is limited the integral follows the output sent,
Ti·I' = u_sat − D − I (Ti = Kp/Ki): the positive-feedback ("external reset") PI of DCS blocks (McMillan, *Good
Tuning*, ISA), where the reset is a filter of the output actually sent. Back-calculation keeps u = P + I + D at the
limit, so a large P (a big setpoint step, a valve lagging 40 s behind it) drives I the other way by as much, and
when the error shrinks the output crosses to the opposite limit and the integral takes minutes to unwind; reset
feedback leaves I at the limit, and the output leaves it as P does.

The block never reads a clock: the scan engine passes ``dt``. The integral and the derivative filter are
discretised with backward Euler (implicit), which is stable for any ``dt``; the back-calculation term is
implicit too, so a large ``dt/Tt`` cannot make the integrator oscillate. All state is in :class:`PidState`,
which can be read and restored, so a logged run replays bit for bit.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Literal

from .perscan import per_scan

__all__ = [
    "Pid",
    "PidGains",
    "PidMode",
    "PidOutput",
    "PidParams",
    "PidState",
    "make_pid",
    "tyreus_luyben",
    "ziegler_nichols",
]


@dataclass(frozen=True, slots=True)
class PidGains:
    """Parallel-form gains: ``Kp`` (–), ``Ki`` (1/s), ``Kd`` (s)."""

    kp: float
    ki: float
    kd: float


def _check_ultimate(ku: float, pu: float) -> None:
    if not (math.isfinite(ku) and ku > 0.0):
        raise ValueError(f"ultimate gain Ku must be positive and finite, got {ku!r}")
    if not (math.isfinite(pu) and pu > 0.0):
        raise ValueError(f"ultimate period Pu must be positive and finite, got {pu!r}")


def ziegler_nichols(ku: float, pu: float, kind: Literal["P", "PI", "PID"] = "PID") -> PidGains:
    """Closed-loop Ziegler–Nichols gains from the ultimate gain ``ku`` and period ``pu`` (s), paper Table 2.

    P: Kp = 0.5·Ku. PI: Kp = 0.45·Ku, Ki = 1.2·Kp/Pu. PID: Kp = 0.6·Ku, Ki = 2·Kp/Pu, Kd = Kp·Pu/8.
    """
    _check_ultimate(ku, pu)
    if kind == "P":
        return PidGains(0.5 * ku, 0.0, 0.0)
    if kind == "PI":
        kp = 0.45 * ku
        return PidGains(kp, 1.2 * kp / pu, 0.0)
    if kind == "PID":
        kp = 0.6 * ku
        return PidGains(kp, 2.0 * kp / pu, kp * pu / 8.0)
    raise ValueError(f"Ziegler–Nichols kind must be 'P', 'PI' or 'PID', got {kind!r}")


def tyreus_luyben(ku: float, pu: float, kind: Literal["PI", "PID"] = "PI") -> PidGains:
    """Tyreus–Luyben gains: a more damped alternative to Ziegler–Nichols (quarter-decay is harsh on valves).

    PI: Kp = Ku/3.2, Ti = 2.2·Pu. PID: Kp = Ku/2.2, Ti = 2.2·Pu, Td = Pu/6.3.
    Returned as Ki = Kp/Ti, Kd = Kp·Td.
    """
    _check_ultimate(ku, pu)
    if kind == "PI":
        kp = ku / 3.2
        return PidGains(kp, kp / (2.2 * pu), 0.0)
    if kind == "PID":
        kp = ku / 2.2
        return PidGains(kp, kp / (2.2 * pu), kp * pu / 6.3)
    raise ValueError(f"Tyreus–Luyben kind must be 'PI' or 'PID', got {kind!r}")


class PidMode(enum.StrEnum):
    """AUTO: the loop computes the output. MANUAL: the output follows an operator value."""

    AUTO = "auto"
    MANUAL = "manual"


@dataclass(frozen=True, slots=True)
class PidState:
    """Everything the block remembers between scans (immutable snapshot; restore with ``Pid.state = s``).

    ``last_d_input`` is the previous ``c·r − y`` (None before the first scan, so the first scan has no
    derivative kick). ``pending_init`` means the next AUTO scan re-initialises the integrator so its output
    equals ``last_output`` exactly (set by MANUAL→AUTO and by :meth:`Pid.track`).
    """

    integral: float = 0.0
    d_filtered: float = 0.0
    last_d_input: float | None = None
    last_output: float = 0.0
    mode: PidMode = PidMode.AUTO
    manual_value: float = 0.0
    pending_init: bool = False


@per_scan
class PidOutput:
    """One scan's result: the output sent on and its P, I, D components (for plotting and the record).

    ``saturated`` is true when the output limits or the rate limit changed the output this scan; in MANUAL it
    means the manual value could not be reached this scan.
    """

    output: float
    p: float
    i: float
    d: float
    saturated: bool


class Pid:
    """Parallel PID: setpoint weighting, filtered derivative, back-calculation anti-windup, limits, modes.

    The caller owns signal quality: ``step`` raises ``ValueError`` on a non-finite setpoint or measurement (a
    bad reading must be handled by the strategy, e.g. hold or failsafe, not silently integrated).
    """

    __slots__ = (
        "_d_in",
        "_d_prev",
        "_integral",
        "_last_output",
        "_manual",
        "_mode",
        "_pending",
        "b",
        "c",
        "filter_n",
        "kd",
        "ki",
        "kp",
        "output_limits",
        "rate_limit",
        "reset_time",
        "tf",
        "tracking_time",
    )

    def __init__(
        self,
        kp: float = 10.8,
        ki: float = 0.65,
        kd: float = 44.5,
        *,
        setpoint_weight: float = 1.0,
        derivative_setpoint_weight: float = 0.0,
        filter_n: float = 10.0,
        tracking_time: float | None = None,
        output_limits: tuple[float, float] = (0.0, 100.0),
        rate_limit: float | None = None,
        initial_output: float | None = None,
        anti_windup: Literal["back_calculation", "reset_feedback"] = "back_calculation",
    ) -> None:
        """Create the block.

        Args:
            kp: proportional gain. The default 10.8, with ``ki`` 0.65 1/s and ``kd`` 44.5 s, is the paper's
                Ziegler–Nichols PID tuning of the flow loops (Ku = 18, Pu = 33 s, Table 2).
            ki: integral gain (1/s): removes steady-state offset.
            kd: derivative gain (s): anticipates; needs ``kp > 0`` because the filter time is set from Kd/Kp.
            setpoint_weight: ``b``, the share of the setpoint in the P term. Below 1 it softens the response
                to setpoint steps without changing disturbance rejection (the I term always sees the full
                error).
            derivative_setpoint_weight: ``c``; the default 0 differentiates the measurement only, so a
                setpoint step gives no derivative kick to the valve.
            filter_n: ``N``; the derivative is low-pass filtered with time constant ``Td/N``, which bounds the
                high-frequency gain at ``Kp·N`` so measurement noise does not reach the valve amplified.
            tracking_time: ``Tt``, how fast the integrator is pulled back to what the output can actually do
                when limited. None picks ``sqrt(Ti·Td)`` (``Ti`` without derivative); ``math.inf`` disables
                anti-windup (only useful to show why it matters).
            output_limits: ``(lo, hi)`` of the actuator, e.g. valve opening in %; either may be infinite.
            rate_limit: largest output change per second (None: unlimited); protects valves from slamming.
            initial_output: the output assumed before the first scan (the valve's position at start-up): the
                rate limit and MANUAL start from it. None: 0 clamped into the limits.
            anti_windup: ``back_calculation`` (I pulled until u is at the limit, time ``Tt``) or
                ``reset_feedback`` (I follows the limited output less D, time Ti; see the module).
        """
        for name, value in (("kp", kp), ("ki", ki), ("kd", kd)):
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f"PID gain {name} must be finite and non-negative, got {value!r}")
        if kd > 0.0 and kp == 0.0:
            raise ValueError("PID with kd > 0 needs kp > 0: the derivative filter time Td/N = Kd/(Kp·N)")
        for name, value in (
            ("setpoint_weight", setpoint_weight),
            ("derivative_setpoint_weight", derivative_setpoint_weight),
        ):
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f"PID {name} must be finite and non-negative, got {value!r}")
        if not (math.isfinite(filter_n) and filter_n > 0.0):
            raise ValueError(f"PID filter_n must be positive and finite, got {filter_n!r}")
        lo, hi = float(output_limits[0]), float(output_limits[1])
        if math.isnan(lo) or math.isnan(hi) or lo >= hi:
            raise ValueError(f"PID output limits need lo < hi, got lo={lo!r}, hi={hi!r}")
        if rate_limit is not None and not (rate_limit > 0.0):
            raise ValueError(f"PID rate_limit must be positive (or None), got {rate_limit!r}")
        if tracking_time is None:
            if ki == 0.0:
                tracking_time = math.inf  # no integral action, nothing to wind up
            elif kp == 0.0:
                raise ValueError("PID with kp == 0 and ki > 0 needs an explicit tracking_time (Ti = Kp/Ki = 0)")
            elif kd == 0.0:
                tracking_time = kp / ki  # Ti
            else:
                # sqrt(Ti·Td) = sqrt(Kd/Ki); a derivative gain so small that this underflows acts like none.
                tracking_time = math.sqrt(kd / ki) or kp / ki
        if not (tracking_time > 0.0):
            raise ValueError(f"PID tracking_time must be positive, got {tracking_time!r}")
        if anti_windup not in ("back_calculation", "reset_feedback"):
            raise ValueError(f"PID anti_windup must be back_calculation or reset_feedback, got {anti_windup!r}")
        # reset feedback's filter time: Ti, or Tt where there is no Ti (kp 0); no integral, nothing to wind up
        self.reset_time: float | None = None
        if anti_windup == "reset_feedback" and ki > 0.0:
            self.reset_time = kp / ki if kp > 0.0 else tracking_time
        self.kp = float(kp)
        self.ki = float(ki)
        self.kd = float(kd)
        self.b = float(setpoint_weight)
        self.c = float(derivative_setpoint_weight)
        self.filter_n = float(filter_n)
        self.tf = self.kd / (self.kp * self.filter_n) if self.kd > 0.0 else 0.0
        self.tracking_time = float(tracking_time)
        self.output_limits = (lo, hi)
        self.rate_limit = None if rate_limit is None else float(rate_limit)
        start = 0.0 if initial_output is None else float(initial_output)
        if not math.isfinite(start):
            raise ValueError(f"PID initial_output must be finite, got {start!r}")
        start = min(max(start, lo), hi)
        self._integral = 0.0
        self._d_prev = 0.0
        self._d_in: float | None = None
        self._last_output = start
        self._mode = PidMode.AUTO
        self._manual = start
        self._pending = False

    # --- state ---------------------------------------------------------------------------------------------

    @property
    def state(self) -> PidState:
        """Snapshot of the state (for recording and replay)."""
        return PidState(
            self._integral,
            self._d_prev,
            self._d_in,
            self._last_output,
            self._mode,
            self._manual,
            self._pending,
        )

    @state.setter
    def state(self, s: PidState) -> None:
        lo, hi = self.output_limits
        values = [s.integral, s.d_filtered, s.last_output, s.manual_value]
        if s.last_d_input is not None:
            values.append(s.last_d_input)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"PID state must be finite, got {s!r}")
        if not lo <= s.last_output <= hi:
            raise ValueError(f"PID state last_output {s.last_output!r} outside limits lo={lo!r}, hi={hi!r}")
        self._integral = float(s.integral)
        self._d_prev = float(s.d_filtered)
        self._d_in = None if s.last_d_input is None else float(s.last_d_input)
        self._last_output = float(s.last_output)
        self._mode = PidMode(s.mode)
        self._manual = float(s.manual_value)
        self._pending = bool(s.pending_init)

    @property
    def mode(self) -> PidMode:
        return self._mode

    @property
    def last_output(self) -> float:
        return self._last_output

    @property
    def manual_value(self) -> float:
        return self._manual

    # --- operator and strategy commands ------------------------------------------------------------------

    def set_mode(self, mode: PidMode) -> None:
        """Switch mode bumplessly: entering MANUAL holds the last output; leaving it re-seeds the integral."""
        mode = PidMode(mode)
        if mode is self._mode:
            return
        if mode is PidMode.MANUAL:
            self._manual = self._last_output
        else:
            self._pending = True
        self._mode = mode

    def set_manual(self, value: float) -> None:
        """Set the MANUAL target (clamped to the limits when applied; approached at the rate limit)."""
        if not math.isfinite(value):
            raise ValueError(f"PID manual value must be finite, got {value!r}")
        self._manual = float(value)

    def track(self, u: float) -> None:
        """Record that the actuator actually received ``u`` (e.g. a failsafe override downstream).

        The rate limit continues from ``u`` and the next AUTO scan outputs exactly ``u`` (clamped to the
        limits), then integrates from there, so handing control back is bumpless. Call it after every
        overridden scan.
        """
        if not math.isfinite(u):
            raise ValueError(f"PID tracked output must be finite, got {u!r}")
        lo, hi = self.output_limits
        self._last_output = min(max(float(u), lo), hi)
        self._pending = True

    # --- the scan ----------------------------------------------------------------------------------------

    def step(self, setpoint: float, measurement: float, dt: float) -> PidOutput:
        """Advance one scan of ``dt`` seconds and return the output and its components."""
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"PID dt must be positive and finite, got {dt!r}")
        if not (math.isfinite(setpoint) and math.isfinite(measurement)):
            raise ValueError(f"PID setpoint and measurement must be finite, got {setpoint!r}, {measurement!r}")
        r = setpoint
        y = measurement
        p = self.kp * (self.b * r - y)
        # Filtered derivative, backward Euler: (Tf + dt)·D_k = Tf·D_{k−1} + Kd·(w_k − w_{k−1}).
        w = self.c * r - y
        dw = 0.0 if self._d_in is None else w - self._d_in
        d = (self.tf * self._d_prev + self.kd * dw) / (self.tf + dt)

        # The output may move only this far this scan (limits ∩ rate limit around the last output).
        lo, hi = self.output_limits
        last = self._last_output
        if self.rate_limit is not None:
            step_max = self.rate_limit * dt
            lo = max(lo, last - step_max)
            hi = min(hi, last + step_max)

        if self._mode is PidMode.MANUAL:
            target = self._manual
            out = lo if target < lo else hi if target > hi else target
            integral = out - p - d  # tracks the output, so the components add up to what is sent
            saturated = out != target
        elif self._pending:
            # Bumpless: the first scan after MANUAL or an override repeats the actual output. The derivative
            # restarts from this scan: a measurement jump across the hand-over (a restarted device, a long
            # outage) would otherwise be absorbed into the integral and take many scans to wind out.
            out = last
            d = 0.0
            integral = out - p
            saturated = False
        else:
            integral = self._integral + dt * self.ki * (r - y)
            u = p + integral + d
            if lo <= u <= hi:
                out = u
                saturated = False
            else:
                out = hi if u > hi else lo
                saturated = True
                if self.reset_time is not None:
                    # Reset feedback, implicit: Ti·(I_k − I_{k−1})/dt = out − d − I_k.
                    k = dt / self.reset_time
                    integral = (self._integral + k * (out - d)) / (1.0 + k)
                # Implicit back-calculation: I_k = I_cand + (dt/Tt)·(out − (p + I_k + d)).
                elif self.tracking_time != math.inf:
                    k = dt / self.tracking_time
                    integral = (integral + k * (out - p - d)) / (1.0 + k)
        if not (math.isfinite(out) and math.isfinite(integral) and math.isfinite(d)):
            raise ValueError(
                f"PID overflow: setpoint {setpoint!r} and measurement {measurement!r} are beyond float range"
            )
        self._pending = False
        self._integral = integral
        self._d_prev = d
        self._d_in = w
        self._last_output = out
        return PidOutput(out, p, integral, d, saturated)


@dataclass(frozen=True, slots=True)
class PidParams:
    """A configured PID (``phplc.strategy_config.PidConfig.to_params`` builds it; each field is documented there)."""

    kp: float
    ki: float
    kd: float
    derivative_filter_n: float
    tracking_time_s: float | None
    setpoint_weight_p: float
    setpoint_weight_d: float
    out_min: float
    out_max: float
    rate_limit_per_s: float | None
    anti_windup: Literal["back_calculation", "reset_feedback"] = "back_calculation"


def make_pid(p: PidParams, initial_output: float = 0.0) -> Pid:
    """The block ``p`` describes, starting from ``initial_output``."""
    return Pid(
        p.kp,
        p.ki,
        p.kd,
        setpoint_weight=p.setpoint_weight_p,
        derivative_setpoint_weight=p.setpoint_weight_d,
        filter_n=p.derivative_filter_n,
        tracking_time=p.tracking_time_s,
        output_limits=(p.out_min, p.out_max),
        rate_limit=p.rate_limit_per_s,
        initial_output=initial_output,
        anti_windup=p.anti_windup,
    )
