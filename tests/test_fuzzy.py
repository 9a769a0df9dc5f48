"""Tests for the Mamdani fuzzy pH controller (paper Tables 3–5) and its lookup table."""

from __future__ import annotations

import math

import numpy as np
import pytest

from phplc.control.fuzzy import (
    PAPER_INPUT,
    PAPER_OUTPUT,
    PAPER_RULES,
    FuzzyBlock,
    FuzzyOutput,
    FuzzyRule,
    FuzzyTable,
    FuzzyVariable,
    MamdaniSISO,
    MembershipFunction,
    paper_controller,
)

# The paper's tables, transcribed independently of the module: (name, params); 3 params = triangle.
TABLE_3 = (
    ("NXL", (-5.0, -5.0, -4.0, -2.0)),
    ("NL", (-3.0, -2.0, -1.0)),
    ("NM", (-2.0, -1.25, -0.5)),
    ("NS", (-1.0, -0.5, 0.0)),
    ("Z", (-0.5, 0.0, 0.5)),
    ("PS", (0.0, 0.5, 1.0)),
    ("PM", (0.5, 1.25, 2.0)),
    ("PL", (1.0, 2.0, 3.0)),
    ("PXL", (2.0, 4.0, 5.0, 5.0)),
)
TABLE_4 = (
    ("ONXL", (-100.0, -100.0, -60.0, -45.0)),
    ("ONL", (-50.0, -40.0, -30.0)),
    ("ONM", (-35.0, -25.0, -15.0)),
    ("ONS", (-20.0, -10.0, 0.0)),
    ("OZ", (-0.5, 0.0, 0.5)),
    ("OPS", (0.0, 10.0, 20.0)),
    ("OPM", (15.0, 25.0, 35.0)),
    ("OPL", (30.0, 40.0, 50.0)),
    ("OPXL", (45.0, 60.0, 100.0, 100.0)),
)
PEAKS = (-5.0, -4.5, -4.0, -2.0, -1.25, -0.5, 0.0, 0.5, 1.25, 2.0, 4.0, 4.5, 5.0)


def _mu(params: tuple[float, ...], x: np.ndarray) -> np.ndarray:
    """Reference membership (vectorised), written without reference to the module's code."""
    a, b, c, d = (params[0], params[1], params[1], params[2]) if len(params) == 3 else params
    rise = np.ones_like(x) if b == a else (x - a) / (b - a)
    fall = np.ones_like(x) if d == c else (d - x) / (d - c)
    return np.clip(np.minimum(rise, fall), 0.0, 1.0) * ((x >= a) & (x <= d))


_GRID_N = 1_000_000
_GRID = -100.0 + (np.arange(_GRID_N) + 0.5) * (200.0 / _GRID_N)  # midpoint rule over the output universe


def _reference_centroid(e: float) -> float:
    """Min implication, max aggregation, centroid by dense numeric integration (1e6 midpoints)."""
    x = min(max(e, -5.0), 5.0)
    agg = np.zeros_like(_GRID)
    for (_, pin), (_, pout) in zip(TABLE_3, TABLE_4, strict=True):
        h = float(_mu(pin, np.array([x]))[0])
        if h > 0.0:
            agg = np.maximum(agg, np.minimum(h, _mu(pout, _GRID)))
    return float(np.sum(agg * _GRID) / np.sum(agg))


@pytest.fixture(scope="module")
def ctrl() -> MamdaniSISO:
    return paper_controller()


@pytest.fixture(scope="module")
def table(ctrl: MamdaniSISO) -> FuzzyTable:
    return FuzzyTable(ctrl)


def test_paper_tables_transcribed_exactly() -> None:
    for var, table, universe in (
        (PAPER_INPUT, TABLE_3, (-5.0, 5.0)),
        (PAPER_OUTPUT, TABLE_4, (-100.0, 100.0)),
    ):
        assert var.universe == universe
        assert [(mf.name, mf.params) for mf in var.sets] == [(n, p) for n, p in table]
        assert [mf.kind for mf in var.sets] == ["triangle" if len(p) == 3 else "trapezoid" for _, p in table]
    assert [(r.if_set, r.then_set) for r in PAPER_RULES] == [
        (i, o) for (i, _), (o, _) in zip(TABLE_3, TABLE_4, strict=True)
    ]


@pytest.mark.parametrize("e", [*PEAKS, -3.3, -0.77, -0.01, 0.003, 0.26, 0.9, 1.6, 2.7, 3.4])
def test_centroid_matches_dense_numeric_integration(ctrl: MamdaniSISO, e: float) -> None:
    assert ctrl.infer(e) == pytest.approx(_reference_centroid(e), abs=1e-3)


def test_exact_centroids_where_one_set_fires(ctrl: MamdaniSISO) -> None:
    # Only OPL fires at e = 2 (symmetric triangle), only OPXL at e ≥ 4: area 7.5 + 40, moment 412.5 + 3200.
    assert ctrl.infer(2.0) == pytest.approx(40.0, abs=1e-12)
    assert ctrl.infer(-2.0) == pytest.approx(-40.0, abs=1e-12)
    assert ctrl.infer(4.5) == pytest.approx(3612.5 / 47.5, abs=1e-12)
    assert ctrl.infer(0.5) == pytest.approx(10.0, abs=1e-12)


def test_zero_error_gives_zero_and_sign_convention(ctrl: MamdaniSISO) -> None:
    assert abs(ctrl.infer(0.0)) <= 1e-12
    # e = setpoint − pH > 0: pH too low, output positive (more base / less acid).
    assert ctrl.infer(1.0) > 0.0 > ctrl.infer(-1.0)


def test_odd_symmetry(ctrl: MamdaniSISO) -> None:
    for e in np.linspace(0.0, 6.0, 241):
        assert ctrl.infer(-float(e)) == pytest.approx(-ctrl.infer(float(e)), abs=1e-9)


def test_monotonic_strict_inside_flat_beyond_4(ctrl: MamdaniSISO) -> None:
    xs = np.concatenate([np.linspace(-5.0, 5.0, 2001), np.linspace(-0.05, 0.05, 401)])
    xs = np.unique(xs)
    ys = np.array([ctrl.infer(float(x)) for x in xs])
    diffs = np.diff(ys)
    assert np.all(diffs >= -1e-12), f"non-monotone at e={xs[1:][diffs < -1e-12]}"
    inner = (xs[1:] > -4.0) & (xs[:-1] < 4.0)
    assert np.all(diffs[inner] > 0.0)
    # Only PXL (plateau 4…5) fires beyond 4: the output saturates at the OPXL centroid, not at 100.
    assert np.all(ys[xs >= 4.0] == ys[-1])


def test_saturates_outside_universe(ctrl: MamdaniSISO, table: FuzzyTable) -> None:
    for f in (ctrl.infer, table):
        assert f(7.0) == f(5.0) == f(1e300)
        assert f(-7.0) == f(-5.0) == f(-1e300)
        assert f(5.0) == pytest.approx(76.05263157894737, abs=1e-9)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_raises(ctrl: MamdaniSISO, table: FuzzyTable, bad: float) -> None:
    with pytest.raises(ValueError, match="finite"):
        ctrl.infer(bad)
    with pytest.raises(ValueError, match="finite"):
        table(bad)
    with pytest.raises(ValueError, match="finite"):
        FuzzyBlock(table).step(bad)


def test_table_matches_inference(ctrl: MamdaniSISO, table: FuzzyTable) -> None:
    rng = np.random.default_rng(1)
    grid = np.array(table.grid)
    mids = 0.5 * (grid[1:] + grid[:-1])
    xs = np.concatenate(
        [
            rng.uniform(-5.0, 5.0, 3000),
            rng.uniform(-0.1, 0.1, 1000),  # the steep part next to zero
            mids[rng.choice(mids.size, 1500, replace=False)],
            np.array(PEAKS),
        ]
    )
    err = max(abs(table(float(x)) - ctrl.infer(float(x))) for x in xs)
    assert err <= 0.01
    assert table.midpoint_error <= 1e-3
    assert table(-5.0) == ctrl.infer(-5.0) and table(5.0) == ctrl.infer(5.0)


def test_coarse_table_is_refined_to_tolerance(ctrl: MamdaniSISO) -> None:
    coarse = FuzzyTable(ctrl, points=11, tolerance=1e-3)
    xs = np.linspace(-5.0, 5.0, 1777)
    assert max(abs(coarse(float(x)) - ctrl.infer(float(x))) for x in xs) <= 0.01
    assert len(coarse.grid) < 3000


def test_table_is_deterministic(ctrl: MamdaniSISO, table: FuzzyTable) -> None:
    again = FuzzyTable(ctrl)
    assert again.grid == table.grid and again.values == table.values


def test_block_step(table: FuzzyTable) -> None:
    block = FuzzyBlock(table)
    assert block.step(0.3) == FuzzyOutput(table(0.3))
    assert block.step(-9.0).output == table(-5.0)


# --- validation ---------------------------------------------------------------------------------------------


def _tri(name: str, a: float, b: float, c: float) -> MembershipFunction:
    return MembershipFunction(name, "triangle", (a, b, c))


def test_membership_validation() -> None:
    with pytest.raises(ValueError, match=r"set 'X'.*non-decreasing"):
        _tri("X", 0.0, -1.0, 1.0)
    with pytest.raises(ValueError, match=r"set 'X'.*takes 4 parameters"):
        MembershipFunction("X", "trapezoid", (0.0, 1.0, 2.0))
    with pytest.raises(ValueError, match=r"set 'X'.*kind"):
        MembershipFunction("X", "gauss", (0.0, 1.0, 2.0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"set 'X'.*zero width"):
        _tri("X", 1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match=r"set 'X'.*finite"):
        _tri("X", 0.0, math.nan, 1.0)


def test_degenerate_shoulders() -> None:
    left = MembershipFunction("L", "trapezoid", (-5.0, -5.0, -4.0, -2.0))
    assert left.degree(-5.0) == 1.0 and left.degree(-3.0) == 0.5 and left.degree(-2.0) == 0.0
    right_tri = _tri("R", 3.0, 5.0, 5.0)
    assert right_tri.degree(5.0) == 1.0 and right_tri.degree(4.0) == 0.5
    assert MembershipFunction("T", "trapezoid", [0, 1, 2, 3]).params == (0.0, 1.0, 2.0, 3.0)  # type: ignore[arg-type]


def test_variable_validation() -> None:
    with pytest.raises(ValueError, match=r"universe"):
        FuzzyVariable("v", (1.0, 1.0), (_tri("A", 0.0, 1.0, 2.0),))
    with pytest.raises(ValueError, match=r"'A' is used twice"):
        FuzzyVariable("v", (0.0, 2.0), (_tri("A", 0.0, 1.0, 2.0), _tri("A", 0.0, 1.0, 2.0)))
    with pytest.raises(ValueError, match=r"set 'B' support \[3.0, 5.0\] lies outside"):
        FuzzyVariable("v", (0.0, 2.0), (_tri("A", 0.0, 1.0, 2.0), _tri("B", 3.0, 4.0, 5.0)))


def _out() -> FuzzyVariable:
    return FuzzyVariable("u", (-1.0, 1.0), (_tri("N", -1.0, -1.0, 0.0), _tri("P", 0.0, 1.0, 1.0)))


def test_uncovered_interval_is_reported() -> None:
    gap = FuzzyVariable("e", (-5.0, 5.0), (_tri("N", -5.0, -5.0, -1.0), _tri("P", 0.0, 5.0, 5.0)))
    with pytest.raises(ValueError, match=r"leave \[-1, 0\] of the universe"):
        MamdaniSISO(gap, _out(), (FuzzyRule("N", "N"), FuzzyRule("P", "P")))
    # Two triangles meeting at a foot leave a single point uncovered.
    point = FuzzyVariable("e", (-1.0, 1.0), (_tri("N", -1.0, -1.0, 0.0), _tri("P", 0.0, 1.0, 1.0)))
    with pytest.raises(ValueError, match=r"leave \[0, 0\]"):
        MamdaniSISO(point, _out(), (FuzzyRule("N", "N"), FuzzyRule("P", "P")))
    # Sets not reaching the universe edge.
    short = FuzzyVariable("e", (-1.0, 1.0), (_tri("N", -0.5, 0.0, 0.5),))
    with pytest.raises(ValueError, match=r"\[-1, -0.5\], \[0.5, 1\]"):
        MamdaniSISO(short, _out(), (FuzzyRule("N", "N"),))


def test_rule_validation() -> None:
    with pytest.raises(ValueError, match=r"rule 2: unknown input set 'PZ'"):
        MamdaniSISO(PAPER_INPUT, PAPER_OUTPUT, (PAPER_RULES[0], FuzzyRule("PZ", "OZ"), *PAPER_RULES[2:]))
    with pytest.raises(ValueError, match=r"rule 1: unknown output set 'OXX'"):
        MamdaniSISO(PAPER_INPUT, PAPER_OUTPUT, (FuzzyRule("NXL", "OXX"), *PAPER_RULES[1:]))
    with pytest.raises(ValueError, match=r"no rule fires on \[.*\].*'Z'"):
        MamdaniSISO(PAPER_INPUT, PAPER_OUTPUT, tuple(r for r in PAPER_RULES if r.if_set != "Z"))
    with pytest.raises(ValueError, match=r"at least one rule"):
        MamdaniSISO(PAPER_INPUT, PAPER_OUTPUT, ())


def test_rules_sharing_an_output_take_the_max() -> None:
    inp = FuzzyVariable("e", (-1.0, 1.0), (_tri("N", -1.0, -1.0, 1.0), _tri("P", -1.0, 1.0, 1.0)))
    both = MamdaniSISO(inp, _out(), (FuzzyRule("N", "P"), FuzzyRule("P", "P")))
    # Max of the two strengths (0.75 at e = 0.5), so the same as a single rule firing P at 0.75.
    assert dict((mf.name, h) for mf, h in both.firing(0.5)) == {"P": 0.75}
