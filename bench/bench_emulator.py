"""Emulator throughput over real TCP: lockstep steps per second seen by a bare pymodbus client, on our Modbus
server and on pymodbus's own hosting the same device, side by side, each also as a ratio to the bare client round
trip (the same client against ``bare_server.py``, which answers with canned bytes: what the client and loopback TCP
cost alone).

The emulator runs as its own process (``plant-emulator serve --lockstep [--modbus-server pymodbus]``), as users run
it; the client does what a lockstep scan needs at least: one read of the input block and one write of [valve
commands, step]. The servers' rounds are interleaved, so all see the same machine load.
"""

from __future__ import annotations

import contextlib
import json
import socket
import statistics
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from pymodbus.client import ModbusTcpClient

from plant_emulator.tools.process import EmulatorProcess

ROOT = Path(__file__).resolve().parent.parent
KINDS = ("phplc", "pymodbus", "bare")


@contextlib.contextmanager
def bare_server() -> Iterator[int]:
    """``bare_server.py`` as a child process; yields its port."""
    proc = subprocess.Popen(
        [sys.executable, str(Path(__file__).with_name("bare_server.py"))],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        yield int(proc.stdout.readline())
    finally:
        assert proc.stdin is not None
        proc.stdin.close()
        proc.wait(10)


def steps_per_s(client: ModbusTcpClient, n: int, start: int) -> float:
    t0 = time.perf_counter()
    for k in range(n):
        rr = client.read_input_registers(0, count=22, device_id=1)
        assert not rr.isError()
        # acid cmd 25.0 %, base cmd 50.0 % (float32 big-endian), step counter +1
        wr = client.write_registers(0, [0x41C8, 0, 0x4248, 0, (start + k + 1) % 65536], device_id=1)
        assert not wr.isError()
    return n / (time.perf_counter() - t0)


def raw_steps_per_s(sock: socket.socket, n: int, start: int) -> float:
    """The same round trips from a client of a few struct calls: the server's share of the time, without
    pymodbus's client (most of the figure above)."""
    read = struct.pack(">HHHBBHH", 1, 0, 6, 1, 4, 0, 22)
    t0 = time.perf_counter()
    for k in range(n):
        sock.sendall(read)
        _recv(sock, 9 + 44)
        step = (start + k + 1) % 65536
        sock.sendall(struct.pack(">HHHBBHHB5H", 2, 0, 17, 1, 16, 0, 5, 10, 0x41C8, 0, 0x4248, 0, step))
        _recv(sock, 12)
    return n / (time.perf_counter() - t0)


def _recv(sock: socket.socket, size: int) -> None:
    got = b""
    while len(got) < size:
        chunk = sock.recv(size - len(got))
        assert chunk, "connection closed"
        got += chunk
    assert got[7] < 0x80, f"exception response {got!r}"


def run(quick: bool = False) -> dict[str, float]:
    n = 200 if quick else 2000
    rates: dict[str, list[float]] = {f"{k}{s}": [] for k in KINDS for s in ("", "_raw")}
    with (
        EmulatorProcess("--lockstep") as ours,
        EmulatorProcess("--lockstep", "--modbus-server", "pymodbus") as theirs,
        bare_server() as bare_port,
    ):
        clients, socks = {}, {}
        for kind, port in (("phplc", ours.port), ("pymodbus", theirs.port), ("bare", bare_port)):
            clients[kind] = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
            assert clients[kind].connect()
            socks[kind] = socket.create_connection(("127.0.0.1", port), timeout=2)
            socks[kind].setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        counter = 0
        for _ in range(3 if quick else 7):
            for kind, client in clients.items():
                rates[kind].append(steps_per_s(client, n, counter))
                rates[f"{kind}_raw"].append(raw_steps_per_s(socks[kind], n, counter + n))
            counter += 2 * n
        for client in clients.values():
            client.close()
        for sock in socks.values():
            sock.close()
    m = {kind: statistics.median(r) for kind, r in rates.items()}
    return {
        "emulator_lockstep_steps_per_s": m["phplc"],
        "emulator_lockstep_steps_per_s_pymodbus_server": m["pymodbus"],
        "emulator_lockstep_steps_per_s_bare_server": m["bare"],
        "emulator_steps_ratio_to_bare": m["phplc"] / m["bare"],
        "emulator_steps_ratio_to_bare_pymodbus_server": m["pymodbus"] / m["bare"],
        "emulator_server_speedup_vs_pymodbus": m["phplc"] / m["pymodbus"],
        "emulator_lockstep_steps_per_s_raw_client": m["phplc_raw"],
        "emulator_lockstep_steps_per_s_raw_client_pymodbus_server": m["pymodbus_raw"],
        "emulator_lockstep_steps_per_s_raw_client_bare_server": m["bare_raw"],
        "emulator_steps_ratio_to_bare_raw_client": m["phplc_raw"] / m["bare_raw"],
        "emulator_steps_ratio_to_bare_raw_client_pymodbus_server": m["pymodbus_raw"] / m["bare_raw"],
        "emulator_server_speedup_vs_pymodbus_raw_client": m["phplc_raw"] / m["pymodbus_raw"],
    }


if __name__ == "__main__":
    print(json.dumps(run("--quick" in sys.argv), indent=2))
