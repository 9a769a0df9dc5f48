"""``phplc commission`` on the plant: read the valves, the feed cells, test the valves' play and resolution, relay-test
both flow loops, record the tank, put the valves back.

The imperative shell of the commissioning method (``phplc.tools.commission`` is its pure core). Before anything is
written the valve commands are read back; whatever happens after (a relay test that does not oscillate, a bad
reading, SIGINT), the valves are written back to those commands before this returns or raises, and the error says
whether that write went through.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

from ..config import Config
from ..engine.clock import Clock, ConfigMismatch, RealtimeClock, prepare_lockstep
from ..io.modbus import TagIO
from .autotune import AutotuneError, AutotuneResult, AutotuneSettings, run_autotune, write_valves
from .commission import LoopName, UltimatePoint
from .valve_test import ValveSignature, ValveTest, ValveTestError, ValveTestSettings


class SessionError(RuntimeError):
    """Commissioning on the plant stopped. ``usage``: the I/O was missing or refused before anything was written
    (exit 2); otherwise a test failed (exit 1). ``restored``: the valves' commands were written back (None:
    nothing had been written)."""

    def __init__(self, message: str, *, usage: bool = False, restored: bool | None = None) -> None:
        super().__init__(message)
        self.usage = usage
        self.restored = restored


@dataclass(frozen=True, slots=True)
class RelayOptions:
    """How the flow loops are relay-tested (``phplc autotune``'s settings, applied to both)."""

    bias_pct: float = 50.0
    amplitude_pct: float = 40.0
    max_duration_s: float = 1200.0
    connect_wait_s: float = 5.0
    tank_test_s: float = 1200.0  # after the relay tests: the tank test's record, s (0: none)
    tank_valves: tuple[float, float] | None = None  # its valve commands (acid, base), %; None: the ones found
    valve_test: bool = True  # before the relay tests, each valve's play and resolution (needs position readbacks)
    valve_settings: ValveTestSettings = field(default_factory=ValveTestSettings)


@dataclass
class TankRecord:
    """The tank test: scan time, pH and both flows, every scan, with the valves held at the test's commands."""

    t_s: list[float] = field(default_factory=list)
    ph: list[float] = field(default_factory=list)
    acid_flow: list[float] = field(default_factory=list)
    base_flow: list[float] = field(default_factory=list)


@dataclass
class SessionResult:
    valves: tuple[float, float]  # the commands found (acid, base), %, written back at the end
    cells: tuple[float, float] | None  # the feed cells' mean readings (acid, base), mS/cm
    relays: dict[LoopName, AutotuneResult] = field(default_factory=dict)
    restored: bool = False
    tank: TankRecord | None = None  # the tank test's record (after the relay tests)
    valve_tests: dict[LoopName, ValveSignature] = field(default_factory=dict)
    valve_test_note: str = ""  # why a valve was not tested (no position readback bound), or ""

    def ultimate(self) -> dict[LoopName, UltimatePoint]:
        return {
            loop: UltimatePoint(
                loop,
                r.analysis.ku,
                r.analysis.pu_s,
                r.analysis.amplitude_pct,
                r.analysis.relay_amplitude_pct,
                r.analysis.cycles,
            )
            for loop, r in self.relays.items()
        }


CELL_WINDOW_S = 20.0
"""How long the feed cells are averaged at the start (with the valves left as found): their noise is filtered."""


def run_session(
    cfg: Config,
    *,
    relay: bool,
    options: RelayOptions = RelayOptions(),
    stop: threading.Event | None = None,
    progress: Callable[[str], None] | None = None,
) -> SessionResult:
    """Measure what the method needs on ``cfg``'s I/O; the valves end where they were found (see the module)."""
    say = progress or (lambda _msg: None)
    stop = stop or threading.Event()
    b = cfg.bindings
    if relay and b.acid_valve is None:
        raise SessionError("the relay tests drive both valves: needs bindings.acid_valve (or --no-relay)", usage=True)
    cell_tags = [b.acid_conductivity, b.base_conductivity]
    want_cells = cfg.strategy.feedforward.enabled and None not in cell_tags
    positions = _position_tags(cfg) if relay and options.valve_test else {}
    reads = [b.ph, b.acid_flow, b.base_flow, *(t for t in cell_tags if t is not None and want_cells)]
    reads += [t for t in positions.values() if t not in reads]
    io = TagIO(cfg, [cfg.tag(t) for t in reads])
    try:
        if not io.start(wait_s=options.connect_wait_s):
            names = ", ".join(f"{d.name} {d.host}:{d.port}" for d in cfg.devices)
            raise SessionError(
                f"the I/O did not answer within {options.connect_wait_s:g} s ({names}): nothing was written", usage=True
            )
        found = _read_valves(cfg, io)
        say(f"valves found at acid {found[0]:.2f} %, base {found[1]:.2f} %: they are put back at the end")
        result = SessionResult(found, None)
        try:
            if want_cells:
                result.cells = _read_cells(cfg, io, found, stop)
                say(f"feed cells: acid {result.cells[0]:.4g} mS/cm, base {result.cells[1]:.4g} mS/cm")
            if relay:
                # The valve test first, around where the controller will run the valves: the relay tests then move
                # the tank away from there, and the tank test has a span to fit.
                if options.valve_test:
                    missing = [loop for loop in ("acid", "base") if loop not in positions]
                    if missing:
                        result.valve_test_note = (
                            f"no valve test on {' and '.join(missing)}: no stem position readback bound "
                            f"(bindings.{missing[0]}_valve_position)"
                        )
                        say(result.valve_test_note)
                    if positions:
                        points = options.tank_valves or found
                        result.valve_tests = _valve_tests(cfg, io, positions, points, options.valve_settings, stop, say)
                for loop in ("acid", "base"):
                    result.relays[loop] = _relay(cfg, loop, found, options, stop, say)
                if options.tank_test_s > 0.0:
                    valves = options.tank_valves or found
                    say(
                        f"tank test: valves at acid {valves[0]:.2f} %, base {valves[1]:.2f} %, the tank recorded for "
                        f"{options.tank_test_s:g} s"
                    )
                    result.tank = _tank_test(cfg, io, valves, options.tank_test_s, stop)
        except BaseException as exc:
            restored = _restore(cfg, io, found)
            if isinstance(exc, SessionError):
                exc.restored = restored
                raise
            if isinstance(exc, AutotuneError | ValueError):
                raise SessionError(str(exc), restored=restored) from exc
            if isinstance(exc, ConfigMismatch):
                raise SessionError(str(exc), usage=True, restored=restored) from exc
            raise
        result.restored = _restore(cfg, io, found)
        if not result.restored:
            raise SessionError("the valves' commands could not be written back", restored=False)
        say(f"valves put back to acid {found[0]:.2f} %, base {found[1]:.2f} %")
        return result
    finally:
        io.close()


def _read_valves(cfg: Config, io: TagIO) -> tuple[float, float]:
    b = cfg.bindings
    values = []
    for tag in (b.acid_valve, b.base_valve):
        v = 0.0 if tag is None else io.read_tag(tag)
        if not math.isfinite(v):
            raise SessionError(f"cannot read the valve command {tag!r} back: nothing was written", usage=True)
        values.append(v)
    return values[0], values[1]


def _clock(cfg: Config, io: TagIO) -> Clock:
    return prepare_lockstep(cfg, io) if cfg.scan.clock == "lockstep" else RealtimeClock(cfg.scan.period_s)


def _read_cells(cfg: Config, io: TagIO, found: tuple[float, float], stop: threading.Event) -> tuple[float, float]:
    """The feed cells' mean over ``CELL_WINDOW_S`` of scans, the valves held where they were found."""
    b = cfg.bindings
    assert b.acid_conductivity is not None and b.base_conductivity is not None
    clock = _clock(cfg, io)
    clock.start()
    outputs = b.output_values(*found)
    sums, n = [0.0, 0.0], 0
    for _ in range(max(1, round(CELL_WINDOW_S / cfg.scan.period_s))):
        if stop.is_set():
            raise SessionError("interrupted")
        clock.wait()
        res = io.read_all()
        values = [res.values[b.acid_conductivity], res.values[b.base_conductivity]]
        if not res.comm_ok or not all(v.good for v in values):
            raise SessionError(f"bad feed cell reading ({'; '.join(res.failures) or 'quality'})")
        sums = [s + v.value for s, v in zip(sums, values, strict=True)]
        n += 1
        failures = io.write({**outputs, **clock.step_outputs()})
        clock.after_write(not failures)
        if failures:
            raise SessionError(f"output write failed ({'; '.join(failures)})")
    return sums[0] / n, sums[1] / n


def _tank_test(
    cfg: Config, io: TagIO, valves: tuple[float, float], duration_s: float, stop: threading.Event
) -> TankRecord:
    """Hold the valves at ``valves`` and record pH and flows (a bad pH reading is NaN, left out)."""
    b = cfg.bindings
    clock = _clock(cfg, io)
    clock.start()
    outputs = b.output_values(*valves)
    rec = TankRecord()
    for _ in range(max(1, round(duration_s / cfg.scan.period_s))):
        if stop.is_set():
            raise SessionError("interrupted")
        tick = clock.wait()
        res = io.read_all()
        flows = [res.values[b.acid_flow], res.values[b.base_flow]]
        if not res.comm_ok or not all(v.good for v in flows):
            raise SessionError(f"tank test: bad flow reading ({'; '.join(res.failures) or 'quality'})")
        ph = res.values[b.ph]
        rec.t_s.append(tick.t)
        rec.ph.append(ph.value if ph.good else math.nan)
        rec.acid_flow.append(flows[0].value)
        rec.base_flow.append(flows[1].value)
        failures = io.write({**outputs, **clock.step_outputs()})
        clock.after_write(not failures)
        if failures:
            raise SessionError(f"tank test: output write failed ({'; '.join(failures)})")
    return rec


def _position_tags(cfg: Config) -> dict[LoopName, str]:
    """The valves whose stem position readback is bound (and whose command is written)."""
    b = cfg.bindings
    out: dict[LoopName, str] = {}
    if b.acid_valve_position is not None and b.acid_valve is not None:
        out["acid"] = b.acid_valve_position
    if b.base_valve_position is not None:
        out["base"] = b.base_valve_position
    return out


def _valve_tests(
    cfg: Config,
    io: TagIO,
    positions: dict[LoopName, str],
    points: tuple[float, float],
    settings: ValveTestSettings,
    stop: threading.Event,
    say: Callable[[str], None],
) -> dict[LoopName, ValveSignature]:
    """Both valves' tests at once (each around its ``points`` command, the other valve's command held there when it
    is not tested), every scan their stem readbacks in and their commands out, bounded by the tests' longest."""
    b = cfg.bindings
    index = {"acid": 0, "base": 1}
    tests = {loop: ValveTest(loop, points[index[loop]], settings) for loop in positions}
    say(
        "valve test: "
        + "; ".join(f"{loop} valve around {t.point:.1f} %" for loop, t in tests.items())
        + " (steps, then a slow reversal each way: play, resolution, actuator lags)"
    )
    clock = _clock(cfg, io)
    clock.start()
    commands = list(points)
    for _ in range(max(1, round(settings.max_duration_s() / cfg.scan.period_s))):
        if stop.is_set():
            raise SessionError("interrupted")
        tick = clock.wait()
        res = io.read_all()
        for loop, test in tests.items():
            v = res.values[positions[loop]]
            if not res.comm_ok or not v.good:
                raise SessionError(
                    f"valve test: bad {loop} stem position reading ({'; '.join(res.failures) or 'quality'})"
                )
            try:
                commands[index[loop]] = test.step(tick.t, v.value)
            except ValveTestError as exc:
                raise SessionError(str(exc)) from exc
        failures = io.write({**b.output_values(*commands), **clock.step_outputs()})
        clock.after_write(not failures)
        if failures:
            raise SessionError(f"valve test: output write failed ({'; '.join(failures)})")
        if all(t.done for t in tests.values()):
            break
    else:
        late = ", ".join(f"{loop} ({t.phase})" for loop, t in tests.items() if not t.done)
        raise SessionError(f"valve test: not finished within {settings.max_duration_s():g} s: {late}")
    out = {loop: t.result for loop, t in tests.items() if t.result is not None}
    for loop, r in out.items():
        say(
            f"{loop} valve: play {r.backlash_pct(getattr(cfg.valves, loop).spans_stroke):.3g} %, resolution "
            f"{r.resolution_pct:.3g} %, lags "
            f"{r.tau_open_s:.3g} s opening / {r.tau_close_s:.3g} s closing ({r.duration_s:.0f} s)"
        )
    return out


def _relay(
    cfg: Config,
    loop: LoopName,
    found: tuple[float, float],
    o: RelayOptions,
    stop: threading.Event,
    say: Callable[[str], None],
) -> AutotuneResult:
    """One loop's relay test, the other valve held at the command it was found at; Tyreus–Luyben reported."""
    settings = AutotuneSettings(
        loop=loop,
        bias_pct=o.bias_pct,
        amplitude_pct=o.amplitude_pct,
        hold_pct=min(100.0, max(0.0, found[1] if loop == "acid" else found[0])),
        max_duration_s=o.max_duration_s,
        settle_max_s=min(600.0, o.max_duration_s),
        rule="tl-pid",
        connect_wait_s=o.connect_wait_s,
    )
    try:
        return run_autotune(cfg, settings, stop=stop, progress=say)
    except AutotuneError as exc:
        if not exc.comm or stop.is_set():
            raise
        # One lost request (a loaded host, a busy PLC) spoils a test but says nothing of the loop: once more.
        say(f"{loop} loop: {exc}; the test is repeated once")
    return run_autotune(cfg, settings, stop=stop, progress=say)


def _restore(cfg: Config, io: TagIO, found: tuple[float, float], retry_wait_s: float = 2.0) -> bool:
    """The valves back to the commands found."""
    return write_valves(cfg, io, *found, retry_wait_s)
