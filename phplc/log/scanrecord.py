"""The /scan record: what one scan saw and computed, as written to the log and read back by replay.

The single owner of the record's shape: the builder (``scan_record``, ``output_fields``), its inverse
(``inputs_from_record``) and the reader of older shapes (``upgrade_record``). ``phplc.log.schemas`` describes the
same shape for Foxglove; both take the input roles from ``phplc.control.signals.INPUT_ROLES``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Protocol

from ..control.safety import Mode, OperatorRequest, SafetyOutput
from ..control.setpoint import SetpointOutput
from ..control.signals import INPUT_ROLES, ControllerInputs
from ..control.strategy import StrategyOutput
from ..io.tags import TagValue

NAN = math.nan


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


def _num(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _pid(out: Any) -> dict[str, float | None] | None:
    return None if out is None else {"p": _num(out.p), "i": _num(out.i), "d": _num(out.d), "out": _num(out.output)}


def output_fields(y: ProgramOutputs) -> dict[str, Any]:
    """Everything the program computed in one scan, as recorded; ``replay --verify`` recomputes and compares it."""
    st, sf, sp = y.strategy, y.safety, y.setpoint
    return {
        "sp": sp.value,
        "sp_target": sp.target,
        "fuzzy": _num(st.fuzzy_output),
        "share": st.base_share,
        "ff_share": _num(st.feedforward_share),
        "acid_sp": _num(st.acid_flow_sp),
        "base_sp": _num(st.base_flow_sp),
        "acid_pid": _pid(st.acid_pid),
        "base_pid": _pid(st.base_pid),
        "ph_pid": _pid(st.ph_pid),
        "conc": {"acid": _num(st.acid_conc_est), "base": _num(st.base_conc_est)},
        "holding": st.holding,
        "co2_per_naoh": _num(st.co2_per_naoh),
        "acid_valve": sf.acid_valve,
        "base_valve": sf.base_valve,
        "mode": sf.mode.value,
        "overridden": sf.overridden,
        "alarms": list(sf.alarms),
    }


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
    op = x.operator
    return {
        "scan": tick.index,
        "t": x.t,
        "dt": x.dt,
        "lat_ms": latency_s * 1000.0,
        "exec_ms": exec_s * 1000.0,
        "missed": tick.missed,
        "overruns": overruns,
        "x": {
            **{role: _num(getattr(x, role)) for role in INPUT_ROLES},
            "comm_ok": x.comm_ok,
            "sp_override": x.setpoint_override,
            "op": None
            if op is None
            else {
                "mode": None if op.mode is None else op.mode.value,
                "acid_valve": op.manual_acid_valve,
                "base_valve": op.manual_base_valve,
            },
        },
        "tags": {
            role: {"v": _num(values[tag].value), "q": values[tag].quality.value, "raw": list(values[tag].raw)}
            for role, tag in bindings.items()
            if tag in values
        },
        **output_fields(y),
        "write_ok": write_ok,
        "band": band,
    }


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
