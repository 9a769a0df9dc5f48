"""The valve test of ``phplc commission``: each valve's play (backlash), resolution (stick-slip) and actuator lags,
from its stem position readback.

The tuned config's valve compensation (``[valves.*]``: ``backlash_pct``, ``min_step_pct``) is otherwise the base
config's, that is someone else's valves: the commissioned pilot on valves with 5 % play holds the hour of feed steps
within ±0.2 90.9 % of the time compensated as 2.5 %, 93.0 % as measured (bench/studies/pilot-worn-valves-soak.toml);
on valves with less play the wrong compensation costs travel (docs/commissioning.md, "The valve test"). The test
follows the step and reversal tests of ANSI/ISA-75.25.01 and McMillan's reading of them (backlash shows as lost
motion on a reversal, stiction as a resolution limit: the stem steps by the resolution): around a test point the
command is

1. stepped up by ``approach_pct``, then down by twice that (the closing lag, from the step), then up to the test
   point (the opening lag; the play is now taken up on the rising side, if it is below ``approach_pct``);
2. ramped down slowly until the stem moves (the command's travel since the reversal is play + resolution), held
   while the stem settles (its jump is the resolution);
3. ramped up again the same way (the other reversal).

The stem is read through its lag: w = y + τ·dy/dt (a least-squares line over a short window) is where the
actuator drives it, so a stick-slip jump shows at once rather than once the lag has carried the stem past the
threshold (``detect_pct``, or six standard errors of w on a noisy readback); the ramp's travel over half that
window is taken off. A settled level is y∞ of y = y∞ + A·exp(−t/τ) fitted over the whole settling, so neither the
lag's remainder nor the readback's noise enters it. A resolution below the threshold reads as about the
threshold.

A pure function block: ``ValveTest.step(t, position)`` → the command; no I/O, no clock
(``phplc.tools.commission_session`` runs it on the plant).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

from .minimize import golden_section

Phase = Literal["above", "below", "rise", "ramp_down", "settle_down", "ramp_up", "settle_up", "done"]


@dataclass(frozen=True, slots=True)
class ValveTestSettings:
    """How the test moves a valve (% of stroke, s)."""

    approach_pct: float = 8.0  # the steps around the test point; must exceed play + resolution
    ramp_pct_s: float = 0.01  # the reversals' ramp rate
    max_reversal_pct: float = 12.0  # a reversal that has not moved the stem by then: the test fails
    settle_window_s: float = 10.0  # settling is judged on a least-squares line over this window
    settle_tol_pct: float = 0.002  # what may be left of the lag (|slope|·τ), or
    settle_rel: float = 0.01  # this share of the phase's move (the fitted level takes out the rest)
    settle_max_s: float = 900.0  # each settling, at most
    detect_pct: float = 0.02  # the smallest stem movement that counts as a move
    detect_window_s: float = 2.0  # w's slope over this window (at least; longer on a noisy readback)
    max_detect_window_s: float = 30.0

    def max_duration_s(self) -> float:
        """The longest the test can take: three settlings and two reversals with their settlings."""
        return 5.0 * self.settle_max_s + 2.0 * self.max_reversal_pct / self.ramp_pct_s


class ValveTestError(RuntimeError):
    """The valve did not behave as a valve (did not settle, did not move on a reversal): the message says which."""


@dataclass(frozen=True, slots=True)
class ValveSignature:
    """What the test measured on one valve (% of stroke, s). ``reversal_*``: the command's travel from a reversal
    until the stem moved; ``jump_*``: how far the stem then moved, settled; ``detect_pct``: the threshold used."""

    valve: str
    test_point_pct: float
    tau_open_s: float
    tau_close_s: float
    reversal_down_pct: float
    reversal_up_pct: float
    jump_down_pct: float
    jump_up_pct: float
    detect_pct: float
    noise_sd_pct: float
    duration_s: float

    @property
    def resolution_pct(self) -> float:
        """The stem's smallest move: the mean of the two reversals' jumps."""
        return 0.5 * (self.jump_down_pct + self.jump_up_pct)

    def backlash_pct(self, spans_stroke: bool) -> float:
        """The play as the compensator takes it: the reversals' travel less the resolution (a centred play, in command
        units), or, with ``spans_stroke`` (the command's 0–100 % spans the stem's travel plus the play), the play b
        of that stretch: travel·(1 + b/100) = b + resolution."""
        t = 0.5 * (self.reversal_down_pct + self.reversal_up_pct)
        r = self.resolution_pct
        b = (t - r) / (1.0 - t / 100.0) if spans_stroke else t - r
        return max(b, 0.0)


class ValveTest:
    """One valve's test (see the module): each scan the stem position in, the command out, until ``done``."""

    __slots__ = (
        "_c_detect",
        "_c_rev",
        "_hist",
        "_jumps",
        "_noise",
        "_phase",
        "_phase_t",
        "_recent",
        "_scan_s",
        "_t0",
        "_taus",
        "_trace",
        "_travel",
        "_y_before",
        "command",
        "name",
        "point",
        "result",
        "s",
    )

    def __init__(self, name: str, test_point_pct: float, settings: ValveTestSettings = ValveTestSettings()) -> None:
        s = settings
        lo, hi = s.approach_pct + s.max_reversal_pct, 100.0 - 2.0 * s.approach_pct
        if lo > hi:
            raise ValueError(
                f"valve test: approach {s.approach_pct:g} % and reversal {s.max_reversal_pct:g} % leave no test point"
            )
        self.name, self.s = name, s
        self.point = min(max(test_point_pct, lo), hi)
        self.command = self.point + s.approach_pct
        self.result: ValveSignature | None = None
        self._phase: Phase = "above"
        self._phase_t = math.nan  # when this phase began
        self._t0 = math.nan
        self._hist: deque[tuple[float, float]] = deque()  # (t, y) over the settle window
        self._recent: deque[tuple[float, float]] = deque()  # (t, y) over the detection window
        self._scan_s = 0.0  # the scan period, from the first two readings
        self._c_detect = math.nan
        self._trace: list[tuple[float, float]] = []  # (t, y) since the phase began: a step's lag, a settled level
        self._taus = {"open": math.nan, "close": math.nan}
        self._noise = 0.0
        self._c_rev = math.nan
        self._y_before = math.nan
        self._travel: list[float] = []
        self._jumps: list[float] = []

    @property
    def done(self) -> bool:
        return self._phase == "done"

    @property
    def phase(self) -> str:
        return self._phase

    def step(self, t: float, position: float) -> float:
        """Advance the test to scan time ``t`` with the stem at ``position`` (%); returns the command to write."""
        if self.done:
            return self.command
        if not math.isfinite(position):
            raise ValueError(f"valve test, {self.name} valve: the stem position reading is not a number")
        if math.isnan(self._t0):
            self._t0 = self._phase_t = t
        elif self._scan_s == 0.0 and self._hist:
            self._scan_s = t - self._hist[-1][0]
        s = self.s
        self._push(self._hist, t, position, s.settle_window_s)
        self._push(self._recent, t, position, self._window)
        ph = self._phase
        self._trace.append((t, position))
        if ph in ("above", "below", "rise", "settle_down", "settle_up"):
            if not self._settled(t):
                if t - self._phase_t > s.settle_max_s:
                    moved = abs(self._hist[-1][1] - self._hist[0][1])
                    raise ValveTestError(
                        f"valve test, {self.name} valve: the stem did not settle within {s.settle_max_s:g} s "
                        f"(phase {ph}; it moved {moved:.3g} % over the last {s.settle_window_s:g} s)"
                    )
                return self.command
            self._settled_in(ph, t)
        else:
            self._ramp(ph, t)
        return self.command

    # -- phases ---------------------------------------------------------------------------------------------------

    def _settled_in(self, ph: Phase, t: float) -> None:
        s = self.s
        level = self._fit()[0]
        if ph == "above":
            self._noise = self._noise_sd()
            self._begin_step(t, level, "below", self.point - s.approach_pct)
        elif ph == "below":
            moved = self._trace[0][1] - level
            if moved < 0.5 * s.approach_pct:  # of a 2·approach step down: not this valve, or it does not move
                raise ValveTestError(
                    f"valve test, {self.name} valve: a {2 * s.approach_pct:g} % step down moved the stem by "
                    f"{moved:.3g} %: it is stuck, its play is larger than that, or the position readback is not this "
                    "valve's"
                )
            self._taus["close"], level = self._step_fit(level)
            self._begin_step(t, level, "rise", self.point)
        elif ph == "rise":
            self._taus["open"], self._y_before = self._step_fit(level)
            self._c_rev = self.command
            self._enter("ramp_down", t)
        elif ph == "settle_down":
            self._reversal_done("close")
            self._y_before, self._c_rev = self._target("close"), self.command
            self._enter("ramp_up", t)
        elif ph == "settle_up":
            self._reversal_done("open")
            taus = self._taus
            self.result = ValveSignature(
                self.name,
                self.point,
                taus["open"],
                taus["close"],
                self._travel[0],
                self._travel[1],
                self._jumps[0],
                self._jumps[1],
                self.detect_pct,
                self._noise,
                t - self._t0,
            )
            self._enter("done", t)

    def _reversal_done(self, direction: str) -> None:
        """The reversal's jump, settled, and the command's travel to it, less the ramp's travel over half the
        detection window (the slope's centre)."""
        s = self.s
        self._jumps.append(abs(self._target(direction) - self._y_before))
        self._travel.append(max(abs(self._c_detect - self._c_rev) - 0.5 * self._window * s.ramp_pct_s, 0.0))

    def _ramp(self, ph: Phase, t: float) -> None:
        s = self.s
        sign = -1.0 if ph == "ramp_down" else 1.0
        r = self._recent
        if r[-1][0] - r[0][0] >= self._window - 1e-9 and t - self._phase_t >= self._window:
            level, slope, _ = self._line(r)
            w = level + self._taus["close" if sign < 0 else "open"] * slope  # where the actuator drives the stem
            if sign * (w - self._y_before) > self.detect_pct:
                self._c_detect = self.command  # held there while the stem settles
                self._enter("settle_down" if sign < 0 else "settle_up", t)
                return
        travel = s.ramp_pct_s * (t - self._phase_t)
        if travel > s.max_reversal_pct:
            raise ValveTestError(
                f"valve test, {self.name} valve: the command reversed by {s.max_reversal_pct:g} % "
                f"({'down' if sign < 0 else 'up'} from {self._c_rev:.2f} %) and the stem has not moved: its play is "
                "larger than that, or it is stuck, or the position readback is not this valve's"
            )
        self.command = self._c_rev + sign * travel

    # -- helpers --------------------------------------------------------------------------------------------------

    @property
    def detect_pct(self) -> float:
        """The move threshold: ``detect_pct``, or six standard errors of w on a noisy readback."""
        return max(self.s.detect_pct, 6.0 * self._w_se(self._window))

    def _w_se(self, window: float) -> float:
        """The standard error of w = level + τ·slope from a least-squares line over ``window`` s of readings."""
        n = max(3.0, window / self._scan_s) if self._scan_s > 0.0 else 3.0
        tau = max((v for v in self._taus.values() if math.isfinite(v)), default=0.0)
        return self._noise * (1.0 / math.sqrt(n) + tau * math.sqrt(12.0 / n) / window)

    @property
    def _window(self) -> float:
        """w's window: ``detect_window_s``, lengthened on a noisy readback until six standard errors of w are
        ``detect_pct`` (the error falls as window^1.5), at most ``max_detect_window_s``."""
        s = self.s
        w = s.detect_window_s
        se = 6.0 * self._w_se(w)
        if se > s.detect_pct:
            w = min(w * (se / s.detect_pct) ** (2.0 / 3.0), s.max_detect_window_s)
        return w

    def _enter(self, ph: Phase, t: float, y0: float | None = None) -> None:
        self._phase, self._phase_t = ph, t
        self._hist.clear()
        self._recent.clear()
        self._trace = [] if y0 is None else [(t, y0)]

    def _begin_step(self, t: float, y: float, ph: Phase, command: float) -> None:
        self.command = command
        self._enter(ph, t, y)

    def _step_fit(self, level: float) -> tuple[float, float]:
        """The last step's lag and settled level: y = y∞ + A·exp(−t/τ) fitted to the step's readings from a tenth of
        its move on (a dead time before it is left out), τ by golden section on log τ (0.1 s to 1 h)."""
        y0 = self._trace[0][1]
        pts = [(t, y) for t, y in self._trace if abs(y - y0) >= 0.1 * abs(level - y0)]
        if len(pts) < 5:
            return math.nan, level
        tau = math.exp(golden_section(lambda x: _exp_fit(pts, math.exp(x))[1], math.log(0.1), math.log(3600.0), 50))
        return tau, _exp_fit(pts, tau)[0]

    @staticmethod
    def _push(q: deque[tuple[float, float]], t: float, y: float, window: float) -> None:
        q.append((t, y))
        while len(q) > 2 and q[1][0] <= t - window:
            q.popleft()

    def _fit(self) -> tuple[float, float, float]:
        """The settle window's least-squares line: (its value at the end, its slope, the residuals' sd)."""
        return self._line(self._hist)

    @staticmethod
    def _line(q: deque[tuple[float, float]]) -> tuple[float, float, float]:
        n = len(q)
        tm = sum(t for t, _ in q) / n
        ym = sum(y for _, y in q) / n
        stt = sum((t - tm) ** 2 for t, _ in q)
        slope = sum((t - tm) * (y - ym) for t, y in q) / stt if stt > 0.0 else 0.0
        sd = math.sqrt(sum((y - ym - slope * (t - tm)) ** 2 for t, y in q) / (n - 2)) if n > 2 else 0.0
        return ym + slope * (q[-1][0] - tm), slope, sd

    def _settled(self, t: float) -> bool:
        """The window is full and what is left of the lag (|slope|·τ) is within the tolerance or ``settle_rel`` of
        the phase's move so far, or within three standard errors of the slope on a noisy readback."""
        h, s = self._hist, self.s
        if h[-1][0] - h[0][0] < s.settle_window_s - 1e-9 or t - self._phase_t < s.settle_window_s:
            return False
        _, slope, sd = self._fit()
        # before any lag is measured, a slow one is assumed: the first step must end at rest
        tau = max((v for v in self._taus.values() if math.isfinite(v)), default=10.0 * s.settle_window_s)
        n, span = len(h), h[-1][0] - h[0][0]
        se = sd * math.sqrt(12.0 / n) / span
        moved = abs(h[-1][1] - self._trace[0][1]) if self._trace else 0.0
        return abs(slope) * tau <= max(s.settle_tol_pct, s.settle_rel * moved) + 3.0 * se * tau

    def _noise_sd(self) -> float:
        """The readback's noise over the settle window: the sd of second differences over √6 (a smooth movement
        has none)."""
        ys = [y for _, y in self._hist]
        d2 = [a - 2.0 * b + c for a, b, c in zip(ys, ys[1:], ys[2:], strict=False)]
        if len(d2) < 2:
            return 0.0
        m = sum(d2) / len(d2)
        return math.sqrt(sum((x - m) ** 2 for x in d2) / (len(d2) - 1) / 6.0)

    def _target(self, direction: str) -> float:
        """Where the settling stem is going: y∞ of y = y∞ + A·exp(−t/τ) over the phase, τ the lag measured in that
        direction, so the lag's remainder and the readback's noise are both taken out."""
        if len(self._trace) < 3:
            return self._fit()[0]
        return _exp_fit(self._trace, self._taus[direction])[0]


def _exp_fit(pts: list[tuple[float, float]], tau: float) -> tuple[float, float]:
    """(y∞, sum of squared residuals) of y = y∞ + A·exp(−(t − t0)/τ) over ``pts`` by linear least squares."""
    t0, n = pts[0][0], len(pts)
    xs = [math.exp(-(t - t0) / tau) for t, _ in pts]
    sx, sxx = sum(xs), sum(x * x for x in xs)
    sy = sum(y for _, y in pts)
    sxy = sum(x * y for x, (_, y) in zip(xs, pts, strict=True))
    det = n * sxx - sx * sx
    if det <= 1e-12 * n * n:  # no decay over the points: a constant
        m = sy / n
        return m, sum((y - m) ** 2 for _, y in pts)
    y_inf = (sxx * sy - sx * sxy) / det
    amp = (n * sxy - sx * sy) / det
    return y_inf, sum((y - y_inf - amp * x) ** 2 for x, (_, y) in zip(xs, pts, strict=True))
