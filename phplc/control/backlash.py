"""Valve backlash compensation: the inverse of the play between a valve's command and its stem.

A valve with backlash (play) of width ``b`` leaves its stem still when the command reverses, until the command has
travelled ``b`` back (paper Fig. 6: 2–6 % difference between opening and closing). A flow loop with integral
action around such a valve limit-cycles, and at pH 7 that cycle alone takes the pH out of 7 ± 1 (docs/strategy.md,
``make ph7-study``). The inverse is simple: add ``b/2`` while the command rises and subtract it while it falls, so
the stem follows the command as if there were no play. The jump on each reversal takes up the play; the stem does
not jump.

The block is deliberately tolerant of a wrong ``b``: a loop whose command jitters (noise through the PID) reverses
often, and a mismatch then becomes a small dither rather than a cycle — ±20 % error in ``b`` changes nothing
measurable on the emulator. Reversals smaller than ``min_reversal`` are left to the play, so the compensation can be
kept from chattering on noise.

A stem with stick-slip (resolution ``r``) moves only once its command has moved more than ``r``; smaller moves only
make the actuator hunt. ``min_step`` holds the written command until the loop's output has left it by that much, so a
noisy loop writes fewer, meaningful moves; the loop's own state is untouched, so nothing winds up. One ``step`` per
scan; no clock, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["BacklashCompensator", "ValveCompensationParams", "ValvesParams", "make_compensator"]


@dataclass(frozen=True, slots=True)
class ValveCompensationParams:
    """One valve's play (``phplc.config.ValveCompensation.to_params`` builds it; the fields are documented there)."""

    backlash_pct: float
    min_reversal_pct: float
    min_step_pct: float


@dataclass(frozen=True, slots=True)
class ValvesParams:
    """CV200 (acid) and CV210 (base)."""

    acid: ValveCompensationParams
    base: ValveCompensationParams


class BacklashCompensator:
    """``step(command)`` → command to write; ``track(written)`` → the command that would have written it."""

    __slots__ = ("_direction", "_held", "_last", "high", "low", "min_reversal", "min_step", "width")

    def __init__(
        self,
        width: float,
        *,
        min_reversal: float = 0.0,
        min_step: float = 0.0,
        output_limits: tuple[float, float] = (0.0, 100.0),
        initial: float = 0.0,
    ) -> None:
        if not width >= 0.0:
            raise ValueError(f"backlash width must be ≥ 0, got {width!r}")
        if not min_reversal >= 0.0:
            raise ValueError(f"min_reversal must be ≥ 0, got {min_reversal!r}")
        if not min_step >= 0.0:
            raise ValueError(f"min_step must be ≥ 0, got {min_step!r}")
        self.width = width
        self.min_reversal = min_reversal
        self.min_step = min_step
        self.low, self.high = output_limits
        self._last = initial
        self._held = initial
        # 0: the play's state is unknown (a long-settled valve sits mid-gap); the first move chooses a side.
        self._direction = 0.0

    @property
    def direction(self) -> float:
        """+1 after a rise, −1 after a fall, 0 before the first move."""
        return self._direction

    def step(self, command: float) -> float:
        if self.min_step > 0.0:
            if abs(command - self._held) < self.min_step and self.low < command < self.high:
                command = self._held
            else:
                self._held = command
        last = self._last
        if command > last + self.min_reversal or (command > last and self._direction > 0.0):
            self._direction = 1.0
            self._last = command
        elif command < last - self.min_reversal or (command < last and self._direction < 0.0):
            self._direction = -1.0
            self._last = command
        # else: a reversal within min_reversal, left to the play; the compensation keeps its side.
        out = command + 0.5 * self.width * self._direction
        return self.low if out < self.low else self.high if out > self.high else out

    def track(self, written: float) -> float:
        """Something else (safety, an operator) wrote ``written``: follow it, and return the command that ``step``
        maps onto it, which the loop upstream tracks so that handing back is bumpless."""
        before = self._last + 0.5 * self.width * self._direction
        if written > before:
            self._direction = 1.0
        elif written < before:
            self._direction = -1.0
        self._last = written - 0.5 * self.width * self._direction
        self._held = self._last
        return self._last


def make_compensator(p: ValveCompensationParams, initial: float) -> BacklashCompensator:
    return BacklashCompensator(
        p.backlash_pct, min_reversal=p.min_reversal_pct, min_step=p.min_step_pct, initial=initial
    )
