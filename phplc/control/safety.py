"""Safety: mode logic (AUTO / MANUAL / FAILSAFE), output overrides and alarms. A pure function block.

It runs after the strategy and has the last word on what reaches the valves: after ``comm_loss_scans`` consecutive
scans in which the device was unreachable or a value the strategy needs had bad quality, it drives the valves to
their safe positions and raises the ``failsafe`` alarm; it goes back to the previous mode only after
``recover_scans`` consecutive good scans (the strategy tracks the safe outputs meanwhile, so the return is bumpless).
Whatever the mode, nothing non-finite or outside 0–100 % ever leaves this block.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from .perscan import per_scan


@dataclass(frozen=True, slots=True)
class SafetyParams:
    """The block's settings (built by ``phplc.config.SafetyConfig.to_params``, where each is documented)."""

    comm_loss_scans: int
    recover_scans: int
    safe_acid_valve: float
    safe_base_valve: float
    ph_high_alarm: float
    ph_low_alarm: float
    alarm_deadband: float
    valve_discrepancy_pct: float
    valve_discrepancy_s: float


class Mode(StrEnum):
    AUTO = "auto"
    MANUAL = "manual"
    FAILSAFE = "failsafe"


@per_scan
class SafetyInputs:
    comm_ok: bool  # every device answered this scan
    ph: float  # NaN when bad
    acid_flow_ok: bool
    base_flow_ok: bool
    acid_valve_position: float = math.nan  # position feedback, NaN when absent or bad
    base_valve_position: float = math.nan
    uses_flows: bool = True  # the `fuzzy` strategy needs no flow measurement
    recording_ok: bool = True  # False once the scan log has failed (disk full, I/O error): an alarm, not a trip


@per_scan
class OperatorRequest:
    """What an operator asked for this scan (from the operator interface); all optional."""

    mode: Mode | None = None  # AUTO or MANUAL; FAILSAFE cannot be requested, only entered
    manual_acid_valve: float | None = None
    manual_base_valve: float | None = None


@per_scan
class SafetyOutput:
    mode: Mode
    acid_valve: float
    base_valve: float
    overridden: bool  # the strategy's outputs were replaced (failsafe, manual or a non-finite value)
    alarms: tuple[str, ...]  # active alarms, sorted
    raised: tuple[str, ...]  # alarms raised this scan
    cleared: tuple[str, ...]  # alarms cleared this scan
    bad_scans: int
    good_scans: int


def _valve(x: float, fallback: float) -> float:
    if not math.isfinite(x):
        return fallback
    return 0.0 if x < 0.0 else 100.0 if x > 100.0 else x


class Safety:
    __slots__ = (
        "_active",
        "_bad",
        "_disc",
        "_disc_s",
        "_good",
        "_high_clear",
        "_last_cmd",
        "_low_clear",
        "_manual",
        "_mode",
        "_resume",
        "_safe",
        "_sorted",
        "cfg",
    )

    def __init__(self, cfg: SafetyParams, initial: tuple[float, float] = (0.0, 0.0)) -> None:
        self.cfg = cfg
        self._mode = Mode.AUTO
        self._resume = Mode.AUTO  # where FAILSAFE returns to
        self._bad = 0
        self._good = 0
        self._active: set[str] = set()
        self._sorted: tuple[str, ...] = ()
        # Clamped like every output: the initial values come from PID limits, which need not be 0–100 %.
        initial = (_valve(initial[0], 0.0), _valve(initial[1], 0.0))
        self._manual = initial
        self._last_cmd = initial
        self._disc = [0.0, 0.0]
        # Derived once from the (frozen) settings, not every scan.
        self._safe = (cfg.safe_acid_valve, cfg.safe_base_valve)
        self._high_clear = cfg.ph_high_alarm - cfg.alarm_deadband
        self._low_clear = cfg.ph_low_alarm + cfg.alarm_deadband
        # Tolerance: dt summed over a few hundred scans falls short of the exact time by rounding.
        self._disc_s = cfg.valve_discrepancy_s * (1.0 - 1e-9)

    @property
    def mode(self) -> Mode:
        return self._mode

    def step(
        self, x: SafetyInputs, requested: tuple[float, float], dt: float, op: OperatorRequest | None = None
    ) -> SafetyOutput:
        cfg = self.cfg
        ph_ok = math.isfinite(x.ph)
        healthy = x.comm_ok and ph_ok and (not x.uses_flows or (x.acid_flow_ok and x.base_flow_ok))
        if healthy:
            self._good += 1
            self._bad = 0
        else:
            self._bad += 1
            self._good = 0

        if op is not None:
            # The mode first: entering MANUAL holds what the valves have, and manual values sent in the same
            # request then apply on top instead of being overwritten by the hold.
            if op.mode in (Mode.AUTO, Mode.MANUAL):
                if self._mode is Mode.FAILSAFE:
                    self._resume = op.mode
                else:
                    if op.mode is Mode.MANUAL and self._mode is Mode.AUTO:
                        self._manual = self._last_cmd  # bumpless into MANUAL: hold what the valves have
                    self._mode = op.mode
            if op.manual_acid_valve is not None or op.manual_base_valve is not None:
                a, b = self._manual
                self._manual = (
                    a if op.manual_acid_valve is None else _valve(op.manual_acid_valve, a),
                    b if op.manual_base_valve is None else _valve(op.manual_base_valve, b),
                )

        safe = self._safe
        if self._mode is not Mode.FAILSAFE and self._bad >= cfg.comm_loss_scans:
            self._resume = self._mode
            self._mode = Mode.FAILSAFE
            # A return to MANUAL (resumed, or requested meanwhile) holds the safe positions, not a stale
            # pre-trip manual value the valves would otherwise jump to when communication comes back.
            self._manual = safe
        elif self._mode is Mode.FAILSAFE and self._good >= cfg.recover_scans:
            self._mode = self._resume

        if self._mode is Mode.FAILSAFE:
            out = safe
        elif self._mode is Mode.MANUAL:
            out = self._manual
        else:
            out = (_valve(requested[0], safe[0]), _valve(requested[1], safe[1]))
        # Not in AUTO, the strategy is overridden even when it asks for what the valves get (as it will once it
        # tracks them): it must keep being told, so that the first AUTO scan starts from the valves.
        overridden = self._mode is not Mode.AUTO or out != requested

        alarms = set()
        if self._mode is Mode.FAILSAFE:
            alarms.add("failsafe")
        if not x.comm_ok:
            alarms.add("comm_loss")
        if not ph_ok:
            alarms.add("bad_ph")
        if x.uses_flows and not x.acid_flow_ok:
            alarms.add("bad_acid_flow")
        if x.uses_flows and not x.base_flow_ok:
            alarms.add("bad_base_flow")
        if not x.recording_ok:
            alarms.add("recording_failed")
        active = self._active
        ph = x.ph
        if ph_ok:  # hysteresis: raised beyond the limit, held until back inside it by the deadband
            if ph > cfg.ph_high_alarm or ("ph_high" in active and not ph < self._high_clear):
                alarms.add("ph_high")
            if ph < cfg.ph_low_alarm or ("ph_low" in active and not ph > self._low_clear):
                alarms.add("ph_low")
        elif "ph_high" in active or "ph_low" in active:
            alarms |= active & {"ph_high", "ph_low"}
        disc, last = self._disc, self._last_cmd
        pos = x.acid_valve_position
        disc[0] = disc[0] + dt if math.isfinite(pos) and abs(pos - last[0]) > cfg.valve_discrepancy_pct else 0.0
        if disc[0] >= self._disc_s:
            alarms.add("acid_valve_discrepancy")
        pos = x.base_valve_position
        disc[1] = disc[1] + dt if math.isfinite(pos) and abs(pos - last[1]) > cfg.valve_discrepancy_pct else 0.0
        if disc[1] >= self._disc_s:
            alarms.add("base_valve_discrepancy")

        raised: tuple[str, ...] = ()
        cleared: tuple[str, ...] = ()
        if alarms != self._active:  # the usual scan changes nothing: the sorted tuple is reused
            raised = tuple(sorted(alarms - self._active))
            cleared = tuple(sorted(self._active - alarms))
            self._active = alarms
            self._sorted = tuple(sorted(alarms))
        self._last_cmd = out
        # Positional (mode, acid_valve, base_valve, overridden, alarms, raised, cleared, bad_scans, good_scans):
        # keyword construction costs about 3× more, every scan.
        return SafetyOutput(
            self._mode, out[0], out[1], overridden, self._sorted, raised, cleared, self._bad, self._good
        )
