"""Tags: decoding, scaling and quality of input values; encoding of outputs; request coalescing.

Pure functions and small frozen plans, no sockets: the Modbus link executes the plans. Decoding uses ``struct``
directly (one call per tag) rather than pymodbus's converters: it is on the scan's hot path, and the emulator encodes
with pymodbus, so the two implementations check each other over TCP.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum

from ..config import Device, Tag
from ..control.perscan import per_scan

#: Modbus allows at most 125 registers in one read and 123 in one write (FC3/FC4, FC16); FC 23 writes at most 121.
MAX_READ_REGISTERS = 125
MAX_WRITE_REGISTERS = 123
MAX_READ_WRITE_REGISTERS = 121

_FORMATS = {"int16": ">h", "uint16": ">H", "int32": ">i", "uint32": ">I", "float32": ">f"}
_RAW_RANGE = {
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
}


class Quality(StrEnum):
    """Why a value may or may not be used. Anything but GOOD is bad quality."""

    GOOD = "good"
    COMM_ERROR = "comm_error"
    TIMEOUT = "timeout"
    EXCEPTION = "exception"  # the device answered with a Modbus exception
    NOT_FINITE = "not_finite"
    OUT_OF_RANGE = "out_of_range"
    STALE = "stale"


@per_scan
class TagValue:
    """One input tag after a scan's read: engineering value, quality, and the raw registers for the log."""

    value: float
    quality: Quality
    raw: tuple[int, ...]

    @property
    def good(self) -> bool:
        return self.quality is Quality.GOOD


BAD_COMM = TagValue(math.nan, Quality.COMM_ERROR, ())


def raw_to_engineering(tag: Tag, registers: Sequence[int]) -> float:
    """Registers (already in the tag's word order) → engineering units."""
    if tag.count == 2:
        hi, lo = (registers[0], registers[1]) if tag.word_order == "big" else (registers[1], registers[0])
        data = struct.pack(">HH", hi, lo)
    else:
        data = struct.pack(">H", registers[0])
    raw: float = struct.unpack(_FORMATS[tag.type], data)[0]
    if tag.type == "float32" and tag.scale == 1.0 and tag.offset == 0.0:
        return raw  # the common case, untouched (bit for bit, signed zeros included)
    return raw * tag.scale + tag.offset


def engineering_to_raw(tag: Tag, value: float) -> list[int]:
    """Engineering units → registers. Refuses what must never reach a valve: NaN, ±inf, values off the raw range."""
    if not math.isfinite(value):
        raise ValueError(f"tag {tag.name}: refusing to write non-finite value {value!r}")
    if tag.type == "float32":
        if tag.scale != 1.0 or tag.offset != 0.0:
            value = (value - tag.offset) / tag.scale
        try:
            data = struct.pack(">f", value)
        except OverflowError:  # rounds beyond ±FLT_MAX
            raise ValueError(f"tag {tag.name}: {value} {tag.units} is outside the float32 range") from None
    else:
        scaled = (value - tag.offset) / tag.scale
        lo, hi = _RAW_RANGE[tag.type]
        # An overflowed quotient (huge value, tiny scale) must fail like any other off-range value, not as
        # the OverflowError round(inf) would raise.
        raw = round(scaled) if math.isfinite(scaled) else scaled
        if not lo <= raw <= hi:
            raise ValueError(f"tag {tag.name}: {value} {tag.units} is raw {raw}, outside {tag.type} {lo}..{hi}")
        data = struct.pack(_FORMATS[tag.type], raw)
    if len(data) == 2:
        return [int.from_bytes(data, "big")]
    hi_w, lo_w = int.from_bytes(data[:2], "big"), int.from_bytes(data[2:], "big")
    return [hi_w, lo_w] if tag.word_order == "big" else [lo_w, hi_w]


def assess(tag: Tag, value: float) -> Quality:
    """Quality of a freshly decoded value (staleness is judged over scans by the reader)."""
    if not math.isfinite(value):
        return Quality.NOT_FINITE
    if (tag.valid_min is not None and value < tag.valid_min) or (tag.valid_max is not None and value > tag.valid_max):
        return Quality.OUT_OF_RANGE
    return Quality.GOOD


@dataclass(frozen=True, slots=True)
class Block:
    """One read or write request: a contiguous register range of one device and table, and the tags in it."""

    device: str
    table: str
    start: int
    count: int
    tags: tuple[tuple[Tag, int], ...]  # (tag, offset of its first register within the block)


def coalesce(tags: Iterable[Tag], *, limit: int = MAX_READ_REGISTERS, max_gap: int = 0) -> list[Block]:
    """Group tags into as few contiguous requests as possible, per device and table.

    Only registers that belong to tags are read unless ``max_gap`` allows bridging a gap: many devices answer a read
    over an unmapped address with an exception, so bridging is opt-in per device.
    """
    groups: dict[tuple[str, str], list[Tag]] = {}
    for tag in tags:
        groups.setdefault((tag.device, tag.table), []).append(tag)
    blocks: list[Block] = []
    for (device, table), members in sorted(groups.items()):
        members.sort(key=lambda t: t.address)
        current: list[Tag] = []
        start = end = 0
        for tag in members:
            if current and tag.address - end <= max_gap and tag.address + tag.count - start <= limit:
                current.append(tag)
                end = max(end, tag.address + tag.count)
                continue
            if current:
                blocks.append(_block(device, table, start, end, current))
            current, start, end = [tag], tag.address, tag.address + tag.count
        if current:
            blocks.append(_block(device, table, start, end, current))
    return blocks


def _block(device: str, table: str, start: int, end: int, tags: list[Tag]) -> Block:
    return Block(device, table, start, end - start, tuple((t, t.address - start) for t in tags))


def decode_block(block: Block, registers: Sequence[int]) -> dict[str, TagValue]:
    """Decode every tag of a block that was read successfully."""
    out: dict[str, TagValue] = {}
    for tag, off in block.tags:
        raw = tuple(registers[off : off + tag.count])
        value = raw_to_engineering(tag, raw)
        out[tag.name] = TagValue(value, assess(tag, value), raw)
    return out


def bad_block(block: Block, quality: Quality) -> dict[str, TagValue]:
    bad = TagValue(math.nan, quality, ())
    return {tag.name: bad for tag, _ in block.tags}


def write_plan(tags: Mapping[str, Tag], names: Iterable[str]) -> list[Block]:
    """The write requests for a set of output tags (computed once per set: the scan writes the same every time)."""
    return coalesce([tags[name] for name in names], limit=MAX_WRITE_REGISTERS)


def write_blocks(
    tags: Mapping[str, Tag], values: Mapping[str, float], plan: Sequence[Block] | None = None
) -> list[tuple[Block, list[int]]]:
    """Encode output values into the requests of ``plan`` (default: coalesced now) as few as possible."""
    encoded = {name: engineering_to_raw(tags[name], v) for name, v in values.items()}
    out = []
    for block in plan if plan is not None else write_plan(tags, values):
        regs = [0] * block.count
        for tag, off in block.tags:
            regs[off : off + tag.count] = encoded[tag.name]
        out.append((block, regs))
    return out


@dataclass(frozen=True, slots=True)
class ReadWritePlan:
    """One FC 23 transaction in place of a scan's write and the next scan's read: ``write`` first, then ``read``
    (its tags' own table and addresses, for decoding) from holding address ``read_at``."""

    write: Block
    read: Block
    read_at: int


def read_write_plan(device: Device, read: Sequence[Block], write: Sequence[Block]) -> ReadWritePlan | None:
    """The FC 23 plan for these blocks, or None when today's transactions must stay: the device must allow FC 23
    (``read_write_multiple``), every input must fit one read block and every output one write block, both on it.
    FC 23 reads holding registers, so an input-table block needs the device's ``input_mirror``."""
    if not device.read_write_multiple or len(read) != 1 or len(write) != 1:
        return None
    r, w = read[0], write[0]
    if r.device != device.name or w.device != device.name or w.table != "holding":
        return None
    if w.count > MAX_READ_WRITE_REGISTERS:
        return None
    if r.table == "holding":
        at = r.start
    elif device.input_mirror is not None:
        at = device.input_mirror + r.start
    else:
        return None
    if at + r.count > 65536:
        return None
    return ReadWritePlan(w, r, at)


class StaleDetector:
    """Marks a tag STALE after ``n`` consecutive scans of bit-identical raw registers (a frozen transmitter)."""

    def __init__(self, tags: Iterable[Tag]) -> None:
        self._limit = {t.name: t.stale_scans for t in tags if t.stale_scans > 0}
        self._last: dict[str, tuple[int, ...]] = {}
        self._same: dict[str, int] = {}

    def apply(self, values: dict[str, TagValue]) -> None:
        for name, limit in self._limit.items():
            tv = values.get(name)
            if tv is None or not tv.raw:
                self._same[name] = 0
                self._last.pop(name, None)
                continue
            same = self._same.get(name, 0) + 1 if self._last.get(name) == tv.raw else 0
            self._same[name] = same
            self._last[name] = tv.raw
            if same >= limit and tv.good:
                values[name] = TagValue(tv.value, Quality.STALE, tv.raw)
