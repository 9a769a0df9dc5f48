"""Stem servo: the valve command that moves a lagging actuator to the wanted stem position in a set time.

The pilot's actuators follow their command as first-order lags, 48 s opening and 38.5 s closing (docs/plant-model.md;
a step test on the stem readback shows them). Where a flow loop closes around the valve, the PID hides that lag.
Where nothing does (the ``trim`` and ``direct`` structures), the pH loop sees the full lag, and an unbuffered tank,
whose share must be placed to a few thousandths of a percent of stroke, then overshoots and rings for minutes.
The stem position readback is the missing measurement. With it, the command that makes a first-order actuator of
lag τ move as a first-order response of time ``response_s`` towards the wanted position w is

    command = y + (τ / response_s)·(w − y)        (y: the stem readback)

τ is the opening lag when w > y and the closing lag otherwise. This is a proportional positioner whose gain is set by
the two time constants, with no integrator: a stem that stops short of w (play, stick-slip) leaves the error on the
command, which grows until the stem moves. Within ``deadband`` of w the command is w itself: there the gain would
only make the stem cycle across the compensated play, each cycle a jump of the command by the play. The backlash
compensator after it turns the command into what to write.
Without a usable readback the command is w itself: the open-loop behaviour of a valve without the servo. One
``step`` per scan; no clock, no I/O.
"""

from __future__ import annotations

import math

from .backlash import ValveCompensationParams

__all__ = ["StemServo", "make_servo"]


class StemServo:
    """``step(wanted, readback)`` → the actuator command; ``track(command, readback)`` → the wanted stem behind it."""

    __slots__ = ("close_gain", "deadband", "open_gain")

    def __init__(self, response_s: float, open_s: float, close_s: float, deadband: float = 0.0) -> None:
        if not (response_s > 0.0 and open_s > 0.0 and close_s > 0.0):
            raise ValueError(f"stem servo times must be > 0, got {response_s!r}, {open_s!r}, {close_s!r}")
        self.open_gain = open_s / response_s
        self.close_gain = close_s / response_s
        self.deadband = deadband

    def step(self, wanted: float, readback: float) -> float:
        if not math.isfinite(readback):
            return wanted
        error = wanted - readback
        if abs(error) <= self.deadband:
            return wanted
        return readback + (self.open_gain if error > 0.0 else self.close_gain) * error

    def track(self, command: float, readback: float) -> float:
        """The wanted position whose ``step`` is ``command`` at this readback (the inverse: the sign of the error is
        the sign of command − readback), so that a loop handed back after an override continues bumplessly."""
        if not math.isfinite(readback) or abs(command - readback) <= self.deadband:
            return command
        error = command - readback
        return readback + error / (self.open_gain if error > 0.0 else self.close_gain)


def make_servo(p: ValveCompensationParams) -> StemServo | None:
    """The valve's servo, or None when ``servo_s`` is 0 (off)."""
    if p.servo_s <= 0.0:
        return None
    return StemServo(p.servo_s, p.actuator_open_s, p.actuator_close_s, p.servo_deadband_pct)
