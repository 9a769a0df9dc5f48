"""Emulator throughput over real TCP: lockstep steps per second seen by a bare pymodbus client.

The emulator runs as its own process (``plant-emulator serve --lockstep``), as users run it; the client does what a
lockstep scan needs at least: one read of the input block and one write of [valve commands, step].
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

from pymodbus.client import ModbusTcpClient

from plant_emulator.tools.process import EmulatorProcess

ROOT = Path(__file__).resolve().parent.parent


def steps_per_s(client: ModbusTcpClient, n: int, start: int) -> float:
    t0 = time.perf_counter()
    for k in range(n):
        rr = client.read_input_registers(0, count=22, device_id=1)
        assert not rr.isError()
        # acid cmd 25.0 %, base cmd 50.0 % (float32 big-endian), step counter +1
        wr = client.write_registers(0, [0x41C8, 0, 0x4248, 0, (start + k + 1) % 65536], device_id=1)
        assert not wr.isError()
    return n / (time.perf_counter() - t0)


def run(quick: bool = False) -> dict[str, float]:
    with EmulatorProcess("--lockstep") as emu:
        client = ModbusTcpClient("127.0.0.1", port=emu.port, timeout=2, retries=0)
        assert client.connect()
        n = 200 if quick else 2000
        counter = 0
        rates = []
        for _ in range(3 if quick else 7):
            rates.append(steps_per_s(client, n, counter))
            counter += n
        client.close()
    return {"emulator_lockstep_steps_per_s": statistics.median(rates)}


if __name__ == "__main__":
    print(json.dumps(run("--quick" in sys.argv), indent=2))
