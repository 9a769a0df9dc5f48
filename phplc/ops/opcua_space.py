"""The OPC UA address space below the plant object: which variables, their types and units, and how a /scan record
gives each one's value and status code (docs/opcua.md lists every node). Pure data and functions: no asyncua, so the
scan's side can import it cheaply; ``opcua_server`` builds the nodes from it in the server's process."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from ..config import Config
from ..io.tags import Quality
from .operator import ALARM_BITS, REQUEST_AUTO, REQUEST_MANUAL, REQUEST_RESET

NAMESPACE = "urn:phplc:opcua"
#: UNECE Rec. 20 codes (OPC UA Part 8 §5.6.3) of the units phplc's configs use; others get UnitId −1.
UNECE = {"pH": "Q30", "L/min": "L2", "%": "P1", "mS/cm": "H61", "ml/s": "40", "ml/min": "41", "s": "SEC", "ms": "C26"}
UNITS_URI = "http://www.opcfoundation.org/UA/units/un/cefact"
#: The tag's quality (phplc/io/tags.py) as an OPC UA status code: a frozen value is the last usable one.
QUALITY_STATUS = {
    Quality.GOOD: "Good",
    Quality.STALE: "UncertainLastUsableValue",
    Quality.OUT_OF_RANGE: "BadOutOfRange",
    Quality.NOT_FINITE: "BadSensorFailure",
    Quality.COMM_ERROR: "BadCommunicationError",
    Quality.TIMEOUT: "BadTimeout",
    Quality.EXCEPTION: "BadDeviceFailure",
}
MODE_WRITES = {"auto": REQUEST_AUTO, "manual": REQUEST_MANUAL, "reset": REQUEST_RESET}
#: Alarm transitions the server may fall behind by before the oldest is dropped (counted in transitions_dropped).
ALARM_BACKLOG = 256
#: The keys of a /scan record the address space reads (``slim`` sends only these to the server's process).
RECORD_KEYS = (
    "t", "scan", "tags", "sp_target", "sp", "mode", "acid_valve", "base_valve", "acid_sp", "base_sp", "overruns",
    "write_ok", "overridden", "alarms", "lat_ms", "exec_ms",
)  # fmt: skip
#: Alarm event severities (1–1000): what stops control highest.
SEVERITY = {"failsafe": 900, "comm_loss": 800, "recording_failed": 600, "ph_high": 500, "ph_low": 500}
POLICY_TYPES = {
    "Basic256Sha256": "Basic256Sha256_SignAndEncrypt",
    "Aes128Sha256RsaOaep": "Aes128Sha256RsaOaep_SignAndEncrypt",
    "Aes256Sha256RsaPss": "Aes256Sha256RsaPss_SignAndEncrypt",
    "None": "NoSecurity",
}


@dataclass(frozen=True, slots=True)
class Point:
    """One variable: where it sits, its type, and how a /scan record gives its value and status code name."""

    folder: str
    name: str
    kind: str  # "analog" (Double, AnalogItemType), "double", "uint64", "bool", "string", "strings"
    read: Callable[[Mapping[str, Any]], tuple[Any, str]]
    description: str
    units: str = ""
    eu_range: tuple[float, float] | None = None
    write: str | None = None  # the holding-register name a write maps onto (check_request's vocabulary)


def _num(v: Any, bad: str = "BadNotConnected") -> tuple[float, str]:
    return (math.nan, bad) if v is None else (float(v), "Good")


def points(cfg: Config) -> list[Point]:
    """The address space below the plant object, in browse order."""
    out: list[Point] = []
    for role, tag_name in cfg.bindings.inputs().items():
        tag = cfg.tag(tag_name)
        lo = tag.valid_min if tag.valid_min is not None else -math.inf
        hi = tag.valid_max if tag.valid_max is not None else math.inf

        def read_tag(rec: Mapping[str, Any], role: str = role) -> tuple[float, str]:
            t = rec["tags"].get(role)
            if t is None:
                return math.nan, "BadWaitingForInitialData"
            v = t["v"]
            return (math.nan if v is None else float(v)), QUALITY_STATUS[Quality(t["q"])]

        out.append(
            Point(
                "Tags",
                role,
                "analog",
                read_tag,
                f"{role}: tag {tag.name} ({tag.device} {tag.table} {tag.address}), the value the scan read",
                tag.units,
                (lo, hi),
            )
        )
    sp, flow = cfg.setpoint, cfg.tag(cfg.bindings.acid_flow).units
    out += [
        Point("Control", "setpoint", "analog", lambda r: (float(r["sp_target"]), "Good"),
              f"setpoint target, pH; write to set it (accepted {sp.min}–{sp.max})", "pH", (sp.min, sp.max),
              "setpoint"),
        Point("Control", "setpoint_ramped", "analog", lambda r: (float(r["sp"]), "Good"),
              "setpoint used this scan (after the rate limit)", "pH", (sp.min, sp.max)),
        Point("Control", "mode", "string", lambda r: (str(r["mode"]), "Good"),
              "auto | manual | failsafe; write auto, manual, or reset (from failsafe)", write="mode_request"),
        Point("Control", "acid_valve", "analog", lambda r: (float(r["acid_valve"]), "Good"),
              "CV200 output written this scan; write in manual to set it", "%", (0.0, 100.0), "acid_valve_manual"),
        Point("Control", "base_valve", "analog", lambda r: (float(r["base_valve"]), "Good"),
              "CV210 output written this scan; write in manual to set it", "%", (0.0, 100.0), "base_valve_manual"),
        Point("Control", "acid_flow_sp", "analog", lambda r: _num(r["acid_sp"]),
              "acid flow loop setpoint (BadNotConnected: no flow loop)", flow, (0.0, math.inf)),
        Point("Control", "base_flow_sp", "analog", lambda r: _num(r["base_sp"]),
              "base flow loop setpoint (BadNotConnected: no flow loop)", flow, (0.0, math.inf)),
        Point("Status", "scan_number", "uint64", lambda r: (int(r["scan"]), "Good"), "number of the last scan, from 0"),
        Point("Status", "plant_time", "double", lambda r: (float(r["t"]), "Good"),
              "scan time since start, s (plant time in lockstep)", "s"),
        Point("Status", "overruns", "uint64", lambda r: (int(r["overruns"]), "Good"),
              "scans that started a period or more late"),
        Point("Status", "comm_ok", "bool", lambda r: (bool(r["x"]["comm_ok"]), "Good"), "every device answered"),
        Point("Status", "write_ok", "bool", lambda r: (bool(r["write_ok"]), "Good"), "the outputs were written"),
        Point("Status", "overridden", "bool", lambda r: (bool(r["overridden"]), "Good"),
              "the safety block overrode the strategy's outputs"),
        Point("Alarms", "active", "strings", lambda r: (list(r["alarms"]), "Good"), "the alarms active this scan"),
    ]  # fmt: skip
    for name in ALARM_BITS:
        out.append(Point("Alarms", name, "bool", _alarm_reader(name), f"alarm {name} active"))
    return out


def _alarm_reader(name: str) -> Callable[[Mapping[str, Any]], tuple[Any, str]]:
    return lambda r: (name in r["alarms"], "Good")


def slim(rec: Mapping[str, Any]) -> dict[str, Any]:
    """The part of a /scan record the address space reads: what the scan hands to the server's process."""
    out = {k: rec[k] for k in RECORD_KEYS}
    out["x"] = {"comm_ok": rec["x"]["comm_ok"]}
    return out
