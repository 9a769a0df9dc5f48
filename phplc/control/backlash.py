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

A reversal left to the play is a residual play of up to ``min_reversal``, which an unbuffered tank at pH 7 cannot
afford (the share must be right to 2e-6 there, a few thousandths of a percent of stroke). A reversal of at least
``small_reversal`` is therefore also compensated once the command has stayed on its far side for
``small_reversal_s``: noise reverses the command for a scan or two, a correction for good; below
``small_reversal`` (the command's own noise) the play keeps it.

Where the command's 0–100 % spans the stem's travel *plus* the play (command 0 closes the valve, 100 opens it
fully, as the emulator's valves are built), stem and command also differ by the stretch (100 + b)/100: rising,
stem = (1 + b/100)·command − b; falling, stem = (1 + b/100)·command. ``spans_stroke`` inverts that exactly, so the
command the loop upstream asks for *is* the stem position, in either direction and from the first move on: a
settled valve is written the command that centres its play, which leaves it where it is.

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
    """One valve's play and stem servo (``phplc.strategy_config.ValveCompensation.to_params`` builds it; see there)."""

    backlash_pct: float
    min_reversal_pct: float
    min_step_pct: float
    small_reversal_pct: float = 0.0
    small_reversal_s: float = 0.0
    spans_stroke: bool = False
    servo_s: float = 0.0
    servo_deadband_pct: float = 0.0
    actuator_open_s: float = 0.0
    actuator_close_s: float = 0.0


@dataclass(frozen=True, slots=True)
class ValvesParams:
    """CV200 (acid) and CV210 (base)."""

    acid: ValveCompensationParams
    base: ValveCompensationParams


class BacklashCompensator:
    """``step(command, dt)`` → command to write; ``track(written)`` → the command that would have written it."""

    __slots__ = (
        "_against_s",
        "_direction",
        "_held",
        "_last",
        "high",
        "low",
        "min_reversal",
        "min_step",
        "small_reversal",
        "small_reversal_s",
        "spans_stroke",
        "width",
    )

    def __init__(
        self,
        width: float,
        *,
        min_reversal: float = 0.0,
        min_step: float = 0.0,
        small_reversal: float = 0.0,
        small_reversal_s: float = 0.0,
        spans_stroke: bool = False,
        output_limits: tuple[float, float] = (0.0, 100.0),
        initial: float = 0.0,
    ) -> None:
        if not width >= 0.0:
            raise ValueError(f"backlash width must be ≥ 0, got {width!r}")
        if not min_reversal >= 0.0:
            raise ValueError(f"min_reversal must be ≥ 0, got {min_reversal!r}")
        if not min_step >= 0.0:
            raise ValueError(f"min_step must be ≥ 0, got {min_step!r}")
        if not (small_reversal >= 0.0 and small_reversal_s >= 0.0):
            raise ValueError(f"small reversal size and time must be ≥ 0, got {small_reversal!r}, {small_reversal_s!r}")
        self.width = width
        self.min_reversal = min_reversal
        self.small_reversal = small_reversal
        self.small_reversal_s = small_reversal_s
        self.min_step = min_step
        self.spans_stroke = spans_stroke
        self.low, self.high = output_limits
        self._last = initial
        self._held = initial
        self._against_s = 0.0  # how long the command has stayed on the far side of a small reversal
        # 0: the play's state is unknown (a long-settled valve sits mid-gap); the first move chooses a side.
        self._direction = 0.0

    @property
    def direction(self) -> float:
        """+1 after a rise, −1 after a fall, 0 before the first move."""
        return self._direction

    def _out(self, command: float, direction: float) -> float:
        """The command to write for ``command`` with the play taken up on ``direction``'s side."""
        b = self.width
        if self.spans_stroke:
            return (command + 0.5 * b * (1.0 + direction)) / (1.0 + 0.01 * b)
        return command + 0.5 * b * direction

    def _command_for(self, written: float, direction: float) -> float:
        """The inverse of ``_out``."""
        b = self.width
        if self.spans_stroke:
            return written * (1.0 + 0.01 * b) - 0.5 * b * (1.0 + direction)
        return written - 0.5 * b * direction

    def step(self, command: float, dt: float = 0.0) -> float:
        if self.min_step > 0.0:
            if abs(command - self._held) < self.min_step and self.low < command < self.high:
                command = self._held
            else:
                self._held = command
        last = self._last
        if command > last + self.min_reversal or (command > last and self._direction > 0.0):
            self._direction = 1.0
            self._last = command
            self._against_s = 0.0
        elif command < last - self.min_reversal or (command < last and self._direction < 0.0):
            self._direction = -1.0
            self._last = command
            self._against_s = 0.0
        elif self.small_reversal_s > 0.0 and abs(command - last) >= self.small_reversal:
            # A small reversal (or a small first move): compensated once it has lasted.
            self._against_s += dt
            if self._against_s >= self.small_reversal_s - 0.5 * dt:  # so many scans, whatever the sum's rounding
                self._direction = 1.0 if command > last else -1.0
                self._last = command
                self._against_s = 0.0
        else:
            # A reversal within min_reversal, left to the play; the compensation keeps its side.
            self._against_s = 0.0
        out = self._out(command, self._direction)
        return self.low if out < self.low else self.high if out > self.high else out

    def track(self, written: float) -> float:
        """Something else (safety, an operator) wrote ``written``: follow it, and return the command that ``step``
        maps onto it, which the loop upstream tracks so that handing back is bumpless."""
        before = self._out(self._last, self._direction)
        if written > before:
            self._direction = 1.0
        elif written < before:
            self._direction = -1.0
        self._last = self._command_for(written, self._direction)
        self._held = self._last
        self._against_s = 0.0
        return self._last


def make_compensator(p: ValveCompensationParams, initial: float) -> BacklashCompensator:
    return BacklashCompensator(
        p.backlash_pct,
        min_reversal=p.min_reversal_pct,
        min_step=p.min_step_pct,
        small_reversal=p.small_reversal_pct,
        small_reversal_s=p.small_reversal_s,
        spans_stroke=p.spans_stroke,
        initial=initial,
    )
