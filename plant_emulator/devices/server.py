"""The plant as a Modbus TCP device: a ``phplc.io.modbus_server.RegisterDevice`` answered by ``action``.

Input registers are refreshed lazily: every plant step re-encodes one register image, and the action copies it into
the device's input block when a read arrives. Holding-register writes are validated as a whole before the server stores
them (a partial float, a read-only or unmapped address, an out-of-range value: the write is refused with an exception
response and nothing of it takes effect), then applied to the plant in map order with the lockstep step last, so a
single write of [acid cmd, base cmd, step] sets the valves and then advances the plant before the response leaves.
The input registers are mirrored read-only in the holding table (``registers.INPUT_MIRROR_BASE``), so one FC 23
(read/write multiple) is write, step, read: the valve commands, the step, and the inputs of the stepped plant.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, TypeVar

import structlog
from pymodbus.constants import ExcCodes

from phplc.io.modbus_server import ModbusServer, Refusals, RegisterDevice, Request, WriteRejected
from phplc.io.server_thread import ServerThread

from ..plants.faults import Scenario, SensorFault
from ..plants.plant import Plant, PlantSnapshot
from .hosting import HostedPlant
from .pymodbus_hosting import PymodbusServer
from .registers import (
    FAULTABLE_SENSORS,
    STATUS_ACID_PUMP,
    STATUS_BASE_PUMP,
    STATUS_FAULT_ACTIVE,
    STATUS_LOCKSTEP,
    STATUS_SCENARIO,
    STATUS_WATCHDOG,
    RegisterMap,
    RegisterSpec,
    Table,
)

#: Upper bound of steps one write of the step register may request (bounds the time one request can take).
MAX_STEPS_PER_WRITE = 1000
Line = Literal["acid", "base"]
ModbusServerKind = Literal["phplc", "pymodbus"]
T = TypeVar("T")


@dataclass
class DeviceCounters:
    """What the device has done, for logs and tests."""

    reads: int = 0
    writes: int = 0
    rejected: int = 0
    steps: int = 0
    last_rejection: str = ""
    rejections: list[str] = field(default_factory=list)


class EmulatorDevice:
    """Binds one plant to the register map and implements the device's behaviour: the pilot ``Plant``
    directly, any other model through ``hosting.HostedPlant`` (its registers by name)."""

    def __init__(
        self,
        plant: Plant | HostedPlant,
        regmap: RegisterMap,
        *,
        lockstep: bool,
        step_dt_s: float,
        scenarios: Sequence[Scenario] = (),
        unit_id: int = 1,
        output_watchdog_s: float = 0.0,
    ) -> None:
        if not 0.001 <= step_dt_s <= 60.0:
            raise ValueError(f"step_dt_s {step_dt_s} outside 0.001–60 s")
        if not 0.0 <= output_watchdog_s <= 60.0:
            raise ValueError(f"output_watchdog_s {output_watchdog_s} outside 0–60 s")
        self.plant = plant
        self.hosted: HostedPlant | None = None if isinstance(plant, Plant) else plant
        if self.hosted is not None:
            if output_watchdog_s:
                raise ValueError("the output watchdog is implemented for the pilot plant only")
            for sc in scenarios:
                self.hosted.check_scenario(sc)
        self.regmap = regmap
        self.lockstep = lockstep
        self.step_dt_s = step_dt_s
        self.scenarios = tuple(scenarios)
        self.unit_id = unit_id
        self.counters = DeviceCounters()
        self.scenario_active = False
        # Output watchdog: plant time of the last valve-command write; tripped until the next one.
        self.output_watchdog_s = round(output_watchdog_s * 1000) / 1000.0
        self.watchdog_tripped = False
        self._last_command_t = plant.time_s
        self.log = structlog.get_logger("plant_emulator.device")
        self.refusals = Refusals(self.counters, self.log, "request_rejected")
        self._holding = regmap.encode_image(Table.HOLDING, self._initial_holding())
        mirror_at, mirror_n = regmap.mirror()
        self._mirror = slice(mirror_at, mirror_at + mirror_n)
        self.refresh_inputs()

    # -- register images -------------------------------------------------------------------------------------------
    def _pilot(self) -> Plant:
        assert isinstance(self.plant, Plant)
        return self.plant

    def _initial_holding(self) -> dict[str, float]:
        if self.hosted is not None:
            return {**self.hosted.holding_values(), "step": 0, "step_dt": round(self.step_dt_s * 1000)}
        plant = self._pilot()
        values: dict[str, float] = {
            # The plant's own command registers: their play holds the stems at the position readbacks.
            "acid_valve_cmd": plant.valve_command("acid"),
            "base_valve_cmd": plant.valve_command("base"),
            "step": 0,
            "step_dt": round(self.step_dt_s * 1000),
            "acid_feed_conc": plant.feed_concentration("acid"),
            "base_feed_conc": plant.feed_concentration("base"),
            "output_watchdog": round(self.output_watchdog_s * 1000),
        }
        return values

    def _input_values(self, snap: PlantSnapshot) -> dict[str, float]:
        status = STATUS_LOCKSTEP if self.lockstep else 0
        status |= STATUS_ACID_PUMP if snap.acid_pump_running else 0
        status |= STATUS_BASE_PUMP if snap.base_pump_running else 0
        status |= STATUS_FAULT_ACTIVE if snap.fault_bits else 0
        status |= STATUS_SCENARIO if self.scenario_active else 0
        status |= STATUS_WATCHDOG if self.watchdog_tripped else 0
        return {
            "ph": snap.ph,
            "acid_flow": snap.acid_flow_lpm,
            "base_flow": snap.base_flow_lpm,
            "acid_conductivity": snap.acid_conductivity_mscm,
            "base_conductivity": snap.base_conductivity_mscm,
            "acid_valve_position": snap.acid_valve_position_pct,
            "base_valve_position": snap.base_valve_position_pct,
            "plant_time": snap.time_s,
            "step_count": self.counters.steps,
            "status": status,
            "fault_bits": snap.fault_bits,
            "true_ph": snap.true_ph,
        }

    def _inputs(self) -> dict[str, float]:
        if self.hosted is None:
            return self._input_values(self._pilot().snapshot())
        status = (STATUS_LOCKSTEP if self.lockstep else 0) | (STATUS_SCENARIO if self.scenario_active else 0)
        return {
            **self.hosted.input_values(),
            "plant_time": self.hosted.time_s,
            "step_count": self.counters.steps,
            "status": status,
        }

    def refresh_inputs(self) -> None:
        """Re-encode the input image and its holding mirror (what FC 3 and FC 23 read of it)."""
        self._input = self.regmap.encode_image(Table.INPUT, self._inputs())
        self._holding[self._mirror] = self._input

    def input_image(self) -> list[int]:
        return list(self._input)

    def holding_value(self, name: str) -> float:
        spec = self.regmap.by_name[name]
        return spec.decode(self._holding[spec.address : spec.address + spec.count])

    def _set_holding(self, name: str, value: float) -> None:
        """Change what a holding register reads back (the device's own decision, not a client's write)."""
        spec = self.regmap.by_name[name]
        self._holding[spec.address : spec.address + spec.count] = spec.encode(value)

    # -- time ------------------------------------------------------------------------------------------------------
    def advance(self, dt_s: float, steps: int = 1) -> None:
        """Advance the plant ``steps`` times by ``dt_s`` and refresh the input image once."""
        for _ in range(steps):
            self.plant.step(dt_s)
            self.counters.steps += 1
            self._check_watchdog()
        if self.hosted is not None:  # a scenario may have moved a plant-owned holding value (a disturbance flow)
            for name, value in self.hosted.holding_values().items():
                self._set_holding(name, value)
        self.refresh_inputs()

    def _check_watchdog(self) -> None:
        """No valve command for ``output_watchdog_s`` of plant time: close both valves until the next command."""
        wd = self.output_watchdog_s
        if wd <= 0.0 or self.watchdog_tripped or self.plant.time_s - self._last_command_t < wd - 1e-9:
            return
        self.watchdog_tripped = True
        for name in ("acid_valve_cmd", "base_valve_cmd"):
            self._set_holding(name, 0.0)
        self._pilot().command_valve("acid", 0.0)
        self._pilot().command_valve("base", 0.0)
        self.log.warning("output_watchdog_tripped", silent_s=round(self.plant.time_s - self._last_command_t, 3))

    # -- Modbus device --------------------------------------------------------------------------------------------
    def register_device(self) -> RegisterDevice:
        """Separate input and holding blocks; the server refuses every other table and function."""
        return RegisterDevice.of(
            self.unit_id,
            [(s.address, s.slot_count) for s in self.regmap.table(Table.HOLDING)],
            [(s.address, s.slot_count) for s in self.regmap.table(Table.INPUT)],
            self.action,
            self.refusals,
        )

    def action(self, request: Request) -> ExcCodes | None:
        """Called by the server for every request to a mapped range, before it reads or stores the block."""
        function_code, start_address, address, _, registers, set_values = request
        if set_values is None:
            self.counters.reads += 1
            image = self._input if function_code == 4 else self._holding
            registers[: len(image) - start_address] = image[start_address:]  # registers[0] is start_address
            return None
        if function_code == 4:  # internal refresh of the input block; nothing else writes input registers
            return None
        try:
            self._write(address, [int(v) for v in set_values])
        except WriteRejected as exc:
            return self._reject(exc.code, exc.reason)
        # The server stores set_values after we return: hand back what we decided (e.g. clear_faults reads back 0).
        set_values[:] = self._holding[address : address + len(set_values)]
        registers[: len(self._holding) - start_address] = self._holding[start_address:]
        self.counters.writes += 1
        return None

    def _reject(self, code: ExcCodes, reason: str) -> ExcCodes:
        return self.refusals.refuse(code, reason)

    def _write(self, address: int, values: list[int]) -> None:
        """Validate the whole write, then apply it; raises WriteRejected and changes nothing on any problem."""
        end = address + len(values)
        touched: list[RegisterSpec] = []
        for a in range(address, end):
            spec = self.regmap.owner(Table.HOLDING, a)
            if spec is None:
                raise WriteRejected(ExcCodes.ILLEGAL_ADDRESS, f"holding register {a} is not mapped")
            if not spec.writable:
                raise WriteRejected(ExcCodes.ILLEGAL_ADDRESS, f"{spec.name} is read-only (mirror of {spec.mirror_of})")
            if spec.address < address or spec.address + spec.count > end:
                raise WriteRejected(
                    ExcCodes.ILLEGAL_ADDRESS,
                    f"write {address}..{end - 1} splits {spec.name} ({spec.count} registers)",
                )
            if not touched or touched[-1] is not spec:
                touched.append(spec)
        image = list(self._holding)
        image[address:end] = values
        new: dict[str, float] = {}
        for spec in touched:
            value = spec.decode(image[spec.address : spec.address + spec.count])
            problem = spec.check_write(value)
            if problem:
                raise WriteRejected(ExcCodes.ILLEGAL_VALUE, problem)
            new[spec.name] = value
        steps = 0
        if "step" in new:
            steps = (int(new["step"]) - int(self.holding_value("step"))) % 65536
            if steps and not self.lockstep:
                raise WriteRejected(ExcCodes.ILLEGAL_VALUE, "step written, but the emulator runs in real time")
            if steps > MAX_STEPS_PER_WRITE:
                raise WriteRejected(ExcCodes.ILLEGAL_VALUE, f"step advance {steps} > {MAX_STEPS_PER_WRITE}")
        if "scenario_select" in new and int(new["scenario_select"]) > len(self.scenarios):
            raise WriteRejected(
                ExcCodes.ILLEGAL_VALUE,
                f"scenario_select {int(new['scenario_select'])}: only {len(self.scenarios)} scenario(s) configured",
            )
        if new.get("clear_faults"):
            spec = self.regmap.by_name["clear_faults"]
            image[spec.address : spec.address + spec.count] = spec.encode(0)
        self._holding = image
        self._apply(new)
        if steps:
            self.advance(self.step_dt_s, steps)  # refreshes the inputs once, after the steps
        else:
            self.refresh_inputs()

    def _apply(self, new: dict[str, float]) -> None:
        """The write's effect on the plant; the caller refreshes the input image after it (and any steps)."""
        if self.hosted is not None:
            self._apply_hosted(self.hosted, new)
            return
        plant = self._pilot()
        if "acid_valve_cmd" in new or "base_valve_cmd" in new:
            self._last_command_t = plant.time_s
            if self.watchdog_tripped:
                self.watchdog_tripped = False
                self.log.info("output_watchdog_reset")
        if "output_watchdog" in new:
            self.output_watchdog_s = new["output_watchdog"] / 1000.0
            self._last_command_t = plant.time_s
        for line in ("acid", "base"):
            if f"{line}_valve_cmd" in new:
                plant.command_valve(line, new[f"{line}_valve_cmd"])
            if f"{line}_feed_conc" in new:
                plant.set_feed_concentration(line, new[f"{line}_feed_conc"])
            if f"{line}_valve_stuck" in new:
                plant.set_valve_stuck(line, bool(new[f"{line}_valve_stuck"]))
            if f"{line}_pump_trip" in new:
                plant.set_pump_trip(line, bool(new[f"{line}_pump_trip"]))
        for sensor in FAULTABLE_SENSORS:
            if f"{sensor}_fault_mode" in new or f"{sensor}_fault_value" in new:
                mode = SensorFault(int(self.holding_value(f"{sensor}_fault_mode")))
                plant.set_sensor_fault(sensor, mode, self.holding_value(f"{sensor}_fault_value"))
        if "step_dt" in new:
            self.step_dt_s = new["step_dt"] / 1000.0
        if new.get("scenario_select"):
            plant.start_scenario(self.scenarios[int(new["scenario_select"]) - 1])
            self.scenario_active = True
        if new.get("clear_faults"):
            plant.clear_faults()
            for sensor in FAULTABLE_SENSORS:
                for suffix in ("mode", "value"):
                    self._set_holding(f"{sensor}_fault_{suffix}", 0)
            for name in ("acid_valve_stuck", "base_valve_stuck", "acid_pump_trip", "base_pump_trip"):
                self._set_holding(name, 0)

    def _apply_hosted(self, hosted: HostedPlant, new: dict[str, float]) -> None:
        hosted.apply_holding(new)
        if "step_dt" in new:
            self.step_dt_s = new["step_dt"] / 1000.0
        if new.get("scenario_select"):
            hosted.start_scenario(self.scenarios[int(new["scenario_select"]) - 1])
            self.scenario_active = True


class EmulatorServer:
    """Serves an ``EmulatorDevice`` over Modbus TCP; in real-time mode also runs the plant clock."""

    def __init__(
        self,
        device: EmulatorDevice,
        *,
        host: str = "127.0.0.1",
        port: int = 5020,
        realtime_tick_s: float = 0.05,
        speed: float = 1.0,
        modbus_server: ModbusServerKind = "phplc",
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be > 0, got {speed}")
        self.device = device
        self.host = host
        self.port = port
        self.realtime_tick_s = realtime_tick_s
        self.speed = speed
        self.modbus_server = modbus_server  # "pymodbus": pymodbus's own server, for comparison (make bench)
        self.log = structlog.get_logger("plant_emulator.server")
        self._server: ModbusServer | PymodbusServer | None = None
        self._clock: asyncio.Task[None] | None = None

    @property
    def bound_port(self) -> int:
        """The TCP port actually bound (useful with port 0)."""
        if self._server is None:
            raise RuntimeError("server not started")
        return self._server.bound_port

    async def start(self) -> None:
        hosting = ModbusServer if self.modbus_server == "phplc" else PymodbusServer
        self._server = hosting(self.device.register_device(), self.host, self.port)
        await self._server.start()
        self.port = self.bound_port
        if not self.device.lockstep:
            self._clock = asyncio.create_task(self._run_clock())
        self.log.info(
            "emulator_listening",
            host=self.host,
            port=self.port,
            lockstep=self.device.lockstep,
            step_dt_s=self.device.step_dt_s,
            speed=self.speed,
        )

    async def _run_clock(self) -> None:
        """Advance plant time with the wall clock (×speed) on absolute deadlines, skipping missed ticks."""
        loop = asyncio.get_running_loop()
        tick = self.realtime_tick_s
        deadline = loop.time()
        while True:
            deadline += tick
            delay = deadline - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            late_ticks = max(0, math.floor((loop.time() - deadline) / tick))
            deadline += late_ticks * tick
            self.device.advance(tick * self.speed * (1 + late_ticks))

    async def stop(self) -> None:
        if self._clock is not None:
            self._clock.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._clock
            self._clock = None
        if self._server is not None:
            await self._server.stop()
            self._server = None
        self.log.info("emulator_stopped", steps=self.device.counters.steps)

    async def serve_until(self, stop: asyncio.Event) -> None:
        await self.start()
        try:
            await stop.wait()
        finally:
            await self.stop()


class ThreadedEmulator:
    """An ``EmulatorServer`` on its own asyncio loop in a background thread (tests, experiments, benchmarks).

    It is the same server as ``plant-emulator serve``, listening on real TCP; only the hosting differs.
    """

    def __init__(self, server: EmulatorServer) -> None:
        self.server = server
        self._host = ServerThread("emulator", server.start, server.stop)

    @property
    def port(self) -> int:
        return self.server.port

    def start(self, timeout_s: float = 10.0) -> int:
        try:
            self._host.start(timeout_s)
        except TimeoutError:
            raise TimeoutError("emulator did not start") from None
        except Exception as exc:  # a bind failure, as the emulator's own error
            raise RuntimeError(f"emulator failed to start: {exc}") from exc
        return self.server.port

    def call(self, fn: Callable[[], T], timeout_s: float = 10.0) -> T:
        """Run ``fn`` on the emulator's loop (to inspect or change the plant without racing the server)."""
        return self._host.call(fn, timeout_s)

    def stop(self, timeout_s: float = 10.0) -> None:
        self._host.stop(timeout_s)
