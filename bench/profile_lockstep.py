"""Where a lockstep scan's time goes: the pieces side by side in one run, and a cProfile of the engine's scans.

Against one ``plant-emulator serve --lockstep`` process, interleaved rounds of: the bare two-transaction step and
the bare FC 23 step with pymodbus's ``ModbusTcpClient`` (the client the engine uses), the same FC 23 from a raw
socket (a few struct calls: what loopback TCP and our server cost without pymodbus's client), and the engine's
``scan_once``; in process, the emulator's compute of one FC 23 step (``ModbusServer.answer``) and of one plant
step. Then ``--profile`` runs the engine's scans, and the pymodbus FC 23 step, under cProfile and prints the top
entries by own time.

    PYTHONPATH=$PWD python bench/profile_lockstep.py [--quick] [--profile]
"""

from __future__ import annotations

import cProfile
import io
import json
import os
import pstats
import socket
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import structlog  # noqa: E402
from bench_scan import bare_fc23_steps, bare_steps, config, fc23_request, raw_fc23_steps  # noqa: E402
from pymodbus.client import ModbusTcpClient  # noqa: E402

from phplc.io.modbus_server import ModbusServer  # noqa: E402
from phplc.ops.service import Service  # noqa: E402
from plant_emulator.devices.registers import RegisterMap  # noqa: E402
from plant_emulator.devices.server import EmulatorDevice  # noqa: E402
from plant_emulator.plants.params import PlantParams  # noqa: E402
from plant_emulator.plants.plant import Plant  # noqa: E402
from plant_emulator.tools.process import EmulatorProcess  # noqa: E402


def server_fc23_us(n: int) -> float:
    """The emulator's compute of one FC 23 step in process (CPU time): decode, write, plant step, re-encode, read."""
    device = EmulatorDevice(Plant(PlantParams.default(), seed=1), RegisterMap.build(), lockstep=True, step_dt_s=0.1)
    modbus = ModbusServer(device.register_device())
    pdus = [fc23_request(k, (k + 1) % 65536)[7:] for k in range(n)]
    t0 = time.process_time()
    for k, pdu in enumerate(pdus):
        answer = modbus.answer(k, 1, pdu)
    dt = (time.process_time() - t0) / n
    assert answer[7] == 23
    return dt * 1e6


def plant_step_us(n: int) -> float:
    """One plant step of 0.1 s on the pilot, in process (CPU time)."""
    plant = Plant(PlantParams.default(), seed=1)
    t0 = time.process_time()
    for _ in range(n):
        plant.step(0.1)
    return (time.process_time() - t0) / n * 1e6


def profiled(fn: Callable[[], object], top: int = 25) -> str:
    prof = cProfile.Profile()
    prof.enable()
    fn()
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(top)
    return buf.getvalue()


def emulator_cpu_s(pid: int) -> float:
    """User + system CPU time of the emulator process so far (``/proc``; clock ticks of 10 ms)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    quick = "--quick" in sys.argv
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(40))
    work = Path(tempfile.mkdtemp(prefix="phplc-profile-"))
    n, rounds = (300, 3) if quick else (2000, 7)
    kinds = ("bare_two", "bare_fc23", "raw_fc23", "scan", "scan_no_recorder")
    wall: dict[str, list[float]] = {k: [] for k in kinds}
    cpu: dict[str, list[float]] = {k: [] for k in kinds}  # this process (every thread)
    emu_cpu: dict[str, list[float]] = {k: [] for k in kinds}
    with EmulatorProcess("--lockstep") as emu:
        svc = Service(config(emu.port, work / "lockstep"))
        engine = svc.start()
        recorder = engine.recorder
        client = ModbusTcpClient("127.0.0.1", port=emu.port, timeout=2, retries=0)
        assert client.connect()
        sock = socket.create_connection(("127.0.0.1", emu.port), timeout=2)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

        def scans(k: int, _c: int) -> float:
            t0 = time.perf_counter()
            for _ in range(k):
                engine.scan_once()
            return (time.perf_counter() - t0) / k

        def scans_no_recorder(k: int, c: int) -> float:
            engine.recorder = None
            try:
                return scans(k, c)
            finally:
                engine.recorder = recorder

        steps: dict[str, Callable[[int, int], float]] = {
            "bare_two": lambda k, c: bare_steps(client, k, c),
            "bare_fc23": lambda k, c: bare_fc23_steps(client, k, c),
            "raw_fc23": lambda k, c: raw_fc23_steps(sock, k, c),
            "scan": scans,
            "scan_no_recorder": scans_no_recorder,
        }
        for _ in range(rounds):  # interleaved: every kind sees the same load
            for kind, step in steps.items():
                c = engine.clock.counter  # type: ignore[attr-defined]
                p0, e0 = time.process_time(), emulator_cpu_s(emu.proc.pid)
                wall[kind].append(step(n, c))
                cpu[kind].append((time.process_time() - p0) / n)
                emu_cpu[kind].append((emulator_cpu_s(emu.proc.pid) - e0) / n)
                if not kind.startswith("scan"):
                    engine.clock.counter = (c + n) % 65536  # type: ignore[attr-defined]
        profiles = {}
        if "--profile" in sys.argv:
            profiles["engine scan_once"] = profiled(lambda: [engine.scan_once() for _ in range(2 * n)])
            c = engine.clock.counter  # type: ignore[attr-defined]
            profiles["pymodbus bare FC 23"] = profiled(lambda: bare_fc23_steps(client, 2 * n, c))
            engine.clock.counter = (c + 2 * n) % 65536  # type: ignore[attr-defined]
        client.close()
        sock.close()
        svc.stop()
    out: dict[str, float] = {}
    for kind in kinds:
        out[f"{kind}_us"] = statistics.median(wall[kind]) * 1e6
        out[f"{kind}_cpu_us"] = statistics.median(cpu[kind]) * 1e6
        out[f"{kind}_emulator_cpu_us"] = statistics.median(emu_cpu[kind]) * 1e6
    for kind in kinds[1:]:
        out[f"{kind}_ratio_to_bare_two"] = out[f"{kind}_us"] / out["bare_two_us"]
    out["server_fc23_compute_us"] = server_fc23_us(n)
    out["plant_step_us"] = plant_step_us(n)
    print(json.dumps(out, indent=2))
    for name, text in profiles.items():
        print(f"=== cProfile, {name}, by own time ===")
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
