"""Recorder and log reader on real files: round trip, kill -9, rotation, I/O failure, recovery."""

from __future__ import annotations

import fcntl
import json
import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import jsonschema  # type: ignore[import-untyped]
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from phplc.log.reader import LoggedMessage, is_finished, iter_messages, read_attachments, read_metadata
from phplc.log.recorder import Channel, Recorder, RecorderSettings, encode_json
from phplc.log.recovery import recover, recover_directory

REPO = Path(__file__).resolve().parents[1]

SCAN_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object",
    "properties": {
        "scan": {"type": "integer", "minimum": 0},
        "ph": {"type": "number"},
        "special": {"type": "number"},
        "flows": {"type": "array", "items": {"type": ["number", "null"]}},
        "mode": {"type": "string", "enum": ["AUTO", "MANUAL"]},
        "alarm": {"type": "boolean"},
        "raw": {"type": "array", "items": {"type": "integer"}},
    },
    "required": ["scan", "special", "flows", "mode", "alarm", "raw"],
    "additionalProperties": False,
}
EVENT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object",
    "properties": {"kind": {"type": "string"}, "text": {"type": "string"}},
    "required": ["kind", "text"],
}
STATS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object",
    "properties": {"scans": {"type": "integer"}, "late_us": {"type": "number"}},
    "required": ["scans", "late_us"],
}
CHANNELS = [
    Channel("/scan", "phplc.Scan", SCAN_SCHEMA),
    Channel("/events", "phplc.Event", EVENT_SCHEMA),
    Channel("/stats", "phplc.Stats", STATS_SCHEMA),
]
METADATA = {"phplc": {"version": "0.1.0", "config_sha256": "ab" * 32}, "plant": {"name": "pilot"}}
ATTACHMENTS = {"config.toml": b'[plant]\nname = "pilot"\n', "notes.bin": bytes(range(256))}
SPECIAL = [0.1 + 0.2, 1e-300, -0.0, 5e-324, 1.7976931348623157e308, math.pi, -1 / 3, 2.0**-1074 * 3]
SIMPLE = [Channel("/scan", "phplc.Simple", {"type": "object"})]


def _bits(obj: Any) -> Any:
    """Structure with floats replaced by their IEEE bits, so == means bit-exact (and -0.0 != 0.0)."""
    if isinstance(obj, float):
        return ("f", struct.pack("<d", obj).hex())
    if isinstance(obj, dict):
        return {k: _bits(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_bits(v) for v in obj]
    return obj


def _scan(i: int) -> dict[str, Any]:
    return {
        "scan": i,
        "ph": 7.0 + math.sin(i * 0.01) / 3 if i % 50 else math.nan,
        "special": SPECIAL[i % len(SPECIAL)],
        "flows": [i * 0.1, math.inf if i % 77 == 0 else 1.0 / (i + 1), -math.inf if i % 91 == 0 else 2.5],
        "mode": "AUTO" if i % 3 else "MANUAL",
        "alarm": i % 7 == 0,
        "raw": [(i * 31 + k) % 65536 for k in range(20)],
    }


def _expected(message: dict[str, Any]) -> dict[str, Any]:
    """What reading back must give: a non-finite float is left out of an object, None in an array."""

    def fix(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, list):
            return [fix(x) for x in v]
        return v

    return {k: fix(v) for k, v in message.items() if not (isinstance(v, float) and not math.isfinite(v))}


def _recorder(directory: Path, channels: list[Channel] = CHANNELS, **kw: Any) -> Recorder:
    return Recorder(RecorderSettings(directory=directory, **kw), channels, metadata=METADATA, attachments=ATTACHMENTS)


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


# ----------------------------------------------------------------------------------------------- round trip
def test_round_trip_is_bit_exact_schema_valid_and_standard(tmp_path: Path) -> None:
    sent: list[tuple[str, int, dict[str, Any]]] = []
    with _recorder(tmp_path) as rec:
        for i in range(600):
            t = 1_700_000_000_000_000_000 + i * 10_000_000
            scan = _scan(i)
            assert rec.write("/scan", t, scan)
            sent.append(("/scan", t, scan))
            if i % 100 == 0:
                event = {"kind": "mode", "text": f"scan {i} µ"}
                assert rec.write("/events", t, event)
                sent.append(("/events", t, event))
            if i % 10 == 0:
                stats = {"scans": i, "late_us": i * 0.37}
                assert rec.write("/stats", t, stats)
                sent.append(("/stats", t, stats))
    assert rec.failed is None and rec.dropped == 0 and rec.written == len(sent)
    [path] = rec.files
    assert is_finished(path)

    got = list(iter_messages(path))
    assert [(m.topic, m.log_time_ns) for m in got] == [(topic, t) for topic, t, _ in sent]
    assert [_bits(m.data) for m in got] == [_bits(_expected(msg)) for _, _, msg in sent]
    validators = {c.topic: jsonschema.Draft202012Validator(c.schema) for c in CHANNELS}
    for m in got:
        validators[m.topic].validate(m.data)
    for topic in ("/scan", "/events", "/stats"):  # per-topic sequence numbers without gaps
        assert [m.sequence for m in got if m.topic == topic] == list(range(sum(t == topic for t, _, _ in sent)))
    assert [m.topic for m in iter_messages(path, topics="/events")] == ["/events"] * 6

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(sent)
        assert {c.topic: c.message_encoding for c in summary.channels.values()} == dict.fromkeys(
            ("/scan", "/events", "/stats"), "json"
        )
        schemas = {s.name: s for s in summary.schemas.values()}
        assert {s.encoding for s in schemas.values()} == {"jsonschema"}
        assert json.loads(schemas["phplc.Scan"].data) == SCAN_SCHEMA
        assert {m.name: m.metadata for m in reader.iter_metadata()} == METADATA
        assert {a.name: a.data for a in reader.iter_attachments()} == ATTACHMENTS
        theirs = [(ch.topic, msg.log_time, json.loads(msg.data)) for _, ch, msg in reader.iter_messages()]
    assert sorted(map(_bits, theirs), key=repr) == sorted(
        (_bits((m.topic, m.log_time_ns, m.data)) for m in got), key=repr
    )
    assert read_metadata(path) == METADATA
    assert read_attachments(path) == ATTACHMENTS


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=8), st.integers(-(2**70), 2**70))
def test_encode_json_floats_round_trip_bit_exactly(values: list[float], n: int) -> None:
    decoded = json.loads(encode_json({"v": values, "n": n, "x": values[0] if values else 0.5}))
    assert _bits(decoded["v"]) == _bits([v if math.isfinite(v) else None for v in values])
    assert decoded["n"] == n
    assert ("x" in decoded) == (math.isfinite(values[0]) if values else True)  # a missing member is left out


def test_encode_json_leaves_missing_members_out_at_every_depth() -> None:
    message = {"a": None, "b": {"c": math.nan, "d": 1.5, "e": {"f": None}}, "g": [None, math.inf, 2], "h": "null"}
    assert json.loads(encode_json(message)) == {"b": {"d": 1.5, "e": {}}, "g": [None, None, 2], "h": "null"}


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**40), 2**40) | st.floats() | st.text(max_size=4),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=3), inner, max_size=4),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.text(max_size=3), _JSON, max_size=5))
def test_encode_json_is_the_c_encoder_on_the_message_without_its_missing_values(message: dict[str, Any]) -> None:
    """The message is copied without its missing values and encoded once: a clean message comes out exactly as the
    C encoder writes it, and any message as the C encoder writes it with each missing member left out and each
    missing array element null (checked here by an independent walk)."""

    def clean(obj: Any) -> Any:
        if isinstance(obj, dict):
            return {k: clean(v) for k, v in obj.items() if v is not None and not _missing(v)}
        if isinstance(obj, list):
            return [None if _missing(v) else clean(v) for v in obj]
        return obj

    expected = json.dumps(clean(message), separators=(",", ":"), allow_nan=False).encode("ascii")
    assert encode_json(message) == expected
    if clean(message) == message and "NaN" not in json.dumps(message):
        assert encode_json(message) == json.dumps(message, separators=(",", ":"), allow_nan=False).encode("ascii")


def _missing(v: Any) -> bool:
    return isinstance(v, float) and not math.isfinite(v)


def test_numpy_values_and_bad_messages_are_handled(tmp_path: Path) -> None:
    with Recorder(RecorderSettings(tmp_path), SIMPLE, metadata={}) as rec:
        assert rec.write("/scan", 1, {"a": np.float64(0.1), "b": np.int64(3), "c": np.array([1.5, np.nan])})
        assert rec.write("/scan", 2, {"bad": object()})  # accepted; the writer thread drops it, counted
        assert rec.write("/scan", 3, {"ok": True})
        with pytest.raises(ValueError, match="unknown topic"):
            rec.write("/nope", 4, {})
    assert rec.encode_errors == 1 and rec.dropped == 1 and rec.written == 2
    got = list(iter_messages(rec.files[0]))
    assert [m.data for m in got] == [{"a": 0.1, "b": 3, "c": [1.5, None]}, {"ok": True}]
    assert [m.sequence for m in got] == [0, 2]  # the dropped message left a gap


def test_clean_close_finishes_file_and_later_writes_are_counted_drops(tmp_path: Path) -> None:
    rec = Recorder(RecorderSettings(tmp_path), SIMPLE, metadata={"phplc": {"v": "1"}})
    rec.start()
    path = rec.current_path
    assert path is not None and not is_finished(path)  # open: no footer yet
    assert rec.write("/scan", 5, {"i": 0})
    rec.close()
    rec.close()  # idempotent
    assert is_finished(path) and rec.current_path is None
    assert not rec.write("/scan", 6, {"i": 1}) and rec.dropped == 1
    assert [m.data for m in iter_messages(path)] == [{"i": 0}]
    assert rec.poll_failure() is None


# ----------------------------------------------------------------------------------------------- crash
KILL_CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from phplc.log.recorder import Channel, Recorder, RecorderSettings
    rec = Recorder(
        RecorderSettings(Path(sys.argv[1]), flush_interval_s=float(sys.argv[2])),
        [Channel("/scan", "phplc.Simple", {"type": "object"})],
        metadata={"phplc": {"version": "test"}},
        attachments={"config.toml": b"x = 1\\n"},
    )
    rec.start()
    print("path", rec.current_path, flush=True)
    deadline, i = time.monotonic(), 0
    while True:
        deadline += 0.005
        delay = deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if not rec.write("/scan", time.time_ns(), {"i": i, "x": i * 0.1, "y": [i, -0.0, 1e-300]}):
            print("drop", i, flush=True)
        i += 1
        if i % 5 == 0:
            print(i, flush=True)
    """
)


def test_kill9_loses_at_most_the_last_flush_interval_and_recovers(tmp_path: Path) -> None:
    flush_s, margin_s = 0.25, 0.35
    proc = subprocess.Popen(
        [sys.executable, "-c", KILL_CHILD, str(tmp_path), str(flush_s)],
        stdout=subprocess.PIPE,
        text=True,
        env=_child_env(),
        cwd=REPO,
    )
    stdout = proc.stdout
    assert stdout is not None
    lines: list[tuple[float, str]] = []
    reader = threading.Thread(target=lambda: lines.extend((time.monotonic(), ln.strip()) for ln in stdout))
    reader.start()
    try:
        t_end = time.monotonic() + 30
        while not any(ln.startswith("path") for _, ln in lines) and time.monotonic() < t_end:
            time.sleep(0.01)
        time.sleep(2.5)
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(10)
        reader.join(10)
    assert proc.returncode == -signal.SIGKILL
    path = Path(next(ln for _, ln in lines if ln.startswith("path")).split(" ", 1)[1])
    assert not [ln for _, ln in lines if ln.startswith("drop")]
    counts = [(t, int(ln)) for t, ln in lines if ln.isdigit()]
    must_have = max((n for t, n in counts if t <= t_kill - flush_s - margin_s), default=0)
    assert must_have >= 200  # ~2 s at 200 Hz, or the test proves nothing

    assert not is_finished(path)
    got = list(iter_messages(path))
    assert [m.data["i"] for m in got] == list(range(len(got)))  # a prefix: no gap, no duplicate
    assert len(got) >= must_have
    assert got[-1].data["y"] == [len(got) - 1, -0.0, 1e-300] and math.copysign(1, got[-1].data["y"][1]) < 0
    assert read_metadata(path) == {"phplc": {"version": "test"}}
    assert read_attachments(path) == {"config.toml": b"x = 1\n"}

    result = recover(path)
    assert result.path_out == path and result.messages == len(got) and result.truncated_bytes >= 0
    assert result.path_broken == path.with_name(path.name + ".broken") and result.path_broken.exists()
    assert not is_finished(result.path_broken) and is_finished(path)
    assert [(m.log_time_ns, m.data, m.sequence) for m in iter_messages(path)] == [
        (m.log_time_ns, m.data, m.sequence) for m in got
    ]
    assert read_metadata(path) == {"phplc": {"version": "test"}}
    assert read_attachments(path) == {"config.toml": b"x = 1\n"}
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(got)
    with pytest.raises(ValueError, match="already finished"):
        recover(path)


def test_any_truncation_reads_a_prefix_and_recovers(tmp_path: Path) -> None:
    src = tmp_path / "src"
    with _recorder(src, channels=SIMPLE, chunk_size=1500) as rec:
        for i in range(400):
            rec.write("/scan", 1000 + i, {"i": i, "v": i / 7})
    [path] = rec.files
    data = path.read_bytes()
    full = [m.data["i"] for m in iter_messages(path)]
    assert full == list(range(400))
    cut_path = tmp_path / "phplc-cut.mcap"
    previous = 0
    for cut in [*range(0, len(data), 97), len(data) - 1, len(data) - 30]:
        cut_path.write_bytes(data[:cut])
        got = [m.data["i"] for m in iter_messages(cut_path)]
        assert got == full[: len(got)] and len(got) >= previous
        previous = len(got)
        assert not is_finished(cut_path)
    assert previous == 400  # cut inside the summary: the data section is complete
    for cut in (9, len(data) // 3, len(data) // 2 + 11, len(data) - 30):
        work = tmp_path / f"rec{cut}"
        work.mkdir()
        target = work / "phplc-x.mcap"
        target.write_bytes(data[:cut])
        expected = [m.data["i"] for m in iter_messages(target)]
        result = recover(target)
        assert result.messages == len(expected) and is_finished(target)
        assert [m.data["i"] for m in iter_messages(target)] == expected
        assert result.path_broken.read_bytes() == data[:cut]
        assert 0 <= result.truncated_bytes <= cut


def test_recover_directory_skips_finished_and_live_files(tmp_path: Path) -> None:
    with _recorder(tmp_path, channels=SIMPLE) as done:
        for i in range(50):
            done.write("/scan", i, {"i": i})
    finished = done.files[0]
    crashed = tmp_path / "phplc-20000101T000000Z-0000.mcap"
    data = finished.read_bytes()
    crashed.write_bytes(data[: len(data) - 200])
    other = tmp_path / "other-20000101T000000Z-0000.mcap"
    other.write_bytes(data[: len(data) - 200])
    live = _recorder(tmp_path, channels=SIMPLE)
    live.start()
    try:
        live.write("/scan", 1, {"i": 0})
        time.sleep(0.05)
        results = recover_directory(tmp_path, "phplc")
        assert [r.path_out for r in results] == [crashed]
        assert results[0].messages == 50
        assert live.current_path is not None and not is_finished(live.current_path)
        assert not other.with_name(other.name + ".broken").exists()
        assert recover_directory(tmp_path, "phplc") == []
    finally:
        live.close()
    assert is_finished(live.files[0])
    with open(crashed, "rb") as f:  # recovery released its lock
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)


# ----------------------------------------------------------------------------------------------- rotation
def _check_self_describing(paths: list[Path], channels: list[Channel]) -> list[LoggedMessage]:
    out: list[LoggedMessage] = []
    for path in paths:
        assert is_finished(path)
        assert read_metadata(path) == METADATA and read_attachments(path) == ATTACHMENTS
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None
        assert {s.name for s in summary.schemas.values()} == {c.schema_name for c in channels}
        out.extend(iter_messages(path))
    return out


def test_rotation_by_size_keeps_every_message_once(tmp_path: Path) -> None:
    with _recorder(tmp_path, channels=SIMPLE, chunk_size=4096, rotate_bytes=16384) as rec:
        for i in range(3000):
            rec.write("/scan", i * 1000, {"i": i, "noise": os.urandom(24).hex()})
    assert rec.dropped == 0 and rec.written == 3000
    assert len(rec.files) >= 5 and rec.files == sorted(rec.files)
    got = _check_self_describing(rec.files, SIMPLE)
    assert [m.sequence for m in got] == list(range(3000)) == [m.data["i"] for m in got]
    assert max(p.stat().st_size for p in rec.files) < 16384 + 3 * 4096


def test_rotation_by_log_time_keeps_every_message_once(tmp_path: Path) -> None:
    with _recorder(tmp_path, rotate_seconds=1.0) as rec:
        for i in range(21):
            rec.write("/scan", 5_000_000_000 + i * 250_000_000, _scan(i))
            rec.write("/stats", 5_000_000_000 + i * 250_000_000, {"scans": i, "late_us": 0.5})
    assert len(rec.files) == 6  # 4 scans (1 s of log time) per file
    got = _check_self_describing(rec.files, CHANNELS)
    for path in rec.files:
        times = [m.log_time_ns for m in iter_messages(path)]
        assert max(times) - min(times) < 1_000_000_000
    assert [m.data["scan"] for m in got if m.topic == "/scan"] == list(range(21))
    assert [m.sequence for m in got if m.topic == "/stats"] == list(range(21))


# ----------------------------------------------------------------------------------------------- load
def test_full_speed_drops_are_counted_and_visible_as_sequence_gaps(tmp_path: Path) -> None:
    n = 100_000
    with Recorder(RecorderSettings(tmp_path), SIMPLE, metadata={}) as rec:
        accepted = sum(rec.write("/scan", i, {"i": i}) for i in range(n))
    assert rec.failed is None
    assert accepted == rec.written and rec.written + rec.dropped == n
    seqs = [m.sequence for m in iter_messages(rec.files[0])]
    assert len(seqs) == rec.written and seqs == sorted(set(seqs))
    assert n - len(seqs) == rec.dropped


def test_no_drops_at_1khz(tmp_path: Path) -> None:
    with Recorder(RecorderSettings(tmp_path), SIMPLE, metadata={}) as rec:
        deadline = time.monotonic()
        for i in range(500):
            deadline += 0.001
            while (delay := deadline - time.monotonic()) > 0:
                time.sleep(delay)
            rec.write("/scan", i, _scan(i))
    assert rec.dropped == 0 and rec.written == 500


# ----------------------------------------------------------------------------------------------- failures
def test_unwritable_directory_never_raises(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    rec = _recorder(blocker / "logs")
    rec.start()  # must not raise
    assert rec.failed is not None and "opening" in rec.failed
    assert not rec.write("/scan", 1, _scan(1)) and not rec.write("/scan", 2, _scan(2))
    assert rec.dropped == 2 and rec.written == 0
    assert rec.poll_failure() == rec.failed and rec.poll_failure() is None
    rec.close()
    assert rec.files == [] and rec.current_path is None


EFBIG_CHILD = textwrap.dedent(
    """
    import json, os, resource, signal, sys, time
    from pathlib import Path
    from phplc.log.recorder import Channel, Recorder, RecorderSettings
    rec = Recorder(
        RecorderSettings(Path(sys.argv[1]), flush_interval_s=0.05, chunk_size=4096),
        [Channel("/scan", "phplc.Simple", {"type": "object"})],
        metadata={"phplc": {"version": "test"}},
    )
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (65536, 65536))
    rec.start()
    attempts, t_end = 0, time.monotonic() + 20
    while rec.failed is None and time.monotonic() < t_end:
        rec.write("/scan", attempts, {"i": attempts, "noise": os.urandom(100).hex()})
        attempts += 1
        time.sleep(0.0005)
    after = [rec.write("/scan", attempts + k, {"i": attempts + k}) for k in range(10)]
    attempts += 10
    polls = [rec.poll_failure(), rec.poll_failure()]
    rec.close()
    rec.close()
    print(json.dumps({"failed": rec.failed, "after": after, "polls": polls, "attempts": attempts,
                      "written": rec.written, "dropped": rec.dropped, "files": [str(p) for p in rec.files]}))
    """
)


def test_file_size_limit_mid_run_fails_soft_and_keeps_data_readable(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-c", EFBIG_CHILD, str(tmp_path)],
        capture_output=True,
        text=True,
        env=_child_env(),
        cwd=REPO,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["failed"] is not None and "File too large" in result["failed"]
    assert result["after"] == [False] * 10
    assert result["polls"] == [result["failed"], None]
    [path] = map(Path, result["files"])
    assert path.stat().st_size <= 65536
    got = list(iter_messages(path))  # the part on disk stays readable, no exception at the cut
    assert [m.data["i"] for m in got] == list(range(len(got)))
    assert result["written"] <= len(got) and len(got) + result["dropped"] >= result["attempts"]
    assert len(got) > 50
    assert read_metadata(path) == {"phplc": {"version": "test"}}
    rescued = recover(path)
    assert rescued.messages == len(got) and is_finished(path)


def test_recorder_settings_reject_nonsense(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        RecorderSettings(tmp_path, prefix="a/b")
    with pytest.raises(ValueError):
        RecorderSettings(tmp_path, flush_interval_s=0)
    with pytest.raises(ValueError):
        Recorder(RecorderSettings(tmp_path), [SIMPLE[0], SIMPLE[0]], metadata={})
