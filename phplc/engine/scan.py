"""The scan engine: read inputs → run the program → write outputs → record → wait for the next deadline.

One engine on either clock (``phplc.engine.clock``): everything but the waiting is the same code, and in lockstep the
write of one scan may bring the next scan's inputs (FC 23: one transaction per scan). The record of
each scan is built by ``phplc.log.scanrecord``; the engine only hands it to the recorder and the listeners.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import structlog

from ..config import Config
from ..control.safety import Mode, OperatorRequest
from ..control.signals import ControllerInputs
from ..io.modbus import LinkStats, ReadResult, TagIO
from ..log.scanrecord import scan_record
from ..log.topics import EVENT_TOPIC, SCAN_TOPIC, STATS_TOPIC
from .clock import Clock, LockstepClock, Tick
from .controller import Controller, ControllerOutputs
from .timing import TimingStats

NAN = math.nan


class Recorder(Protocol):
    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any]) -> bool: ...
    def poll_failure(self) -> str | None: ...
    @property
    def dropped(self) -> int: ...


@dataclass
class OperatorInbox:
    """Thread-safe hand-over of operator requests to the scan: taken once, at the start of a scan."""

    _lock: threading.Lock = field(default_factory=threading.Lock)
    _setpoint: float | None = None
    _mode: Mode | None = None
    _manual: dict[str, float] = field(default_factory=dict)

    def post(self, *, setpoint: float | None = None, mode: Mode | None = None, **manual: float) -> None:
        with self._lock:
            if setpoint is not None:
                self._setpoint = setpoint
            if mode is not None:
                self._mode = mode
            self._manual.update(manual)

    def take(self) -> tuple[float | None, OperatorRequest | None]:
        with self._lock:
            sp, mode, manual = self._setpoint, self._mode, self._manual
            self._setpoint, self._mode, self._manual = None, None, {}
        if mode is None and not manual:
            return sp, None
        return sp, OperatorRequest(mode, manual.get("acid_valve"), manual.get("base_valve"))


class ScanEngine:
    """Runs the control program against the I/O on a clock, and hands every scan to the recorder."""

    def __init__(
        self,
        cfg: Config,
        io: TagIO,
        clock: Clock,
        *,
        recorder: Recorder | None = None,
        on_scan: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.io = io
        self.clock = clock
        self.recorder = recorder
        self.on_scan = on_scan
        # Called in the scan thread after every scan with the /scan record (watchdog pings, status for the operator
        # interface and metrics): each must be cheap and must not block.
        self.listeners: list[Callable[[dict[str, Any]], None]] = []
        self.controller = Controller(cfg)
        self.stats = TimingStats()
        self.inbox = OperatorInbox()
        self.log = structlog.get_logger("phplc.scan").bind(plant=cfg.plant.name)
        self.bindings: dict[str, str] = cfg.bindings.inputs()  # bound input role -> tag; unbound roles stay NaN
        self.last_record: dict[str, Any] | None = None
        self.first_good_scan = threading.Event()
        self._mode: Mode | None = None
        self._comm_ok_prev = True
        self._recording_ok = True
        self._next_stats_t = cfg.scan.stats_interval_s
        self.alarms: tuple[str, ...] = ()
        self._band = {"lo": cfg.safety.ph_low_alarm, "hi": cfg.safety.ph_high_alarm}
        self._t = 0.0  # the current scan's time, for now_ns
        self._virtual = isinstance(clock, LockstepClock)
        # Lockstep: the inputs the last scan's FC 23 read after its step (nothing moves the plant between scans),
        # so a scan is one transaction; None: read them (the first scan, a device without FC 23, a failed one).
        self._next_read: ReadResult | None = None
        # The run's wall-clock start: every channel's log time is epoch_ns + scan time (s → ns), so Foxglove sees
        # one timeline. Real time: the wall clock at each scan's deadline; lockstep: the start plus plant time.
        self.epoch_ns = time.time_ns()

    def log_time_ns(self, t: float) -> int:
        """Log and publish time of a message about scan time ``t`` (nanoseconds since the Unix epoch)."""
        return self.epoch_ns + round(t * 1e9)

    def now_ns(self) -> int:
        """Now on the log's time base, for messages not tied to a scan (the /log mirror): the wall clock in real
        time, the current scan's plant time in lockstep (which runs faster than the wall clock)."""
        return self.log_time_ns(self._t) if self._virtual else time.time_ns()

    # -- events ----------------------------------------------------------------------------------------------------
    def event(self, t: float, kind: str, **fields: Any) -> None:
        msg = {"t": t, "kind": kind, **fields}
        self.log.info(kind, t=t, **fields)
        if self.recorder is not None:
            self.recorder.write(EVENT_TOPIC, self.log_time_ns(t), msg)

    # -- one scan --------------------------------------------------------------------------------------------------
    def scan_once(self) -> dict[str, Any]:
        tick = self.clock.wait()
        self._t = tick.t
        t_start = time.perf_counter()
        read = self._next_read or self.io.read_all()
        self._next_read = None
        values = read.values

        def v(tag: str) -> float:
            tv = values[tag]
            return tv.value if tv.good else NAN

        sp_override, op = self.inbox.take()
        x = ControllerInputs(
            t=tick.t,
            dt=self.clock.period,
            **{role: v(tag) for role, tag in self.bindings.items()},
            comm_ok=read.comm_ok,
            recording_ok=self._recording_ok,
            setpoint_override=sp_override,
            operator=op,
        )
        y = self.controller.step(x)
        outputs = {**self.cfg.bindings.output_values(y.acid_valve, y.base_valve), **self.clock.step_outputs()}
        if self._virtual:  # one FC 23 where the device allows it: the step's write returns the next scan's inputs
            failures, self._next_read = self.io.write_read(outputs, skip=read.lost)
        else:
            failures = self.io.write(outputs, skip=read.lost)
        self.clock.after_write(not failures)
        exec_s = time.perf_counter() - t_start
        self.stats.add(tick.latency_s, exec_s, tick.missed)
        rec = scan_record(
            tick,
            x,
            y,
            values,
            self.bindings,
            latency_s=tick.latency_s,
            exec_s=exec_s,
            overruns=self.stats.overruns,
            write_ok=not failures,
            band=self._band,
        )
        if self.recorder is not None:
            self.recorder.write(SCAN_TOPIC, self.log_time_ns(tick.t), rec)
        self._events(tick, y, read.comm_ok, read.failures + failures, sp_override, op)
        self.last_record = rec
        self.alarms = y.safety.alarms
        if y.safety.mode is Mode.AUTO and read.comm_ok and not self.first_good_scan.is_set() and not failures:
            self.first_good_scan.set()
        if self.on_scan is not None:
            self.on_scan(rec)
        for listener in self.listeners:
            listener(rec)
        return rec

    def _events(
        self,
        tick: Tick,
        y: ControllerOutputs,
        comm_ok: bool,
        failures: list[str],
        sp_override: float | None,
        op: OperatorRequest | None,
    ) -> None:
        t = tick.t
        mode = y.safety.mode
        if mode is not self._mode:
            self.event(t, "mode_change", mode=mode.value, previous=None if self._mode is None else self._mode.value)
            self._mode = mode
        for name in y.safety.raised:
            self.event(t, "alarm_raised", alarm=name)
        for name in y.safety.cleared:
            self.event(t, "alarm_cleared", alarm=name)
        if comm_ok != self._comm_ok_prev or (failures and self._comm_ok_prev):
            if failures:
                self.event(t, "comm_error", failures=failures[:8])
            else:
                self.event(t, "comm_restored")
            self._comm_ok_prev = comm_ok and not failures
        if sp_override is not None or op is not None:
            self.event(
                t,
                "operator_request",
                setpoint=sp_override,
                mode=None if op is None or op.mode is None else op.mode.value,
                acid_valve=None if op is None else op.manual_acid_valve,
                base_valve=None if op is None else op.manual_base_valve,
            )
        if tick.missed:
            self.event(t, "overrun", missed_periods=tick.missed)
        if self.recorder is not None:
            failure = self.recorder.poll_failure()
            if failure:
                self.event(t, "recorder_failed", error=failure)
                self._recording_ok = False  # from the next scan on: the `recording_failed` alarm, until restart
        if t >= self._next_stats_t:
            self._next_stats_t += self.cfg.scan.stats_interval_s
            stats = self.stats.summary()
            if self.recorder is not None:
                stats["record_dropped"] = self.recorder.dropped
                self.recorder.write(STATS_TOPIC, self.log_time_ns(t), {"t": t, **stats})
            self.log.info("scan_stats", t=t, **stats)

    # -- the loop --------------------------------------------------------------------------------------------------
    def run(self, *, duration_s: float | None = None, stop: threading.Event | None = None) -> None:
        """Scan until ``stop`` is set or ``duration_s`` of scan time has passed."""
        stop = stop or threading.Event()
        max_scans = None if duration_s is None else math.floor(duration_s / self.clock.period + 1e-9)
        self.clock.start()
        self._next_read = None
        self.epoch_ns = time.time_ns()  # paired with the clock's start: scan k's deadline is epoch + k·period
        n = 0
        while not stop.is_set() and (max_scans is None or n < max_scans):
            self.scan_once()
            n += 1

    def link_status(self) -> dict[str, tuple[LinkStats, bool]]:
        """The I/O links' counters and state, for the metrics endpoint (read from its thread: plain integers)."""
        return self.io.link_status()

    def write_safe_outputs(self) -> list[str]:
        """Drive the valves to their safe positions (shutdown, fatal error)."""
        s = self.cfg.safety
        self._next_read = None  # the plant may change before another scan reads it
        return self.io.write(self.cfg.bindings.output_values(s.safe_acid_valve, s.safe_base_valve))
