"""The controller process itself failing: kill -9 of ``phplc run`` (the log is recovered at the next start and the run
resumes), and the disk filling up or the log directory being unusable (control goes on; the failure is evented and
reported on exit). SIGTERM (safe outputs written, log finished) is
``test_closed_loop.test_cli_sigterm_writes_safe_outputs_and_finishes_the_log``.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymodbus.client import ModbusTcpClient

from phplc.log.reader import is_finished, iter_messages
from plant_emulator.devices.registers import RegisterMap, Table

from .conftest import ROOT
from .test_closed_loop import write_config
from .test_fault_tolerance import EmulatorProcess

REGMAP = RegisterMap.build()


def phplc(config: Path, log_dir: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "phplc.cli", "run", "--config", str(config), "--log-dir", str(log_dir), *args]


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONDONTWRITEBYTECODE": "1"}


def events(stderr: str) -> list[dict[str, Any]]:
    """phplc's structlog JSON lines (one event each) from a captured stderr."""
    out = []
    for line in stderr.splitlines():
        if line.startswith("{"):
            out.append(json.loads(line))
    return out


def device_values(port: int, *names: str) -> dict[str, float]:
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
    assert client.connect()  # type: ignore[no-untyped-call]
    try:
        values = {}
        for name in names:
            spec = REGMAP.by_name[name]
            read = client.read_input_registers if spec.table is Table.INPUT else client.read_holding_registers
            rr = read(spec.address, count=spec.count, device_id=1)
            assert not rr.isError(), rr
            values[name] = spec.decode(rr.registers)
        return values
    finally:
        client.close()  # type: ignore[no-untyped-call]


@pytest.fixture
def realtime_emulator() -> Iterator[EmulatorProcess]:
    emu = EmulatorProcess("--seed", "7")
    emu.start()
    yield emu
    emu.stop()


@pytest.fixture
def lockstep_emulator() -> Iterator[EmulatorProcess]:
    emu = EmulatorProcess("--lockstep", "--seed", "7")
    emu.start()
    yield emu
    emu.stop()


def test_kill9_of_phplc_log_recovered_at_next_start_and_the_run_resumes(
    realtime_emulator: EmulatorProcess, tmp_path: Path
) -> None:
    config = write_config(tmp_path, realtime_emulator.port, **{'clock = "lockstep"': 'clock = "realtime"'})
    logs = tmp_path / "logs"
    proc = subprocess.Popen(phplc(config, logs), cwd=ROOT, env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 30
        while not (files := sorted(logs.glob("pilot-*.mcap"))) or len(list(iter_messages(files[0], "/scan"))) < 20:
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "no scans reached the log"
            time.sleep(0.1)
        time.sleep(0.5)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    [crashed] = sorted(logs.glob("pilot-*.mcap"))
    assert not is_finished(crashed)  # no footer: killed mid-file
    size = crashed.stat().st_size
    before = [m.data["scan"] for m in iter_messages(crashed, "/scan")]  # readable as is, up to the last chunk
    assert before == list(range(len(before))) and len(before) >= 20

    out = subprocess.run(phplc(config, logs, "--duration", "3"), cwd=ROOT, env=env(), capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    recovered = [e for e in events(out.stderr) if e.get("event") == "log_recovered"]
    assert [Path(e["path"]) for e in recovered] == [crashed] and recovered[0]["messages"] >= len(before)
    # The unfinished file is now a finished, indexed MCAP holding the same scans; the original is kept beside it.
    assert is_finished(crashed)
    assert [m.data["scan"] for m in iter_messages(crashed, "/scan")] == before
    broken = crashed.with_name(crashed.name + ".broken")
    assert broken.exists() and broken.stat().st_size == size and not is_finished(broken)
    # The second run wrote its own, finished log: 3 s at 0.1 s (real time: give or take an overrun).
    second = [p for p in sorted(logs.glob("pilot-*.mcap")) if p != crashed]
    assert len(second) == 1 and is_finished(second[0])
    scans = [m.data for m in iter_messages(second[0], "/scan")]
    assert [s["scan"] for s in scans] == list(range(len(scans)))
    assert len(scans) + sum(s["missed"] for s in scans) == 30
    assert scans[-1]["mode"] == "auto" and scans[-1]["write_ok"]
    assert '"safe_outputs_written": true' in out.stderr


def limit_file_size(limit: int) -> Callable[[], None]:
    """preexec_fn: the child may write files of at most ``limit`` bytes and gets EFBIG, not SIGXFSZ, beyond."""

    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


@pytest.mark.parametrize("limit", [48 * 1024, 0], ids=["disk_full_mid_run", "disk_full_at_start"])
def test_disk_full_control_goes_on_the_failure_is_evented_and_reported(
    limit: int, lockstep_emulator: EmulatorProcess, tmp_path: Path
) -> None:
    """RLIMIT_FSIZE in the phplc process: writes fail with EFBIG like on a full disk, only for the log."""
    duration_s, period_s = 120.0, 0.1
    config = write_config(tmp_path, lockstep_emulator.port)
    logs = tmp_path / "logs"
    logs.mkdir()
    steps_before = device_values(lockstep_emulator.port, "step_count")["step_count"]
    out = subprocess.run(
        phplc(config, logs, "--duration", str(duration_s)),
        cwd=ROOT,
        env=env(),
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=limit_file_size(limit),
    )
    assert out.returncode == 0, out.stderr
    scans = round(duration_s / period_s)
    # Control went on to the end: in lockstep every scan's output write advanced the plant by one step, and the
    # shutdown wrote the safe outputs.
    after = device_values(lockstep_emulator.port, "step_count", "acid_valve_cmd", "base_valve_cmd")
    assert after["step_count"] - steps_before == scans
    assert (after["acid_valve_cmd"], after["base_valve_cmd"]) == (0.0, 0.0)
    log = events(out.stderr)
    failed = [e for e in log if e.get("event") == "recorder_failed"]
    assert len(failed) == 1 and "File too large" in failed[0]["error"]
    # ...and it is an alarm from the next scan on (the operator interface's alarm register shows it too).
    raised = [e for e in log if e.get("event") == "alarm_raised" and e.get("alarm") == "recording_failed"]
    assert len(raised) == 1 and raised[0]["t"] >= failed[0]["t"]
    shutdown = [e for e in log if e.get("event") == "shutdown"]
    assert len(shutdown) == 1 and shutdown[0]["scans"] == scans and shutdown[0]["safe_outputs_written"]
    # What reached the disk is a readable prefix of the scans; the rest is counted as dropped on exit.
    [path] = sorted(logs.glob("pilot-*.mcap"))
    assert path.stat().st_size <= limit
    logged = [m.data["scan"] for m in iter_messages(path, "/scan")]
    assert logged == list(range(len(logged))) and len(logged) < scans
    if limit:
        assert len(logged) > 0
    dropped = int(out.stderr.rsplit("dropped ", 1)[1].split()[0])
    assert dropped >= scans - len(logged)


def test_a_required_log_that_cannot_be_written_refuses_to_start(
    lockstep_emulator: EmulatorProcess, tmp_path: Path
) -> None:
    """record.required: a full disk at start is a refusal (exit 2, the reason on stderr), not a run without a log."""
    config = write_config(tmp_path, lockstep_emulator.port, **{"[record]\n": "[record]\nrequired = true\n"})
    logs = tmp_path / "logs"
    logs.mkdir()
    steps_before = device_values(lockstep_emulator.port, "step_count")["step_count"]
    out = subprocess.run(
        phplc(config, logs, "--duration", "5"),
        cwd=ROOT,
        env=env(),
        capture_output=True,
        text=True,
        timeout=60,
        preexec_fn=limit_file_size(0),
    )
    assert out.returncode == 2
    assert "record.required" in out.stderr and "File too large" in out.stderr
    assert device_values(lockstep_emulator.port, "step_count")["step_count"] == steps_before  # never scanned


def test_unusable_log_directory_refuses_to_start_with_the_reason(
    lockstep_emulator: EmulatorProcess, tmp_path: Path
) -> None:
    """A log directory that cannot be created is a configuration error found at start, not mid-run."""
    config = write_config(tmp_path, lockstep_emulator.port)
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory\n")
    steps_before = device_values(lockstep_emulator.port, "step_count")["step_count"]
    out = subprocess.run(
        phplc(config, blocker / "logs", "--duration", "5"), cwd=ROOT, env=env(), capture_output=True, text=True
    )
    assert out.returncode == 2
    assert str(blocker) in out.stderr and "phplc:" in out.stderr
    assert device_values(lockstep_emulator.port, "step_count")["step_count"] == steps_before  # never scanned
