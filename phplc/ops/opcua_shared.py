"""The memory the controller and its OPC UA server's process share: the server's counters and the record slot.

One file mapping, unlinked at once (so nothing is left behind however either process ends), handed to the server's
process as an inherited descriptor: doubles for the counters and the slot's header, then the slot's two buffers.
"""

from __future__ import annotations

import mmap
import os
import tempfile
import zlib

from .operator import TIMING_WINDOW

# Counter slots; after them, a ring of TIMING_WINDOW update durations (s) indexed by UPDATE_N.
UPDATES, SERVED, WRITES, REFUSED, LOGINS_REFUSED, CERTS_REFUSED, RECEIVED, TRANSITIONS_ACK, UPDATE_N = range(9)
COUNTERS = 9
SLOTS = COUNTERS + TIMING_WINDOW
#: The largest pickled record the slot holds (a record is ~0.7 kB; a larger one is refused, counted by the writer).
SLOT_BYTES = 1 << 16
_CUR, _SEQ, _LEN, _CRC = 0, 1, 2, 4  # the slot's header: current buffer, last seq, length and CRC per buffer
_HEADER = 6
SIZE = (SLOTS + _HEADER) * 8 + 2 * SLOT_BYTES


class RecordSlot:
    """The latest record, written by the scan and read by the server without a lock or a system call.

    Two buffers: the writer fills the one not current, then flips ``_CUR``; the reader copies the current one and
    checks its CRC-32, so a read the writer lapped (two publishes during one copy of a few µs) or saw out of order
    (a weakly ordered CPU) is skipped until the next look, never used."""

    def __init__(self, hdr: memoryview[float], data: memoryview[int]) -> None:
        self.hdr = hdr  # doubles
        self.data = data  # bytes

    def write(self, seq: int, payload: bytes) -> bool:
        n = len(payload)
        if n > SLOT_BYTES:
            return False
        hdr = self.hdr
        buf = 1 - int(hdr[_CUR])
        start = buf * SLOT_BYTES
        self.data[start : start + n] = payload
        hdr[_LEN + buf] = n
        hdr[_CRC + buf] = zlib.crc32(payload)
        hdr[_CUR] = buf
        hdr[_SEQ] = seq
        return True

    def read(self, seen: int) -> bytes | None:
        """The latest record's bytes if it is newer than ``seen`` (a seq) and whole, else None."""
        hdr = self.hdr
        if int(hdr[_SEQ]) == seen:
            return None
        buf = int(hdr[_CUR])
        n = int(hdr[_LEN + buf])
        start = buf * SLOT_BYTES
        payload = bytes(self.data[start : start + n])
        return payload if n and zlib.crc32(payload) == int(hdr[_CRC + buf]) else None


class Shared:
    """The mapping over descriptor ``fd``: ``counters`` (doubles, ``SLOTS``) and ``slot``. The mapping lives as
    long as this object; the descriptor may be closed once the server's process has inherited it."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self._mm = mmap.mmap(fd, SIZE)
        view = memoryview(self._mm)
        self.counters = view[: SLOTS * 8].cast("d")
        hdr = view[SLOTS * 8 : (SLOTS + _HEADER) * 8].cast("d")
        self.slot = RecordSlot(hdr, view[(SLOTS + _HEADER) * 8 :])

    @classmethod
    def create(cls) -> Shared:
        """A new zeroed mapping in /dev/shm (memory), else the temporary directory; its file already unlinked."""
        shm = "/dev/shm"
        where = shm if os.path.isdir(shm) and os.access(shm, os.W_OK) else None
        fd, name = tempfile.mkstemp(prefix="phplc-opcua-", dir=where)
        os.unlink(name)
        os.ftruncate(fd, SIZE)
        return cls(fd)
