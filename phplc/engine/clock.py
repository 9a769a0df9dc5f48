"""The scan's clocks: real time (absolute monotonic deadlines, overruns counted and skipped) and lockstep.

``RealtimeClock`` sleeps until absolute deadlines on the monotonic clock (no drift); a scan that overruns is
counted and the missed periods are skipped, never run back to back. ``LockstepClock`` never sleeps: scan time is
virtual (scans × period), and each scan's output write also advances the emulator by one period through its step
register, in the same request as the valve commands (an FC 23 that also reads back the stepped plant's inputs,
where the device allows it: ``TagIO.write_read``). The engine takes either as an argument.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Protocol

from ..config import Config
from ..control.perscan import per_scan
from ..io.modbus import TagIO


class ConfigMismatch(Exception):
    """The I/O does not match the config (e.g. the emulator's lockstep step differs from our scan period)."""


@per_scan
class Tick:
    index: int  # scan number from 0
    t: float  # scan time, s since start
    latency_s: float  # how late the scan woke after its deadline (0 in lockstep)
    missed: int  # whole periods skipped before this scan because the previous one overran


class Clock(Protocol):
    period: float

    def start(self) -> None: ...
    def wait(self) -> Tick: ...
    def step_outputs(self) -> dict[str, float]: ...
    def after_write(self, ok: bool) -> None: ...


class RealtimeClock:
    """Absolute deadlines t0 + k·period on ``time.monotonic``; late scans skip the periods they missed."""

    def __init__(
        self,
        period: float,
        *,
        now: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.period = period
        self._now = now
        self._sleep = sleep
        self._t0 = 0.0
        self._k = 0
        self._index = 0

    def start(self) -> None:
        self._t0 = self._now()
        self._k = 0
        self._index = 0

    def wait(self) -> Tick:
        deadline = self._t0 + self._k * self.period
        delay = deadline - self._now()
        if delay > 0:
            self._sleep(delay)
        woke = self._now()
        late = woke - deadline
        missed = 0
        if late >= self.period:  # overrun: skip to the latest deadline already passed
            missed = int(late // self.period)
            self._k += missed
            deadline = self._t0 + self._k * self.period
            late = woke - deadline
        tick = Tick(self._index, self._k * self.period, max(0.0, late), missed)
        self._k += 1
        self._index += 1
        return tick

    def step_outputs(self) -> dict[str, float]:
        return {}

    def after_write(self, ok: bool) -> None:
        return None


class LockstepClock:
    """Virtual time; each scan's write carries ``step += 1`` so the emulator advances exactly one period."""

    def __init__(self, period: float, step_tag: str, *, sleep: Callable[[float], None] = time.sleep) -> None:
        self.period = period
        self.step_tag = step_tag
        self.counter = 0
        self._index = 0
        self._sleep = sleep
        self._pending_pause = False

    def start(self) -> None:
        self._index = 0

    def wait(self) -> Tick:
        if self._pending_pause:  # the emulator is unreachable: pace at the real period instead of spinning
            self._sleep(self.period)
            self._pending_pause = False
        tick = Tick(self._index, self._index * self.period, 0.0, 0)
        self._index += 1
        return tick

    def step_outputs(self) -> dict[str, float]:
        return {self.step_tag: float((self.counter + 1) % 65536)}

    def after_write(self, ok: bool) -> None:
        if ok:
            self.counter = (self.counter + 1) % 65536
        else:
            self._pending_pause = True


def prepare_lockstep(cfg: Config, io: TagIO) -> LockstepClock:
    """Check (and by default set) the emulator's step length to our period; read its step counter."""
    ls = cfg.scan.lockstep
    assert ls is not None
    period_ms = round(cfg.scan.period_s * 1000)
    if abs(period_ms / 1000 - cfg.scan.period_s) > 1e-9:
        raise ConfigMismatch(f"scan.period_s {cfg.scan.period_s} is not a whole number of milliseconds")
    if ls.set_step_dt:
        failures = io.write({ls.step_dt_tag: float(period_ms)})
        if failures:
            raise ConfigMismatch(f"cannot set the emulator's step length: {failures}")
    step_dt = io.read_tag(ls.step_dt_tag)
    if step_dt != period_ms:
        raise ConfigMismatch(
            f"emulator step length is {step_dt} ms but scan.period_s is {cfg.scan.period_s} s: refusing to run"
        )
    counter = io.read_tag(ls.step_tag)
    if not math.isfinite(counter):
        raise ConfigMismatch("cannot read the emulator's step counter")
    clock = LockstepClock(cfg.scan.period_s, ls.step_tag)
    clock.counter = int(counter)
    return clock
