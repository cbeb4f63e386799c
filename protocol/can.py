"""CAN mapping: one message = one classic CAN frame.

Messages 0..31 use 11-bit standard identifiers, ``arbitration_id = node_id << 5 | msg_id``
(6-bit node 0..63, 5-bit message id, as ODrive's CAN Simple). Messages 32..255 (the
session messages and later additions: the 5-bit space is full) use 29-bit extended
identifiers, ``arbitration_id = node_id << 8 | msg_id``; a frame's IDE bit tells the two
apart, so the ranges never collide and every standard identifier keeps its meaning. The node id is always the *device's* (the firmware axis on the host
bus, the board on the board bus): a commander addresses device N with N's id and device N
answers with its own, and because every message has a fixed direction each identifier
has exactly one transmitter, as CAN arbitration requires.

The data field is the message payload (:mod:`protocol.messages`, little endian) followed,
for COMMAND messages only, by one sequence byte, so commands are deduplicated on CAN as on
serial links (every COMMAND payload is at most 7 bytes for this reason). Other messages
carry no sequence number on CAN (``seq`` decodes as 0). No FD, no remote frames.
"""

from __future__ import annotations

from protocol.enums import ErrorCode
from protocol.errors import DecodeError, EncodeError
from protocol.messages import BY_ID, MAX_MSG_ID, Message, Reliability, spec

__all__ = [
    "NODE_BITS", "MSG_BITS", "EXT_MSG_BITS", "MAX_NODE", "MAX_STANDARD_MSG_ID", "can_id", "is_extended",
    "split_can_id", "can_dlc", "encode_can", "decode_can",
]

MSG_BITS = 5
#: message-id bits of an extended (29-bit) identifier
EXT_MSG_BITS = 8
NODE_BITS = 6
MAX_NODE = (1 << NODE_BITS) - 1
#: the last message id with an 11-bit standard identifier
MAX_STANDARD_MSG_ID = (1 << MSG_BITS) - 1


def is_extended(msg_id: int) -> bool:
    """Whether message ``msg_id`` travels with a 29-bit extended identifier (ids 32..255)."""
    return msg_id > MAX_STANDARD_MSG_ID


def can_id(node: int, msg_id: int) -> int:
    """Identifier of message ``msg_id`` (0..255) for node ``node`` (0..63): 11-bit
    ``node << 5 | msg_id`` for ids 0..31, 29-bit ``node << 8 | msg_id`` above."""
    if not 0 <= node <= MAX_NODE:
        raise EncodeError(f"CAN node id {node!r} outside [0, {MAX_NODE}]")
    if not 0 <= msg_id <= MAX_MSG_ID:
        raise EncodeError(f"message id {msg_id!r} outside [0, {MAX_MSG_ID}]")
    if msg_id > MAX_STANDARD_MSG_ID:
        return node << EXT_MSG_BITS | msg_id
    return node << MSG_BITS | msg_id


def split_can_id(arbitration_id: int, extended: bool = False) -> tuple[int, int]:
    """``(node, msg_id)`` of an identifier (``extended``: a 29-bit one)."""
    if extended:
        return arbitration_id >> EXT_MSG_BITS & MAX_NODE, arbitration_id & MAX_MSG_ID
    return arbitration_id >> MSG_BITS & MAX_NODE, arbitration_id & MAX_STANDARD_MSG_ID


def can_dlc(msg_id: int) -> int:
    """Data length of message ``msg_id`` on CAN (payload plus the COMMAND seq byte)."""
    s = spec(msg_id)
    return s.size + (s.reliability is Reliability.COMMAND)


def encode_can(msg: Message, node: int | None = None) -> tuple[int, bytes]:
    """``(arbitration_id, data)`` of ``msg`` (``node`` defaults to ``msg.node``)."""
    s = spec(msg.name)
    data = s.encode(msg.values) if msg.payload is None else msg.payload
    if s.reliability is Reliability.COMMAND:
        if not 0 <= msg.seq <= 0xFF:
            raise EncodeError(f"{msg.name}: seq {msg.seq!r} outside [0, 255]")
        data += bytes((msg.seq,))
    return can_id(msg.node if node is None else node, s.id), data


def decode_can(arbitration_id: int, data: bytes | bytearray, extended: bool = False) -> Message:
    """Decode a CAN frame (``extended``: its IDE bit). Raises :class:`DecodeError` (``code`` =
    NACK reason)."""
    if extended:
        if not 0 <= arbitration_id <= (MAX_NODE << EXT_MSG_BITS | MAX_MSG_ID):
            raise DecodeError(f"CAN id 0x{arbitration_id:x} is not a stickslip extended id", ErrorCode.UNKNOWN_MESSAGE)
    elif not 0 <= arbitration_id <= 0x7FF:
        raise DecodeError(f"CAN id 0x{arbitration_id:x} is not an 11-bit id", ErrorCode.UNKNOWN_MESSAGE)
    node, msg_id = split_can_id(arbitration_id, extended)
    s = BY_ID.get(msg_id)
    if s is None or is_extended(msg_id) != extended:
        raise DecodeError(f"unknown message id {msg_id} (CAN id 0x{arbitration_id:03x})", ErrorCode.UNKNOWN_MESSAGE)
    seq = 0
    if s.reliability is Reliability.COMMAND:
        if len(data) != s.size + 1:
            raise DecodeError(
                f"{s.name}: CAN data is {len(data)} bytes, expected {s.size + 1}", ErrorCode.BAD_LENGTH
            )
        seq = data[-1]
        data = data[:-1]
    return Message(s.name, s.decode(bytes(data)), seq, node)
