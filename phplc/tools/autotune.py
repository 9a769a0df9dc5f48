"""``phplc autotune``: Åström–Hägglund relay-feedback tuning of one flow loop over the real I/O.

The paper found each flow loop's ultimate point by hand (P-only, raise the gain until the oscillation is sustained:
G = 18, P = 33 s) and took Ziegler–Nichols gains from it. A relay in the loop finds the same point in a few cycles,
without ever driving the loop unstable: the valve is switched between bias ± d by the sign of the flow error, the
loop settles into a limit cycle at (nearly) the frequency where the process lags 180°, and the describing function
of the relay gives the gain there, Ku = 4d/(πa).

Three layers, as everywhere in phplc: ``phplc.control.relay.Relay`` is a pure function block (state + ``step``),
and ``phplc.tools.relay_analysis.analyze_relay`` a pure function of the recorded series; :func:`run_autotune` is the
imperative shell that drives them against the configured devices (lockstep or real time) and always leaves the
valves at the configured safe positions; ``phplc.cli.autotune`` is the command line.
"""

from __future__ import annotations

import csv
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..config import Config
from ..control.pid import PidGains
from ..control.relay import Relay
from ..engine.clock import Clock, ConfigMismatch, RealtimeClock, prepare_lockstep
from ..io.modbus import TagIO
from ..strategy_config import PidConfig
from .relay_analysis import (
    TUNING_RULES,
    Estimator,
    LoopName,
    RelayAnalysis,
    RelayNotSettled,
    analyze_relay,
    toml_snippet,
    tunings,
)


class AutotuneError(RuntimeError):
    """The experiment was aborted or gave no result; the valves were (``safe_outputs_written``) left safe."""

    def __init__(self, message: str, *, comm: bool = False) -> None:
        super().__init__(message)
        self.safe_outputs_written: bool | None = None
        self.comm = comm  # aborted by a failed read or write (the link), not by the loop: worth a repeat


@dataclass(frozen=True, slots=True)
class AutotuneSettings:
    """How to run the experiment on one loop (see ``phplc autotune --help`` for the why of each)."""

    loop: LoopName
    bias_pct: float = 50.0
    amplitude_pct: float = 40.0
    hysteresis_pct: float = 0.05
    hold_pct: float | None = None  # None: leave the other valve at its current command
    setpoint_pct: float | None = None  # None: the flow settled at the bias
    max_duration_s: float = 1200.0
    settle_window_s: float = 30.0
    settle_band_pct: float = 0.25
    settle_max_s: float = 600.0
    discard_cycles: int = 2
    cycles: int = 4
    estimator: Estimator = "fundamental"
    max_period_spread: float = 0.05
    max_amplitude_spread: float = 0.05
    rule: str = "zn-pid"
    connect_wait_s: float = 5.0


@dataclass(frozen=True, slots=True)
class AutotuneResult:
    loop: LoopName
    clock: str
    analysis: RelayAnalysis
    gains: dict[str, PidGains]
    rule: str
    setpoint_pct: float
    bias_pct: float
    hold_pct: float
    settle_s: float
    duration_s: float
    safe_outputs_written: bool
    samples: int

    @property
    def toml(self) -> str:
        a = self.analysis
        return toml_snippet(self.loop, self.gains[self.rule], rule=self.rule, ku=a.ku, pu=a.pu_s)

    def to_json(self) -> dict[str, Any]:
        a = self.analysis
        return {
            "loop": self.loop,
            "clock": self.clock,
            "ku": a.ku,
            "pu_s": a.pu_s,
            "amplitude_pct": a.amplitude_pct,
            "cycles": a.cycles,
            "analysis": asdict(a),
            "gains": {k: asdict(g) for k, g in self.gains.items()},
            "rule": self.rule,
            "toml": self.toml,
            "setpoint_pct": self.setpoint_pct,
            "bias_pct": self.bias_pct,
            "hold_pct": self.hold_pct,
            "settle_s": self.settle_s,
            "duration_s": self.duration_s,
            "samples": self.samples,
            "safe_outputs_written": self.safe_outputs_written,
        }


@dataclass
class _Series:
    phase: list[str] = field(default_factory=list)
    t: list[float] = field(default_factory=list)
    pv: list[float] = field(default_factory=list)
    u: list[float] = field(default_factory=list)

    def add(self, phase: str, t: float, pv: float, u: float) -> None:
        self.phase.append(phase)
        self.t.append(t)
        self.pv.append(pv)
        self.u.append(u)

    def write_csv(self, path: Path) -> None:
        with path.open("w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["phase", "t_s", "pv_pct", "valve_pct"])
            for row in zip(self.phase, self.t, self.pv, self.u, strict=True):
                w.writerow([row[0], f"{row[1]:.3f}", f"{row[2]:.5f}", f"{row[3]:.3f}"])


def _loop_pid(cfg: Config, loop: LoopName) -> PidConfig:
    return cfg.flow_loops.acid if loop == "acid" else cfg.flow_loops.base


def _write_safe(cfg: Config, io: TagIO, retry_wait_s: float = 2.0) -> bool:
    """Both valves to ``safety.safe_*_valve``; after a comm failure, once more when the links are back."""
    return write_valves(cfg, io, cfg.safety.safe_acid_valve, cfg.safety.safe_base_valve, retry_wait_s)


def write_valves(cfg: Config, io: TagIO, acid: float, base: float, retry_wait_s: float = 2.0) -> bool:
    """Both valves to these commands, the way out of a test (True if written): after a comm failure, once more when
    the links are back; never raises over the error that brought it here."""
    outputs = cfg.bindings.output_values(acid, base)
    try:
        if not io.write(outputs):
            return True
        deadline = time.monotonic() + retry_wait_s
        for link in io.links.values():
            link.wait_up(max(0.0, deadline - time.monotonic()))
        return not io.write(outputs)
    except Exception:  # the shutdown path must not raise over the original error
        return False


def run_autotune(
    cfg: Config,
    settings: AutotuneSettings,
    *,
    stop: threading.Event | None = None,
    progress: Callable[[str], None] | None = None,
    record_csv: Path | None = None,
    on_scan_time: Callable[[float], None] | None = None,
) -> AutotuneResult:
    """Run the relay experiment on ``settings.loop`` with ``cfg``'s devices and clock; valves end safe.

    The other valve is held (``hold_pct``, or its current command read back); the tested valve goes to the bias
    and the flow is left to settle (its spread over ``settle_window_s`` within ``settle_band_pct``); then the relay
    runs until the last ``cycles`` cycles agree or ``max_duration_s`` of scan time (settling included) has passed.
    Any bad-quality flow reading, failed read or failed write aborts at once: a relay test with a hole in it is
    not a measurement. Raises :class:`AutotuneError` (with ``safe_outputs_written`` set) on abort or no result.
    ``progress`` gets the phase messages, ``on_scan_time`` every scan's time (for a progress bar).
    """
    say = progress or (lambda _msg: None)
    stop = stop or threading.Event()
    loop = settings.loop
    b = cfg.bindings
    if b.acid_valve is None:
        raise AutotuneError("autotune drives one valve and holds the other: needs bindings.acid_valve")
    flow_tag = b.acid_flow if loop == "acid" else b.base_flow
    valve_tag = b.acid_valve if loop == "acid" else b.base_valve
    held_tag = b.base_valve if loop == "acid" else b.acid_valve
    held_pos = b.base_valve_position if loop == "acid" else b.acid_valve_position
    pid_cfg = _loop_pid(cfg, loop)
    limits = (pid_cfg.out_min, pid_cfg.out_max)
    # Validate the relay before touching the plant.
    Relay(50.0, bias_pct=settings.bias_pct, amplitude_pct=settings.amplitude_pct, output_limits=limits)
    if settings.rule not in TUNING_RULES:
        raise AutotuneError(f"unknown tuning rule {settings.rule!r}; known: {', '.join(TUNING_RULES)}")
    if settings.hold_pct is not None and not 0.0 <= settings.hold_pct <= 100.0:
        raise AutotuneError(f"--hold {settings.hold_pct} is outside 0–100 %")

    series = _Series()
    io = TagIO(cfg, [cfg.tag(flow_tag)])
    try:
        outcome = _experiment(
            cfg, settings, io, series, stop, say, flow_tag, valve_tag, held_tag, held_pos, on_scan_time
        )
    except BaseException as exc:
        safe = _write_safe(cfg, io)
        io.close()
        if record_csv is not None:
            series.write_csv(record_csv)
        if isinstance(exc, AutotuneError):
            exc.safe_outputs_written = safe
        elif isinstance(exc, ConfigMismatch):
            err = AutotuneError(str(exc))
            err.safe_outputs_written = safe
            raise err from exc
        raise
    safe = _write_safe(cfg, io)
    io.close()
    if record_csv is not None:
        series.write_csv(record_csv)
    setpoint, hold, settle_s, duration_s, clock_kind = outcome
    k0 = series.phase.index("relay")
    try:
        analysis = _analyze(series, k0, settings)
    except RelayNotSettled as exc:
        err = AutotuneError(f"no ultimate point after {duration_s:.0f} s of scan time: {exc}")
        err.safe_outputs_written = safe
        raise err from exc
    return AutotuneResult(
        loop=loop,
        clock=clock_kind,
        analysis=analysis,
        gains=tunings(analysis.ku, analysis.pu_s),
        rule=settings.rule,
        setpoint_pct=setpoint,
        bias_pct=settings.bias_pct,
        hold_pct=hold,
        settle_s=settle_s,
        duration_s=duration_s,
        safe_outputs_written=safe,
        samples=len(series.t),
    )


def _analyze(series: _Series, k0: int, s: AutotuneSettings) -> RelayAnalysis:
    return analyze_relay(
        series.t[k0:],
        series.pv[k0:],
        series.u[k0:],
        relay_amplitude_pct=s.amplitude_pct,
        hysteresis_pct=s.hysteresis_pct,
        discard_cycles=s.discard_cycles,
        cycles=s.cycles,
        estimator=s.estimator,
        max_period_spread=s.max_period_spread,
        max_amplitude_spread=s.max_amplitude_spread,
    )


def _experiment(
    cfg: Config,
    s: AutotuneSettings,
    io: TagIO,
    series: _Series,
    stop: threading.Event,
    say: Callable[[str], None],
    flow_tag: str,
    valve_tag: str,
    held_tag: str,
    held_pos: str | None,
    on_scan_time: Callable[[float], None] | None,
) -> tuple[float, float, float, float, str]:
    """Connect, hold, settle, relay. Returns (setpoint %, hold %, settle s, duration s, clock)."""
    loop = s.loop
    flow_range = cfg.flow_loops.acid_range if loop == "acid" else cfg.flow_loops.base_range
    connected = io.start(wait_s=s.connect_wait_s)
    if not connected:
        raise AutotuneError(f"the devices did not answer within {s.connect_wait_s} s: nothing was written")
    clock: Clock = prepare_lockstep(cfg, io) if cfg.scan.clock == "lockstep" else RealtimeClock(cfg.scan.period_s)
    hold = s.hold_pct
    if hold is None:
        hold = io.read_tag(held_tag)
        if not math.isfinite(hold) and held_pos is not None:
            hold = io.read_tag(held_pos)
        if not (math.isfinite(hold) and -1.0 <= hold <= 101.0):
            raise AutotuneError(f"cannot read the {held_tag!r} valve's current position: give --hold PCT")
        hold = min(100.0, max(0.0, hold))
    say(f"{loop} loop: holding {held_tag} at {hold:.1f} %, {valve_tag} to {s.bias_pct:.1f} %, waiting for the flow")

    def scan() -> tuple[float, float]:
        """One scan: read the flow (abort on anything bad), then write u (and the lockstep step)."""
        if stop.is_set():
            raise AutotuneError("interrupted")
        tick = clock.wait()
        if on_scan_time is not None:
            on_scan_time(tick.t)
        res = io.read_all()
        tv = res.values[flow_tag]
        if not res.comm_ok or not tv.good:
            why = "; ".join(res.failures) or f"{flow_tag} quality {tv.quality.value}"
            raise AutotuneError(f"aborted at t = {tick.t:.1f} s: bad flow reading ({why})", comm=not res.comm_ok)
        return tick.t, 100.0 * tv.value / flow_range

    def write(u: float) -> None:
        failures = io.write({valve_tag: u, held_tag: hold, **clock.step_outputs()})
        clock.after_write(not failures)
        if failures:
            raise AutotuneError(f"aborted: output write failed ({'; '.join(failures)})", comm=True)

    clock.start()
    # Settle at the bias.
    window: deque[tuple[float, float]] = deque()
    t = 0.0
    settle_limit = min(s.settle_max_s, s.max_duration_s)
    while True:
        t, pv = scan()
        series.add("settle", t, pv, s.bias_pct)
        window.append((t, pv))
        while window and window[0][0] < t - s.settle_window_s:
            window.popleft()
        full = t - window[0][0] >= s.settle_window_s - 1e-9
        values = [p for _, p in window]
        if full and max(values) - min(values) <= s.settle_band_pct:
            break
        if t >= settle_limit:
            raise AutotuneError(
                f"the flow did not settle within {settle_limit:.0f} s at {s.bias_pct} % "
                f"(spread {max(values) - min(values):.3f} % over the last {s.settle_window_s:.0f} s, "
                f"allowed {s.settle_band_pct} %): check the valve and pump, or widen --settle-band"
            )
        write(s.bias_pct)
    tail = [p for tp, p in window if tp >= t - 0.2 * s.settle_window_s]
    settled = sum(tail) / len(tail)
    setpoint = settled if s.setpoint_pct is None else s.setpoint_pct
    settle_s = t
    say(f"{loop} loop: flow settled at {settled:.2f} % of range after {t:.0f} s; relay ±{s.amplitude_pct:g} % on")
    pid_cfg = _loop_pid(cfg, loop)
    relay = Relay(
        setpoint,
        bias_pct=s.bias_pct,
        amplitude_pct=s.amplitude_pct,
        hysteresis_pct=s.hysteresis_pct,
        output_limits=(pid_cfg.out_min, pid_cfg.out_max),
    )
    k0 = len(series.t)
    t_prev = t
    dt = clock.period
    u = relay.step(pv, dt)
    series.add("relay", t, pv, u)
    write(u)
    switches = relay.switches
    while True:
        t, pv = scan()
        u = relay.step(pv, max(t - t_prev, 1e-9))
        t_prev = t
        series.add("relay", t, pv, u)
        if relay.switches != switches:
            switches = relay.switches
            if u > relay.bias:  # back on the high side: a cycle just completed
                n = switches // 2
                say(f"{loop} loop: cycle {n} done at t = {t:.0f} s")
                # The analysis counts cycles between switches to high, so the first, from the start, is not one.
                if n - 1 >= s.discard_cycles + s.cycles:
                    try:
                        _analyze(series, k0, s)
                    except RelayNotSettled:
                        pass
                    else:
                        return setpoint, hold, settle_s, t, cfg.scan.clock
        if t >= s.max_duration_s:
            return setpoint, hold, settle_s, t, cfg.scan.clock
        write(u)


def format_table(r: AutotuneResult) -> str:
    a = r.analysis
    lines = [
        f"{r.loop} loop, {r.clock}: Ku {a.ku:.3f}  Pu {a.pu_s:.2f} s  a {a.amplitude_pct:.3f} % ({a.estimator})",
        f"  relay {r.bias_pct:g} ± {a.relay_amplitude_pct:g} %, ε {a.hysteresis_pct:g} % (phase offset "
        f"{a.hysteresis_phase_deg:.1f}°), setpoint {r.setpoint_pct:.2f} %, other valve held at {r.hold_pct:.1f} %",
        f"  {a.cycles} cycles analysed after {a.discarded_cycles} discarded: period spread "
        f"{100 * a.period_spread:.1f} %, amplitude spread {100 * a.amplitude_spread:.1f} %, "
        f"high {100 * a.high_fraction:.0f} % of the period",
        f"  Ku by peak amplitude {a.ku_peak:.3f} (a {a.peak_amplitude_pct:.3f} %); by fundamental "
        f"{a.ku_fundamental:.3f} (a {a.fundamental_amplitude_pct:.3f} %)",
        f"  settled in {r.settle_s:.0f} s, done at {r.duration_s:.0f} s of scan time",
        "",
        f"  {'rule':22} {'Kp':>9} {'Ki 1/s':>9} {'Kd s':>9}",
    ]
    for key, g in r.gains.items():
        mark = " *" if key == r.rule else ""
        lines.append(f"  {TUNING_RULES[key][0]:22} {g.kp:9.3f} {g.ki:9.4f} {g.kd:9.2f}{mark}")
    lines += ["", r.toml.rstrip()]
    if not r.safe_outputs_written:
        lines.append("WARNING: the safe valve positions could not be written")
    return "\n".join(lines)
