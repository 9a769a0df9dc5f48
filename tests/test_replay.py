"""``phplc replay`` on real recorded runs: verify bit for bit, altered and gapped logs, summary, plot, what-if,
Modbus playback, schema conformance, errors."""

from __future__ import annotations

import json
import math
import os
import pty
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsonschema  # type: ignore[import-untyped]
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from pymodbus.client import ModbusTcpClient

from phplc.cli.main import main as cli_main
from phplc.config import INPUT_ROLES, Config, load_config
from phplc.log.reader import iter_messages
from phplc.log.schemas import channels
from phplc.ops.service import Service
from phplc.replay.log import ReplayError, open_log
from phplc.replay.playback import Playback
from phplc.replay.report import format_verify
from phplc.replay.summary import summarize
from phplc.replay.verify import verify
from phplc.replay.whatif import what_if
from plant_emulator.devices.registers import RegisterMap
from plant_emulator.devices.server import EmulatorDevice, EmulatorServer, ThreadedEmulator
from plant_emulator.plants.params import PlantParams
from plant_emulator.plants.plant import Plant

from .conftest import ROOT, controller_config

DURATION_S = 30.0
SCANS = 300


@dataclass(frozen=True)
class Run:
    files: list[Path]
    cfg: Config
    scans: list[dict[str, Any]]

    @property
    def log(self) -> Path:
        return self.files[0]


def record(tmp: Path, duration_s: float = DURATION_S, **changes: Any) -> Run:
    """A real lockstep run against the emulator over loopback TCP, recorded by the service."""
    plant = Plant(PlantParams.default(), seed=3)
    device = EmulatorDevice(plant, RegisterMap.build(None), lockstep=True, step_dt_s=0.1)
    emu = ThreadedEmulator(EmulatorServer(device, host="127.0.0.1", port=0))
    emu.start()
    try:
        cfg = controller_config(emu.port, tmp, **changes)
        svc = Service(cfg)
        svc.start()
        svc.run(duration_s)
        summary = svc.stop()
    finally:
        emu.stop()
    assert summary.dropped == 0 and summary.record_failure is None
    scans = [m.data for f in summary.files for m in iter_messages(f, "/scan")]
    return Run(summary.files, cfg, scans)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    return record(tmp_path_factory.mktemp("replay"), scan={"stats_interval_s": 5.0})


def rewrite(
    src: Path,
    dst: Path,
    transform: Callable[[str, dict[str, Any]], dict[str, Any] | None] = lambda topic, data: data,
    *,
    attachments: bool = True,
    replace: dict[str, bytes] | None = None,
) -> Path:
    """Copy an MCAP file with the mcap writer, passing every message through ``transform`` (None drops it);
    ``attachments=False`` leaves them out, ``replace`` swaps the content of named ones."""
    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        writer = Writer(f_out, compression=CompressionType.ZSTD)
        writer.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.id not in channels:
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                sid = schemas[schema.id] if schema is not None else 0
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, sid)
            data = transform(channel.topic, json.loads(message.data))
            if data is not None:
                writer.add_message(
                    channels[channel.id],
                    message.log_time,
                    json.dumps(data).encode(),
                    message.publish_time,
                    message.sequence,
                )
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, dict(m.metadata))
        if attachments:
            for a in reader.iter_attachments():
                content = (replace or {}).get(a.name, a.data)
                writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, content)
        writer.finish()  # type: ignore[no-untyped-call]
    return dst


def cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    """The real CLI in a fresh interpreter."""
    cmd = [sys.executable, "-m", "phplc.cli", "replay", *map(str, args)]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)


def raw_image(rec: dict[str, Any]) -> list[int]:
    """Input registers 0–13 of the emulator's map as one scan logged them (7 float32 tags, contiguous)."""
    return [r for role in INPUT_ROLES for r in rec["tags"][role]["raw"]]


# -- verify ------------------------------------------------------------------------------------------------------------
def test_recorded_run_verifies_through_the_cli(run: Run) -> None:
    assert len(run.scans) == SCANS
    p = cli(run.log, "--verify")
    assert p.returncode == 0, p.stdout + p.stderr
    assert f"all {SCANS} scans reproduce bit for bit" in p.stdout
    assert "reading log" not in p.stderr  # no progress line when stderr is not a TTY


def test_one_ulp_change_of_one_output_fails_at_that_scan(
    run: Run, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    k = 137
    original = run.scans[k]["acid_valve"]
    altered_value = math.nextafter(original, 50.0)  # the smallest possible change of a double

    def alter(topic: str, data: dict[str, Any]) -> dict[str, Any]:
        if topic == "/scan" and data["scan"] == k:
            data["acid_valve"] = altered_value
        return data

    bad = rewrite(run.log, tmp_path / "altered.mcap", alter)
    assert cli_main(["replay", str(bad), "--verify", "--json"]) == 1
    result = json.loads(capsys.readouterr().out)
    assert result["ok"] is False and result["scans_verified"] == k  # every scan before it reproduced
    d = result["divergence"]
    assert (d["scan"], d["field"]) == (k, "acid_valve")
    assert d["logged"] == altered_value and d["recomputed"] == original


@pytest.mark.parametrize("dropped", [0, 211])
def test_dropped_scan_is_a_verification_failure(run: Run, tmp_path: Path, dropped: int) -> None:
    gapped = rewrite(
        run.log,
        tmp_path / "gapped.mcap",
        lambda topic, data: None if topic == "/scan" and data["scan"] == dropped else data,
    )
    result = verify(open_log([gapped]))
    assert result.divergence is not None
    assert result.divergence.field == "scan" and result.divergence.scan == dropped
    assert f"scan {dropped} missing from the log" in result.divergence.reason
    assert result.scans_verified == dropped
    assert f"verify: FAILED at scan {dropped}" in format_verify(result)


def test_rotated_files_verify_together_not_alone(tmp_path: Path) -> None:
    rotated = record(tmp_path, 20.0, record={"rotate_mb": 0.02})
    assert len(rotated.files) >= 3
    assert verify(open_log(rotated.files)).scans_verified == 200
    later = verify(open_log(rotated.files[1:]))
    assert later.divergence is not None and later.divergence.field == "scan"


def test_unfinished_file_summarizes_and_its_prefix_verifies(run: Run, tmp_path: Path) -> None:
    cut = tmp_path / "crashed.mcap"
    data = run.log.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])  # what a kill -9 leaves: no summary, a torn last record
    log = open_log([cut])
    s = summarize(log)
    assert s["finished"] is False
    assert 0 < s["scans"] < SCANS and s["last_scan"] == s["scans"] - 1
    result = verify(log)
    assert result.ok and result.scans_verified == s["scans"]


# -- summary -----------------------------------------------------------------------------------------------------------
def test_summary_json_matches_the_run(run: Run, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["replay", str(run.log), "--summary", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    phs = [r["x"]["ph"] for r in run.scans if r["x"].get("ph") is not None]
    assert s["scans"] == SCANS and s["missing_scans"] == 0
    assert s["duration_s"] == pytest.approx(DURATION_S)
    assert s["ph_last"] == phs[-1]
    assert s["ph_mean"] == pytest.approx(sum(phs) / len(phs))
    assert s["ph_min"] == min(phs) and s["ph_max"] == max(phs)
    assert s["overruns"] == 0 and s["missed_periods"] == 0
    assert s["latency_p99_ms"] == 0.0  # lockstep never waits
    exec_ms = sorted(r["exec_ms"] for r in run.scans)
    assert s["exec_max_ms"] == exec_ms[-1] and s["exec_p99_ms"] == exec_ms[math.ceil(0.99 * SCANS) - 1]
    assert sum(s["mode_time_s"].values()) == pytest.approx(DURATION_S)
    assert s["finished"] is True and s["plant"] == "pilot" and s["strategy"] == "hybrid"
    assert s["config_sha256"] == run.cfg.sha256()
    raised: dict[str, int] = {}
    for m in iter_messages(run.log, "/events"):
        if m.data["kind"] == "alarm_raised":
            raised[m.data["alarm"]] = raised.get(m.data["alarm"], 0) + 1
    assert s["alarms_raised"] == raised


def test_summary_text_is_the_default(run: Run, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["replay", str(run.log)]) == 0
    out = capsys.readouterr().out
    assert f"{SCANS} scans (0–{SCANS - 1}, none missing) over 30.0 s" in out
    assert "finished" in out and "time in mode: auto 30.0 s" in out


def test_progress_on_a_tty_only(run: Run) -> None:
    master, slave = pty.openpty()
    try:
        cmd = [sys.executable, "-m", "phplc.cli", "replay", str(run.log), "--json"]
        p = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=slave, timeout=60)
        os.close(slave)
        slave = -1
        seen = b""
        with _suppress_eio():
            while chunk := os.read(master, 4096):
                seen += chunk
    finally:
        os.close(master)
        if slave >= 0:
            os.close(slave)
    assert p.returncode == 0
    assert b"reading log:" in seen and b"%" in seen


class _suppress_eio:
    """Reading a pty master after the slave closed raises EIO on Linux: that is the end of the data."""

    def __enter__(self) -> None:
        return None

    def __exit__(self, typ: type[BaseException] | None, exc: BaseException | None, tb: object) -> bool:
        return isinstance(exc, OSError)


# -- plot --------------------------------------------------------------------------------------------------------------
def test_plot_writes_a_png(run: Run, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run.png"
    assert cli_main(["replay", str(run.log), "--plot", str(out), "--start", "10", "--end", "20"]) == 0
    assert "plot: 101 scans" in capsys.readouterr().out
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 30_000
    assert cli_main(["replay", str(run.log), "--plot", str(out), "--start", "100"]) == 2
    assert "no scans between" in capsys.readouterr().err


# -- what-if -----------------------------------------------------------------------------------------------------------
def _changed(cfg: Config, **flow_acid: float) -> Config:
    data = cfg.model_dump(mode="json")
    data["flow_loops"]["acid"].update(flow_acid)
    return Config.model_validate(data)


def test_what_if_with_other_tuning_differs_and_same_config_does_not(run: Run) -> None:
    log = open_log([run.log])
    same = what_if(log, run.cfg)
    assert same.scans == SCANS and same.mode_differs == 0
    for name, d in same.outputs.items():
        assert d.n > 0 and d.max_abs == 0.0 and d.rms == 0.0, name
    other = what_if(log, _changed(run.cfg, kp=5.0, ki=0.2))
    acid = other.outputs["acid_valve"]
    assert acid.n == SCANS and acid.max_abs > 1.0 and 0 < acid.rms <= acid.max_abs
    assert other.outputs["share"].max_abs == 0.0  # open loop: the pH loop sees the same logged pH


def test_what_if_through_the_cli_with_plot_overlay(
    run: Run, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    other = tmp_path / "other.json"
    other.write_text(_changed(run.cfg, kp=5.0).canonical_json())
    png = tmp_path / "what_if.png"
    assert cli_main(["replay", str(run.log), "--config", str(other), "--json", "--plot", str(png)]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    w = next(obj for obj in lines if obj["action"] == "what_if")
    assert w["open_loop"] is True and "open loop" in w["note"]
    assert w["outputs"]["acid_valve"]["max_abs_diff"] > 0 and w["outputs"]["base_valve"]["max_abs_diff"] == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # --verify with another config: does that config reproduce the log? (no: exit 1)
    assert cli_main(["replay", str(run.log), "--verify", "--config", str(other)]) == 1
    assert "FAILED at scan 0" in capsys.readouterr().out


# -- play --------------------------------------------------------------------------------------------------------------
@pytest.fixture
def client_for() -> Iterator[Callable[[int], ModbusTcpClient]]:
    clients: list[ModbusTcpClient] = []

    def make(port: int) -> ModbusTcpClient:
        c = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
        assert c.connect()  # type: ignore[no-untyped-call]
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.close()  # type: ignore[no-untyped-call]


def test_play_serves_logged_raw_registers_at_logged_timing(
    run: Run, client_for: Callable[[int], ModbusTcpClient]
) -> None:
    rate = 30.0  # 30 s of log in 1 s
    images = [raw_image(r) for r in run.scans]
    pb = Playback(open_log([run.log]), port=0, rate=rate)
    t0 = time.monotonic()
    port = pb.start()
    c = client_for(port)
    seen: list[int] = []
    for _ in range(4):
        before = time.monotonic() - t0
        rr = c.read_input_registers(0, count=14, device_id=1)
        after = time.monotonic() - t0
        assert not rr.isError(), rr
        matches = [k for k, img in enumerate(images) if img == rr.registers]
        assert matches, "the served registers are not any logged scan's raw registers"
        # scan k is served from k·dt/rate on: never early; late by up to 0.25 s on a loaded machine
        lo, hi = math.floor((before - 0.25) * rate / 0.1), math.ceil(after * rate / 0.1) + 1
        assert any(lo <= k <= hi for k in matches), (matches[:3], before, after)
        seen.append(max(k for k in matches if lo <= k <= hi))
        time.sleep(0.15)
    assert seen == sorted(seen) and seen[-1] > seen[0]
    assert c.write_registers(0, [1, 2, 3, 4], device_id=1).isError() is False  # outputs of a controller under test
    assert pb.wait(DURATION_S / rate + 5.0), "playback did not stop at the end of the log"
    assert pb.error is None and pb.scans_served == SCANS
    probe = ModbusTcpClient("127.0.0.1", port=port, timeout=0.5, retries=0)
    assert not probe.connect()  # type: ignore[no-untyped-call]
    probe.close()  # type: ignore[no-untyped-call]


def test_play_answers_unreadable_tags_with_an_exception_and_stops_on_request(
    run: Run, tmp_path: Path, client_for: Callable[[int], ModbusTcpClient]
) -> None:
    def no_ph(topic: str, data: dict[str, Any]) -> dict[str, Any]:
        if topic == "/scan" and data["scan"] < 50:
            data["tags"]["ph"] = {"v": None, "q": "timeout", "raw": []}
        return data

    log = open_log([rewrite(run.log, tmp_path / "comm_loss.mcap", no_ph)])
    pb = Playback(log, port=0, rate=1.0)  # 5 s of comm loss at the start: well beyond the reads below
    t0 = time.monotonic()
    c = client_for(pb.start())
    rr = c.read_input_registers(0, count=2, device_id=1)
    assert rr.isError() and rr.exception_code == 11  # gateway target failed to respond
    rr = c.read_input_registers(2, count=2, device_id=1)
    first = math.ceil((time.monotonic() - t0) / 0.1) + 1  # the first scan(s), at the logged timing
    assert not rr.isError() and rr.registers in [r["tags"]["acid_flow"]["raw"] for r in run.scans[:first]]
    pb.stop()
    assert pb.wait(5.0) and pb.scans_served < 50


def test_play_cli_stops_on_sigint(run: Run) -> None:
    cmd = [sys.executable, "-m", "phplc.cli", "replay", str(run.log), "--play", "--port", "0", "--rate", "0.5"]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stderr is not None
        lines = [p.stderr.readline() for _ in range(1)]
        while "serving" not in lines[-1] and lines[-1] and len(lines) < 50:  # skip any log lines before it
            lines.append(p.stderr.readline())
        assert "serving" in lines[-1] and "127.0.0.1:" in lines[-1], lines
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=10) == 0
        assert "playback ended" in p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


# -- schemas and errors ------------------------------------------------------------------------------------------------
def test_recorded_messages_validate_against_the_channel_schemas(run: Run) -> None:
    validators = {c.topic: jsonschema.Draft202012Validator(c.schema) for c in channels(run.cfg)}
    counts: dict[str, int] = {}
    for m in iter_messages(run.log):
        validators[m.topic].validate(m.data)
        counts[m.topic] = counts.get(m.topic, 0) + 1
    assert counts["/scan"] == SCANS and counts["/events"] >= 3 and counts["/stats"] >= 5


def test_errors_are_one_line_naming_the_file_exit_2(
    run: Run, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("hello\n")
    no_scan = rewrite(run.log, tmp_path / "events_only.mcap", lambda t, d: None if t == "/scan" else d)
    no_config = rewrite(run.log, tmp_path / "no_config.mcap", attachments=False)
    cases = [
        ([str(tmp_path / "absent.mcap")], "absent.mcap: no such file"),
        ([str(not_mcap)], "notes.mcap: not an MCAP file"),
        ([str(no_scan)], "events_only.mcap: no /scan messages"),
        ([str(no_config), "--verify"], "no_config.mcap: no config.json attachment"),
        ([str(no_config), "--play", "--port", "0"], "no_config.mcap: no config.json attachment"),
        ([str(run.log), "--config", str(tmp_path / "absent.toml")], "absent.toml: cannot read"),
        ([str(run.log), "--rate", "2"], "--rate only goes with --play"),
    ]
    for argv, expected in cases:
        assert cli_main(["replay", *argv]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and expected in err, (argv, err)
    # a log without config still summarizes (the summary does not need it)
    assert cli_main(["replay", str(no_config)]) == 0
    assert "config not attached" in capsys.readouterr().out
    with pytest.raises(ReplayError, match=r"no config\.json"):
        open_log([no_config]).config()


def test_files_of_other_runs_are_refused_or_fail(run: Run, tmp_path: Path) -> None:
    config = json.loads(run.cfg.canonical_json())
    config["flow_loops"]["acid"]["kp"] = 1.0
    foreign = rewrite(run.log, tmp_path / "foreign.mcap", replace={"config.json": json.dumps(config).encode()})
    with pytest.raises(ReplayError, match="recorded with another config"):
        open_log([run.log, foreign])
    # the same run twice passes the config check, but its scan numbers start over: a verification failure
    result = verify(open_log([run.log, run.log]))
    assert result.divergence is not None and result.divergence.scan == SCANS
    assert f"where {SCANS} was due" in result.divergence.reason


def test_play_loops_until_stopped(run: Run) -> None:
    pb = Playback(open_log([run.log]), port=0, rate=300.0, loop=True)  # one pass of the log: 0.1 s
    pb.start()
    time.sleep(0.4)
    assert not pb.finished.is_set() and pb.scans_served > SCANS
    pb.stop()
    assert pb.wait(5.0) and pb.error is None


def test_the_valve_chain_verifies_bit_for_bit(tmp_path: Path) -> None:
    """The stem servo (from the recorded readbacks), the exact inverse of a play spanning the stroke and the
    time-gated small reversals re-run from the log to the last bit."""
    valves = load_config(ROOT / "config" / "pilot-ideal-tuned.toml").model_dump(mode="json")["valves"]
    assert valves["acid"]["servo_s"] > 0.0 and valves["base"]["spans_stroke"]
    changed = record(
        tmp_path,
        15.0,
        flow_loops={"structure": "direct"},
        valves=valves,
        setpoint={"schedule": [{"at_s": 5.0, "ph": 8.0}]},
    )
    result = verify(open_log(changed.files))
    assert result.divergence is None and result.scans_verified == 150
    written = [s["acid_valve"] for s in changed.scans]
    assert max(written) - min(written) > 1.0  # the servo moved the valve


@pytest.mark.parametrize("structure", ["pid", "trim", "direct"])
@pytest.mark.parametrize("kind", ["hybrid", "fuzzy", "pid", "model"])
def test_every_strategy_and_inner_structure_verifies_bit_for_bit(tmp_path: Path, kind: str, structure: str) -> None:
    """A real run of each outer loop on each inner structure (trim with its lead and meter lag on, feedforward on,
    a setpoint step inside the run) re-runs from its log to the last bit."""
    loops: dict[str, Any] = {"structure": structure}
    if structure == "trim":
        loops |= {"valve_lead_s": 48.0, "trim_meter_lag_s": 13.0}
    ff = {"enabled": True, "lead_s": 5.0, "lag_s": 1.0, "filter_s": 1.0}
    changed = record(
        tmp_path,
        15.0,
        strategy={"kind": kind, "feedforward": ff},
        flow_loops=loops,
        setpoint={"schedule": [{"at_s": 5.0, "ph": 8.0}]},
    )
    result = verify(open_log(changed.files))
    assert result.divergence is None and result.scans_verified == 150
    assert changed.scans[-1]["sp"] == 8.0
