"""JSON Schemas of the MCAP channels, in the subset Foxglove's JSON-schema parser takes.

Foxglove (and Lichtblick) turn a channel's schema into message definitions for the Plot, State Transitions and
Raw Message panels: every object declares its properties all the way down, every field has exactly one type (a
missing value is left out of the message, see :func:`phplc.log.recorder.encode_json`, never ``[T, "null"]``), there
are no free-form maps and an enum says its type. ``tests/test_foxglove.py`` checks every channel against those
rules. The /scan schema has one property per bound input tag, so it is built from the config at start.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, Final

from ..config import Config
from ..control.safety import Mode
from ..control.signals import INPUT_ROLES
from ..io.tags import Quality
from .recorder import Channel
from .topics import EVENT_TOPIC, LOG_TOPIC, SCAN_TOPIC, STATS_TOPIC

__all__ = ["EVENT_SCHEMA", "LOG_SCHEMA", "STATS_SCHEMA", "channels", "scan_schema"]

_DRAFT: Final = "https://json-schema.org/draft/2020-12/schema"
_NUM: Final[dict[str, Any]] = {"type": "number"}
_INT: Final[dict[str, Any]] = {"type": "integer", "minimum": 0}
_STR: Final[dict[str, Any]] = {"type": "string"}
_BOOL: Final[dict[str, Any]] = {"type": "boolean"}
_MODE: Final[dict[str, Any]] = {"type": "string", "enum": [m.value for m in Mode]}


def _obj(description: str, properties: dict[str, Any], required: Iterable[str] = ()) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "description": description, "properties": properties}
    if required := list(required):
        out["required"] = required
    return out


def _pid(loop: str) -> dict[str, Any]:
    return _obj(
        f"{loop} PID terms (absent when the loop does not run); a term is absent when not finite",
        {"p": _NUM, "i": _NUM, "d": _NUM, "out": _NUM},
    )


_TAG: Final = _obj(
    "one input tag as read: value (absent when not finite), quality, raw registers",
    {
        "v": _NUM,
        "q": {"type": "string", "enum": [q.value for q in Quality], "description": "anything but good is bad"},
        "raw": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 65535}},
    },
    ("q", "raw"),
)

_TIMING: Final[dict[str, Any]] = {
    "scans": _INT,
    **{f"{p}_{k}_ms": _NUM for p in ("latency", "exec") for k in ("min", "mean", "p99", "max")},
    "overruns": _INT,
    "missed_periods": _INT,
}


def scan_schema(roles: Iterable[str]) -> dict[str, Any]:
    """The /scan schema for these bound input roles (``tags`` gets one property per role)."""
    return {
        "$schema": _DRAFT,
        "title": "phplc.Scan",
        "description": "One control scan: the program's inputs, raw tags with quality, every output, timing. "
        "A value that is missing (bad quality, loop not running) is absent from the message",
        "type": "object",
        "properties": {
            "scan": _INT,
            "t": {"type": "number", "description": "scan time, s from the run's start (plant time in lockstep)"},
            "dt": {"type": "number", "description": "scan period, s"},
            "lat_ms": {"type": "number", "description": "wake-up latency after the deadline"},
            "exec_ms": {"type": "number", "description": "read + control + write"},
            "missed": _INT,
            "overruns": _INT,
            "x": _obj(
                "the control program's inputs (a value is absent when its quality is bad)",
                {
                    **{role: _NUM for role in INPUT_ROLES},
                    "comm_ok": _BOOL,
                    "sp_override": {"type": "number", "description": "operator setpoint request this scan"},
                    "op": _obj(
                        "operator mode/manual-valve request this scan (absent: none)",
                        {"mode": _MODE, "acid_valve": _NUM, "base_valve": _NUM},
                    ),
                },
                ("comm_ok",),
            ),
            "tags": _obj("the bound input tags by role", {role: _TAG for role in roles}),
            "sp": {"type": "number", "description": "pH setpoint in force"},
            "sp_target": {"type": "number", "description": "setpoint the ramp is heading for"},
            "fuzzy": _NUM,
            "share": {"type": "number", "description": "base share of the total flow setpoint"},
            "ff_share": _NUM,
            "acid_sp": {"type": "number", "description": "acid flow setpoint, L/min"},
            "base_sp": {"type": "number", "description": "base flow setpoint, L/min"},
            "acid_pid": _pid("acid flow"),
            "base_pid": _pid("base flow"),
            "ph_pid": _pid("pH"),
            "conc": _obj("estimated acid and base concentrations, mol/L", {"acid": _NUM, "base": _NUM}),
            "holding": _BOOL,
            "co2_per_naoh": {
                "type": "number",
                "description": "buffer belief in use, mol CO2 per mol NaOH (strategy.buffer_estimation on)",
            },
            "acid_valve": {"type": "number", "minimum": 0, "maximum": 100, "description": "command, %"},
            "base_valve": {"type": "number", "minimum": 0, "maximum": 100, "description": "command, %"},
            "mode": _MODE,
            "overridden": _BOOL,
            "alarms": {"type": "array", "items": _STR, "description": "alarms active this scan"},
            "osc": _obj(
                "the oscillation detector ([oscillation] on only): Hägglund's IAE detector and the gain back-off",
                {
                    "on": _BOOL,
                    "detections": {"type": "number", "description": "load detections, exponentially forgotten"},
                    "declarations": _INT,
                    "half_period_s": {"type": "number", "description": "the last half period of the error, s"},
                    "amplitude": {"type": "number", "description": "peak |error| of the last detection, pH"},
                    "period_s": {"type": "number", "description": "the period the IAE limit uses, s"},
                    "gain": {"type": "number", "description": "the factor on the pH loop's error"},
                },
            ),
            "adapt": _obj(
                "the lab curve's online correction (strategy.characterizer.adapt on only)",
                {
                    "points": {**_INT, "description": "settled points learnt (those loaded at start included)"},
                    "settled_s": {"type": "number", "description": "how long the current window has been settled, s"},
                    "learnt": {"type": "boolean", "description": "a point was learnt this scan"},
                    "bins_ph": {"type": "array", "items": _NUM, "description": "the learnt bins' centre pH"},
                    "shift": {
                        "type": "array",
                        "items": _NUM,
                        "description": "the learnt curve's base share less the lab's at those pH",
                    },
                },
            ),
            "write_ok": _BOOL,
            "band": _obj(
                "pH alarm limits (safety.ph_low_alarm, ph_high_alarm), for plotting beside the pH",
                {"lo": _NUM, "hi": _NUM},
            ),
        },
        "required": ["scan", "t", "dt", "x", "tags", "sp", "share", "acid_valve", "base_valve", "mode", "alarms"],
    }


EVENT_SCHEMA: Final[dict[str, Any]] = {
    "$schema": _DRAFT,
    "title": "phplc.Event",
    "description": "Mode changes, alarms, comm errors, operator requests and writes, config loads, shutdown. "
    "Which fields are present depends on kind",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "scan time, s"},
        "kind": {"type": "string", "description": "mode_change, alarm_raised, comm_error, config_loaded, ..."},
        "mode": _MODE,
        "previous": _MODE,
        "alarm": _STR,
        "failures": {"type": "array", "items": _STR},
        "error": _STR,
        "setpoint": _NUM,
        "acid_valve": _NUM,
        "base_valve": _NUM,
        "acid_valve_manual": _NUM,
        "base_valve_manual": _NUM,
        "mode_request": {"type": "string", "enum": ["auto", "manual", "reset"]},
        "via": {"type": "string", "description": "operator_write: the interface, when not Modbus (opcua, live)"},
        "user": {"type": "string", "description": "operator_write via OPC UA: the session's user"},
        "version": _STR,
        "config_sha256": _STR,
        "strategy": _STR,
        "clock": {"type": "string", "enum": ["realtime", "lockstep"]},
        "period_s": _NUM,
        "connected": _BOOL,
        "host": _STR,
        "port": _INT,
        "unit_id": _INT,
        "safe_outputs_written": _BOOL,
        "path": _STR,
        "reason": _STR,
        "points": _INT,
        **_TIMING,
    },
    "required": ["t", "kind"],
}

STATS_SCHEMA: Final[dict[str, Any]] = {
    "$schema": _DRAFT,
    "title": "phplc.ScanStats",
    "description": "Scan timing over the run so far (p99 over a sliding window), every scan.stats_interval_s",
    "type": "object",
    "properties": {
        "t": {"type": "number"},
        **_TIMING,
        "record_dropped": _INT,
        "live_dropped": {"type": "integer", "minimum": 0, "description": "live view ([live] on): messages dropped"},
    },
    "required": ["t", "scans", "overruns"],
}

# foxglove.Log, so the structlog lines mirrored into the file show in Foxglove's log panel.
LOG_SCHEMA: Final[dict[str, Any]] = {
    "$schema": _DRAFT,
    "title": "foxglove.Log",
    "type": "object",
    "properties": {
        "timestamp": _obj("on the log's time base", {"sec": _INT, "nsec": _INT}, ("sec", "nsec")),
        "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
        "message": _STR,
        "name": _STR,
        "file": _STR,
        "line": _INT,
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}


def channels(cfg: Config) -> tuple[Channel, ...]:
    """The recorder's channels for this config (the /scan schema names its bound input tags)."""
    return (
        Channel(SCAN_TOPIC, "phplc.Scan", scan_schema(cfg.bindings.inputs())),
        Channel(EVENT_TOPIC, "phplc.Event", EVENT_SCHEMA),
        Channel(STATS_TOPIC, "phplc.ScanStats", STATS_SCHEMA),
        Channel(LOG_TOPIC, "foxglove.Log", LOG_SCHEMA),
    )
