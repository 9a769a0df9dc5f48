"""Scan engine against the emulator process over TCP: lockstep overhead vs the protocol floor, real-time timing,
a naive sleep loop's drift for contrast, and memory growth over a long lockstep run."""

from __future__ import annotations

import json
import math
import os
import socket
import statistics
import struct
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import structlog  # noqa: E402
from pymodbus.client import ModbusTcpClient  # noqa: E402

from phplc.config import Config, load_config, parse_config  # noqa: E402
from phplc.ops.service import Service  # noqa: E402
from plant_emulator.tools.process import EmulatorProcess  # noqa: E402


def config(port: int, log_dir: Path, **scan: Any) -> Config:
    data = load_config(ROOT / "config" / "emulator.toml").model_dump(mode="json")
    data["devices"][0]["port"] = port
    data["record"]["directory"] = str(log_dir)
    data["scan"].update(scan)
    data["scan"]["stats_interval_s"] = 1e6
    return parse_config(data, "bench")


def bare_steps(client: ModbusTcpClient, n: int, counter: int) -> float:
    t0 = time.perf_counter()
    for k in range(n):
        client.read_input_registers(0, count=14, device_id=1)
        client.write_registers(0, [0x41C8, 0, 0x4248, 0, (counter + k + 1) % 65536], device_id=1)
    return (time.perf_counter() - t0) / n


def bare_fc23_steps(client: ModbusTcpClient, n: int, counter: int) -> float:
    """The same step as one FC 23: the valve commands and the step written, the inputs' mirror read after it."""
    t0 = time.perf_counter()
    for k in range(n):
        client.readwrite_registers(
            read_address=100, read_count=14, write_address=0, values=[0x41C8, 0, 0x4248, 0, (counter + k + 1) % 65536]
        )
    return (time.perf_counter() - t0) / n


def fc23_request(tid: int, step: int) -> bytes:
    """The FC 23 ADU of that step: the valves and the step written at holding 0, the 14 mirrored inputs read at 100."""
    return struct.pack(">HHHBBHHHHB5H", tid, 0, 21, 1, 23, 100, 14, 0, 5, 10, 0x41C8, 0, 0x4248, 0, step)


def raw_fc23_steps(sock: socket.socket, n: int, counter: int) -> float:
    """The same FC 23 step from a raw socket (one sendall, one recv of the 37-byte answer): what loopback TCP and
    the emulator cost without pymodbus's client, the floor of any client (a reference, not a production path)."""
    t0 = time.perf_counter()
    for k in range(n):
        sock.sendall(fc23_request(k % 65536, (counter + k + 1) % 65536))
        got = b""
        while len(got) < 37:
            chunk = sock.recv(37 - len(got))
            assert chunk, "connection closed"
            got += chunk
        assert got[7] == 23, f"exception response {got!r}"
    return (time.perf_counter() - t0) / n


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def lockstep(quick: bool, work: Path, *server: str, memory: bool = True) -> dict[str, float]:
    """The controller's lockstep scan against the emulator (``server``: its extra arguments, e.g. the pymodbus
    server) beside the bare two-transaction step, interleaved; with ``memory``, RSS over a long run."""
    with EmulatorProcess("--lockstep", *server) as emu:
        port = emu.port
        svc = Service(config(port, work / ("lockstep" + "-".join(server))))
        engine = svc.start()
        client = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
        assert client.connect()
        sock = socket.create_connection(("127.0.0.1", port), timeout=2)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        n = 300 if quick else 3000
        bare, fc23, raw, full = [], [], [], []
        for _ in range(3 if quick else 7):  # interleaved, side by side
            counter = engine.clock.counter  # type: ignore[attr-defined]
            bare.append(bare_steps(client, n, counter))
            fc23.append(bare_fc23_steps(client, n, counter + n))
            raw.append(raw_fc23_steps(sock, n, counter + 2 * n))
            engine.clock.counter = (counter + 3 * n) % 65536  # type: ignore[attr-defined]
            t0 = time.perf_counter()
            for _ in range(n):
                engine.scan_once()
            full.append((time.perf_counter() - t0) / n)
        client.close()
        sock.close()
        # memory: RSS after 10 % and at the end of a long run
        long_n = (5000 if quick else 100_000) if memory else 0
        rss_at = {}
        for k in range(long_n):
            engine.scan_once()
            if k + 1 in (long_n // 10, long_n):
                rss_at[k + 1] = rss_mb()
        result = svc.stop()
        a, b = statistics.median(bare), statistics.median(full)
        f, r = statistics.median(fc23), statistics.median(raw)
        out = {
            "lockstep_bare_us_per_step": a * 1e6,  # read + write: the two transactions a scan used to take
            "lockstep_bare_fc23_us_per_step": f * 1e6,  # the one a scan takes now, with pymodbus's client
            # The floor of the ratio below with pymodbus's client: a scan is that FC 23 and more.
            "lockstep_bare_fc23_ratio": f / a,
            "lockstep_raw_fc23_us_per_step": r * 1e6,  # the same FC 23 from a raw socket (reference only)
            "lockstep_raw_fc23_ratio": r / a,  # the floor with no client cost at all
            "lockstep_scan_us": b * 1e6,
            "lockstep_overhead_ratio": b / a,  # the scan ÷ the bare two-transaction step (target ≤ 0.6)
            "lockstep_scans_per_s": 1 / b,
            "lockstep_dropped": float(result.dropped),
        }
        if memory:
            out["rss_growth_mb"] = rss_at[long_n] - rss_at[long_n // 10]
            out["rss_scans"] = float(long_n)
        return out


def realtime(period: float, duration: float, work: Path) -> dict[str, float]:
    with EmulatorProcess() as emu:
        svc = Service(config(emu.port, work / f"rt{period}", clock="realtime", period_s=period))
        engine = svc.start()
        last_end = [0.0]
        engine.listeners.append(lambda _rec: last_end.__setitem__(0, time.monotonic()))
        t0 = time.monotonic()  # just before the clock's start: deadline k is at most t0 + k·period
        svc.run(duration)
        elapsed = last_end[0] - t0
        stats = engine.stats.summary()
        svc.stop()
        # Accounting: every deadline that had passed when the last scan ended (0, 1, …, floor(elapsed / period):
        # the first one at t0 counts) was either scanned or counted as a missed period. The old
        # round(elapsed / period) counted the periods between deadlines (one fewer than the deadlines), which
        # came out −1; the engine's counts were right.
        expected = math.floor(elapsed / period) + 1
        counted = stats["scans"] + stats["missed_periods"]
        return {
            "latency_p99_ms": stats["latency_p99_ms"],
            "latency_max_ms": stats["latency_max_ms"],
            "exec_p99_ms": stats["exec_p99_ms"],
            "overruns": stats["overruns"],
            "missed_scans": float(expected - counted),
            "elapsed_s": elapsed,
        }


def naive_drift_ms(period: float, duration: float) -> float:
    """A ``sleep(period)`` loop doing a little work: how far behind the schedule it ends up."""
    n = int(duration / period)
    t0 = time.monotonic()
    for _ in range(n):
        sum(range(2000))  # ~the work of a scan's control step
        time.sleep(period)
    return (time.monotonic() - t0 - n * period) * 1000.0


def run(quick: bool = False) -> dict[str, float]:
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(40))
    work = Path(tempfile.mkdtemp(prefix="phplc-bench-"))
    out = lockstep(quick, work)
    theirs = lockstep(quick, work, "--modbus-server", "pymodbus", memory=False)  # the same scans on pymodbus's server
    out.update({f"{k}_pymodbus_server": v for k, v in theirs.items()})
    out["lockstep_speedup_vs_pymodbus_server"] = out["lockstep_scans_per_s"] / theirs["lockstep_scans_per_s"]
    for period, duration, tag in ((0.1, 3.0 if quick else 60.0, "100"), (0.01, 2.0 if quick else 20.0, "10")):
        rt = realtime(period, duration, work)
        out[f"rt_latency_p99_ms_{tag}"] = rt["latency_p99_ms"]
        out[f"rt_latency_max_ms_{tag}"] = rt["latency_max_ms"]
        out[f"rt_exec_p99_ms_{tag}"] = rt["exec_p99_ms"]
        out[f"rt_overruns_{tag}"] = rt["overruns"]
        out[f"rt_missed_scans_{tag}"] = rt["missed_scans"]
    out["naive_drift_ms_100"] = naive_drift_ms(0.1, 3.0 if quick else 60.0)
    return out


if __name__ == "__main__":
    print(json.dumps(run("--quick" in sys.argv), indent=2))
