"""Fuzzing the two Modbus TCP servers of the project over real TCP: the emulator's device and phplc's operator
interface. 10 000 seeded random and malformed frames in total per server, across many connections, with stalled
clients holding partial frames meanwhile. Every few hundred frames, and at the end, a fresh client's valid requests
must be answered, and answered correctly (the registers equal what the server's own state says they should be).
"""

from __future__ import annotations

import contextlib
import select
import socket
import struct
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
from pymodbus.client import ModbusTcpClient

from phplc.ops.operator import OperatorInterface
from phplc.ops.service import Service
from plant_emulator.devices.registers import Table
from plant_emulator.devices.server import ThreadedEmulator

from .conftest import EmulatorFactory, controller_config

FRAMES = 10_000
CHECK_EVERY = 250
ANSWER_WAIT_S = 0.05  # loopback answers take ~1 ms; a request unanswered after this is not going to be
STALLED_CLIENTS = 4


def mbap(tid: int, pdu: bytes, unit: int = 1, protocol: int = 0, length: int | None = None) -> bytes:
    return struct.pack(">HHHB", tid, protocol, len(pdu) + 1 if length is None else length, unit) + pdu


def fuzz_frames(
    rng: np.random.Generator, n: int, protected: frozenset[int] = frozenset()
) -> Iterator[tuple[bytes, bool]]:
    """Seeded frames, from garbage to well-formed requests with random addresses and values, each with whether it
    is a complete request with a valid header (which a server may answer; the others poison the connection).

    Writes never touch ``protected`` holding registers (the emulator's step and step-length registers: a valid
    random write there would make one request simulate hours of plant time, a slow test, not a finding).
    """

    def u16() -> int:
        return int(rng.integers(0, 65536))

    def rand(k: int) -> bytes:
        return rng.integers(0, 256, k, dtype=np.uint8).tobytes()

    def write_address(count: int) -> int:
        while True:
            a = int(rng.integers(0, 64)) if rng.random() < 0.7 else u16()
            if not protected & set(range(a, a + count)):
                return a

    for i in range(n):
        tid = i & 0xFFFF
        kind = int(rng.integers(0, 9))
        if kind == 0:  # raw garbage
            yield rand(int(rng.integers(1, 300))), False
        elif kind == 1:  # a header whose length field lies (too short, too long, zero, huge)
            pdu = rand(int(rng.integers(0, 20)))
            yield mbap(tid, pdu, length=int(rng.choice([0, 1, 2, 255, 65535, len(pdu) + 7]))), False
        elif kind == 2:  # wrong protocol id or an unknown unit
            pdu = bytes([4]) + struct.pack(">HH", 0, 2)
            if rng.random() < 0.5:
                yield mbap(tid, pdu, protocol=u16() or 1), False
            else:
                yield mbap(tid, pdu, unit=int(rng.integers(2, 256))), False
        elif kind == 3:  # any function code, random body
            yield mbap(tid, bytes([int(rng.integers(0, 256))]) + rand(int(rng.integers(0, 40)))), True
        elif kind == 4:  # reads: random address and count, including 0 and beyond the 125-register limit
            fc = int(rng.choice([3, 4]))
            address = int(rng.integers(0, 64)) if rng.random() < 0.7 else u16()
            yield mbap(tid, struct.pack(">BHH", fc, address, int(rng.integers(0, 130)))), True
        elif kind == 5:  # single-register writes
            yield mbap(tid, struct.pack(">BHH", 6, write_address(1), u16())), True
        elif kind == 6:  # multi-register writes, with byte counts that may disagree with the count
            count = int(rng.integers(1, 12))
            values = [u16() for _ in range(count)]
            byte_count = 2 * count if rng.random() < 0.8 else int(rng.integers(0, 256))
            yield mbap(tid, struct.pack(f">BHHB{count}H", 16, write_address(count), count, byte_count, *values)), True
        elif kind == 7:  # the other function codes the servers refuse: bits, diagnostics, mask write, file records
            fc = int(rng.choice([1, 2, 5, 7, 8, 11, 12, 15, 17, 20, 21, 22, 24, 43]))
            yield mbap(tid, bytes([fc]) + struct.pack(">HH", write_address(1), u16())), True
        else:  # a valid request cut short
            whole = mbap(tid, struct.pack(">BHH", 4, 0, 2))
            yield whole[: int(rng.integers(1, len(whole)))], False


class Fuzzer:
    """Sends frames one at a time. After a request it waits briefly for the answer; a frame that was not answered
    (garbage, a lying header, a frame cut short) ends its connection, so that every frame meets a clean parser."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.sock: socket.socket | None = None
        self.connections = 0
        self.server_closes = 0
        self.answered = 0
        self.unanswered = 0

    def send(self, frame: bytes, request: bool) -> None:
        if self.sock is None:
            self.sock = socket.create_connection(("127.0.0.1", self.port), timeout=2)
            self.connections += 1
        try:
            self.sock.sendall(frame)
            if request and self._answer():
                self.answered += 1
                return
        except ConnectionError:  # the server hung up on us: a legitimate answer to garbage
            self.server_closes += 1
        self.unanswered += 1
        self.close()

    def _answer(self) -> bool:
        assert self.sock is not None
        ready, _, _ = select.select([self.sock], [], [], ANSWER_WAIT_S)
        if not ready:
            return False
        data = self.sock.recv(65536)
        if not data:
            raise ConnectionResetError("closed by the server")
        return True

    def close(self) -> None:
        if self.sock is not None:
            with contextlib.suppress(OSError):
                self.sock.close()
            self.sock = None


@contextlib.contextmanager
def stalled_clients(port: int) -> Iterator[list[socket.socket]]:
    """Clients that sent half a request header and then nothing: they must not hold up anyone else."""
    socks = []
    try:
        for _ in range(STALLED_CLIENTS):
            s = socket.create_connection(("127.0.0.1", port), timeout=2)
            s.sendall(b"\x00\x01\x00")
            socks.append(s)
        yield socks
    finally:
        for s in socks:
            s.close()


def fuzz(
    port: int,
    seed: int,
    check: Callable[[], None],
    protected: frozenset[int] = frozenset(),
    plausible: Callable[[np.random.Generator, int], bytes] | None = None,
) -> Fuzzer:
    """``plausible``: a generator of well-formed writes a real client might send, mixed in at one frame in ten
    (random frames are almost never accepted, so they alone would not exercise what an accepted write does)."""
    fuzzer = Fuzzer(port)
    rng = np.random.default_rng(seed)
    with stalled_clients(port):
        for i, (frame, request) in enumerate(fuzz_frames(rng, FRAMES, protected)):
            if plausible is not None and i % 10 == 9:
                frame, request = plausible(rng, i & 0xFFFF), True
            fuzzer.send(frame, request)
            if (i + 1) % CHECK_EVERY == 0:
                fuzzer.close()
                check()
        fuzzer.close()
        check()
    check()
    return fuzzer


def fresh_client(port: int) -> ModbusTcpClient:
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
    assert client.connect(), "the server no longer accepts connections"  # type: ignore[no-untyped-call]
    return client


def test_emulator_survives_10k_fuzzed_frames_and_answers_correctly(make_emulator: EmulatorFactory) -> None:
    emu: ThreadedEmulator = make_emulator(lockstep=True, seed=31)
    device = emu.server.device
    regmap = device.regmap
    n_in = regmap.extent(Table.INPUT)
    holding = regmap.table(Table.HOLDING)
    checks = [0]

    def check() -> None:
        client = fresh_client(emu.port)
        try:
            rr = client.read_input_registers(0, count=n_in, device_id=1)
            assert not rr.isError(), rr
            assert rr.registers == emu.call(device.input_image)  # what the plant's state encodes to
            for spec in holding:  # one read each: the holding table has unmapped gaps, refused by design
                rh = client.read_holding_registers(spec.address, count=spec.count, device_id=1)
                assert not rh.isError(), rh
                got = spec.decode(rh.registers)
                want = emu.call(lambda spec=spec: device.holding_value(spec.name))  # type: ignore[misc]
                assert got == want or (got != got and want != want), spec.name  # NaN == NaN here
            # A valid lockstep step still advances the plant by exactly one step.
            steps = emu.call(lambda: device.counters.steps)
            counter = int(emu.call(lambda: device.holding_value("step")))
            assert not client.write_register(4, (counter + 1) % 65536, device_id=1).isError()
            assert emu.call(lambda: device.counters.steps) == steps + 1
        finally:
            client.close()  # type: ignore[no-untyped-call]
        checks[0] += 1

    fuzzer = fuzz(emu.port, seed=101, check=check, protected=frozenset({4, 5}))
    assert checks[0] == FRAMES // CHECK_EVERY + 2
    assert fuzzer.answered > FRAMES // 3 and fuzzer.connections > FRAMES // 10
    assert device.counters.rejected > 1000  # most of it was refused, as it should be


def operator_write(rng: np.random.Generator, tid: int) -> bytes:
    """Setpoint, manual valves and mode request in one write, each sometimes out of range."""
    sp, acid, base = rng.uniform(0.0, 14.0), rng.uniform(-20.0, 120.0), rng.uniform(-20.0, 120.0)
    mode = int(rng.choice([1, 2, 2, 3]))
    return mbap(tid, struct.pack(">BHHBfffH", 16, 0, 7, 14, sp, acid, base, mode))


def test_operator_interface_survives_10k_fuzzed_frames_and_the_valves_stay_bounded(
    make_emulator: EmulatorFactory, tmp_path: Path
) -> None:
    emu = make_emulator(lockstep=True, seed=32)
    cfg = controller_config(emu.port, tmp_path, operator={"enabled": True, "port": 0})
    svc = Service(cfg)
    engine = svc.start()
    records: list[dict[str, object]] = []
    engine.on_scan = records.append
    try:
        operator = svc.operator
        assert isinstance(operator, OperatorInterface) and operator.port > 0
        n_in = max(r.address + r.count for r in operator.registers if r.table == "input")
        n_hold = max(r.address + r.count for r in operator.registers if r.table == "holding")
        engine.scan_once()

        def check() -> None:
            # Accepted fuzz writes (setpoints, modes, manual valves) reach the program at the next scans.
            for _ in range(3):
                engine.scan_once()
            rec = engine.last_record
            assert rec is not None
            client = fresh_client(operator.port)
            try:
                rr = client.read_input_registers(0, count=n_in, device_id=cfg.operator.unit_id)
                assert not rr.isError(), rr
                assert rr.registers == operator.input_image(rec)
                rh = client.read_holding_registers(0, count=n_hold, device_id=cfg.operator.unit_id)
                assert not rh.isError(), rh
                assert rh.registers == operator.holding_image(rec)
            finally:
                client.close()  # type: ignore[no-untyped-call]

        fuzzer = fuzz(operator.port, seed=202, check=check, plausible=operator_write)
        assert fuzzer.answered > FRAMES // 3 and operator.counters.rejected > 1000
        assert operator.counters.writes > 50  # accepted writes did reach the program
    finally:
        summary = svc.stop()
    assert summary.scans == len(records) > FRAMES // CHECK_EVERY
    for rec in records:
        for valve in ("acid_valve", "base_valve"):
            v = rec[valve]
            assert isinstance(v, float) and 0.0 <= v <= 100.0
        assert rec["mode"] in ("auto", "manual", "failsafe")
    assert {"auto", "manual"} <= {rec["mode"] for rec in records}
