"""Reading phplc's MCAP logs, finished or not, and recovering files left unfinished by a crash.

Finished and unfinished files go through one tolerant linear scanner, so both yield the same messages in the
same (file, i.e. write) order. The scanner checks every record's framing against the file size before parsing
it and parses it with mcap's own record classes; a chunk counts only if it decompresses and its CRC matches.
The first record that is incomplete or does not parse ends the data: that is the tail a crash leaves, and it
is never an exception for the caller. (mcap's ``StreamReader`` is not used directly because a short read
inside a record silently yields a truncated field and the tail then fails with assorted exceptions.)
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, BinaryIO, Final, cast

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
from mcap.writer import CompressionType, Writer

__all__ = [
    "LoggedMessage",
    "RecoveryResult",
    "is_finished",
    "iter_messages",
    "read_attachments",
    "read_metadata",
    "recover",
    "recover_directory",
]

MAGIC: Final = b"\x89MCAP0\r\n"
_FRAME: Final = struct.Struct("<BQ")
_FOOTER_BODY: Final = 8 + 8 + 4
_FOOTER_TOTAL: Final = _FRAME.size + _FOOTER_BODY + len(MAGIC)

_log = structlog.get_logger("phplc.logread")


@dataclass(frozen=True, slots=True)
class LoggedMessage:
    """One decoded message; ``sequence`` is the per-topic counter the recorder assigned (gaps = drops)."""

    topic: str
    log_time_ns: int
    data: dict[str, Any]
    sequence: int = 0


@dataclass(frozen=True, slots=True)
class RecoveryResult:
    """Outcome of :func:`recover`: the finished file, how many messages it holds, and the bytes of the
    original that could not be carried over (an incomplete trailing record or a partial summary section)."""

    path_out: Path
    messages: int
    truncated_bytes: int
    path_broken: Path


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


class _Scanner:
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


def _open_read(path: str | os.PathLike[str]) -> BinaryIO:
    return open(path, "rb")


def iter_messages(path: str | os.PathLike[str], topics: Iterable[str] | str | None = None) -> Iterator[LoggedMessage]:
    """Decode the JSON messages of a finished or unfinished file in file order, optionally only ``topics``.

    An unfinished file yields every message up to its last complete chunk, then stops without an exception.
    Channels whose message encoding is not JSON are skipped.
    """
    wanted_topics = None if topics is None else frozenset([topics] if isinstance(topics, str) else topics)
    with _open_read(path) as f:
        channels: dict[int, str | None] = {}
        scanner = _Scanner(f, wanted=frozenset({Opcode.CHANNEL, Opcode.MESSAGE}), chunks=True)
        for record in scanner:
            if isinstance(record, Channel):
                use = record.message_encoding == "json" and (wanted_topics is None or record.topic in wanted_topics)
                channels[record.id] = record.topic if use else None
            elif isinstance(record, Message):
                topic = channels.get(record.channel_id)
                if topic is not None:
                    yield LoggedMessage(topic, record.log_time, json.loads(record.data), record.sequence)


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """Metadata records by name, for finished and unfinished files (whatever reached the disk)."""
    with _open_read(path) as f:
        return {
            r.name: dict(r.metadata)
            for r in _Scanner(f, wanted=frozenset({Opcode.METADATA}), chunks=False)
            if isinstance(r, Metadata)
        }


def read_attachments(path: str | os.PathLike[str]) -> dict[str, bytes]:
    """Attachment contents by name, for finished and unfinished files (whatever reached the disk)."""
    with _open_read(path) as f:
        return {
            r.name: bytes(r.data)
            for r in _Scanner(f, wanted=frozenset({Opcode.ATTACHMENT}), chunks=False)
            if isinstance(r, Attachment)
        }


def _is_finished(f: BinaryIO) -> bool:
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
    with _open_read(path) as f:
        return _is_finished(f)


def _lock_or_raise(f: IO[bytes], path: Path) -> None:
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise BlockingIOError(f"{path} is locked by a live recorder") from None


def _free_name(path: Path, suffix: str) -> Path:
    candidate = path.with_name(path.name + suffix)
    n = 1
    while candidate.exists():
        candidate = path.with_name(f"{path.name}{suffix}.{n}")
        n += 1
    return candidate


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _copy_records(src: BinaryIO, out: IO[bytes]) -> tuple[int, int]:
    """Rewrite the complete data records of ``src`` with a fresh mcap Writer; return (messages, valid_end)."""
    scanner = _Scanner(
        src,
        wanted=frozenset(
            {Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.ATTACHMENT, Opcode.MESSAGE}
        ),
        chunks=True,
    )
    writer = Writer(out, compression=CompressionType.ZSTD)
    started = False
    schema_ids: dict[int, int] = {0: 0}
    channel_ids: dict[int, int] = {}
    messages = 0

    def ensure_started(header: Header | None) -> None:
        nonlocal started
        if not started:
            writer.start(
                profile=header.profile if header else "",
                library=header.library if header else "phplc.logread.recover",
            )
            started = True

    for record in scanner:
        if isinstance(record, Header):
            ensure_started(record)
            continue
        ensure_started(scanner.header)
        if isinstance(record, Schema):
            if record.id not in schema_ids:
                schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            if record.id not in channel_ids and record.schema_id in schema_ids:
                channel_ids[record.id] = writer.register_channel(
                    record.topic, record.message_encoding, schema_ids[record.schema_id], dict(record.metadata)
                )
        elif isinstance(record, Message):
            channel = channel_ids.get(record.channel_id)
            if channel is not None:
                writer.add_message(channel, record.log_time, record.data, record.publish_time, record.sequence)
                messages += 1
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
    ensure_started(scanner.header)
    writer.finish()  # type: ignore[no-untyped-call]
    return messages, scanner.valid_end


def recover(path: str | os.PathLike[str]) -> RecoveryResult:
    """Rewrite an unfinished file's complete records into a finished, indexed MCAP at the same path.

    The original is kept as ``<name>.broken`` (never deleted). The new file is written to
    ``<name>.recovering``, fsynced, and only then put in place; the original is hard-linked to ``.broken``
    first where the file system allows, so at every instant the data is at ``path``. Raises ``ValueError``
    for a finished file and ``BlockingIOError`` for a file a live recorder holds.
    """
    path = Path(path)
    with _open_read(path) as src:
        _lock_or_raise(src, path)
        if _is_finished(src):
            raise ValueError(f"{path} is already finished")
        size = os.fstat(src.fileno()).st_size
        tmp = path.with_name(path.name + ".recovering")
        with open(tmp, "wb") as out:
            messages, valid_end = _copy_records(src, out)
            out.flush()
            os.fsync(out.fileno())
        broken = _free_name(path, ".broken")
        try:
            os.link(path, broken)
        except OSError:  # no hard links (e.g. FAT): a short window where only .broken and .recovering exist
            os.rename(path, broken)
        os.replace(tmp, path)
    _fsync_directory(path.parent)
    return RecoveryResult(path_out=path, messages=messages, truncated_bytes=size - valid_end, path_broken=broken)


def recover_directory(directory: str | os.PathLike[str], prefix: str = "phplc") -> list[RecoveryResult]:
    """Recover every unfinished ``{prefix}-*.mcap`` in ``directory``; the engine calls this at start.

    Files held by a live recorder are skipped, as is any file whose recovery fails (logged; the original is
    left untouched). A ``.recovering`` file whose original vanished (a crash mid-recovery on a file system
    without hard links) is put in place first.
    """
    directory = Path(directory)
    for tmp in sorted(directory.glob(f"{prefix}-*.mcap.recovering")):
        target = tmp.with_name(tmp.name.removesuffix(".recovering"))
        if not target.exists():
            with contextlib.suppress(OSError):
                with _open_read(tmp) as f:
                    complete = _is_finished(f)
                if complete:
                    os.replace(tmp, target)
    results: list[RecoveryResult] = []
    for path in sorted(directory.glob(f"{prefix}-*.mcap")):
        try:
            if is_finished(path):
                continue
            results.append(recover(path))
        except BlockingIOError:
            continue
        except Exception as exc:  # one bad file must not keep the controller from starting
            _log.warning("could not recover log file", path=str(path), error=f"{type(exc).__name__}: {exc}")
    return results
