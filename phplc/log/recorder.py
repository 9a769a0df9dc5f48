"""MCAP recorder: every scan's data to disk, off the scan's hot path.

The scan calls :meth:`Recorder.write`, which only appends the message object to a bounded queue (~1 µs
warm, ~6 µs median at 1 kHz pacing on the 2-core dev VM); a writer thread serialises it to JSON, writes it
with ``mcap`` and rotates files. Messages use ``message_encoding="json"`` with a ``jsonschema`` schema per
channel, so Foxglove opens and plots the files.

JSON has no NaN or infinity, and Foxglove's schemas allow one type per field: a missing value (``None`` or a
non-finite float) in an object is left out of the message, in an array it is written as ``null`` (the scan engine
records quality separately). Finite floats are written with ``repr`` and round-trip bit-exactly, which replay
depends on.

Crash bound (kill -9, not power loss): the writer finalises the chunk in progress and hands it to the OS
within ``flush_interval_s`` of the oldest message in it, so after kill -9 every message enqueued more than
about ``flush_interval_s + 10 ms`` (two 5 ms writer polls) plus the time to serialise a backlog and write
one chunk ago is in the file; :func:`phplc.log.recovery.recover` turns the unfinished file into a finished one.
With ``fsync=True`` the same bound holds for power loss, at the cost of an ``fsync`` per flush (writer
thread).

I/O failure (unwritable directory, ENOSPC, EFBIG, EROFS) never raises into the scan: the recorder records the
error (:attr:`Recorder.failed`, :meth:`Recorder.poll_failure`), counts every later message as dropped, and
leaves what is already on disk readable by :mod:`phplc.log.reader`.

Over 500 lines on purpose: one job, the writer thread and everything it must survive (rotation, full disk,
encode errors, crash bounds); the parts share one queue and one file state and are not useful apart.
"""

from __future__ import annotations

import collections
import contextlib
import fcntl
import itertools
import json
import math
import mimetypes
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import IO, Any, BinaryIO, Final, Literal, cast

import structlog
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from ..version import package_version

__all__ = [
    "MESSAGE_ENCODING",
    "SCHEMA_ENCODING",
    "Channel",
    "Compression",
    "Recorder",
    "RecorderSettings",
    "encode_json",
]

SCHEMA_ENCODING: Final = "jsonschema"
MESSAGE_ENCODING: Final = "json"
Compression = Literal["zstd", "lz4", "none"]

_COMPRESSION: Final[Mapping[str, CompressionType]] = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_MEDIA_TYPES: Final[Mapping[str, str]] = {
    ".toml": "application/toml",
    ".json": "application/json",
    ".yaml": "application/yaml",
    ".yml": "application/yaml",
}
_POLL_S: Final = 0.005  # writer thread's idle poll: bounds the latency from enqueue to the chunk builder
_U32: Final = 0xFFFFFFFF
_U64_END: Final = 1 << 64

_log = structlog.get_logger("phplc.record")


def _library() -> str:
    return f"phplc/{package_version()}; {LIBRARY_IDENTIFIER}"


@dataclass(frozen=True)
class Channel:
    """One MCAP topic with its JSON Schema (draft 2020-12), e.g. ``/scan`` or ``/events``."""

    topic: str
    schema_name: str
    schema: Mapping[str, Any]


@dataclass(frozen=True)
class RecorderSettings:
    """Where and how to record.

    ``chunk_size`` is the uncompressed size at which a chunk is cut; chunks are also cut every
    ``flush_interval_s``, so at slow scan rates the flush sets the chunk size. Measured on a ~40-field scan
    dict (~1160 B of JSON) at 1 kHz with zstd (``bench/bench_record.py --chunks``): 64 KiB gives ~351 B/scan,
    256 KiB ~361, 1 MiB ~367 (zstd's level-3 parameters for inputs <= 128 KiB match better), and small chunks
    keep memory and Foxglove's seek cost low. ``fsync`` extends the crash bound from process death to power
    loss.
    """

    directory: Path
    prefix: str = "phplc"
    flush_interval_s: float = 1.0
    rotate_bytes: int = 256 * 2**20
    rotate_seconds: float = 3600.0
    queue_size: int = 65536
    compression: Compression = "zstd"
    chunk_size: int = 64 * 2**10
    fsync: bool = False

    def __post_init__(self) -> None:
        if not self.prefix or "/" in self.prefix or os.sep in self.prefix:
            raise ValueError(f"prefix must be a non-empty file name part, got {self.prefix!r}")
        if not (self.flush_interval_s > 0 and math.isfinite(self.flush_interval_s)):
            raise ValueError(f"flush_interval_s must be positive and finite, got {self.flush_interval_s}")
        if not self.rotate_seconds > 0:
            raise ValueError(f"rotate_seconds must be positive, got {self.rotate_seconds}")
        if self.rotate_bytes <= 0 or self.queue_size <= 0 or self.chunk_size <= 0:
            raise ValueError("rotate_bytes, queue_size and chunk_size must be positive")
        if self.compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {self.compression!r}")


def _default(obj: object) -> Any:
    """Let the JSON encoder take numpy scalars/arrays (via ``tolist``) and non-dict mappings."""
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    if isinstance(obj, Mapping):
        return dict(obj)
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serializable")


def _general(obj: Any) -> Any:
    """``_finite`` for anything but the plain types: float subclasses, other mappings and sequences, numpy."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return _finite(dict(obj))
    if isinstance(obj, list | tuple):
        return _finite(list(obj))
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return _finite(tolist())
    return obj


def _finite(obj: Any) -> Any:
    """Copy of ``obj`` without missing values (left out of objects, null in arrays), for the encoder.

    Dispatches on the exact type of the plain JSON types first, and tests a float as ``v - v == 0.0`` (false for
    NaN and ±inf only): every message takes this path, and this is the writer thread's largest cost after the
    encoder itself.
    """
    kind = type(obj)
    if kind is dict:
        out = {}
        for key, value in obj.items():
            vk = type(value)
            if vk is float:
                if value - value == 0.0:
                    out[key] = value
            elif vk is int or vk is str or vk is bool:
                out[key] = value
            elif value is None:
                continue
            elif vk is dict:
                out[key] = _finite(value)
            elif vk is list:
                out[key] = _finite_list(value)
            elif (clean := _general(value)) is not None:
                out[key] = clean
        return out
    if kind is list:
        return _finite_list(obj)
    if kind is float:
        return obj if obj - obj == 0.0 else None
    if obj is None or kind is int or kind is str or kind is bool:
        return obj
    return _general(obj)


def _finite_list(items: list[Any]) -> list[Any]:
    """``_finite`` of a list: itself if it holds only ints (raw registers), else a copy, null for a missing value."""
    for v in items:
        if type(v) is not int:
            break
    else:
        return items
    out: list[Any] = []
    for v in items:
        vk = type(v)
        if vk is float:
            out.append(v if v - v == 0.0 else None)
        elif vk is int or vk is str or vk is bool or v is None:
            out.append(v)
        else:
            out.append(_finite(v))
    return out


_ENCODER: Final = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=_default)


def encode_json(message: Mapping[str, Any]) -> bytes:
    """Serialise one message as the recorder does: compact JSON, ``repr`` floats, missing values left out.

    A member whose value is ``None`` or a non-finite float is omitted (Foxglove's JSON-schema parser takes one
    type per field, so a field is either a number or absent); in an array such a value is ``null``. The message
    is copied without its missing values (``_finite``) and encoded once: trying the C encoder first, as this did,
    only paid off for a message without missing values, and every /scan record holds some (it failed on them,
    or found "null", and encoded twice: 133 µs a record against 58, measured on the 2-core machine, loaded). The
    copy changes nothing in a clean message, so the bytes are the same either way.
    """
    return _ENCODER.encode(_finite(message)).encode("ascii")


def _media_type(name: str) -> str:
    suffix = Path(name).suffix.lower()
    if suffix in _MEDIA_TYPES:
        return _MEDIA_TYPES[suffix]
    guessed, _ = mimetypes.guess_type(name)
    return guessed or "application/octet-stream"


class _CountingFile:
    """File wrapper whose ``tell`` is a byte counter: the size check for rotation costs no syscall."""

    def __init__(self, raw: BinaryIO) -> None:
        self.raw = raw
        self.count = 0

    def write(self, data: bytes) -> int:
        self.raw.write(data)
        self.count += len(data)
        return len(data)

    def tell(self) -> int:
        return self.count

    def flush(self) -> None:
        self.raw.flush()


@dataclass
class _OpenFile:
    path: Path
    raw: BinaryIO
    counter: _CountingFile
    writer: Writer
    channel_ids: list[int]
    first_log_time: int | None = None
    messages: int = 0
    unflushed: int = 0  # messages in the writer's buffers, lost (and then counted as dropped) on a failure


_QueueItem = tuple[int, int, int, Mapping[str, Any]]


@dataclass
class _Counters:
    dropped: int = 0
    written: int = 0
    encode_errors: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


class Recorder:
    """Record scan messages to rotating, self-describing MCAP files from a writer thread.

    ``write`` may be called from any thread; per-topic sequence numbers (the MCAP ``sequence`` field,
    modulo 2**32) are assigned at ``write`` time, also to messages that are then dropped, so every drop shows
    as a gap in the file as well as in :attr:`dropped`. The message object is owned by the recorder once
    passed: the caller must not mutate it afterwards (it is serialised later, on the writer thread).

    Every file carries the schemas, channels, ``metadata`` (name -> {key: value}) and ``attachments``
    (name -> bytes), so each file describes itself after rotation.
    """

    def __init__(
        self,
        settings: RecorderSettings,
        channels: Sequence[Channel],
        *,
        metadata: Mapping[str, Mapping[str, str]],
        attachments: Mapping[str, bytes] = MappingProxyType({}),
    ) -> None:
        if not channels:
            raise ValueError("at least one channel is required")
        topics = [c.topic for c in channels]
        if len(set(topics)) != len(topics):
            raise ValueError(f"duplicate topics in {topics}")
        for name, values in metadata.items():
            if not isinstance(name, str) or not all(
                isinstance(k, str) and isinstance(v, str) for k, v in values.items()
            ):
                raise TypeError(f"metadata {name!r} must map str to str")
        for name, data in attachments.items():
            if not isinstance(data, bytes | bytearray | memoryview):
                raise TypeError(f"attachment {name!r} must be bytes")
        self._settings = settings
        self._channels = tuple(channels)
        self._schemas = tuple(json.dumps(c.schema, separators=(",", ":")).encode() for c in channels)
        self._metadata = {name: dict(values) for name, values in metadata.items()}
        self._attachments = {name: bytes(data) for name, data in attachments.items()}
        self._topic_index = {topic: i for i, topic in enumerate(topics)}
        self._sequences = [itertools.count() for _ in channels]
        self._queue: collections.deque[_QueueItem] = collections.deque()
        self._queue_size = settings.queue_size
        self._counters = _Counters()
        self._accepting = True
        self._failure: str | None = None
        self._failure_reported = False
        self._first_encode_error: str | None = None
        self._stop = threading.Event()
        self._abandon = False
        self._thread: threading.Thread | None = None
        self._started = False
        self._closed = False
        self._current: _OpenFile | None = None
        self._files: list[Path] = []
        self._file_seq = 0
        self._rotate_ns = math.ceil(settings.rotate_seconds * 1e9) if math.isfinite(settings.rotate_seconds) else 0
        #: Called on the writer thread with (topic, log time, bytes) of every message handed to the file: the live
        #: view publishes the file's own bytes (phplc.ops.live); it must not block, and its errors are ignored.
        self.on_encoded: Callable[[str, int, bytes], object] | None = None

    # --- hot path
    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any]) -> bool:
        """Enqueue one message (also before :meth:`start`); never blocks, never raises on I/O trouble.

        Returns False (and counts a drop) when the queue is full, the recorder has failed or is closed.
        An unknown topic is a programming error and raises ``ValueError``.
        """
        index = self._topic_index.get(topic)
        if index is None:
            raise ValueError(f"unknown topic {topic!r}; channels are {list(self._topic_index)}")
        sequence = next(self._sequences[index])
        if self._failure is None and self._accepting and len(self._queue) < self._queue_size:
            self._queue.append((index, sequence, log_time_ns, message))
            return True
        self._count_drops(1)
        return False

    # --- status
    @property
    def dropped(self) -> int:
        """Messages passed to :meth:`write` that never reach a file (queue full, failure, bad message)."""
        return self._counters.dropped

    @property
    def written(self) -> int:
        """Messages handed to the MCAP writer (on disk a flush interval later; moved to dropped if lost)."""
        return self._counters.written

    @property
    def encode_errors(self) -> int:
        """Messages dropped because they could not be serialised (also counted in :attr:`dropped`)."""
        return self._counters.encode_errors

    @property
    def queued(self) -> int:
        """Messages waiting for the writer thread right now (for the engine's statistics)."""
        return len(self._queue)

    @property
    def failed(self) -> str | None:
        """The error text once writing has failed, else None."""
        return self._failure

    @property
    def current_path(self) -> Path | None:
        """The file being written, or None before start, after close or after a failure."""
        current = self._current
        return current.path if current is not None else None

    @property
    def files(self) -> list[Path]:
        """Every file this recorder created, oldest first."""
        return list(self._files)

    def poll_failure(self) -> str | None:
        """Return a failure the first time it is polled and None afterwards, so the engine alarms once."""
        failure = self._failure
        if failure is None or self._failure_reported:
            return None
        self._failure_reported = True
        return failure

    # --- lifecycle
    def start(self) -> None:
        """Open the first file (synchronously, so a failure shows on return) and start the writer thread."""
        if self._started or self._closed:
            raise RuntimeError("Recorder.start() may be called once, before close()")
        self._started = True
        try:
            self._open_file()
        except Exception as exc:  # any failure to open is a recording failure, never the scan's problem
            self._fail(exc, "opening a log file")
            self._close_current_quietly()
            return
        self._thread = threading.Thread(target=self._run, name="phplc-recorder", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 10.0) -> None:
        """Drain the queue, finish the file (summary and footer) and join the writer thread; never raises.

        If the queue cannot be drained within ``timeout_s`` the rest is dropped (counted) and the file is
        finished anyway; if even that hangs (e.g. a dead NFS server) the thread is left behind as a daemon.
        """
        if self._closed:
            return
        self._closed = True
        self._accepting = False
        thread = self._thread
        if thread is not None:
            self._stop.set()
            thread.join(max(timeout_s, 0.0))
            if thread.is_alive():
                self._abandon = True
                thread.join(max(1.0, 0.1 * timeout_s))
            if thread.is_alive():
                self._fail(TimeoutError(f"writer thread did not finish within {timeout_s} s"), "closing")
                return
        self._drop_queue()

    def __enter__(self) -> Recorder:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- writer thread
    def _run(self) -> None:
        interval = self._settings.flush_interval_s
        poll = min(_POLL_S, interval / 10)
        queue = self._queue
        pending_since: float | None = None  # monotonic time the oldest unflushed message was written
        try:
            while self._failure is None:
                while queue and not self._abandon:
                    if self._write_item(queue.popleft()) and pending_since is None:
                        pending_since = time.monotonic()
                    if pending_since is not None and time.monotonic() - pending_since >= interval:
                        self._flush()
                        pending_since = None
                if pending_since is not None and time.monotonic() - pending_since >= interval:
                    self._flush()
                    pending_since = None
                if self._stop.is_set() and (not queue or self._abandon):
                    break
                if not queue:
                    self._stop.wait(poll)
            if self._failure is None:
                self._finish_current()
        except Exception as exc:
            self._fail(exc, "writing")
        finally:
            if self._failure is not None:
                self._close_current_quietly()
                self._drop_queue()

    def _write_item(self, item: _QueueItem) -> bool:
        """Serialise and add one message; False if it was dropped as unencodable. I/O errors propagate."""
        index, sequence, log_time, message = item
        try:
            data = encode_json(message)
            log_time = int(log_time)
            if not 0 <= log_time < _U64_END:
                raise ValueError(f"log_time_ns {log_time} is outside 0..2**64-1")
        except (TypeError, ValueError, OverflowError, RecursionError) as exc:
            with self._counters.lock:
                self._counters.encode_errors += 1
                self._counters.dropped += 1
            if self._first_encode_error is None:
                self._first_encode_error = f"{type(exc).__name__}: {exc}"
                _log.error(
                    "recorder dropped an unencodable message",
                    topic=self._channels[index].topic,
                    error=self._first_encode_error,
                )
            return False
        current = self._current
        assert current is not None  # the thread only runs with a file open
        if current.messages and (
            current.counter.count >= self._settings.rotate_bytes
            or (
                self._rotate_ns
                and current.first_log_time is not None
                and log_time - current.first_log_time >= self._rotate_ns
            )
        ):
            try:
                self._finish_current()
                self._open_file()
            except BaseException:
                self._count_drops(1)
                raise
            current = self._current
            assert current is not None
        # Counted before add_message, which may finalise a chunk and fail (_close_current_quietly then
        # moves it to dropped).
        current.unflushed += 1
        self._counters.written += 1
        current.writer.add_message(
            channel_id=current.channel_ids[index],
            log_time=log_time,
            data=data,
            publish_time=log_time,
            sequence=sequence & _U32,
        )
        if current.first_log_time is None:
            current.first_log_time = log_time
        current.messages += 1
        if self.on_encoded is not None:
            with contextlib.suppress(Exception):  # the live view never breaks the recording
                self.on_encoded(self._channels[index].topic, log_time, data)
        return True

    # --- files
    def _open_file(self) -> None:
        settings = self._settings
        directory = Path(settings.directory)
        directory.mkdir(parents=True, exist_ok=True)
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        raw: BinaryIO | None = None
        path = directory
        for _ in range(10000):
            path = directory / f"{settings.prefix}-{stamp}-{self._file_seq:04d}.mcap"
            self._file_seq += 1
            try:
                raw = open(path, "xb")  # noqa: SIM115 - closed by _finish_current / _close_current_quietly
            except FileExistsError:
                continue
            break
        if raw is None:
            raise FileExistsError(f"no free file name for {settings.prefix}-{stamp}-NNNN.mcap in {directory}")
        self._files.append(path)
        try:
            # Marks the file as live: logread.recover_directory skips files another process holds locked.
            fcntl.flock(raw.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            counter = _CountingFile(raw)
            writer = Writer(
                cast(IO[Any], counter),
                chunk_size=settings.chunk_size,
                compression=_COMPRESSION[settings.compression],
                index_types=IndexType.ALL,
            )
            writer.start(profile="", library=_library())
            now = time.time_ns()
            for name, values in self._metadata.items():
                writer.add_metadata(name, values)
            for name, data in self._attachments.items():
                writer.add_attachment(create_time=now, log_time=now, name=name, media_type=_media_type(name), data=data)
            channel_ids = []
            for channel, schema in zip(self._channels, self._schemas, strict=True):
                schema_id = writer.register_schema(channel.schema_name, SCHEMA_ENCODING, schema)
                channel_ids.append(writer.register_channel(channel.topic, MESSAGE_ENCODING, schema_id))
            # Header, metadata and attachments reach the OS now; schemas and channels go in the first chunk.
            writer.flush()  # type: ignore[no-untyped-call]
            if settings.fsync:
                os.fsync(raw.fileno())
                fsync_directory(directory)
        except BaseException:
            with contextlib.suppress(OSError):
                raw.close()
            raise
        self._current = _OpenFile(path=path, raw=raw, counter=counter, writer=writer, channel_ids=channel_ids)

    def _flush(self) -> None:
        current = self._current
        assert current is not None
        current.writer.flush()  # type: ignore[no-untyped-call]
        if self._settings.fsync:
            os.fsync(current.raw.fileno())
        current.unflushed = 0

    def _finish_current(self) -> None:
        current = self._current
        if current is None:
            return
        current.writer.finish()  # type: ignore[no-untyped-call]
        current.raw.flush()
        if self._settings.fsync:
            os.fsync(current.raw.fileno())
        self._current = None
        current.raw.close()

    def _close_current_quietly(self) -> None:
        """After a failure: close the fd (pushing out what the OS accepts) without finishing the file.

        Messages not yet flushed are counted as dropped (and no longer as written): a chunk that made it to
        disk just before the failure may make this an overcount, never an undercount.
        """
        current, self._current = self._current, None
        if current is not None:
            with self._counters.lock:
                self._counters.written -= current.unflushed
                self._counters.dropped += current.unflushed
            current.unflushed = 0
            with contextlib.suppress(OSError, ValueError):
                current.raw.close()

    # --- failures
    def _fail(self, exc: BaseException, doing: str) -> None:
        if self._failure is not None:
            return
        where = self._current.path if self._current is not None else self._settings.directory
        self._failure = f"recorder failed while {doing} ({where}): {type(exc).__name__}: {exc}"
        _log.error("recording failed; further messages are dropped", error=self._failure)

    def _count_drops(self, n: int) -> None:
        with self._counters.lock:
            self._counters.dropped += n

    def _drop_queue(self) -> None:
        n = 0
        while self._queue:
            try:
                self._queue.popleft()
            except IndexError:
                break
            n += 1
        if n:
            self._count_drops(n)


def fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
