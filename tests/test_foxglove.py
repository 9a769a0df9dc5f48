"""Opening logs in Foxglove: one time base on every channel, schemas in Foxglove's JSON-schema subset, the layout.

The rule checker follows Foxglove's documented JSON-schema conventions (schema encoding ``jsonschema``, a root of
``"type": "object"``) and what its parser (``parseJsonSchema`` in mcap-support) turns into message definitions:
an object declares its properties, a field has one type out of boolean/string/number/integer/object/array
(``[T, "null"]`` is rejected as "Unsupported type"), array items are one such type, strings carry no
``contentEncoding`` but base64, enums say their type, and there are no free-form maps. The runs are real: the
``phplc run`` CLI against the emulator over loopback Modbus TCP, in lockstep and in real time.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsonschema  # type: ignore[import-untyped]
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from phplc.cli.main import main as cli_main
from phplc.config import load_config
from phplc.log.reader import LoggedMessage, iter_messages
from plant_emulator.tools.process import EmulatorProcess

from .conftest import ROOT

LAYOUT = ROOT / "phplc" / "foxglove" / "layout.json"
_TYPES = frozenset({"boolean", "string", "number", "integer", "object", "array"})
_PYTYPES: dict[str, tuple[type, ...]] = {
    "string": (str,),
    "number": (int, float),
    "integer": (int,),
    "boolean": (bool,),
}


# -- the rule checker --------------------------------------------------------------------------------------------------
def foxglove_problems(schema: Mapping[str, Any], path: str = "") -> list[str]:
    """Every place where ``schema`` leaves Foxglove's JSON-schema subset (empty: Foxglove can use it)."""
    where = path or "<root>"
    if schema.get("type") != "object":
        return [f'{where}: an object schema needs "type": "object", got {schema.get("type")!r}']
    problems: list[str] = []
    properties = schema.get("properties")
    if not isinstance(properties, dict) or not properties:
        problems.append(f"{where}: an object without declared properties (a free-form map or an untyped object)")
        properties = {}
    for key in ("additionalProperties", "patternProperties"):
        if isinstance(schema.get(key), dict) or schema.get(key) is True:
            problems.append(f"{where}: {key} makes a free-form map")
    for name, field in properties.items():
        problems += _field_problems(field, f"{path}.{name}" if path else name)
    return problems


def _field_problems(field: Mapping[str, Any], path: str) -> list[str]:
    kind = field.get("type")
    if not isinstance(kind, str) or kind not in _TYPES:
        return [f"{path}: unsupported type {json.dumps(kind)} (one of {sorted(_TYPES)}, never a union)"]
    problems: list[str] = []
    if "enum" in field:
        wrong = [
            v
            for v in field["enum"]
            if not isinstance(v, _PYTYPES.get(kind, ())) or isinstance(v, bool) != (kind == "boolean")
        ]
        if wrong:
            problems.append(f"{path}: enum values {wrong} are not {kind}")
    if kind == "string" and field.get("contentEncoding", "base64") != "base64":
        problems.append(f"{path}: contentEncoding {field['contentEncoding']!r} (only base64)")
    if kind == "object":
        problems += foxglove_problems(field, path)
    if kind == "array":
        items = field.get("items")
        if not isinstance(items, dict):
            problems.append(f"{path}: an array needs one items schema")
        elif items.get("type") == "array":
            problems.append(f"{path}: arrays of arrays are not supported")
        else:
            problems += _field_problems(items, f"{path}[]")
    return problems


def undeclared(message: Any, schema: Mapping[str, Any], path: str = "") -> list[str]:
    """Members of ``message`` its schema does not declare (Foxglove would not offer them in a message path)."""
    if isinstance(message, dict):
        props = schema.get("properties", {})
        out = [f"{path}.{k}" for k in message if k not in props]
        return out + [p for k, v in message.items() if k in props for p in undeclared(v, props[k], f"{path}.{k}")]
    if isinstance(message, list) and isinstance(schema.get("items"), dict):
        return [p for v in message for p in undeclared(v, schema["items"], f"{path}[]")]
    return []


def test_the_checker_rejects_what_foxglove_rejected_in_the_old_scan_schema() -> None:
    old = {
        "type": "object",
        "properties": {
            "x": {
                "type": "object",
                "properties": {"ph": {"type": ["number", "null"]}, "op": {"type": ["object", "null"]}},
            },
            "tags": {
                "type": "object",
                "additionalProperties": {"type": "object", "properties": {"v": {"type": "number"}}},
            },
            "conc": {"type": "array", "items": {"type": ["number", "null"]}},
            "mode": {"enum": ["auto", "manual", "failsafe"]},
            "blob": {"type": "string", "contentEncoding": "hex"},
            "level": {"type": "integer", "enum": ["a"]},
        },
    }
    problems = "\n".join(foxglove_problems(old))
    for where in ("x.ph:", "x.op:", "tags:", "conc[]:", "mode:", "blob:", "level:"):
        assert where in problems, problems
    assert foxglove_problems({"type": "object", "properties": {"a": {"type": "number"}}}) == []


# -- real runs -------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Run:
    clock: str
    log: Path
    wall_start_ns: int
    wall_end_ns: int
    duration_s: float
    messages: list[LoggedMessage]


def _run_cli(tmp: Path, clock: str, duration_s: float) -> Run:
    emulator = EmulatorProcess(*(["--lockstep"] if clock == "lockstep" else []))
    try:
        text = (ROOT / "config" / "emulator.toml").read_text().replace("port = 5020", f"port = {emulator.port}")
        text = text.replace('clock = "lockstep"', f'clock = "{clock}"').replace(
            "stats_interval_s = 60.0", "stats_interval_s = 1.0"
        )
        config = tmp / "phplc.toml"
        config.write_text(text)
        cli = ["run", "--config", str(config), "--duration", str(duration_s), "--log-dir", str(tmp / "logs")]
        start = time.time_ns()
        out = subprocess.run(
            [sys.executable, "-m", "phplc.cli", *cli],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        end = time.time_ns()
        assert out.returncode == 0, out.stderr
    finally:
        emulator.close()
    [log] = sorted((tmp / "logs").glob("*.mcap"))
    return Run(clock, log, start, end, duration_s, list(iter_messages(log)))


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    return _run_cli(tmp_path_factory.mktemp("lockstep"), "lockstep", 60.0)


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    return _run_cli(tmp_path_factory.mktemp("realtime"), "realtime", 2.0)


@pytest.fixture(params=["lockstep", "realtime"])
def run(request: pytest.FixtureRequest) -> Run:
    value: Run = request.getfixturevalue(f"{request.param}_run")
    return value


def _raw(log: Path) -> Iterator[tuple[str, str, bytes, int, int]]:
    """(topic, schema name, schema data, log time, publish time) of every message, through mcap's own reader."""
    with open(log, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            assert schema is not None
            yield channel.topic, schema.name, schema.data, message.log_time, message.publish_time


def test_every_log_time_is_in_the_runs_wall_clock_window(run: Run) -> None:
    """Real time: inside the wall-clock window of the process. Lockstep: from the run's wall-clock start on, at
    most the plant time the run covered after its wall-clock end (plant time runs faster than the wall clock; its
    base is the clock's start, some time within the window, later on a loaded machine)."""
    late = run.wall_end_ns if run.clock == "realtime" else run.wall_end_ns + round(run.duration_s * 1e9)
    topics: set[str] = set()
    for topic, _, _, log_time, publish_time in _raw(run.log):
        assert run.wall_start_ns <= log_time <= max(late, run.wall_end_ns), (topic, log_time)
        assert publish_time == log_time
        topics.add(topic)
    assert topics == {"/scan", "/events", "/stats", "/log"}


def test_scan_event_and_stats_times_are_the_runs_start_plus_scan_time(run: Run) -> None:
    offsets = {m.log_time_ns - round(m.data["t"] * 1e9) for m in run.messages if m.topic != "/log"}
    # scan 0's deadline and the start-up events (t = 0, written just before the clock starts) may differ by the
    # start-up time; everything from the first scan on is on one base
    scan_offsets = {m.log_time_ns - round(m.data["t"] * 1e9) for m in run.messages if m.topic == "/scan"}
    assert len(scan_offsets) == 1
    assert max(offsets) - min(offsets) < 5e9
    log_times = [m.log_time_ns for m in run.messages if m.topic == "/log"]
    assert log_times and all(run.wall_start_ns <= t for t in log_times)


def test_every_channel_schema_is_in_foxgloves_subset_and_every_message_fits_it(run: Run) -> None:
    schemas: dict[str, dict[str, Any]] = {}
    for topic, _, data, _, _ in _raw(run.log):
        schemas.setdefault(topic, json.loads(data))
    assert set(schemas) == {"/scan", "/events", "/stats", "/log"}
    for topic, schema in schemas.items():
        assert foxglove_problems(schema) == [], topic
    cfg = load_config(ROOT / "config" / "emulator.toml")
    bound = {r for r in schemas["/scan"]["properties"]["x"]["properties"] if getattr(cfg.bindings, r, None)}
    assert set(schemas["/scan"]["properties"]["tags"]["properties"]) == bound  # one property per configured tag
    validators = {t: jsonschema.Draft202012Validator(s) for t, s in schemas.items()}
    for m in run.messages:
        validators[m.topic].validate(m.data)
        assert undeclared(m.data, schemas[m.topic]) == [], m.topic


# -- the layout ------------------------------------------------------------------------------------------------------
def _panels(node: Any) -> Iterator[str]:
    if isinstance(node, str):
        yield node
    else:
        yield from _panels(node["first"])
        yield from _panels(node["second"])


def _message_paths(obj: Any) -> Iterator[str]:
    if isinstance(obj, dict):
        for key, value in obj.items():
            if key in ("value", "topicPath", "topicToRender") and isinstance(value, str) and value:
                yield value
            else:
                yield from _message_paths(value)
    elif isinstance(obj, list):
        for value in obj:
            yield from _message_paths(value)


def _has(message: Any, fields: list[str]) -> bool:
    for name in fields:
        if not isinstance(message, dict) or name not in message:
            return False
        message = message[name]
    return True


def test_layout_names_only_topics_and_fields_that_exist(lockstep_run: Run) -> None:
    layout = json.loads(LAYOUT.read_text())
    assert set(_panels(layout["layout"])) == set(layout["configById"])  # every panel placed, none dangling
    kinds = {panel.split("!")[0] for panel in layout["configById"]}
    assert {"Plot", "StateTransitions", "RosOut", "Table", "RawMessages"} <= kinds
    schemas = {topic: json.loads(data) for topic, _, data, _, _ in _raw(lockstep_run.log)}
    paths = list(_message_paths(layout["configById"]))
    assert len(paths) >= 15
    for path in paths:
        topic, *fields = path.split(".")
        assert topic in schemas, path
        schema = schemas[topic]
        for name in fields:
            schema = schema.get("properties", {}).get(name)
            assert schema is not None, f"{path}: {name} is not in the {topic} schema"
        if fields:
            assert any(_has(m.data, fields) for m in lockstep_run.messages if m.topic == topic), path


# -- old logs --------------------------------------------------------------------------------------------------------
_OPTIONAL_X = ("ph", "acid_flow", "base_flow", "acid_conductivity", "base_conductivity", "sp_override", "op")


def _as_old(topic: str, data: dict[str, Any]) -> dict[str, Any]:
    """A message as phplc wrote it before the time base and schema changes: lists and nulls."""
    if topic != "/scan":
        return data
    old = dict(data)
    old.pop("band", None)
    old["x"] = {k: None for k in _OPTIONAL_X} | data["x"]
    for key in ("acid_pid", "base_pid", "ph_pid"):
        pid = data.get(key)
        old[key] = None if pid is None else [pid.get(k) for k in ("p", "i", "d", "out")]
    old["conc"] = [data["conc"].get("acid"), data["conc"].get("base")]
    for key in ("fuzzy", "ff_share", "acid_sp", "base_sp"):
        old.setdefault(key, None)
    return old


def test_old_logs_with_1970_times_and_list_fields_still_summarise_and_verify(
    lockstep_run: Run, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    old = tmp_path / "old.mcap"
    with open(lockstep_run.log, "rb") as src, open(old, "wb") as out:
        reader = make_reader(src)
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start()
        ids: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema is not None
            if channel.id not in ids:
                sid = writer.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, sid)
            data = _as_old(channel.topic, json.loads(message.data))
            t = round(data["t"] * 1e9) if "t" in data else 0
            writer.add_message(ids[channel.id], t, json.dumps(data).encode(), t, message.sequence)
        for a in reader.iter_attachments():
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, m.metadata)
        writer.finish()  # type: ignore[no-untyped-call]
    scans = [m for m in iter_messages(old, "/scan")]
    assert scans[0].log_time_ns == 0 and isinstance(scans[-1].data["conc"], list)
    assert all(m.data["x"]["sp_override"] is None for m in scans)  # the old nulls are there
    assert cli_main(["replay", str(old), "--verify", "--summary", "--json"]) == 0
    summary, result = (json.loads(line) for line in capsys.readouterr().out.splitlines())
    assert summary["scans"] == len(scans) and result["ok"] and result["scans_verified"] == len(scans)
