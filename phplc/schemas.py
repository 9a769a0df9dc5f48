"""JSON Schemas of the MCAP channels, so Foxglove (and jsonschema in the tests) know every field."""

from __future__ import annotations

from typing import Any

from .record import Channel

_NUM: dict[str, Any] = {"type": ["number", "null"]}
_PID: dict[str, Any] = {
    "type": ["array", "null"],
    "description": "[P, I, D, output]",
    "items": _NUM,
    "minItems": 4,
    "maxItems": 4,
}
_TAG: dict[str, Any] = {
    "type": "object",
    "properties": {
        "v": _NUM,
        "q": {"type": "string"},
        "raw": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 65535}},
    },
    "required": ["v", "q", "raw"],
}

SCAN_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "phplc.Scan",
    "description": "One control scan: the program's inputs, raw tags with quality, every output, timing",
    "type": "object",
    "properties": {
        "scan": {"type": "integer", "minimum": 0},
        "t": {"type": "number", "description": "scan time, s (plant time in lockstep)"},
        "dt": {"type": "number"},
        "lat_ms": {"type": "number", "description": "wake-up latency"},
        "exec_ms": {"type": "number", "description": "read + control + write"},
        "missed": {"type": "integer", "minimum": 0},
        "overruns": {"type": "integer", "minimum": 0},
        "x": {
            "type": "object",
            "description": "the control program's inputs (null: bad quality)",
            "properties": {
                "ph": _NUM,
                "acid_flow": _NUM,
                "base_flow": _NUM,
                "acid_conductivity": _NUM,
                "base_conductivity": _NUM,
                "acid_valve_position": _NUM,
                "base_valve_position": _NUM,
                "comm_ok": {"type": "boolean"},
                "sp_override": _NUM,
                "op": {"type": ["object", "null"]},
            },
            "required": ["ph", "acid_flow", "base_flow", "comm_ok"],
        },
        "tags": {"type": "object", "additionalProperties": _TAG},
        "sp": {"type": "number"},
        "sp_target": {"type": "number"},
        "fuzzy": _NUM,
        "share": {"type": "number", "description": "base share of the total flow setpoint"},
        "ff_share": _NUM,
        "acid_sp": _NUM,
        "base_sp": _NUM,
        "acid_pid": _PID,
        "base_pid": _PID,
        "ph_pid": _PID,
        "conc": {"type": "array", "items": _NUM},
        "holding": {"type": "boolean"},
        "acid_valve": {"type": "number", "minimum": 0, "maximum": 100},
        "base_valve": {"type": "number", "minimum": 0, "maximum": 100},
        "mode": {"enum": ["auto", "manual", "failsafe"]},
        "overridden": {"type": "boolean"},
        "alarms": {"type": "array", "items": {"type": "string"}},
        "write_ok": {"type": "boolean"},
    },
    "required": ["scan", "t", "dt", "x", "sp", "share", "acid_valve", "base_valve", "mode", "alarms"],
}

EVENT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "phplc.Event",
    "description": "Mode changes, alarms, comm errors, operator writes, config loads",
    "type": "object",
    "properties": {"t": {"type": "number"}, "kind": {"type": "string"}},
    "required": ["t", "kind"],
}

STATS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "phplc.ScanStats",
    "type": "object",
    "properties": {
        "t": {"type": "number"},
        "scans": {"type": "integer"},
        "latency_p99_ms": _NUM,
        "exec_p99_ms": _NUM,
        "overruns": {"type": "integer"},
        "missed_periods": {"type": "integer"},
        "record_dropped": {"type": "integer"},
    },
    "required": ["t", "scans", "overruns"],
}

# foxglove.Log, so the structlog lines mirrored into the file show in Foxglove's log panel.
LOG_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.Log",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0},
            },
            "required": ["sec", "nsec"],
        },
        "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}

CHANNELS = (
    Channel("/scan", "phplc.Scan", SCAN_SCHEMA),
    Channel("/events", "phplc.Event", EVENT_SCHEMA),
    Channel("/stats", "phplc.ScanStats", STATS_SCHEMA),
    Channel("/log", "foxglove.Log", LOG_SCHEMA),
)
