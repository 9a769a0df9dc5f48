"""Pipelined requests: several Modbus TCP requests in one ``send`` get every answer, in order, from each of our
servers (the emulator, the operator interface, the log playback). A burst of 100, a frame split over two sends, a
bad frame among good ones (its exception in its place), and the same answers from pymodbus's server hosting the same
device, one request at a time (pymodbus 3.16.3 answers a burst too, but a bad frame out of order)."""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from phplc.ops.service import Service
from phplc.replay.log import open_log
from phplc.replay.playback import Playback
from plant_emulator.devices.registers import RegisterMap
from plant_emulator.devices.server import EmulatorDevice, EmulatorServer, ModbusServerKind, ThreadedEmulator
from plant_emulator.plants.params import PlantParams
from plant_emulator.plants.plant import Plant

from .conftest import EmulatorFactory, controller_config
from .test_replay import record

COUNTS = (2, 5, 20)
BURST = 100


def request(tid: int, unit: int, fc: int, address: int, count: int) -> bytes:
    """One read request ADU (MBAP header + PDU)."""
    return struct.pack(">HHHBBHH", tid, 0, 6, unit, fc, address, count)


def read_responses(sock: socket.socket, n: int, timeout_s: float = 5.0) -> list[tuple[int, int, bytes]]:
    """Up to ``n`` response ADUs as (tid, function code, data), or fewer if the server goes quiet."""
    buf = b""
    out: list[tuple[int, int, bytes]] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        while len(buf) >= 6 and len(buf) >= 6 + struct.unpack(">H", buf[4:6])[0]:
            size = 6 + struct.unpack(">H", buf[4:6])[0]
            tid, fc = struct.unpack(">H", buf[0:2])[0], buf[7]
            out.append((tid, fc, buf[8:size]))
            buf = buf[size:]
        if len(out) >= n:
            break
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            break
        if not chunk:
            break
        buf += chunk
    return out


def check_pipelined(port: int, unit: int, fc: int, address: int, max_count: int) -> None:
    """For 2, 5 and 20 requests in one send: one normal response each, in order, of the size asked for."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        tid = 100
        for n in COUNTS:
            counts = [1 + k % max_count for k in range(n)]
            tids = list(range(tid, tid + n))
            tid += n
            sock.sendall(b"".join(request(t, unit, fc, address, c) for t, c in zip(tids, counts, strict=True)))
            got = read_responses(sock, n)
            assert [g[0] for g in got] == tids, (n, got)
            assert [g[1] for g in got] == [fc] * n, (n, got)
            assert [g[2][0] for g in got] == [2 * c for c in counts]  # byte count: the registers asked for
        # And the connection still serves one request at a time afterwards.
        sock.sendall(request(tid, unit, fc, address, 1))
        assert [g[0] for g in read_responses(sock, 1)] == [tid]


def test_emulator_answers_every_pipelined_request_in_order(make_emulator: EmulatorFactory) -> None:
    emu = make_emulator(lockstep=True)
    check_pipelined(emu.port, unit=1, fc=4, address=0, max_count=4)
    check_pipelined(emu.port, unit=1, fc=3, address=0, max_count=4)


def test_a_request_split_across_segments_after_a_pipelined_burst(make_emulator: EmulatorFactory) -> None:
    """Two requests and half of a third in one send, the rest later: all three answered."""
    emu = make_emulator(lockstep=True)
    third = request(3, 1, 4, 0, 2)
    with socket.create_connection(("127.0.0.1", emu.port), timeout=5) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.sendall(request(1, 1, 4, 0, 2) + request(2, 1, 4, 0, 2) + third[:5])
        assert [g[0] for g in read_responses(sock, 2)] == [1, 2]
        time.sleep(0.05)
        sock.sendall(third[5:])
        assert [g[0] for g in read_responses(sock, 1)] == [3]


def test_pipelined_writes_take_effect_one_by_one_in_order(make_emulator: EmulatorFactory) -> None:
    """Five writes of the lockstep step register (1, 2, ... 5) in one send: five echoes, five plant steps."""
    emu = make_emulator(lockstep=True)
    step = emu.server.device.regmap.by_name["step"].address
    writes = b"".join(struct.pack(">HHHBBHH", 10 + k, 0, 6, 1, 6, step, k) for k in range(1, 6))
    with socket.create_connection(("127.0.0.1", emu.port), timeout=5) as sock:
        sock.sendall(writes)
        got = read_responses(sock, 5)
    assert [(g[0], g[1], struct.unpack(">HH", g[2])) for g in got] == [(10 + k, 6, (step, k)) for k in range(1, 6)]
    assert emu.call(lambda: emu.server.device.counters.steps) == 5


@pytest.fixture
def operator_port(make_emulator: EmulatorFactory, tmp_path: Path) -> Iterator[int]:
    emu = make_emulator(lockstep=True)
    svc = Service(controller_config(emu.port, tmp_path, operator={"enabled": True, "port": 0}))
    engine = svc.start()
    try:
        for _ in range(3):
            engine.scan_once()  # the operator interface answers status reads once there is a scan to report
        assert svc.operator is not None
        yield svc.operator.port
    finally:
        svc.stop()


def test_operator_interface_answers_every_pipelined_request_in_order(operator_port: int) -> None:
    check_pipelined(operator_port, unit=1, fc=4, address=0, max_count=4)


def test_playback_answers_every_pipelined_request_in_order(tmp_path: Path) -> None:
    run = record(tmp_path, duration_s=2.0)
    pb = Playback(open_log([run.log]), port=0, rate=0.1)  # 2 s of log in 20 s: serving throughout the test
    port = pb.start()
    try:
        first = pb.served[0].tag
        check_pipelined(port, unit=pb.device.unit_id, fc=4, address=first.address, max_count=first.count)
    finally:
        pb.stop()
        pb.join(5.0)


def check_burst_split_and_bad(port: int, unit: int, fc: int, address: int, count: int) -> None:
    """100 reads in one send; a read split over two sends; bad frames among good ones, each answered in its place."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.sendall(b"".join(request(1000 + k, unit, fc, address, count) for k in range(BURST)))
        got = read_responses(sock, BURST)
        assert [(g[0], g[1], g[2][0]) for g in got] == [(1000 + k, fc, 2 * count) for k in range(BURST)]

        whole = request(2000, unit, fc, address, count)
        sock.sendall(whole[:9])  # the header and part of the PDU
        assert read_responses(sock, 1, timeout_s=0.2) == []  # nothing until the frame is complete
        sock.sendall(whole[9:])
        assert [(g[0], g[1]) for g in read_responses(sock, 1)] == [(2000, fc)]

        bad = [
            struct.pack(">HHHBB", 3002, 0, 2, unit, 0x41),  # an unknown function code
            request(3004, unit, fc, address, 0),  # quantity 0
            request(3006, unit, fc, address, 126),  # quantity above 125
            struct.pack(">HHHBBH", 3008, 0, 4, unit, fc, address),  # a read PDU cut short (length says so)
            request(3010, unit, 1, 0, 1),  # read coils: not supported
        ]
        codes = {3002: (0xC1, 1), 3004: (fc | 0x80, 3), 3006: (fc | 0x80, 3), 3008: (fc | 0x80, 3), 3010: (0x81, 1)}
        frames = [request(3001, unit, fc, address, count)]
        for k, frame in enumerate(bad):
            frames += [frame, request(3003 + 2 * k, unit, fc, address, count)]
        sock.sendall(b"".join(frames))
        got = read_responses(sock, len(frames))
        assert [g[0] for g in got] == list(range(3001, 3001 + len(frames)))
        for tid, got_fc, data in got:
            if tid in codes:
                assert (got_fc, data) == (codes[tid][0], bytes([codes[tid][1]])), tid
            else:
                assert (got_fc, data[0]) == (fc, 2 * count), tid


def test_emulator_burst_split_and_bad_frames(make_emulator: EmulatorFactory) -> None:
    emu = make_emulator(lockstep=True)
    check_burst_split_and_bad(emu.port, unit=1, fc=4, address=0, count=4)
    check_burst_split_and_bad(emu.port, unit=1, fc=3, address=0, count=2)
    refused = emu.call(lambda: emu.server.device.counters.rejected)
    assert refused == 2 * 5  # each bad frame counted once, the good ones not at all


def test_operator_interface_burst_split_and_bad_frames(operator_port: int) -> None:
    check_burst_split_and_bad(operator_port, unit=1, fc=4, address=0, count=4)


def test_playback_burst_split_and_bad_frames(tmp_path: Path) -> None:
    run = record(tmp_path, duration_s=2.0)
    pb = Playback(open_log([run.log]), port=0, rate=0.1)
    port = pb.start()
    try:
        first = pb.served[0].tag
        check_burst_split_and_bad(port, unit=pb.device.unit_id, fc=4, address=first.address, count=first.count)
    finally:
        pb.stop()
        pb.join(5.0)


def test_lost_framing_closes_only_that_connection(make_emulator: EmulatorFactory) -> None:
    """A wrong protocol id or an impossible length: the framing is lost, so the connection is closed after the
    frames before it were answered; other connections are untouched."""
    emu = make_emulator(lockstep=True)
    with (
        socket.create_connection(("127.0.0.1", emu.port), timeout=5) as other,
        socket.create_connection(("127.0.0.1", emu.port), timeout=5) as sock,
    ):
        for garbage in (struct.pack(">HHHBBHH", 2, 7, 6, 1, 4, 0, 2), struct.pack(">HHHB", 2, 0, 300, 1)):
            sock.sendall(request(1, 1, 4, 0, 2) + garbage + request(3, 1, 4, 0, 2))
            assert [g[0] for g in read_responses(sock, 3, timeout_s=2.0)] == [1]
            sock.settimeout(2.0)
            assert sock.recv(100) == b""  # closed by the server
            sock.close()
            sock = socket.create_connection(("127.0.0.1", emu.port), timeout=5)
        sock.close()
        other.sendall(request(9, 1, 4, 0, 2))
        assert [g[0] for g in read_responses(other, 1)] == [9]


def test_read_write_multiple_writes_the_step_then_reads_in_one_transaction(make_emulator: EmulatorFactory) -> None:
    """FC 23: write [valve commands, step], then read them back, in one request; the plant stepped once."""
    emu = make_emulator(lockstep=True)
    values = [0x41C8, 0, 0x4248, 0, 1]  # acid 25 %, base 50 %, step 0 -> 1
    pdu = struct.pack(">BHHHHB5H", 23, 0, 5, 0, 5, 10, *values)
    with socket.create_connection(("127.0.0.1", emu.port), timeout=5) as sock:
        sock.sendall(struct.pack(">HHHB", 77, 0, 1 + len(pdu), 1) + pdu)
        got = read_responses(sock, 1)
    assert got == [(77, 23, bytes([10]) + struct.pack(">5H", *values))]
    assert emu.call(lambda: emu.server.device.counters.steps) == 1


def _threaded(kind: ModbusServerKind) -> ThreadedEmulator:
    device = EmulatorDevice(Plant(PlantParams.default(), seed=1), RegisterMap.build(None), lockstep=True, step_dt_s=0.1)
    emu = ThreadedEmulator(EmulatorServer(device, host="127.0.0.1", port=0, modbus_server=kind))
    emu.start()
    return emu


def _one_by_one(port: int, frames: list[bytes]) -> list[tuple[int, int, bytes]]:
    out = []
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        for frame in frames:
            sock.sendall(frame)
            out += read_responses(sock, 1, timeout_s=2.0)
    return out


def test_pymodbus_hosting_gives_the_same_answers_one_request_at_a_time() -> None:
    """The same device on both servers, the same requests one at a time (pymodbus's cannot pipeline): the same
    responses, refusals included, and the same refusal count."""
    step = 4
    frames = [
        request(1, 1, 4, 0, 22),
        request(2, 1, 3, 0, 6),
        struct.pack(">HHHBBHHB5H", 3, 0, 17, 1, 16, 0, 5, 10, 0x41C8, 0, 0x4248, 0, 1),  # valves + one step
        request(4, 1, 4, 0, 22),
        struct.pack(">HHHBBHH", 5, 0, 6, 1, 6, step, 2),  # another step
        request(6, 1, 4, 20, 5),  # past the input map: ILLEGAL_ADDRESS
        struct.pack(">HHHBBHH", 7, 0, 6, 1, 6, 7, 1),  # unmapped holding register
        struct.pack(">HHHBBHH", 8, 0, 6, 1, 6, 1, 0),  # half a float: refused by the device
        struct.pack(">HHHBBHH", 9, 0, 6, 1, 5, 0, 0xFF00),  # write coil: not supported
        request(10, 2, 4, 0, 2),  # another unit id: GATEWAY_NO_RESPONSE
        struct.pack(">HHHBB", 11, 0, 2, 1, 0x41),  # an unknown function code
        request(12, 1, 3, 0, 0),  # quantity 0
        request(13, 1, 4, 0, 22),
    ]
    answers, refused = [], []
    kinds: tuple[ModbusServerKind, ...] = ("phplc", "pymodbus")
    for kind in kinds:
        emu = _threaded(kind)
        try:
            answers.append(_one_by_one(emu.port, frames))
            refused.append(emu.call(lambda emu=emu: emu.server.device.counters.rejected))  # type: ignore[misc]
        finally:
            emu.stop()
    assert len(answers[0]) == len(frames)
    assert answers[0] == answers[1]
    assert refused[0] == refused[1] == 7


def test_pymodbus_server_answers_a_bad_frame_out_of_order() -> None:
    """Why our server is kept even though pymodbus 3.16.3 answers a burst: hosting the same device, it sends an
    undecodable frame's exception at once, ahead of the answers to the good frames sent before it."""
    emu = _threaded("pymodbus")
    try:
        with socket.create_connection(("127.0.0.1", emu.port), timeout=5) as sock:
            sock.sendall(request(1, 1, 4, 0, 2) + struct.pack(">HHHBB", 2, 0, 2, 1, 0x41) + request(3, 1, 4, 0, 2))
            got = read_responses(sock, 3, timeout_s=2.0)
        assert [g[0] for g in got] == [2, 1, 3]
    finally:
        emu.stop()


def test_a_long_burst_is_answered_in_order_in_bounded_batches(make_emulator: EmulatorFactory) -> None:
    """3000 reads sent at once by one thread while another reads: more than one batch of the server and more
    responses than its write buffer holds, so reading pauses and resumes; every answer arrives, in order."""
    emu = make_emulator(lockstep=True)
    n = 3000
    burst = b"".join(request(k, 1, 4, 0, 22) for k in range(n))
    with socket.create_connection(("127.0.0.1", emu.port), timeout=10) as sock:
        sender = threading.Thread(target=sock.sendall, args=(burst,), daemon=True)
        sender.start()
        got = read_responses(sock, n, timeout_s=20.0)
        sender.join(5.0)
    assert [g[0] for g in got] == list(range(n))
    assert all(g[1] == 4 and g[2][0] == 44 for g in got)
