"""The live view over real WebSockets: `phplc run` against the emulator (lockstep), watched by a client no one here
wrote (@foxglove/ws-protocol's FoxgloveClient under node, tests/live_client/), compared with the run's MCAP.

The client is installed by ``make setup-live-client`` (``npm ci --prefix tests/live_client``; ``make test`` and CI
run it first). Without it these tests fail, saying so: they never skip.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from mcap.reader import make_reader

from phplc.config import ConfigError, load_config, parse_config
from phplc.log.recorder import Channel, encode_json
from phplc.log.topics import EVENT_TOPIC, LOG_TOPIC, SCAN_TOPIC, STATS_TOPIC
from phplc.ops.live import LiveServer, LiveTee, _Listener
from plant_emulator.tools.process import EmulatorProcess

from .conftest import ROOT

CLIENT_DIR = ROOT / "tests" / "live_client"
CLIENT = CLIENT_DIR / "client.mjs"
N_SCANS = 40


def node() -> str:
    exe = shutil.which("node")
    if exe is None:
        pytest.fail("node is not on PATH: the live view's tests need node (v18 or later) and `make setup-live-client`")
    if not (CLIENT_DIR / "node_modules" / "@foxglove" / "ws-protocol").is_dir():
        pytest.fail(
            "tests/live_client/node_modules is missing: run `make setup-live-client` (npm ci in tests/live_client)"
        )
    return exe


@dataclass
class LiveRun:
    """A `phplc run` child with the live view on, its stderr drained by a thread."""

    proc: subprocess.Popen[str]
    log_dir: Path
    port: int = 0
    metrics_port: int = 0
    stderr: list[str] = field(default_factory=list)

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=30)
        return "".join(self.stderr)

    def mcap(self) -> Path:
        [path] = sorted(self.log_dir.glob("pilot-*.mcap"))
        return path


@pytest.fixture
def live_run(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[LiveRun]:
    """`phplc run` (lockstep, no duration: stopped by SIGTERM) with ``[live]`` and ``[metrics]`` on port 0;
    parametrized (indirect) with ``writable``, ``toml`` (more config) and ``record_off``."""
    options = getattr(request, "param", {})
    writable = bool(options.get("writable", False))
    with EmulatorProcess("--lockstep") as emulator:
        text = (ROOT / "config" / "emulator.toml").read_text().replace("port = 5020", f"port = {emulator.port}")
        text = text.replace("stats_interval_s = 60.0", "stats_interval_s = 1.0")
        text += f"\n[live]\nenabled = true\nport = 0\nwritable = {'true' if writable else 'false'}\n"
        text += "\n[metrics]\nenabled = true\nport = 0\n" + options.get("toml", "")
        if options.get("record_off"):
            text = text.replace("[record]\n", "[record]\nenabled = false\n")
        config = tmp_path / "phplc.toml"
        config.write_text(text)
        log_dir = tmp_path / "logs"
        proc = subprocess.Popen(
            [sys.executable, "-m", "phplc.cli", "run", "--config", str(config), "--log-dir", str(log_dir)],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        run = LiveRun(proc, log_dir)
        found = threading.Event()

        def drain() -> None:
            assert proc.stderr is not None
            for line in proc.stderr:
                run.stderr.append(line)
                if '"metrics_listening"' in line:
                    run.metrics_port = int(json.loads(line)["port"])
                    found.set()
                elif '"live_listening"' in line:
                    run.port = int(json.loads(line)["port"])

        threading.Thread(target=drain, daemon=True).start()
        try:
            assert found.wait(60), "phplc did not report live_listening:\n" + "".join(run.stderr)
            assert run.port > 0
            yield run
        finally:
            run.stop()


def client(port: int, *args: str, timeout_s: float = 60.0) -> list[dict[str, Any]]:
    out = subprocess.run(
        [node(), str(CLIENT), f"ws://127.0.0.1:{port}", *args, "--timeout", str(timeout_s - 10)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    lines = [json.loads(line) for line in out.stdout.splitlines() if line.strip()]
    assert out.returncode == 0, f"client failed ({out.returncode}): {lines[-3:]} {out.stderr[-2000:]}"
    return lines


def mcap_messages(path: Path) -> tuple[dict[str, tuple[str, bytes]], list[tuple[str, int, bytes]]]:
    """(schemas by topic: (name, data)), and every message as (topic, log time, raw bytes), from the file itself."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {
            c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].data)
            for c in summary.channels.values()
        }
        messages = [(c.topic, m.log_time, bytes(m.data)) for _, c, m in reader.iter_messages(log_time_order=False)]
    return schemas, messages


def _metrics(port: int) -> dict[str, float]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as response:
        text = response.read().decode()
    return {
        name: float(value)
        for name, _, value in (line.partition(" ") for line in text.splitlines())
        if name.startswith("phplc_live_")
    }


def test_live_scans_are_the_mcaps_scans_byte_for_byte(live_run: LiveRun) -> None:
    assert _metrics(live_run.metrics_port) == {
        "phplc_live_published_total": 0.0,
        "phplc_live_dropped_total": 0.0,
        "phplc_live_clients": 0.0,
    }
    lines = client(live_run.port, "--topic", SCAN_TOPIC, "--count", str(N_SCANS))
    metrics = _metrics(live_run.metrics_port)
    assert metrics["phplc_live_published_total"] >= N_SCANS and metrics["phplc_live_dropped_total"] == 0
    stderr = live_run.stop()
    assert live_run.proc.returncode == 0, stderr
    opened = next(line for line in lines if line["event"] == "open")
    assert opened["protocol"] == "foxglove.sdk.v1"
    received = [line for line in lines if line["event"] == "message"]
    assert len(received) == N_SCANS and all(line["topic"] == SCAN_TOPIC for line in received)
    scans = [json.loads(line["data"])["scan"] for line in received]
    assert scans == list(range(scans[0], scans[0] + N_SCANS)), "not consecutive"

    schemas, messages = mcap_messages(live_run.mcap())
    logged = {json.loads(data)["scan"]: (t, data) for topic, t, data in messages if topic == SCAN_TOPIC}
    for line in received:
        t, data = logged[json.loads(line["data"])["scan"]]
        assert line["data"].encode() == data  # the same bytes: one record, one encoder
        assert int(line["log_time"]) == t
    # Every channel advertised with the file's schema, so the shipped layout reads a live connection as it reads
    # the file (tests/test_foxglove.py checks the layout against the file's schemas).
    advertised = {line["topic"]: line for line in lines if line["event"] == "advertise"}
    assert set(advertised) == {SCAN_TOPIC, EVENT_TOPIC, STATS_TOPIC, LOG_TOPIC} == set(schemas)
    for topic, (name, data) in schemas.items():
        ad = advertised[topic]
        assert (ad["schemaName"], ad["schemaEncoding"], ad["encoding"]) == (name, "jsonschema", "json")
        assert json.loads(ad["schema"]) == json.loads(data)
    stats = [json.loads(data) for topic, _, data in messages if topic == STATS_TOPIC]
    assert stats and all(s["live_dropped"] == 0 for s in stats), (len(logged), stats)


def _response(lines: list[dict[str, Any]], n: int) -> dict[str, Any]:
    [reply] = [line for line in lines if line["event"] == "parameterValues" and line["id"] == f"set-{n}"]
    return {p["name"]: p["value"] for p in reply["parameters"]}


def _events(path: Path, kind: str) -> list[dict[str, Any]]:
    _, messages = mcap_messages(path)
    out = [json.loads(data) for topic, _, data in messages if topic == EVENT_TOPIC]
    return [e for e in out if e["kind"] == kind]


def test_parameter_writes_are_refused_when_not_writable(live_run: LiveRun) -> None:
    lines = client(live_run.port, "--count", "3", "--set", '{"setpoint": 7.5}', "--set", '{"mode": "manual"}')
    stderr = live_run.stop()
    first, second = _response(lines, 0), _response(lines, 1)
    assert first["setpoint"] == 7.0 and second["mode"] == "auto"  # what is in force, unchanged
    statuses = [line["message"] for line in lines if line["event"] == "status"]
    assert len(statuses) == 2 and all("read-only" in s for s in statuses)
    assert _events(live_run.mcap(), "operator_write") == []
    assert _events(live_run.mcap(), "operator_request") == []
    assert stderr.count('"live_write_refused"') == 2


@pytest.mark.parametrize("live_run", [{"writable": True}], indirect=True, ids=["writable"])
def test_parameter_writes_are_validated_when_writable(live_run: LiveRun) -> None:
    sets = ('{"setpoint": 7.5}', '{"setpoint": 20}', '{"mode": "reset"}', '{"mode": "manual"}', '{"bogus": 1}')
    lines = client(
        live_run.port, "--count", "3", *(a for s in sets for a in ("--set", s)), "--await-param", '["mode", "manual"]'
    )
    stderr = live_run.stop()
    assert live_run.proc.returncode == 0, stderr
    assert _response(lines, 0)["setpoint"] == 7.5  # accepted
    assert _response(lines, 1)["setpoint"] != 20  # out of range (2–12): refused
    assert _response(lines, 2)["mode"] == "auto"  # a failsafe reset outside FAILSAFE: refused
    pushed = [line for line in lines if line["event"] == "parameterValues" and line["id"] is None]
    assert any(("mode", "manual") in [(p["name"], p["value"]) for p in line["parameters"]] for line in pushed)
    statuses = [line["message"] for line in lines if line["event"] == "status"]
    assert len(statuses) == 3
    assert "outside 2.0–12.0" in statuses[0] and "failsafe reset" in statuses[1] and "bogus" in statuses[2]
    writes = _events(live_run.mcap(), "operator_write")
    assert [(w.get("setpoint"), w.get("mode_request"), w["via"]) for w in writes] == [
        (7.5, None, "live"),
        (None, "manual", "live"),
    ]
    _, messages = mcap_messages(live_run.mcap())
    scans = [json.loads(data) for topic, _, data in messages if topic == SCAN_TOPIC]
    assert scans[-1]["sp_target"] == 7.5 and scans[-1]["mode"] == "manual"  # both reached the scan
    assert stderr.count('"live_write_refused"') == 3


@pytest.mark.parametrize("live_run", [{"record_off": True}], indirect=True, ids=["record_off"])
def test_without_recording_the_publisher_encodes_and_the_scans_still_arrive(live_run: LiveRun) -> None:
    lines = client(live_run.port, "--topic", SCAN_TOPIC, "--count", str(N_SCANS))
    stderr = live_run.stop()
    assert live_run.proc.returncode == 0, stderr
    assert not list(live_run.log_dir.glob("*.mcap"))  # nothing recorded: the tee fed the live view directly
    records = [json.loads(line["data"]) for line in lines if line["event"] == "message"]
    assert [r["scan"] for r in records] == list(range(records[0]["scan"], records[0]["scan"] + N_SCANS))
    for line, rec in zip((line for line in lines if line["event"] == "message"), records, strict=True):
        assert encode_json(rec) == line["data"].encode()  # the recorder's encoding, from the publisher thread
    assert {"x", "tags", "sp", "acid_valve", "base_valve", "mode", "alarms"} <= set(records[0])


SCHEDULED = "\n[[setpoint.schedule]]\nat_s = 300.0\nph = 8.0\n"


@pytest.mark.parametrize("live_run", [{"toml": SCHEDULED}], indirect=True, ids=["scheduled"])
def test_parameter_changes_made_by_the_scan_are_pushed_to_subscribers(live_run: LiveRun) -> None:
    """A setpoint change no client asked for (the schedule's step at 300 s plant time) reaches a client subscribed
    to the setpoint parameter."""
    lines = client(live_run.port, "--count", "1", "--await-param", '["setpoint", 8]')
    live_run.stop()
    pushed = [line for line in lines if line["event"] == "parameterValues" and line["id"] is None]
    assert any(("setpoint", 8) in [(p["name"], p["value"]) for p in line["parameters"]] for line in pushed)
    assert _events(live_run.mcap(), "operator_write") == []  # the scan's own change, no write from anyone


def test_a_missing_sdk_is_named_with_its_install_command(tmp_path: Path) -> None:
    shadow = tmp_path / "shadow"
    shadow.mkdir()
    (shadow / "foxglove.py").write_text("raise ImportError('no foxglove here')\n")
    text = (ROOT / "config" / "emulator.toml").read_text() + "\n[live]\nenabled = true\n"
    config = tmp_path / "phplc.toml"
    config.write_text(text)
    out = subprocess.run(
        [sys.executable, "-m", "phplc.cli", "run", "--config", str(config), "--log-dir", str(tmp_path / "logs")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": f"{shadow}{os.pathsep}{ROOT}"},
    )
    assert out.returncode == 2, out.stderr
    assert "live.enabled" in out.stderr and "pip install phplc[live]" in out.stderr
    assert not list((tmp_path / "logs").glob("*.mcap"))  # refused before anything ran


def test_the_hand_off_is_bounded_and_counts_drops_into_stats() -> None:
    """The scan's side without a server: no subscriber, nothing queued; a full hand-off drops and counts."""
    channels = [Channel(SCAN_TOPIC, "phplc.Scan", {"type": "object"}), Channel(STATS_TOPIC, "s", {"type": "object"})]
    live = LiveServer(channels, queue_size=16)
    assert live.write(SCAN_TOPIC, 1, {"scan": 0}) is False and live.dropped == 0  # nobody is watching
    _Listener(live).on_subscribe(SimpleNamespace(id=1), SimpleNamespace(topic=SCAN_TOPIC))  # type: ignore[arg-type]
    _Listener(live).on_subscribe(SimpleNamespace(id=1), SimpleNamespace(topic=STATS_TOPIC))  # type: ignore[arg-type]
    assert live.clients == 1
    accepted = [live.write(SCAN_TOPIC, i, {"scan": i}) for i in range(20)]
    assert accepted == [True] * 16 + [False] * 4 and live.dropped == 4

    class Sink:
        def __init__(self) -> None:
            self.got: list[tuple[str, dict[str, Any]]] = []
            self.dropped = 0

        def write(self, topic: str, log_time_ns: int, message: Any) -> bool:
            self.got.append((topic, message))
            return True

        def poll_failure(self) -> str | None:
            return None

    sink = Sink()
    tee = LiveTee(sink, live)
    assert tee.write(STATS_TOPIC, 5, {"t": 1.0, "scans": 10, "overruns": 0}) is True
    assert sink.got == [(STATS_TOPIC, {"t": 1.0, "scans": 10, "overruns": 0, "live_dropped": 4})]
    assert live.dropped == 5  # the stats message found the hand-off full too


def test_replay_play_live_serves_a_recorded_run_as_it_was_recorded(tmp_path: Path) -> None:
    """`phplc replay --play --live` of a lockstep run: the client gets consecutive scans, the file's bytes, the file's
    log times, and every channel with the file's schema."""
    with EmulatorProcess("--lockstep") as emulator:
        text = (ROOT / "config" / "emulator.toml").read_text().replace("port = 5020", f"port = {emulator.port}")
        config = tmp_path / "phplc.toml"
        config.write_text(text)
        log_dir = tmp_path / "logs"
        cmd = [sys.executable, "-m", "phplc.cli", "run", "--config", str(config), "--duration", "60"]
        done = subprocess.run([*cmd, "--log-dir", str(log_dir)], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
    [log] = sorted(log_dir.glob("pilot-*.mcap"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "phplc.cli", "replay", str(log), "--play", "--live", "127.0.0.1:0", "--rate", "10"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()
        assert "serving" in line and "ws://127.0.0.1:" in line, line
        port = int(line.split("ws://127.0.0.1:")[1].split()[0])
        lines = client(port, "--topic", SCAN_TOPIC, "--count", "30")
        _, rest = proc.communicate(timeout=60)
        assert proc.returncode == 0, rest
        assert "live playback ended" in rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    received = [line for line in lines if line["event"] == "message"]
    scans = [json.loads(line["data"])["scan"] for line in received]
    assert len(scans) == 30 and scans == list(range(scans[0], scans[0] + 30))
    schemas, messages = mcap_messages(log)
    logged = {json.loads(data)["scan"]: (t, data) for topic, t, data in messages if topic == SCAN_TOPIC}
    for line in received:
        t, data = logged[json.loads(line["data"])["scan"]]
        assert line["data"].encode() == data and int(line["log_time"]) == t
    advertised = {line["topic"]: line for line in lines if line["event"] == "advertise"}
    assert set(advertised) == set(schemas)
    for topic, (name, data) in schemas.items():
        assert advertised[topic]["schemaName"] == name and json.loads(advertised[topic]["schema"]) == json.loads(data)


def test_a_live_port_in_use_stops_the_start_with_exit_2(tmp_path: Path) -> None:
    with socket.socket() as taken, EmulatorProcess("--lockstep") as emulator:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        text = (ROOT / "config" / "emulator.toml").read_text().replace("port = 5020", f"port = {emulator.port}")
        config = tmp_path / "phplc.toml"
        config.write_text(text + f"\n[live]\nenabled = true\nport = {port}\n")
        out = subprocess.run(
            [sys.executable, "-m", "phplc.cli", "run", "--config", str(config), "--log-dir", str(tmp_path / "logs")],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert out.returncode == 2, out.stderr
    assert f"live view on 127.0.0.1:{port}" in out.stderr and '"safe_outputs_written": true' in out.stderr


def test_live_is_off_by_default_and_loopback_8765_when_on(tmp_path: Path) -> None:
    cfg = load_config(ROOT / "config" / "emulator.toml")
    assert (cfg.live.enabled, cfg.live.host, cfg.live.port, cfg.live.writable) == (False, "127.0.0.1", 8765, False)
    data = cfg.model_dump(mode="json")
    data["live"] = {"enabled": True, "port": 70000}
    with pytest.raises(ConfigError) as err:
        parse_config(data, "test")
    assert any(p.startswith("live.port:") for p in err.value.problems), err.value.problems


def test_the_recorder_hands_the_live_view_the_files_bytes_and_survives_a_failing_hook(tmp_path: Path) -> None:
    from phplc.log.recorder import Recorder, RecorderSettings

    got: list[tuple[str, int, bytes]] = []
    channels = [Channel(SCAN_TOPIC, "phplc.Scan", {"type": "object"}), Channel(EVENT_TOPIC, "e", {"type": "object"})]
    rec = Recorder(RecorderSettings(tmp_path, flush_interval_s=0.05), channels, metadata={})

    def hook(topic: str, log_time: int, data: bytes) -> None:
        got.append((topic, log_time, data))
        if topic == EVENT_TOPIC:
            raise RuntimeError("a broken live view")

    rec.on_encoded = hook
    rec.start()
    for k in range(5):
        rec.write(SCAN_TOPIC, 10 + k, {"scan": k, "x": None, "v": 0.1 * k})
        rec.write(EVENT_TOPIC, 10 + k, {"t": 0.1 * k, "kind": "alarm_raised"})
    rec.close()
    assert rec.failed is None and rec.dropped == 0
    _, messages = mcap_messages(rec.files[0])
    assert got == messages  # every message, in file order, as the file's bytes
