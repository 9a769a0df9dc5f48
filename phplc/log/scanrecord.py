"""The /scan record: what one scan saw and computed, as written to the log and read back by replay.

The single owner of the record's shape: the builder (``scan_record``, ``output_fields``), its inverse
(``inputs_from_record``) and the reader of older shapes (``upgrade_record``). ``phplc.log.schemas`` describes the
same shape for Foxglove; both take the input roles from ``phplc.control.signals.INPUT_ROLES``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from operator import attrgetter
from typing import Any, Protocol

from ..control.oscillation import OscillationOutput
from ..control.safety import Mode, OperatorRequest, SafetyOutput
from ..control.setpoint import SetpointOutput
from ..control.signals import INPUT_ROLES, ControllerInputs
from ..control.strategy import StrategyOutput
from ..io.tags import Quality, TagValue

NAN = math.nan
_isfinite = math.isfinite
#: The input roles' values of a ``ControllerInputs``, as a tuple in ``INPUT_ROLES`` order (one C call a scan).
_input_values = attrgetter(*INPUT_ROLES)
# An enum member's ``.value`` goes through a Python-level descriptor; a dict keyed by the (str) member does not.
_MODE_VALUE: dict[Mode, str] = {m: m.value for m in Mode}
_QUALITY_VALUE: dict[Quality, str] = {q: q.value for q in Quality}


class ScanTick(Protocol):
    """The clock's account of one scan (``phplc.engine.clock.Tick``)."""

    @property
    def index(self) -> int: ...
    @property
    def missed(self) -> int: ...


class ProgramOutputs(Protocol):
    """What the control program computed in one scan (``phplc.engine.controller.ControllerOutputs``)."""

    @property
    def setpoint(self) -> SetpointOutput: ...
    @property
    def strategy(self) -> StrategyOutput: ...
    @property
    def safety(self) -> SafetyOutput: ...
    @property
    def oscillation(self) -> OscillationOutput | None: ...


def _num(x: float) -> float | None:
    return x if _isfinite(x) else None


def _pid(out: Any) -> dict[str, float | None] | None:
    if out is None:
        return None
    p, i, d, o = out.p, out.i, out.d, out.output
    return {
        "p": p if _isfinite(p) else None,
        "i": i if _isfinite(i) else None,
        "d": d if _isfinite(d) else None,
        "out": o if _isfinite(o) else None,
    }


def output_fields(y: ProgramOutputs) -> dict[str, Any]:
    """Everything the program computed in one scan, as recorded; ``replay --verify`` recomputes and compares it."""
    st, sf, sp = y.strategy, y.safety, y.setpoint
    isfinite = _isfinite  # the finite-or-None conversions are written out: a call each costs more than the test
    fuzzy, ff, acid_sp, base_sp = st.fuzzy_output, st.feedforward_share, st.acid_flow_sp, st.base_flow_sp
    c1, c2, co2 = st.acid_conc_est, st.base_conc_est, st.co2_per_naoh
    out: dict[str, Any] = {
        "sp": sp.value,
        "sp_target": sp.target,
        "fuzzy": fuzzy if isfinite(fuzzy) else None,
        "share": st.base_share,
        "ff_share": ff if isfinite(ff) else None,
        "acid_sp": acid_sp if isfinite(acid_sp) else None,
        "base_sp": base_sp if isfinite(base_sp) else None,
        "acid_pid": _pid(st.acid_pid),
        "base_pid": _pid(st.base_pid),
        "ph_pid": _pid(st.ph_pid),
        "conc": {"acid": c1 if isfinite(c1) else None, "base": c2 if isfinite(c2) else None},
        "holding": st.holding,
        "co2_per_naoh": co2 if isfinite(co2) else None,
        "acid_valve": sf.acid_valve,
        "base_valve": sf.base_valve,
        "mode": _MODE_VALUE[sf.mode],
        "overridden": sf.overridden,
        "alarms": list(sf.alarms),
    }
    osc = y.oscillation
    if osc is not None:  # only with [oscillation] on: the shipped configs' records keep their shape
        out["osc"] = _osc(osc)
    ad = st.adapt
    if ad is not None:  # only with strategy.characterizer.adapt on, likewise
        out["adapt"] = {
            "points": ad.points,
            "settled_s": ad.settled_s,
            "learnt": ad.learnt,
            "bins_ph": list(ad.bins_ph),
            "shift": list(ad.shift),
        }
    return out


def _osc(o: OscillationOutput) -> dict[str, Any]:
    return {
        "on": o.oscillating,
        "detections": o.detections,
        "declarations": o.declarations,
        "half_period_s": _num(o.half_period_s),
        "amplitude": _num(o.amplitude),
        "period_s": o.period_s,
        "gain": o.gain,
    }


def _inputs_field(x: ControllerInputs) -> dict[str, Any]:
    """The ``x`` part: the input roles (finite or None), then the scan's flags and requests."""
    vals = _input_values(x)
    total = sum(vals)
    if total - total == 0.0:  # the sum is finite only if every value is: then none needs converting
        out: dict[str, Any] = dict(zip(INPUT_ROLES, vals, strict=True))
    else:
        out = {role: v if _isfinite(v) else None for role, v in zip(INPUT_ROLES, vals, strict=True)}
    op = x.operator
    out["comm_ok"] = x.comm_ok
    out["sp_override"] = x.setpoint_override
    out["op"] = (
        None
        if op is None
        else {
            "mode": None if op.mode is None else op.mode.value,
            "acid_valve": op.manual_acid_valve,
            "base_valve": op.manual_base_valve,
        }
    )
    return out


def scan_record(
    tick: ScanTick,
    x: ControllerInputs,
    y: ProgramOutputs,
    values: Mapping[str, TagValue],
    bindings: Mapping[str, str],
    *,
    latency_s: float,
    exec_s: float,
    overruns: int,
    write_ok: bool,
    band: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """The /scan message: inputs as the program saw them, raw registers and quality, every output, timing.

    ``band`` ({"lo", "hi"}: the pH alarm limits) is constant, and recorded every scan only so that Foxglove's
    Plot draws it beside the pH; replay ignores it.
    """
    tags: dict[str, Any] = {}
    for role, tag in bindings.items():
        tv = values.get(tag)
        if tv is not None:
            v = tv.value
            tags[role] = {"v": v if _isfinite(v) else None, "q": _QUALITY_VALUE[tv.quality], "raw": list(tv.raw)}
    rec = {
        "scan": tick.index,
        "t": x.t,
        "dt": x.dt,
        "lat_ms": latency_s * 1000.0,
        "exec_ms": exec_s * 1000.0,
        "missed": tick.missed,
        "overruns": overruns,
        "x": _inputs_field(x),
        "tags": tags,
    }
    rec.update(output_fields(y))
    rec["write_ok"] = write_ok
    rec["band"] = band
    return rec


_PID_KEYS = ("p", "i", "d", "out")


def upgrade_record(rec: dict[str, Any]) -> dict[str, Any]:
    """A /scan message of any phplc version in today's shape, so replay reads old logs like new ones.

    Before the Foxglove-ready schema the PID terms were ``[P, I, D, output]`` and ``conc`` was
    ``[acid, base]``, with ``null`` for a missing value; now they are objects and a missing value is left out
    (as :func:`phplc.log.recorder.encode_json` writes them). The floats are carried over untouched, so ``--verify``
    stays bit for bit on old files.
    """
    old = [k for k in ("acid_pid", "base_pid", "ph_pid") if isinstance(rec.get(k), list)]
    if not old and not isinstance(rec.get("conc"), list):
        return rec
    rec = dict(rec)
    for key in old:
        rec[key] = {k: v for k, v in zip(_PID_KEYS, rec[key], strict=False) if v is not None}
    conc = rec.get("conc")
    if isinstance(conc, list):
        rec["conc"] = {k: v for k, v in zip(("acid", "base"), conc, strict=False) if v is not None}
    return rec


def inputs_from_record(rec: Mapping[str, Any]) -> ControllerInputs:
    """Rebuild the program's inputs from a /scan message (the inverse of the ``x`` part of ``scan_record``)."""
    x = rec["x"]

    def f(key: str) -> float:
        v = x.get(key)
        return NAN if v is None else float(v)

    op = x.get("op")
    inputs = ControllerInputs(
        t=float(rec["t"]),
        dt=float(rec["dt"]),
        ph=NAN,
        acid_flow=NAN,
        base_flow=NAN,
        comm_ok=bool(x["comm_ok"]),
        setpoint_override=x.get("sp_override"),
        operator=None
        if op is None
        else OperatorRequest(
            None if op.get("mode") is None else Mode(op["mode"]), op.get("acid_valve"), op.get("base_valve")
        ),
    )
    for role in INPUT_ROLES:
        setattr(inputs, role, f(role))
    return inputs
