"""Single-input single-output Mamdani fuzzy controller for the pH loop (paper §6, Tables 3–5).

Sign convention: the input is the pH error ``e = setpoint − pH``. A positive error means the pH is below the
setpoint and must rise, so a positive output means "more base / less acid"; a negative output means "more acid
/ less base". The output (−100…100 for the paper's sets) is a demand that the strategy maps onto the flow
setpoints of the acid and base PID loops.

Inference is min implication, max aggregation and centroid defuzzification. The aggregated output is piecewise
linear, so the centroid is integrated analytically (split at every breakpoint, clip point and crossing between
clipped sets), not sampled. Full inference is too slow for every scan, so :class:`FuzzyTable` precomputes it
on a dense grid and :class:`FuzzyBlock` is the per-scan function block built on that table.

Everything here is a pure function of its inputs: no clock, no I/O, no hidden state, iteration only over
tuples in declaration order, so a replayed run reproduces the same bits.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from typing import Literal

from .perscan import per_scan

__all__ = [
    "PAPER_INPUT",
    "PAPER_OUTPUT",
    "PAPER_RULES",
    "FuzzyBlock",
    "FuzzyOutput",
    "FuzzyParams",
    "FuzzyRule",
    "FuzzyTable",
    "FuzzyVariable",
    "MamdaniSISO",
    "MembershipFunction",
    "MembershipKind",
    "paper_controller",
]

MembershipKind = Literal["triangle", "trapezoid"]

_PARAM_COUNT: dict[str, int] = {"triangle": 3, "trapezoid": 4}

# A linear piece of a membership function: (x0, y0, x1, y1) with x0 < x1.
_Segment = tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class MembershipFunction:
    """A triangle ``(a, b, c)`` or trapezoid ``(a, b, c, d)`` fuzzy set.

    Parameters must be non-decreasing. Equal neighbours are allowed and make a vertical edge (degree 1 at that
    point): this is how a shoulder at the edge of the universe is written, e.g. the paper's NXL
    ``(−5, −5, −4, −2)``. The support ``(a, c)`` or ``(a, d)`` must have positive width, otherwise the set has
    no area and no meaning.
    """

    name: str
    kind: MembershipKind
    params: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.kind not in _PARAM_COUNT:
            raise ValueError(f"set {self.name!r}: kind must be 'triangle' or 'trapezoid', got {self.kind!r}")
        # The config layer may hand over lists or ints; store a tuple of floats so equality and hashing are
        # exact.
        params = tuple(float(p) for p in self.params)
        object.__setattr__(self, "params", params)
        expected = _PARAM_COUNT[self.kind]
        if len(params) != expected:
            raise ValueError(f"set {self.name!r}: a {self.kind} takes {expected} parameters, got {len(params)}")
        if not all(math.isfinite(p) for p in params):
            raise ValueError(f"set {self.name!r}: parameters must be finite, got {params}")
        if any(p1 > p2 for p1, p2 in pairwise(params)):
            raise ValueError(f"set {self.name!r}: parameters must be non-decreasing, got {params}")
        if params[0] == params[-1]:
            raise ValueError(f"set {self.name!r}: support has zero width, got {params}")

    @property
    def support(self) -> tuple[float, float]:
        """The interval outside which the degree is zero."""
        return self.params[0], self.params[-1]

    def degree(self, x: float) -> float:
        """Membership degree of ``x`` in [0, 1]."""
        p = self.params
        a = p[0]
        if self.kind == "triangle":
            b, c = p[1], p[2]
            if x < a or x > c:
                return 0.0
            if x == b:
                return 1.0
            return (x - a) / (b - a) if x < b else (c - x) / (c - b)
        b, c, d = p[1], p[2], p[3]
        if x < a or x > d:
            return 0.0
        if b <= x <= c:
            return 1.0
        return (x - a) / (b - a) if x < b else (d - x) / (d - c)

    def clipped_segments(self, height: float) -> tuple[_Segment, ...]:
        """Linear pieces of ``min(height, degree(x))`` over the support, ascending, vertical edges dropped."""
        p = self.params
        corners = (
            ((p[0], 0.0), (p[1], 1.0), (p[2], 0.0))
            if self.kind == "triangle"
            else (
                (p[0], 0.0),
                (p[1], 1.0),
                (p[2], 1.0),
                (p[3], 0.0),
            )
        )
        out: list[_Segment] = []
        for (x0, y0), (x1, y1) in pairwise(corners):
            if x1 <= x0:
                continue
            if y0 <= height and y1 <= height:
                out.append((x0, y0, x1, y1))
            elif y0 >= height and y1 >= height:
                out.append((x0, height, x1, height))
            else:
                xm = x0 + (height - y0) * (x1 - x0) / (y1 - y0)
                if y0 < height:
                    out.extend(((x0, y0, xm, height), (xm, height, x1, height)))
                else:
                    out.extend(((x0, height, xm, height), (xm, height, x1, y1)))
        return tuple(s for s in out if s[2] > s[0])


@dataclass(frozen=True, slots=True)
class FuzzyVariable:
    """A linguistic variable: a universe ``(lo, hi)`` and its named fuzzy sets.

    Every set must overlap the universe (a set wholly outside it can never matter and is a configuration
    slip). Coverage of the universe is checked where it matters, by :class:`MamdaniSISO` for its input.
    """

    name: str
    universe: tuple[float, float]
    sets: tuple[MembershipFunction, ...]

    def __post_init__(self) -> None:
        universe = (float(self.universe[0]), float(self.universe[1]))
        object.__setattr__(self, "universe", universe)
        object.__setattr__(self, "sets", tuple(self.sets))
        lo, hi = universe
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
            raise ValueError(f"variable {self.name!r}: universe must be finite with lo < hi, got {universe}")
        if not self.sets:
            raise ValueError(f"variable {self.name!r}: needs at least one fuzzy set")
        seen: set[str] = set()
        for mf in self.sets:
            if mf.name in seen:
                raise ValueError(f"variable {self.name!r}: set name {mf.name!r} is used twice")
            seen.add(mf.name)
            a, d = mf.support
            if d <= lo or a >= hi:
                raise ValueError(
                    f"variable {self.name!r}: set {mf.name!r} support [{a}, {d}] lies outside the universe [{lo}, {hi}]"
                )

    def get(self, name: str) -> MembershipFunction:
        """The set called ``name``; ``KeyError`` if there is none."""
        for mf in self.sets:
            if mf.name == name:
                return mf
        raise KeyError(name)

    def uncovered(self, names: Sequence[str] | None = None) -> tuple[tuple[float, float], ...]:
        """Closed intervals of the universe where every set in ``names`` (default: all) has degree zero.

        Exact, not sampled: between consecutive breakpoints each degree is linear and non-negative, so it is
        zero on the whole open interval iff it is zero at the midpoint; breakpoints themselves are tested
        directly.
        """
        sets = self.sets if names is None else tuple(self.get(n) for n in names)
        lo, hi = self.universe
        points = sorted({lo, hi, *(p for mf in sets for p in mf.params if lo < p < hi)})
        # Alternate: point, open gap, point, ... each tagged with whether it is covered.
        probes: list[tuple[float, float, bool]] = []
        for i, x in enumerate(points):
            probes.append((x, x, any(mf.degree(x) > 0.0 for mf in sets)))
            if i + 1 < len(points):
                mid = 0.5 * (x + points[i + 1])
                probes.append((x, points[i + 1], any(mf.degree(mid) > 0.0 for mf in sets)))
        gaps: list[tuple[float, float]] = []
        for start, end, covered in probes:
            if covered:
                continue
            if gaps and gaps[-1][1] == start:
                gaps[-1] = (gaps[-1][0], end)
            else:
                gaps.append((start, end))
        return tuple(gaps)


@dataclass(frozen=True, slots=True)
class FuzzyRule:
    """``IF input IS if_set THEN output IS then_set`` (single input, single output)."""

    if_set: str
    then_set: str


@dataclass(frozen=True, slots=True)
class MamdaniSISO:
    """Mamdani inference from one input variable to one output variable.

    Construction checks that every rule names existing sets and that for every input in the universe at least
    one rule fires, so :meth:`infer` always has something to defuzzify.
    """

    input: FuzzyVariable
    output: FuzzyVariable
    rules: tuple[FuzzyRule, ...]
    # Each rule resolved to (input set, index of output set): name look-ups done once, not per inference.
    _compiled: tuple[tuple[MembershipFunction, int], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rules", tuple(self.rules))
        if not self.rules:
            raise ValueError("fuzzy controller needs at least one rule")
        in_names = {mf.name for mf in self.input.sets}
        out_names = {mf.name for mf in self.output.sets}
        for i, rule in enumerate(self.rules, start=1):
            if rule.if_set not in in_names:
                raise ValueError(
                    f"rule {i}: unknown input set {rule.if_set!r} (input {self.input.name!r} has {sorted(in_names)})"
                )
            if rule.then_set not in out_names:
                raise ValueError(
                    f"rule {i}: unknown output set {rule.then_set!r} (output {self.output.name!r} has "
                    f"{sorted(out_names)})"
                )
        gaps = self.input.uncovered()
        if gaps:
            raise ValueError(
                f"input {self.input.name!r}: sets leave {_fmt_intervals(gaps)} of the universe "
                f"{list(self.input.universe)} uncovered (membership sum zero)"
            )
        used = tuple(dict.fromkeys(rule.if_set for rule in self.rules))
        gaps = self.input.uncovered(used)
        if gaps:
            unused = [mf.name for mf in self.input.sets if mf.name not in used]
            raise ValueError(
                f"input {self.input.name!r}: no rule fires on {_fmt_intervals(gaps)} (sets without a rule: {unused})"
            )
        out_index = {mf.name: k for k, mf in enumerate(self.output.sets)}
        compiled = tuple((self.input.get(r.if_set), out_index[r.then_set]) for r in self.rules)
        object.__setattr__(self, "_compiled", compiled)

    def firing(self, e: float) -> tuple[tuple[MembershipFunction, float], ...]:
        """Each fired output set with its strength at (clamped) ``e``; max over rules sharing an output."""
        x = self._clamp(e)
        strengths = [0.0] * len(self.output.sets)
        for in_set, k in self._compiled:
            h = in_set.degree(x)
            if h > strengths[k]:
                strengths[k] = h
        return tuple((self.output.sets[k], h) for k, h in enumerate(strengths) if h > 0.0)

    def infer(self, e: float) -> float:
        """Crisp output for error ``e`` (clamped to the input universe); ``ValueError`` if not finite."""
        fired = self.firing(e)
        if not fired:
            return 0.0  # unreachable after the coverage check; kept so a zero-area case cannot divide by zero
        area, moment = _aggregate_integrals(tuple(mf.clipped_segments(h) for mf, h in fired), self.output.universe)
        return moment / area if area > 0.0 else 0.0

    def _clamp(self, e: float) -> float:
        if not math.isfinite(e):
            raise ValueError(f"fuzzy input must be finite, got {e!r}")
        lo, hi = self.input.universe
        return lo if e < lo else hi if e > hi else e


def _fmt_intervals(gaps: Sequence[tuple[float, float]]) -> str:
    return ", ".join(f"[{a:g}, {b:g}]" for a, b in gaps)


def _value_on(segments: Sequence[_Segment], p: float, q: float) -> tuple[float, float]:
    """Values at ``p`` and ``q`` of the piece covering ``[p, q]`` (no breakpoint inside), or zeros if none."""
    for x0, y0, x1, y1 in segments:
        if x0 <= p and q <= x1:
            slope = (y1 - y0) / (x1 - x0)
            return y0 + slope * (p - x0), y0 + slope * (q - x0)
    return 0.0, 0.0


def _aggregate_integrals(functions: Sequence[Sequence[_Segment]], universe: tuple[float, float]) -> tuple[float, float]:
    """Area and first moment of ``max_i f_i`` over ``universe``, exactly, for piecewise-linear ``f_i ≥ 0``.

    Between consecutive breakpoints of all the ``f_i`` each one is linear, so the max is linear between the
    crossings of the pairs; integrating each such piece with the trapezoid rule is exact.
    """
    lo, hi = universe
    # Only the supports matter (the max is zero elsewhere); clip them to the universe.
    xs = sorted({min(max(x, lo), hi) for segs in functions for s in segs for x in (s[0], s[2])})
    area = 0.0
    moment = 0.0
    for p, q in pairwise(xs):
        ends = [_value_on(segs, p, q) for segs in functions]
        ts = [0.0, 1.0]
        for i in range(len(ends)):
            for j in range(i + 1, len(ends)):
                dp = ends[i][0] - ends[j][0]
                dq = ends[i][1] - ends[j][1]
                if dp * dq < 0.0:
                    ts.append(dp / (dp - dq))
        ts.sort()
        width = q - p
        prev_x = p
        prev_y = max(0.0, *(v[0] for v in ends))
        for t in ts[1:]:
            x = p + t * width if t < 1.0 else q
            y = max(0.0, *(v0 + t * (v1 - v0) for v0, v1 in ends))
            dx = x - prev_x
            if dx > 0.0:
                area += 0.5 * dx * (prev_y + y)
                moment += dx * (prev_x * (2.0 * prev_y + y) + x * (prev_y + 2.0 * y)) / 6.0
            prev_x, prev_y = x, y
    return area, moment


class FuzzyTable:
    """Precomputed lookup of :meth:`MamdaniSISO.infer` with linear interpolation: the per-scan evaluator.

    Nodes are a uniform grid of ``points`` over the input universe plus every breakpoint of the input sets (so
    the kinks of the input–output curve sit on nodes). A uniform grid alone is not enough for the paper's
    sets: next to ``e = 0`` the narrow OZ against the wide OPS/ONS gives a slope of about 800 output units per
    pH unit and a strong curvature, and 2001 uniform points miss full inference there by 0.24. So each cell is
    then bisected until linear interpolation matches full inference at its midpoint within ``tolerance`` (at
    most ``max_depth`` halvings, which only a discontinuous curve — a vertical edge inside the input universe
    — would exhaust). ``midpoint_error`` is the largest remaining midpoint mismatch. Lookup is ``bisect`` on a
    plain list (C speed), then one multiply-add; plain lists are several times faster than numpy arrays when
    indexed from Python.
    """

    __slots__ = ("_hi", "_lo", "_slopes", "_values", "_xs", "controller", "midpoint_error")

    def __init__(
        self, controller: MamdaniSISO, points: int = 2001, tolerance: float = 1e-3, max_depth: int = 24
    ) -> None:
        if points < 2:
            raise ValueError(f"fuzzy table needs at least 2 points, got {points}")
        if not (tolerance > 0.0 and math.isfinite(tolerance)):
            raise ValueError(f"fuzzy table tolerance must be positive and finite, got {tolerance!r}")
        self.controller = controller
        lo, hi = controller.input.universe
        step = (hi - lo) / (points - 1)
        seeds = {lo + i * step for i in range(points - 1)} | {hi}
        seeds |= {p for mf in controller.input.sets for p in mf.params if lo < p < hi}
        nodes = sorted(seeds)
        infer = controller.infer
        xs = [nodes[0]]
        ys = [infer(nodes[0])]
        worst = 0.0
        for x1 in nodes[1:]:
            # Depth-first, left cell first: the accepted cells come out in ascending order.
            stack = [(xs[-1], ys[-1], x1, infer(x1), 0)]
            while stack:
                a, ya, b, yb, depth = stack.pop()
                mid = 0.5 * (a + b)
                ym = infer(mid)
                err = abs(ym - 0.5 * (ya + yb))
                if err > tolerance and depth < max_depth and a < mid < b:
                    stack.append((mid, ym, b, yb, depth + 1))
                    stack.append((a, ya, mid, ym, depth + 1))
                else:
                    worst = max(worst, err)
                    xs.append(b)
                    ys.append(yb)
        self._xs = xs
        self._values = ys
        self._slopes = [(ys[i + 1] - ys[i]) / (xs[i + 1] - xs[i]) for i in range(len(xs) - 1)]
        self._lo = lo
        self._hi = hi
        self.midpoint_error = worst

    @property
    def grid(self) -> tuple[float, ...]:
        """The input values of the nodes, ascending."""
        return tuple(self._xs)

    @property
    def values(self) -> tuple[float, ...]:
        """Full-inference outputs at the nodes."""
        return tuple(self._values)

    def __call__(self, e: float) -> float:
        """Interpolated output at ``e``; saturates outside the universe; ``ValueError`` on NaN or ±inf."""
        if self._lo < e < self._hi:
            i = bisect_right(self._xs, e) - 1
            return self._values[i] + self._slopes[i] * (e - self._xs[i])
        if e <= self._lo and e != -math.inf:
            return self._values[0]
        if e >= self._hi and e != math.inf:
            return self._values[-1]
        raise ValueError(f"fuzzy input must be finite, got {e!r}")


@per_scan
class FuzzyOutput:
    """What one scan of :class:`FuzzyBlock` produces: the crisp demand (see the module's sign convention)."""

    output: float


class FuzzyBlock:
    """The pH loop's fuzzy function block: stateless, one :meth:`step` per scan over a precomputed table."""

    __slots__ = ("table",)

    def __init__(self, table: FuzzyTable) -> None:
        self.table = table

    @classmethod
    def from_controller(cls, controller: MamdaniSISO, points: int = 2001, tolerance: float = 1e-3) -> FuzzyBlock:
        """Build the lookup table for ``controller`` (full inference at every node, done once at start-up)."""
        return cls(FuzzyTable(controller, points, tolerance))

    def step(self, error: float) -> FuzzyOutput:
        """Output for ``error = setpoint − pH``; ``ValueError`` if not finite (quality is upstream)."""
        return FuzzyOutput(self.table(error))


@dataclass(frozen=True, slots=True)
class FuzzyParams:
    """The configured controller and its table's resolution (``phplc.strategy_config.FuzzyConfig.to_params``)."""

    controller: MamdaniSISO
    table_points: int

    def block(self) -> FuzzyBlock:
        return FuzzyBlock.from_controller(self.controller, self.table_points)


def _tri(name: str, a: float, b: float, c: float) -> MembershipFunction:
    return MembershipFunction(name, "triangle", (a, b, c))


def _trap(name: str, a: float, b: float, c: float, d: float) -> MembershipFunction:
    return MembershipFunction(name, "trapezoid", (a, b, c, d))


# Table 3: input, pH error (setpoint − pH).
PAPER_INPUT = FuzzyVariable(
    "ph_error",
    (-5.0, 5.0),
    (
        _trap("NXL", -5.0, -5.0, -4.0, -2.0),
        _tri("NL", -3.0, -2.0, -1.0),
        _tri("NM", -2.0, -1.25, -0.5),
        _tri("NS", -1.0, -0.5, 0.0),
        _tri("Z", -0.5, 0.0, 0.5),
        _tri("PS", 0.0, 0.5, 1.0),
        _tri("PM", 0.5, 1.25, 2.0),
        _tri("PL", 1.0, 2.0, 3.0),
        _trap("PXL", 2.0, 4.0, 5.0, 5.0),
    ),
)

# Table 4: output, demand to the flow loops (positive = more base / less acid).
PAPER_OUTPUT = FuzzyVariable(
    "flow_demand",
    (-100.0, 100.0),
    (
        _trap("ONXL", -100.0, -100.0, -60.0, -45.0),
        _tri("ONL", -50.0, -40.0, -30.0),
        _tri("ONM", -35.0, -25.0, -15.0),
        _tri("ONS", -20.0, -10.0, 0.0),
        _tri("OZ", -0.5, 0.0, 0.5),
        _tri("OPS", 0.0, 10.0, 20.0),
        _tri("OPM", 15.0, 25.0, 35.0),
        _tri("OPL", 30.0, 40.0, 50.0),
        _trap("OPXL", 45.0, 60.0, 100.0, 100.0),
    ),
)

# Table 5: one rule per input set.
PAPER_RULES: tuple[FuzzyRule, ...] = tuple(
    FuzzyRule(i, o)
    for i, o in (
        ("NXL", "ONXL"),
        ("NL", "ONL"),
        ("NM", "ONM"),
        ("NS", "ONS"),
        ("Z", "OZ"),
        ("PS", "OPS"),
        ("PM", "OPM"),
        ("PL", "OPL"),
        ("PXL", "OPXL"),
    )
)


def paper_controller() -> MamdaniSISO:
    """The paper's fuzzy pH controller (Tables 3–5)."""
    return MamdaniSISO(PAPER_INPUT, PAPER_OUTPUT, PAPER_RULES)
