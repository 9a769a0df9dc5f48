"""Tags: register decoding/encoding against pymodbus's converters, scaling, quality, staleness and coalescing."""

from __future__ import annotations

import itertools
import math
import struct
from typing import Any, Literal

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from pymodbus.client import ModbusTcpClient

from phplc.config import DType, Tag, WordOrder, load_config
from phplc.io.tags import (
    BAD_COMM,
    MAX_READ_REGISTERS,
    MAX_WRITE_REGISTERS,
    Block,
    Quality,
    StaleDetector,
    TagValue,
    assess,
    bad_block,
    coalesce,
    decode_block,
    engineering_to_raw,
    raw_to_engineering,
    write_blocks,
)

from .conftest import EMULATOR_TOML

DT = ModbusTcpClient.DATATYPE
PYMODBUS_TYPE = {"int16": DT.INT16, "uint16": DT.UINT16, "int32": DT.INT32, "uint32": DT.UINT32, "float32": DT.FLOAT32}
RAW_RANGE = {"int16": (-(2**15), 2**15 - 1), "uint16": (0, 2**16 - 1), "int32": (-(2**31), 2**31 - 1)}
RAW_RANGE["uint32"] = (0, 2**32 - 1)
TYPES: tuple[DType, ...] = ("int16", "uint16", "int32", "uint32", "float32")
ORDERS: tuple[WordOrder, ...] = ("big", "little")
FLT_MAX = struct.unpack(">f", b"\x7f\x7f\xff\xff")[0]
QUICK = settings(max_examples=40, deadline=None)


def tag(
    name: str = "t",
    *,
    type: DType = "float32",
    word_order: WordOrder = "big",
    address: int = 0,
    device: str = "dev",
    table: Literal["input", "holding"] = "holding",
    **kw: Any,
) -> Tag:
    return Tag(name=name, device=device, table=table, address=address, type=type, word_order=word_order, **kw)


def pymodbus_decode(t: Tag, regs: list[int]) -> float:
    v = ModbusTcpClient.convert_from_registers(regs, PYMODBUS_TYPE[t.type], word_order=t.word_order)
    assert isinstance(v, int | float)
    return float(v)


def same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


# --- decoding and encoding --------------------------------------------------------------------------------------


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("dtype", TYPES)
@QUICK
@given(data=st.data())
def test_decode_matches_pymodbus_for_any_registers(dtype: DType, order: WordOrder, data: st.DataObject) -> None:
    t = tag(type=dtype, word_order=order)
    regs = data.draw(st.lists(st.integers(0, 0xFFFF), min_size=t.count, max_size=t.count))
    value = raw_to_engineering(t, regs)
    assert isinstance(value, float)
    assert same(value, pymodbus_decode(t, regs))


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("dtype", TYPES)
@QUICK
@given(data=st.data())
def test_encode_matches_pymodbus(dtype: DType, order: WordOrder, data: st.DataObject) -> None:
    t = tag(type=dtype, word_order=order)
    if dtype == "float32":
        v: float = data.draw(st.floats(width=32, allow_nan=False, allow_infinity=False))
        expected = ModbusTcpClient.convert_to_registers(v, DT.FLOAT32, word_order=order)
    else:
        lo, hi = RAW_RANGE[dtype]
        n = data.draw(st.integers(lo, hi))
        v = float(n)
        expected = ModbusTcpClient.convert_to_registers(n, PYMODBUS_TYPE[dtype], word_order=order)
    assert engineering_to_raw(t, v) == expected


@pytest.mark.parametrize(
    ("dtype", "order", "value", "regs"),
    [
        ("float32", "big", 7.0, [0x40E0, 0x0000]),
        ("float32", "little", 7.0, [0x0000, 0x40E0]),
        ("float32", "big", -1.5, [0xBFC0, 0x0000]),
        ("int16", "big", -2.0, [0xFFFE]),
        ("int16", "little", -2.0, [0xFFFE]),  # one register: word order does not apply
        ("uint16", "big", 65535.0, [0xFFFF]),
        ("int32", "big", -2.0, [0xFFFF, 0xFFFE]),
        ("int32", "little", -2.0, [0xFFFE, 0xFFFF]),
        ("uint32", "big", float(0x12345678), [0x1234, 0x5678]),
        ("uint32", "little", float(0x12345678), [0x5678, 0x1234]),
    ],
)
def test_known_encodings(dtype: DType, order: WordOrder, value: float, regs: list[int]) -> None:
    t = tag(type=dtype, word_order=order)
    assert engineering_to_raw(t, value) == regs
    assert raw_to_engineering(t, regs) == value


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("dtype", ["int16", "uint16", "int32", "uint32"])
def test_scaling_is_raw_times_scale_plus_offset(dtype: DType, order: WordOrder) -> None:
    t = tag(type=dtype, word_order=order, scale=0.01, offset=-5.0)
    for raw in (0, 1, 1234, RAW_RANGE[dtype][1], RAW_RANGE[dtype][0]):
        regs = ModbusTcpClient.convert_to_registers(raw, PYMODBUS_TYPE[dtype], word_order=order)
        assert raw_to_engineering(t, regs) == pytest.approx(raw * 0.01 - 5.0, rel=1e-15, abs=1e-12)
        assert engineering_to_raw(t, raw * 0.01 - 5.0) == regs
    neg = tag(type=dtype, word_order=order, scale=-0.5, offset=100.0)  # a reversed-acting transmitter
    regs = ModbusTcpClient.convert_to_registers(40, PYMODBUS_TYPE[dtype], word_order=order)
    assert raw_to_engineering(neg, regs) == 80.0
    assert engineering_to_raw(neg, 80.0) == regs


def test_float32_applies_a_scale_and_offset_when_given() -> None:
    """A float32 output in % onto a command in other units (henson-seborg: % of 31.2 ml/s onto ml/s)."""
    t = tag(type="float32", scale=10.0, offset=3.0)
    regs = engineering_to_raw(t, 7.25)
    assert struct.unpack(">f", struct.pack(">HH", *regs))[0] == pytest.approx(0.425, rel=1e-7)
    assert raw_to_engineering(t, regs) == pytest.approx(7.25, rel=1e-7)
    plain = tag(type="float32")
    for v in (7.25, -0.0, -1.5):
        back = raw_to_engineering(plain, engineering_to_raw(plain, v))
        assert back == v and math.copysign(1.0, back) == math.copysign(1.0, v)  # identity: bit for bit


@pytest.mark.parametrize("dtype", TYPES)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_encode_refuses_non_finite(dtype: DType, bad: float) -> None:
    with pytest.raises(ValueError, match="tag acid_cmd"):
        engineering_to_raw(tag("acid_cmd", type=dtype), bad)


@pytest.mark.parametrize(
    ("dtype", "scale", "offset", "value"),
    [
        ("int16", 1.0, 0.0, 32768.0),
        ("int16", 1.0, 0.0, -32769.0),
        ("int16", 0.01, 0.0, 327.68),  # raw 32768 after scaling
        ("uint16", 1.0, 0.0, -1.0),
        ("uint16", 1.0, 0.0, 65536.0),
        ("uint16", 0.1, 10.0, 9.9),  # raw -1 after the offset
        ("int32", 1.0, 0.0, 2.0**31),
        ("uint32", 1.0, 0.0, -1.0),
        ("uint32", 1.0, 0.0, 2.0**32),
        ("uint16", 1e-300, 0.0, 1e300),  # the quotient overflows to inf
        ("int16", 1.0, -1e308, 1e308),  # so does the difference
        ("float32", 1.0, 0.0, 3.5e38),  # beyond FLT_MAX
        ("float32", 1.0, 0.0, -1e300),
    ],
)
def test_encode_refuses_values_off_the_raw_range(dtype: DType, scale: float, offset: float, value: float) -> None:
    with pytest.raises(ValueError, match="tag base_cmd"):
        engineering_to_raw(tag("base_cmd", type=dtype, scale=scale, offset=offset), value)


def test_encode_accepts_the_raw_range_ends() -> None:
    assert engineering_to_raw(tag(type="int16"), 32767.0) == [0x7FFF]
    assert engineering_to_raw(tag(type="int16"), -32768.0) == [0x8000]
    assert engineering_to_raw(tag(type="uint16"), 65535.4) == [0xFFFF]  # rounds into range
    assert raw_to_engineering(tag(), engineering_to_raw(tag(), FLT_MAX)) == FLT_MAX


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("dtype", TYPES)
@QUICK
@given(data=st.data())
def test_round_trip_within_resolution(dtype: DType, order: WordOrder, data: st.DataObject) -> None:
    """decode(encode(v)) ≈ v for any finite v in range: half a count for integers, float32 rounding for float32."""
    if dtype == "float32":
        t = tag(type=dtype, word_order=order)
        v = data.draw(st.floats(-FLT_MAX, FLT_MAX))
        back = raw_to_engineering(t, engineering_to_raw(t, v))
        assert abs(back - v) <= max(abs(v) * 2.0**-24, 2.0**-150)
        return
    scale = data.draw(st.sampled_from([1.0, 0.01, 0.1, 2.5, -0.05, 1e-6]))
    offset = data.draw(st.sampled_from([0.0, -4.0, 273.15, 1e3]))
    t = tag(type=dtype, word_order=order, scale=scale, offset=offset)
    lo, hi = RAW_RANGE[dtype]
    ends = sorted((lo * scale + offset, hi * scale + offset))
    # Keep half a count inside the ends, where rounding could otherwise leave the raw range.
    margin = abs(scale) / 2
    v = data.draw(st.floats(ends[0] + margin, ends[1] - margin))
    back = raw_to_engineering(t, engineering_to_raw(t, v))
    assert abs(back - v) <= abs(scale) / 2 + 1e-9 * max(abs(v), abs(offset), abs(scale))


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("dtype", TYPES)
@QUICK
@given(regs=st.lists(st.integers(0, 0xFFFF), min_size=2, max_size=2))
def test_decode_never_raises(dtype: DType, order: WordOrder, regs: list[int]) -> None:
    t = tag(type=dtype, word_order=order, scale=0.37, offset=-1.5)
    value = raw_to_engineering(t, regs[: t.count])
    assert isinstance(value, float)
    assert math.isfinite(value) or dtype == "float32"


def test_tag_cannot_run_past_the_last_register() -> None:
    assert tag(type="uint16", address=65535).count == 1
    assert tag(type="float32", address=65534).count == 2
    with pytest.raises(ValidationError, match="runs past the last register"):
        tag(type="float32", address=65535)


# --- quality ----------------------------------------------------------------------------------------------------


def test_assess_quality() -> None:
    t = tag(valid_min=0.0, valid_max=14.0)
    assert assess(t, 7.0) is Quality.GOOD
    assert assess(t, 0.0) is Quality.GOOD and assess(t, 14.0) is Quality.GOOD  # the limits are valid
    assert assess(t, -0.001) is Quality.OUT_OF_RANGE
    assert assess(t, 14.001) is Quality.OUT_OF_RANGE
    for bad in (math.nan, math.inf, -math.inf):
        assert assess(t, bad) is Quality.NOT_FINITE
    assert assess(tag(), 1e30) is Quality.GOOD  # no limits configured
    assert assess(tag(valid_max=1.0), -1e30) is Quality.GOOD


def test_decode_block_quality_and_raw() -> None:
    cfg = load_config(EMULATOR_TOML)
    inputs = [t for t in cfg.tags if t.table == "input"]
    (block,) = coalesce(inputs)
    assert (block.start, block.count) == (0, 14)
    image = [0] * block.count
    for t, off in block.tags:
        image[off : off + t.count] = engineering_to_raw(t, 7.0)
    image[2:4] = [0x7FC0, 0x0000]  # acid_flow: a quiet NaN, which engineering_to_raw would refuse to make
    image[4:6] = engineering_to_raw(cfg.tag("base_flow"), 2.0)
    image[6:8] = engineering_to_raw(cfg.tag("acid_conductivity"), -3.0)
    out = decode_block(block, image)
    assert set(out) == {t.name for t in inputs}
    assert out["ph"] == TagValue(7.0, Quality.GOOD, (0x40E0, 0))
    assert math.isnan(out["acid_flow"].value) and out["acid_flow"].quality is Quality.NOT_FINITE
    assert out["acid_flow"].raw == (0x7FC0, 0)
    assert out["base_flow"].quality is Quality.OUT_OF_RANGE and out["base_flow"].value == 2.0  # valid_max 1.1
    assert out["acid_conductivity"].quality is Quality.OUT_OF_RANGE
    assert out["base_valve_position"].good and out["base_valve_position"].value == 7.0
    bad = bad_block(block, Quality.TIMEOUT)
    assert set(bad) == set(out)
    assert all(
        math.isnan(v.value) and v.quality is Quality.TIMEOUT and not v.good and v.raw == () for v in bad.values()
    )
    assert not BAD_COMM.good and BAD_COMM.quality is Quality.COMM_ERROR


def _reading(t: Tag, regs: list[int]) -> dict[str, TagValue]:
    value = raw_to_engineering(t, regs)
    return {t.name: TagValue(value, assess(t, value), tuple(regs))}


def test_stale_after_n_repeats_and_recovers() -> None:
    """stale_scans = n: the (n+1)-th bit-identical reading in a row (n repeats) is STALE; a change recovers."""
    t = tag("ph", stale_scans=3, valid_min=0.0, valid_max=14.0)
    other = tag("flow", address=2)  # stale detection off for this one
    det = StaleDetector([t, other])
    regs = engineering_to_raw(t, 7.0)
    qualities = []
    for _ in range(6):
        values = {**_reading(t, regs), **_reading(other, regs)}
        det.apply(values)
        assert values["flow"].good
        qualities.append(values["ph"].quality)
        assert values["ph"].value == 7.0 and values["ph"].raw == tuple(regs)
    assert qualities == [Quality.GOOD] * 3 + [Quality.STALE] * 3
    moved = _reading(t, engineering_to_raw(t, 7.01))
    det.apply(moved)
    assert moved["ph"].good
    # Counting restarts from the new value: three more repeats before it is stale again.
    seq = []
    for _ in range(4):
        v = _reading(t, engineering_to_raw(t, 7.01))
        det.apply(v)
        seq.append(v["ph"].quality)
    assert seq == [Quality.GOOD] * 2 + [Quality.STALE] * 2


def test_stale_count_restarts_after_a_comm_error_and_keeps_other_bad_qualities() -> None:
    t = tag("ph", stale_scans=2, valid_max=5.0)
    det = StaleDetector([t])
    regs = engineering_to_raw(t, 7.0)  # out of range (valid_max 5)
    for _ in range(4):
        v = _reading(t, regs)
        det.apply(v)
        assert v["ph"].quality is Quality.OUT_OF_RANGE  # a worse reason is not replaced by STALE
    good = engineering_to_raw(t, 4.0)
    seq = []
    for i in range(6):
        v = {"ph": BAD_COMM} if i == 2 else _reading(t, good)
        det.apply(v)
        seq.append(v["ph"].quality)
    # good, good(1 repeat), comm error (resets), good, good(1), stale(2 repeats)
    assert seq == [Quality.GOOD, Quality.GOOD, Quality.COMM_ERROR, Quality.GOOD, Quality.GOOD, Quality.STALE]
    missing: dict[str, TagValue] = {}
    det.apply(missing)  # a tag absent from the scan is not invented
    assert missing == {}


# --- coalescing -------------------------------------------------------------------------------------------------


def _floats(addresses: list[int], **kw: Any) -> list[Tag]:
    return [tag(f"t{a}", address=a, **kw) for a in addresses]


def test_adjacent_tags_merge_and_gaps_split() -> None:
    tags = [*_floats([4, 0, 2]), tag("u", type="uint16", address=6), tag("far", address=10)]
    blocks = coalesce(tags)
    assert [(b.start, b.count) for b in blocks] == [(0, 7), (10, 2)]
    assert [(t.name, off) for t, off in blocks[0].tags] == [("t0", 0), ("t2", 2), ("t4", 4), ("u", 6)]
    assert [(t.name, off) for t, off in blocks[1].tags] == [("far", 0)]


@pytest.mark.parametrize(("max_gap", "expected"), [(0, 2), (2, 2), (3, 1), (16, 1)])
def test_max_gap_bridges_only_up_to_the_gap(max_gap: int, expected: int) -> None:
    blocks = coalesce(_floats([0, 5]), max_gap=max_gap)  # registers 2, 3, 4 unmapped: a gap of 3
    assert len(blocks) == expected
    if expected == 1:
        assert (blocks[0].start, blocks[0].count) == (0, 7)
        assert [off for _, off in blocks[0].tags] == [0, 5]


def test_read_limit_splits_without_straddling() -> None:
    tags = _floats(list(range(0, 140, 2)))  # 70 float32: 140 registers
    blocks = coalesce(tags)
    assert [(b.start, b.count) for b in blocks] == [(0, 124), (124, 16)]  # a 63rd tag would need 126
    words = coalesce([tag(f"w{a}", type="uint16", address=a) for a in range(300)])
    assert [(b.start, b.count) for b in words] == [(0, 125), (125, 125), (250, 50)]
    assert MAX_READ_REGISTERS == 125 and MAX_WRITE_REGISTERS == 123


def test_devices_and_tables_never_merge() -> None:
    tags = [
        tag("a", device="d1", table="input", address=0),
        tag("b", device="d1", table="holding", address=2),
        tag("c", device="d2", table="input", address=2),
        tag("d", device="d1", table="input", address=2),
    ]
    blocks = coalesce(tags, max_gap=16)
    got = sorted((b.device, b.table, b.start, b.count, tuple(t.name for t, _ in b.tags)) for b in blocks)
    assert got == [
        ("d1", "holding", 2, 2, ("b",)),
        ("d1", "input", 0, 4, ("a", "d")),
        ("d2", "input", 2, 2, ("c",)),
    ]


@st.composite
def tag_layouts(draw: st.DrawFn) -> list[Tag]:
    tags = []
    for dev in ("d1", "d2"):
        for table in ("input", "holding"):
            addr = draw(st.integers(0, 300))
            for i in range(draw(st.integers(0, 70))):
                dtype = draw(st.sampled_from(TYPES))
                tags.append(tag(f"{dev}.{table}.{i}", device=dev, table=table, address=addr, type=dtype))
                addr += (2 if dtype in ("int32", "uint32", "float32") else 1) + draw(st.sampled_from([0, 0, 0, 1, 3]))
    return tags


@settings(max_examples=40, deadline=None)
@given(
    tags=tag_layouts(), max_gap=st.integers(0, 4), limit=st.sampled_from([MAX_READ_REGISTERS, MAX_WRITE_REGISTERS, 7])
)
def test_coalesce_properties(tags: list[Tag], max_gap: int, limit: int) -> None:
    blocks = coalesce(tags, limit=limit, max_gap=max_gap)
    seen = [t.name for b in blocks for t, _ in b.tags]
    assert sorted(seen) == sorted(t.name for t in tags)  # every tag exactly once
    for b in blocks:
        assert 1 <= b.count <= limit
        covered = [False] * b.count
        prev_end = None
        for t, off in b.tags:
            assert (t.device, t.table) == (b.device, b.table)
            assert t.address == b.start + off and off + t.count <= b.count
            if prev_end is not None:
                assert 0 <= t.address - prev_end <= max_gap
            prev_end = t.address + t.count
            covered[off : off + t.count] = [True] * t.count
        assert covered[0] and covered[-1]  # no block reads beyond its first and last tag
    # As few blocks as the rules allow: two consecutive blocks of one device/table could not have been merged.
    by_key: dict[tuple[str, str], list[Block]] = {}
    for b in blocks:
        by_key.setdefault((b.device, b.table), []).append(b)
    for group in by_key.values():
        group.sort(key=lambda b: b.start)
        for a, b in itertools.pairwise(group):
            first = b.tags[0][0]
            assert b.start - (a.start + a.count) > max_gap or first.address + first.count - a.start > limit


def test_write_blocks_one_request_for_adjacent_outputs() -> None:
    cfg = load_config(EMULATOR_TOML)
    tags = {t.name: t for t in cfg.tags}
    out = write_blocks(tags, {"base_valve_cmd": 60.0, "acid_valve_cmd": 40.0})
    assert len(out) == 1
    block, regs = out[0]
    assert (block.device, block.table, block.start, block.count) == ("emulator", "holding", 0, 4)
    assert regs == engineering_to_raw(tags["acid_valve_cmd"], 40.0) + engineering_to_raw(tags["base_valve_cmd"], 60.0)
    both = write_blocks(tags, {"acid_valve_cmd": 1.0, "base_valve_cmd": 2.0, "step": 7.0, "step_dt": 100.0})
    assert len(both) == 1 and both[0][0].count == 6 and both[0][1][4:] == [7, 100]
    # A gap is never bridged in a write: that would overwrite the register in between.
    split = write_blocks(tags, {"acid_valve_cmd": 1.0, "step": 7.0})
    assert [(b.start, b.count, r) for b, r in split] == [
        (0, 2, engineering_to_raw(tags["acid_valve_cmd"], 1.0)),
        (4, 1, [7]),
    ]
    with pytest.raises(ValueError, match="tag base_valve_cmd"):
        write_blocks(tags, {"acid_valve_cmd": 1.0, "base_valve_cmd": math.nan})


def test_write_blocks_respect_the_write_limit() -> None:
    tags = {t.name: t for t in _floats(list(range(0, 140, 2)))}
    out = write_blocks(tags, {name: float(i) for i, name in enumerate(tags)})
    assert [(b.start, b.count) for b, _ in out] == [(0, 122), (122, 18)]
    for block, regs in out:
        assert len(regs) == block.count
        for t, off in block.tags:
            assert raw_to_engineering(t, regs[off : off + 2]) == float(list(tags).index(t.name))
