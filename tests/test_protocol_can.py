"""CAN mapping and DBC parity with cantools (both directions, every message)."""

from __future__ import annotations

from enum import Enum
from typing import Any

import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_protocol_messages import values_strategy

from protocol.can import MAX_NODE, can_dlc, can_id, decode_can, encode_can, is_extended, split_can_id
from protocol.dbc import DBC_PATH, generate_dbc
from protocol.errors import DecodeError, EncodeError
from protocol.messages import BY_NAME, MESSAGES, Message, Reliability, make
from protocol.samples import example_message

DB = cantools.database.load_file(str(DBC_PATH), strict=True)
IDS = [m.name for m in MESSAGES]


def _plain(values: dict[str, Any]) -> dict[str, Any]:
    return {k: int(v) if isinstance(v, (Enum, bool)) else v for k, v in values.items()}


def test_ids_carry_node_and_message() -> None:
    assert can_id(0, 0) == 0 and can_id(MAX_NODE, 31) == 0x7FF
    assert can_id(1, 13) == 0x2D
    assert split_can_id(0x2D) == (1, 13)
    with pytest.raises(EncodeError):
        can_id(64, 1)
    with pytest.raises(EncodeError):
        can_id(0, 256)
    # ids 32..255 (the 5-bit space is full) take 29-bit extended ids: node << 8 | msg_id
    assert is_extended(32) and not is_extended(31)
    assert can_id(1, 32) == 0x120 and can_id(MAX_NODE, 255) == 0x3FFF
    assert split_can_id(0x120, extended=True) == (1, 32)
    arb, data = encode_can(make("SESSION", token_lo=1, token_hi=2, request=1, seq=4, node=1))
    assert arb == 0x120 and data == bytes([1, 0, 0, 0, 2, 0, 1, 4])
    assert decode_can(arb, data, extended=True)["token_hi"] == 2
    # the IDE bit is part of the id: 0x120 as a standard id is node 9's IDENTIFY, and a
    # message below 32 never comes in an extended frame
    assert decode_can(0x120, bytes(7)).name == "IDENTIFY"
    with pytest.raises(DecodeError, match="unknown message id 0"):
        decode_can(1 << 8 | 0, b"", extended=True)  # IDENTIFY is never extended


def test_dlc_and_seq_byte() -> None:
    for s in MESSAGES:
        assert can_dlc(s.id) <= 8
    arb, data = encode_can(make("MOVE_ABS", position=1e-7, seq=9, node=3))
    assert arb == 3 << 5 | 13 and data == bytes([0xE8, 3, 0, 0, 9])
    back = decode_can(arb, data)
    assert back.seq == 9 and back.node == 3 and back["position"] == pytest.approx(1e-7)
    with pytest.raises(DecodeError, match="expected 5"):
        decode_can(arb, data[:-1])
    # every 5-bit message id is taken (31 = BOARD_TRUTH): on CAN a wrong length is what is left
    with pytest.raises(DecodeError, match="BOARD_TRUTH: payload is 0 bytes, expected 8"):
        decode_can(31, b"")
    with pytest.raises(DecodeError, match="not an 11-bit id"):
        decode_can(0x800, b"")


def test_dbc_loads_and_lists_every_message() -> None:
    assert len(DB.messages) == len(MESSAGES)
    for s in MESSAGES:
        m = DB.get_message_by_frame_id(s.id, force_extended_id=is_extended(s.id))
        assert m.name == s.name and m.length == can_dlc(s.id) and m.is_extended_frame == is_extended(s.id)
        names = [sig.name for sig in m.signals]
        expected = [f.name for f in s.fields] + (["seq"] if s.reliability is Reliability.COMMAND else [])
        assert names == expected


def test_dbc_expands_nodes_on_request() -> None:
    db = cantools.database.load_string(generate_dbc(nodes=(1, 2)), "dbc")
    assert db.get_message_by_frame_id(can_id(2, 13)).name == "N2_MOVE_ABS"


def _check_parity(msg: Message) -> None:
    s = msg.spec
    arb, data = encode_can(msg)
    ext = is_extended(s.id)
    dbm = DB.get_message_by_frame_id(arb & (0xFF if ext else 0x1F), force_extended_id=ext)
    # ours -> cantools
    decoded = dbm.decode(data, decode_choices=False, scaling=True)
    expected = _plain(dict(msg.values))
    if s.reliability is Reliability.COMMAND:
        expected["seq"] = msg.seq
    assert decoded == expected
    # cantools -> ours
    encoded = dbm.encode(expected, scaling=True, strict=True)
    assert bytes(encoded) == data
    back = decode_can(arb, bytes(encoded), extended=ext)
    assert back.values == msg.values


@pytest.mark.parametrize("name", IDS)
def test_cantools_parity_at_the_edges(name: str) -> None:
    for which in range(3):
        _check_parity(example_message(BY_NAME[name], which, seq=200 + which, node=5))


@pytest.mark.parametrize("name", IDS)
@given(data=st.data())
def test_cantools_parity_over_full_ranges(name: str, data: st.DataObject) -> None:
    s = BY_NAME[name]
    values = data.draw(values_strategy(s))
    seq = data.draw(st.integers(0, 255))
    node = data.draw(st.integers(0, MAX_NODE))
    _check_parity(Message(name, values, seq, node))
