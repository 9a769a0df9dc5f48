"""Shared fixtures: emulators on real loopback TCP (port 0: the OS picks), controller configs pointed at them."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from phplc.config import Config, load_config, merge_patch, parse_config
from plant_emulator.devices.registers import ModbusMapSettings, RegisterMap
from plant_emulator.devices.server import EmulatorDevice, EmulatorServer, ThreadedEmulator
from plant_emulator.plants.params import PlantParams
from plant_emulator.plants.plant import Plant

ROOT = Path(__file__).resolve().parent.parent
EMULATOR_TOML = ROOT / "config" / "emulator.toml"
PILOT_IDEAL_TOML = ROOT / "config" / "pilot-ideal.toml"

EmulatorFactory = Callable[..., ThreadedEmulator]


def wait_for_port_file(proc: subprocess.Popen[bytes], port_file: Path, timeout_s: float = 30.0) -> int:
    """The port a ``plant-emulator serve --port-file`` child wrote, once it has; fails if it exits or times out."""
    deadline = time.monotonic() + timeout_s
    while not port_file.exists() or not port_file.read_text().strip():
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        assert time.monotonic() < deadline, "emulator did not start"
        time.sleep(0.05)
    return int(port_file.read_text())


@pytest.fixture
def make_emulator() -> Iterator[EmulatorFactory]:
    started: list[ThreadedEmulator] = []

    def make(
        *,
        lockstep: bool = True,
        seed: int = 1,
        step_dt_s: float = 0.1,
        params: PlantParams | None = None,
        modbus: ModbusMapSettings | None = None,
        port: int = 0,
        speed: float = 1.0,
        output_watchdog_s: float = 0.0,
    ) -> ThreadedEmulator:
        plant = Plant(params or PlantParams.default(), seed=seed)
        device = EmulatorDevice(
            plant,
            RegisterMap.build(modbus),
            lockstep=lockstep,
            step_dt_s=step_dt_s,
            output_watchdog_s=output_watchdog_s,
        )
        emu = ThreadedEmulator(EmulatorServer(device, host="127.0.0.1", port=port, speed=speed))
        emu.start()
        started.append(emu)
        return emu

    yield make
    for emu in started:
        emu.stop()


def controller_config(port: int, tmp_path: Path, *, base: Path = EMULATOR_TOML, **changes: Any) -> Config:
    """config/emulator.toml (or ``base``) pointed at ``port``, logging under ``tmp_path``; ``changes`` patch
    top-level sections."""
    data = load_config(base).model_dump(mode="json")
    data["devices"][0]["port"] = port
    data["record"]["directory"] = str(tmp_path / "logs")
    return parse_config(merge_patch(data, changes), "test-config")
