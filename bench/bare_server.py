"""The least a Modbus TCP server can cost: canned answers, no device, no decoding beyond the MBAP header.

The reference for ``bench_emulator``: the same client's round trips against this server are "the bare client
round trip", so each real server's figure can be given as a ratio to what the client and loopback TCP cost alone.
Run as its own process (as the emulator is): prints its port on stdout, serves until stdin closes.
"""

from __future__ import annotations

import asyncio
import struct
import sys

_READ = struct.Struct(">HHHBBHH")  # MBAP + FC 3/4: address, count


class _Canned(asyncio.Protocol):
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.buf = b""

    def data_received(self, data: bytes) -> None:
        buf = self.buf + data
        while len(buf) >= 8:
            (length,) = struct.unpack_from(">H", buf, 4)
            end = 6 + length
            if len(buf) < end:
                break
            frame, buf = buf[:end], buf[end:]
            fc = frame[7]
            if fc in (3, 4):
                count = _READ.unpack_from(frame)[6]
                answer = frame[7:8] + bytes([2 * count]) + bytes(2 * count)
            else:  # FC 6 / 16: the echo of address and count (or value)
                answer = frame[7:12]
            self.transport.write(frame[:4] + struct.pack(">HB", 1 + len(answer), frame[6]) + answer)
        self.buf = buf


async def _main() -> None:
    loop = asyncio.get_running_loop()
    server = await loop.create_server(_Canned, "127.0.0.1", 0)
    print(server.sockets[0].getsockname()[1], flush=True)
    await loop.run_in_executor(None, sys.stdin.read)  # until the parent closes our stdin
    server.close()


if __name__ == "__main__":
    asyncio.run(_main())
