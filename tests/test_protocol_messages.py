"""The message table and payload codec (issue 3: round trips, range refusal, table rules)."""

from __future__ import annotations

import math
import struct
from enum import IntFlag

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol import messages as M
from protocol.enums import ErrorCode
from protocol.errors import DecodeError, EncodeError
from protocol.messages import MESSAGES, Field, MessageSpec, Reliability, decode, encode, make
from protocol.samples import edge_values, example_message

IDS = [m.name for m in MESSAGES]

REQUIRED = {
    "IDENTIFY", "IDENTIFY_REPLY", "ACK", "NACK", "DRIVE_DC", "DRIVE_SAWTOOTH", "DRIVE_STOP", "ADVANCE",
    "BOARD_SAMPLE", "GET_BOARD_STATUS", "BOARD_STATUS", "CLEAR_BOARD_FAULT", "MOVE_ABS", "MOVE_REL", "STOP",
    "ESTOP", "CLEAR_FAULT", "SET_MODE", "OPEN_LOOP_DC", "OPEN_LOOP_SAWTOOTH", "GET_PARAM", "PARAM_VALUE",
    "SET_PARAM", "GET_STATUS", "STATUS", "STATUS_TARGET", "STATUS_COUNTERS", "TELEMETRY", "TELEMETRY_AUX",
}


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def raw_strategy(f: Field) -> st.SearchStrategy[object]:
    """Every valid value of a field, drawn over its full range (as decoded values)."""
    kind = f.kind
    if kind == "bool":
        return st.booleans()
    if kind == "enum":
        assert f.enum is not None
        return st.sampled_from(list(f.enum))
    if kind == "flags":
        assert f.enum is not None
        enum = f.enum
        assert issubclass(enum, IntFlag)
        return st.lists(st.sampled_from(list(enum)), unique=True).map(lambda bits: enum(sum(int(b) for b in bits)))
    if kind == "float":
        lo, hi = f.lo, f.hi
        return st.floats(min_value=lo, max_value=hi, width=32, allow_nan=False, allow_infinity=False)
    rlo, rhi = f.raw_range()
    ints = st.integers(rlo, rhi)
    if kind == "int":
        return ints
    return ints.map(lambda r: r * f.scale)


def values_strategy(s: MessageSpec) -> st.SearchStrategy[dict[str, object]]:
    return st.fixed_dictionaries({f.name: raw_strategy(f) for f in s.fields})


# --- table rules --------------------------------------------------------------------------
def test_table_covers_the_issue_and_fits_can() -> None:
    # the 5-bit (11-bit CAN id) space is used up before any extended id is handed out
    assert sorted(m.id for m in MESSAGES)[:32] == list(range(32))
    names = {m.name for m in MESSAGES}
    assert names >= REQUIRED
    assert len({m.id for m in MESSAGES}) == len(MESSAGES)
    for m in MESSAGES:
        # 0..31 take 11-bit CAN ids; 32..255 29-bit extended ones (protocol.can)
        assert 0 <= m.id <= 255, m.name
        assert m.size <= 8, m.name
        if m.reliability is Reliability.COMMAND:
            assert m.size <= 7, f"{m.name}: commands leave a byte for the CAN seq"
        for f in m.fields:
            assert f.doc, f"{m.name}.{f.name} has no doc"


def test_positions_resolution_and_range() -> None:
    for m in MESSAGES:
        for f in m.fields:
            if f.unit == "m":
                assert f.scale <= 0.1e-9 + 1e-24
                assert f.lo <= -0.1 and f.hi >= 0.1
                assert f.bits <= 64


def test_wire_layout_is_little_endian() -> None:
    _, payload = encode(make("MOVE_ABS", position=100e-9))
    assert payload == (1000).to_bytes(4, "little", signed=True)
    _, payload = encode(make("DRIVE_DC", volts=-300.0, ramp_time=1.0))
    assert payload == (-60000).to_bytes(4, "little", signed=True) + (10**9).to_bytes(4, "little")


def test_board_commands_allow_overrange_volts_for_the_board_to_clamp() -> None:
    f = M.BY_NAME["DRIVE_DC"].fields[0]
    assert f.lo <= -300 and f.hi >= 300 and f.scale <= 0.005
    assert make("DRIVE_DC", volts=250.0, ramp_time=0.0)["volts"] == 250.0


# --- round trips ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", IDS)
def test_edges_round_trip_exactly(name: str) -> None:
    s = M.BY_NAME[name]
    for which in range(3):
        msg = example_message(s, which)
        msg_id, payload = encode(msg)
        assert len(payload) == s.size
        back = decode(msg_id, payload)
        assert back.values == msg.values
        assert encode(back) == (msg_id, payload)


@pytest.mark.parametrize("name", IDS)
@given(data=st.data())
def test_every_message_round_trips_over_full_ranges(name: str, data: st.DataObject) -> None:
    s = M.BY_NAME[name]
    values = data.draw(values_strategy(s))
    payload = s.encode(values)
    back = s.decode(payload)
    assert back == values  # raw * scale on both sides: exact
    assert s.encode(back) == payload
    for v in back.values():
        assert type(v) in (int, float, bool) or isinstance(v, int)  # enums are IntEnum / IntFlag


@pytest.mark.parametrize("name", [m.name for m in MESSAGES if any(f.kind == "scaled" for f in m.fields)])
@given(data=st.data())
def test_real_values_round_to_the_nearest_count(name: str, data: st.DataObject) -> None:
    s = M.BY_NAME[name]
    values = data.draw(values_strategy(s))
    scaled = [f for f in s.fields if f.kind == "scaled"]
    for f in scaled:
        values[f.name] = data.draw(st.floats(min_value=f.lo, max_value=f.hi, allow_nan=False))
    back = s.decode(s.encode(values))
    for f in scaled:
        assert abs(back[f.name] - values[f.name]) <= f.scale / 2 * (1 + 1e-9), f.name


# --- refusals ----------------------------------------------------------------------------------
def _bounded_fields() -> list[tuple[str, str]]:
    return [(m.name, f.name) for m in MESSAGES for f in m.fields if f.kind in ("scaled", "int", "float")]


@pytest.mark.parametrize(("msg", "field"), _bounded_fields())
def test_out_of_range_values_are_refused_with_message_and_field(msg: str, field: str) -> None:
    s = M.BY_NAME[msg]
    f = next(f for f in s.fields if f.name == field)
    base = example_message(s).values
    step = f.scale if f.kind != "float" else abs(f.hi) * 1e-6
    too_big = [f.hi + step]
    too_small = [f.lo - step]
    if f.kind == "float" and f.minimum is None:
        too_big, too_small = [float("inf"), 1e39], [float("-inf"), -1e39]
    for bad in too_big + too_small + [float("nan"), "12", None]:
        values = dict(base, **{field: bad})
        with pytest.raises(EncodeError) as exc:
            s.encode(values)
        assert f"{msg}.{field}" in str(exc.value)
        assert isinstance(exc.value, ValueError)


def test_integer_fields_refuse_fractions_and_enums_refuse_unknown_values() -> None:
    with pytest.raises(EncodeError, match="GET_PARAM.param_id"):
        make("GET_PARAM", param_id=1.5)
    with pytest.raises(EncodeError, match="SET_MODE.mode: 99 is not a Mode"):
        make("SET_MODE", mode=99)
    with pytest.raises(EncodeError, match="BOARD_SAMPLE.faults.*bits outside BoardFault"):
        make("BOARD_SAMPLE", counts=0, voltage=0, periods=0, valid=True, generator=0, faults=16, index=False)
    with pytest.raises(EncodeError, match="valid: 2 is not a bool"):
        make("BOARD_SAMPLE", counts=0, voltage=0, periods=0, valid=2, generator=0, faults=0, index=False)


def test_missing_and_unknown_fields_are_refused() -> None:
    with pytest.raises(EncodeError, match="missing field.*ramp_time"):
        make("DRIVE_DC", volts=1.0)
    with pytest.raises(EncodeError, match="unknown field.*speed"):
        make("STOP", speed=1)
    with pytest.raises(EncodeError, match="unknown message 'JUMP'"):
        make("JUMP")


def test_decode_refusals_carry_the_nack_code() -> None:
    unused = next(i for i in range(256) if i not in M.BY_ID)
    with pytest.raises(DecodeError) as exc:
        decode(unused, b"")
    assert exc.value.code is ErrorCode.UNKNOWN_MESSAGE
    with pytest.raises(DecodeError) as exc:
        decode(M.BY_NAME["MOVE_ABS"].id, b"\x00\x00\x00")
    assert exc.value.code is ErrorCode.BAD_LENGTH
    with pytest.raises(DecodeError) as exc:  # 0.21 m: a raw value the type holds but the range refuses
        decode(M.BY_NAME["MOVE_ABS"].id, (2_100_000_000).to_bytes(4, "little", signed=True))
    assert exc.value.code is ErrorCode.OUT_OF_RANGE and exc.value.field_index == 0
    with pytest.raises(DecodeError, match="SET_MODE.mode"):
        decode(M.BY_NAME["SET_MODE"].id, b"\x63")
    nan = struct.pack("<Hf", 1, math.nan)
    with pytest.raises(DecodeError, match="SET_PARAM.value") as exc:
        decode(M.BY_NAME["SET_PARAM"].id, nan)
    assert exc.value.field_index == 1


def test_float32_values_survive_as_float32() -> None:
    msg = make("SET_PARAM", param_id=1, value=383_749_529.0)
    back = decode(*encode(msg))
    assert back["value"] == _f32(383_749_529.0)


# --- schema hash ---------------------------------------------------------------------------------
def test_schema_hash_is_stable_and_sensitive() -> None:
    assert M._schema_hash(M.schema_text()) == M.SCHEMA_HASH
    assert 0 <= M.SCHEMA_HASH < 2**32
    # changing one field's scale changes the hash (as MAVLink's CRC_EXTRA would)
    s = M.BY_NAME["MOVE_ABS"]
    changed = MessageSpec(s.id, s.name, s.direction, s.reliability,
                          (Field("position", "i32", "m", 1e-9, -0.2, 0.2, "x"),), s.doc)
    table = [changed if m.name == "MOVE_ABS" else m for m in MESSAGES]
    assert M._schema_hash(M.schema_text(table)) != M.SCHEMA_HASH


def test_message_object_access() -> None:
    msg = make("MOVE_REL", distance=-1e-6, seq=3)
    assert msg.distance == msg["distance"] == -1e-6
    assert msg.id == 14 and msg.seq == 3
    with pytest.raises(AttributeError, match="no field 'speed'"):
        _ = msg.speed
    assert str(msg) == "MOVE_REL(distance=-1e-06)"
    assert edge_values(M.BY_NAME["MOVE_REL"].fields[0])[0] == pytest.approx(-0.2)
