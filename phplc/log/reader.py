"""Reading phplc's MCAP logs, finished or not (``phplc.log.recovery`` rewrites an unfinished one).

Finished and unfinished files go through one tolerant linear scanner, so both yield the same messages in the
same (file, i.e. write) order. The scanner checks every record's framing against the file size before parsing
it and parses it with mcap's own record classes; a chunk counts only if it decompresses and its CRC matches.
The first record that is incomplete or does not parse ends the data: that is the tail a crash leaves, and it
is never an exception for the caller. (mcap's ``StreamReader`` is not used directly because a short read
inside a record silently yields a truncated field and the tail then fails with assorted exceptions.)
"""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, BinaryIO, Final, cast

import structlog
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk

__all__ = [
    "MAGIC",
    "LoggedMessage",
    "RawChannel",
    "Scanner",
    "is_finished",
    "is_finished_file",
    "iter_messages",
    "iter_raw",
    "open_read",
    "raw_channels",
    "read_attachments",
    "read_metadata",
]

MAGIC: Final = b"\x89MCAP0\r\n"
_FRAME: Final = struct.Struct("<BQ")
_FOOTER_BODY: Final = 8 + 8 + 4
_FOOTER_TOTAL: Final = _FRAME.size + _FOOTER_BODY + len(MAGIC)

_log = structlog.get_logger("phplc.log.reader")


@dataclass(frozen=True, slots=True)
class LoggedMessage:
    """One decoded message; ``sequence`` is the per-topic counter the recorder assigned (gaps = drops)."""

    topic: str
    log_time_ns: int
    data: dict[str, Any]
    sequence: int = 0


def _parse(opcode: int, body: bytes) -> McapRecord:
    stream = ReadDataStream(io.BytesIO(body))
    parser = _PARSERS[opcode]
    return parser(stream, len(body))


_PARSERS: Final[dict[int, Callable[[ReadDataStream, int], McapRecord]]] = {
    Opcode.HEADER: lambda s, n: cast(McapRecord, Header.read(s)),
    Opcode.SCHEMA: lambda s, n: cast(McapRecord, Schema.read(s)),
    Opcode.CHANNEL: lambda s, n: cast(McapRecord, Channel.read(s)),
    Opcode.MESSAGE: lambda s, n: cast(McapRecord, Message.read(s, n)),
    Opcode.CHUNK: lambda s, n: cast(McapRecord, Chunk.read(s)),
    Opcode.ATTACHMENT: lambda s, n: cast(McapRecord, Attachment.read(s)),
    Opcode.METADATA: lambda s, n: cast(McapRecord, Metadata.read(s)),
}


class Scanner:
    """Yield the complete data-section records of an MCAP file, stopping quietly at the first bad one.

    ``wanted`` are the top-level opcodes to parse (others are skipped by seeking); with ``chunks`` the records
    inside each chunk (schemas, channels, messages) are yielded too. After iteration ``valid_end`` is the
    offset just past the last complete record and ``data_end`` tells whether the DataEnd record was reached.
    """

    def __init__(self, f: BinaryIO, *, wanted: frozenset[int], chunks: bool) -> None:
        self._f = f
        self._wanted = wanted | ({Opcode.CHUNK} if chunks else set())
        self.size = os.fstat(f.fileno()).st_size
        self.valid_end = 0
        self.data_end = False
        self.header: Header | None = None

    def __iter__(self) -> Iterator[McapRecord]:
        f = self._f
        f.seek(0)
        if f.read(len(MAGIC)) != MAGIC:
            return
        pos = self.valid_end = len(MAGIC)
        while self.size - pos >= _FRAME.size:
            head = f.read(_FRAME.size)
            if len(head) < _FRAME.size:
                return
            opcode, length = _FRAME.unpack(head)
            end = pos + _FRAME.size + length
            if opcode == 0 or end > self.size:  # zero fill or a record cut by the crash
                return
            records: list[McapRecord] = []
            if opcode in self._wanted or opcode == Opcode.HEADER:
                body = f.read(length)
                if len(body) != length:
                    return
                try:
                    record = _parse(opcode, body)
                    records = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else [record]
                except Exception:  # corrupt record: treat as the end of the readable data
                    return
                if isinstance(record, Header):
                    self.header = record
                    if opcode not in self._wanted:
                        records = []
            else:
                f.seek(end)
            pos = self.valid_end = end
            if opcode == Opcode.DATA_END or opcode == Opcode.FOOTER:
                self.data_end = True
                return
            yield from records


def open_read(path: str | os.PathLike[str]) -> BinaryIO:
    return open(path, "rb")


def iter_messages(path: str | os.PathLike[str], topics: Iterable[str] | str | None = None) -> Iterator[LoggedMessage]:
    """Decode the JSON messages of a finished or unfinished file in file order, optionally only ``topics``.

    An unfinished file yields every message up to its last complete chunk, then stops without an exception.
    Channels whose message encoding is not JSON are skipped.
    """
    wanted_topics = None if topics is None else frozenset([topics] if isinstance(topics, str) else topics)
    with open_read(path) as f:
        channels: dict[int, str | None] = {}
        scanner = Scanner(f, wanted=frozenset({Opcode.CHANNEL, Opcode.MESSAGE}), chunks=True)
        for record in scanner:
            if isinstance(record, Channel):
                use = record.message_encoding == "json" and (wanted_topics is None or record.topic in wanted_topics)
                channels[record.id] = record.topic if use else None
            elif isinstance(record, Message):
                topic = channels.get(record.channel_id)
                if topic is not None:
                    yield LoggedMessage(topic, record.log_time, json.loads(record.data), record.sequence)


@dataclass(frozen=True, slots=True)
class RawChannel:
    """A channel as the file declares it: topic, schema name and the schema's bytes (JSON Schema for phplc's)."""

    topic: str
    schema_name: str
    schema: bytes


def _raw_records(f: BinaryIO) -> Iterator[RawChannel | tuple[RawChannel, int, bytes]]:
    """Each JSON channel as it is declared, and each of its messages as (channel, log time ns, payload bytes)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, RawChannel | None] = {}
    for record in Scanner(f, wanted=frozenset({Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE}), chunks=True):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            schema = schemas.get(record.schema_id)
            if schema is not None and record.message_encoding == "json":
                channels[record.id] = raw = RawChannel(record.topic, schema.name, bytes(schema.data))
                yield raw
            else:
                channels[record.id] = None
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is not None:
                yield channel, record.log_time, bytes(record.data)


def iter_raw(path: str | os.PathLike[str]) -> Iterator[tuple[RawChannel, int, bytes]]:
    """(channel, log time ns, payload bytes) of every JSON message in file order, undecoded: ``replay --live``
    publishes them as they are. Finished or unfinished files alike, as :func:`iter_messages`."""
    with open_read(path) as f:
        for item in _raw_records(f):
            if isinstance(item, tuple):
                yield item


def raw_channels(path: str | os.PathLike[str]) -> list[RawChannel]:
    """The JSON channels a file declares before its first message (the recorder declares all of them there)."""
    found: list[RawChannel] = []
    with open_read(path) as f:
        for item in _raw_records(f):
            if isinstance(item, tuple):
                break
            found.append(item)
    return found


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """Metadata records by name, for finished and unfinished files (whatever reached the disk)."""
    with open_read(path) as f:
        return {
            r.name: dict(r.metadata)
            for r in Scanner(f, wanted=frozenset({Opcode.METADATA}), chunks=False)
            if isinstance(r, Metadata)
        }


def read_attachments(path: str | os.PathLike[str]) -> dict[str, bytes]:
    """Attachment contents by name, for finished and unfinished files (whatever reached the disk)."""
    with open_read(path) as f:
        return {
            r.name: bytes(r.data)
            for r in Scanner(f, wanted=frozenset({Opcode.ATTACHMENT}), chunks=False)
            if isinstance(r, Attachment)
        }


def is_finished_file(f: BinaryIO) -> bool:
    size = os.fstat(f.fileno()).st_size
    if size < len(MAGIC) + _FOOTER_TOTAL:
        return False
    f.seek(0)
    if f.read(len(MAGIC)) != MAGIC:
        return False
    footer_at = size - _FOOTER_TOTAL
    f.seek(footer_at)
    tail = f.read(_FOOTER_TOTAL)
    if tail[-len(MAGIC) :] != MAGIC:
        return False
    opcode, length = _FRAME.unpack_from(tail)
    if opcode != Opcode.FOOTER or length != _FOOTER_BODY:
        return False
    summary_start, _summary_offset_start, crc = struct.unpack_from("<QQI", tail, _FRAME.size)
    if summary_start > footer_at or (summary_start and summary_start < len(MAGIC)):
        return False
    if crc == 0:
        return True
    start = summary_start or footer_at
    f.seek(start)
    summary = f.read(footer_at - start)
    return bool(zlib.crc32(tail[: _FRAME.size + 16], zlib.crc32(summary)) == crc)


def is_finished(path: str | os.PathLike[str]) -> bool:
    """True if the file ends in a valid footer and magic (summary CRC checked), i.e. it was closed cleanly."""
    with open_read(path) as f:
        return is_finished_file(f)
