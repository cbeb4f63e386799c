"""The message table: the single source of truth of the stickslip wire protocol.

Every message is declared once below (:data:`_TABLE`); the payload codecs, the CAN mapping
(:mod:`protocol.can`), the DBC file (:mod:`protocol.dbc`), the schema hash checked at the
handshake and the tables of ``PROTOCOL.md`` (:mod:`protocol.doc`) are all derived from it.

Conventions (SPEC §4):

* every payload fits one classic CAN frame (at most 8 bytes; reliable commands at most 7,
  because CAN carries their sequence number in one extra byte), little endian;
* each field has a wire type (``u8 i8 u16 i16 u32 i32 u64 i64 f32``, or a sub-byte bit field
  ``b1`` / ``uN`` with N < 8, packed LSB first into one byte), an engineering unit, a scale
  (engineering value = raw * scale), and an engineering range ``[minimum, maximum]``;
* encoding refuses a value outside its range (no silent clamping) with an
  :class:`~protocol.errors.EncodeError` naming message and field; decoding refuses a raw
  value outside the range or an unknown enum value with a :class:`~protocol.errors.DecodeError`
  whose ``code`` is the :class:`~protocol.enums.ErrorCode` a receiver answers with;
* positions are i32 in units of 0.1 nm (range +-0.2 m of the +-214.7 mm the type allows).

Ids 0..3 (IDENTIFY, IDENTIFY_REPLY, ACK, NACK) are frozen: their ids and layouts never
change, so that two peers with different tables can still tell each other so.
"""

from __future__ import annotations

import hashlib
import re
import struct
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from enum import Enum, IntEnum, IntFlag
from types import MappingProxyType
from typing import Any

from protocol.codegen import flag_mask, generate, save_code_cache
from protocol.enums import (
    Access,
    BoardFault,
    BoardMode,
    ErrorCode,
    GeneratorState,
    Mode,
    SessionReason,
    SessionRequest,
    StatusFlag,
    TimingItem,
    TimingTask,
)
from protocol.errors import DecodeError, EncodeError
from protocol.framing import (
    CRC_C,
    CRC_INIT,
    CRC_TABLE,
    MIN_FRAME,
    SOF,
    Frame,
    NeedMore,
    Skip,
    encode_frame,
    parse_frame,
)

__all__ = [
    "PROTOCOL_VERSION",
    "MAX_PAYLOAD",
    "MAX_MSG_ID",
    "Role",
    "Direction",
    "Reliability",
    "Field",
    "MessageSpec",
    "Message",
    "MESSAGES",
    "BY_ID",
    "BY_NAME",
    "SCHEMA_HASH",
    "spec",
    "make",
    "encode",
    "frame_message",
    "decode",
    "decode_frame",
    "schema_text",
    "POSITION_SCALE_M",
    "VOLT_SCALE_V",
]

#: bumped when the framing or the meaning of the frozen messages changes
PROTOCOL_VERSION = 1
#: classic CAN payload: the hard upper bound of every message
MAX_PAYLOAD = 8
#: message ids are one byte on serial links; on CAN ids 0..31 take 11-bit identifiers
#: ``node_id << 5 | msg_id`` and ids 32..255 29-bit ones ``node_id << 8 | msg_id`` (protocol.can)
MAX_MSG_ID = 255
#: position fixed point: 0.1 nm per count, i32 -> +-214.7 mm
POSITION_SCALE_M = 1e-10
#: voltage fixed point of DC commands and samples
VOLT_SCALE_V = 0.005

Value = int | float | bool


class Role(IntEnum):
    """Who an endpoint is; carried by IDENTIFY / IDENTIFY_REPLY."""

    HOST = 0  #: the host (CLI / Python client)
    FIRMWARE = 1  #: the controller firmware
    BOARD = 2  #: the (virtual) driver board


class Direction(IntFlag):
    """Which way a message travels. A message may be used on both links (e.g. ACK)."""

    HOST_TO_FW = 1
    FW_TO_HOST = 2
    FW_TO_BOARD = 4
    BOARD_TO_FW = 8
    #: the virtual board to a simulation observer (a host-side judge or test, on its own
    #: link): SIMULATION ONLY. It carries the emulator's ground truth, which a real board
    #: cannot know; a real board need not implement it and the firmware never sees it.
    BOARD_TO_OBSERVER = 16

    def describe(self) -> str:
        """``"host->fw, fw->board"`` style text for docs."""
        names = {
            Direction.HOST_TO_FW: "host->fw",
            Direction.FW_TO_HOST: "fw->host",
            Direction.FW_TO_BOARD: "fw->board",
            Direction.BOARD_TO_FW: "board->fw",
            Direction.BOARD_TO_OBSERVER: "board->observer",
        }
        return ", ".join(text for bit, text in names.items() if self & bit)

    @property
    def simulation_only(self) -> bool:
        """Only a simulation has this message (it goes to an observer): real devices skip it."""
        return bool(self & Direction.BOARD_TO_OBSERVER)


class Reliability(Enum):
    """Delivery class of a message (see PROTOCOL.md, "Reliability")."""

    #: acknowledged by ACK/NACK, retransmitted on timeout, executed once (sequence numbers)
    COMMAND = "command"
    #: answered by its reply message(s) (or a NACK); the requester repeats it on timeout;
    #: it must therefore be idempotent
    REQUEST = "request"
    #: a setpoint stream: not acknowledged, sent on every change and refreshed periodically
    #: (repeats are no-ops), latest wins
    STREAM = "stream"
    #: an answer (reply, ack, nack): never acknowledged, never retransmitted
    REPLY = "reply"
    #: periodic telemetry: unreliable, latest wins
    TELEMETRY = "telemetry"


_INT_TYPES: dict[str, tuple[str, int, int]] = {
    "u8": ("B", 0, 0xFF),
    "i8": ("b", -0x80, 0x7F),
    "u16": ("H", 0, 0xFFFF),
    "i16": ("h", -0x8000, 0x7FFF),
    "u32": ("I", 0, 0xFFFF_FFFF),
    "i32": ("i", -0x8000_0000, 0x7FFF_FFFF),
    "u64": ("Q", 0, 0xFFFF_FFFF_FFFF_FFFF),
    "i64": ("q", -0x8000_0000_0000_0000, 0x7FFF_FFFF_FFFF_FFFF),
}
_INTEGER_UNITS = frozenset({"", "count", "ns", "us"})
_FLOAT32_MAX = 3.4028234663852886e38
_BITS_RE = re.compile(r"^(?:b1|u([1-7]))$")


_EnumClass = type[IntEnum] | type[IntFlag]


@dataclass(frozen=True)
class Field:
    """One payload field.

    ``type``: wire type; ``unit``: engineering unit of the decoded value; ``scale``: engineering
    value per raw count (1 for plain integers); ``minimum``/``maximum``: engineering range
    (default: what the wire type can carry); ``enum``: an ``IntEnum`` (value must be a member)
    or ``IntFlag`` (only defined bits) the raw value is decoded to; ``doc``: meaning.
    """

    name: str
    type: str
    unit: str = ""
    scale: float = 1.0
    minimum: float | None = None
    maximum: float | None = None
    doc: str = ""
    enum: _EnumClass | None = None

    # --- derived facts -------------------------------------------------------------
    @property
    def bits(self) -> int:
        """Width on the wire in bits."""
        if self.type == "f32":
            return 32
        if self.type in _INT_TYPES:
            return int(self.type[1:])
        m = _BITS_RE.match(self.type)
        if not m:
            raise ValueError(f"field {self.name}: unknown wire type {self.type!r}")
        return 1 if self.type == "b1" else int(m.group(1))

    @property
    def is_bitfield(self) -> bool:
        """Sub-byte field packed with its neighbours into one byte."""
        return self.bits < 8

    @property
    def signed(self) -> bool:
        return self.type.startswith("i") or self.type == "f32"

    @property
    def kind(self) -> str:
        """``float`` (f32), ``scaled`` (fixed point), ``bool``, ``enum``, ``flags`` or ``int``."""
        if self.type == "f32":
            return "float"
        if self.type == "b1":
            return "bool"
        if self.enum is not None:
            return "flags" if issubclass(self.enum, IntFlag) else "enum"
        # counts, ids, times in integer units are integers; any other quantity is a real
        # number rounded to the nearest raw count (a ramp rate of 1e6 V/s need not be an int)
        return "int" if self.scale == 1.0 and self.unit in _INTEGER_UNITS else "scaled"

    def raw_limits(self) -> tuple[int, int]:
        """Smallest and largest raw value the wire type can carry."""
        if self.type in _INT_TYPES:
            _, lo, hi = _INT_TYPES[self.type]
            return lo, hi
        return 0, (1 << self.bits) - 1

    @property
    def lo(self) -> float:
        """Engineering minimum (explicit or the wire type's)."""
        if self.minimum is not None:
            return self.minimum
        if self.type == "f32":
            return -_FLOAT32_MAX
        return self.raw_limits()[0] * self.scale

    @property
    def hi(self) -> float:
        """Engineering maximum (explicit or the wire type's)."""
        if self.maximum is not None:
            return self.maximum
        if self.type == "f32":
            return _FLOAT32_MAX
        if self.kind == "flags":
            assert self.enum is not None
            return float(flag_mask(self.enum))
        return self.raw_limits()[1] * self.scale

    def raw_range(self) -> tuple[int, int]:
        """Raw values a valid engineering value encodes to (integer types only)."""
        tlo, thi = self.raw_limits()
        # exact integers where no explicit bound is given: u64 does not survive a float
        rlo = tlo if self.minimum is None else round(self.minimum / self.scale)
        if self.kind == "flags":
            assert self.enum is not None
            rhi = flag_mask(self.enum)
        else:
            rhi = thi if self.maximum is None else round(self.maximum / self.scale)
        return rlo, rhi




@dataclass(slots=True)
class Message:
    """A decoded (or to-be-encoded) message: name, engineering-unit field values, and the
    link-level ``seq`` (serial frame sequence / CAN seq byte) and ``node`` (CAN node id).

    Treat it as immutable (it is not frozen only because frozen dataclasses construct
    several times slower, and the lock-step loop builds a few per 50 us tick)."""

    name: str
    values: Mapping[str, Any]
    seq: int = 0
    node: int = 0
    #: the encoded payload when known (set by :func:`make` and :func:`decode`): a link sends
    #: it as it is, so a message is encoded once
    payload: bytes | None = field(default=None, compare=False, repr=False)

    @property
    def spec(self) -> MessageSpec:
        return BY_NAME[self.name]

    @property
    def id(self) -> int:
        return BY_NAME[self.name].id

    def __getitem__(self, key: str) -> Any:
        return self.values[key]

    def __getattr__(self, key: str) -> Any:
        # field access as attributes (msg.position); only called for unknown attributes
        if key.startswith("_"):
            raise AttributeError(key)
        try:
            return object.__getattribute__(self, "values")[key]
        except (KeyError, AttributeError):
            raise AttributeError(f"{object.__getattribute__(self, 'name')} has no field {key!r}") from None

    def with_seq(self, seq: int) -> Message:
        return Message(self.name, self.values, seq, self.node, self.payload)

    def __str__(self) -> str:
        body = ", ".join(f"{k}={_show(v)}" for k, v in self.values.items())
        return f"{self.name}({body})"


@dataclass(frozen=True)
class MessageSpec:
    """One row of the message table.

    ``replies``: for a REQUEST, the reply message names in the order they are sent.
    """

    id: int
    name: str
    direction: Direction
    reliability: Reliability
    fields: tuple[Field, ...]
    doc: str
    replies: tuple[str, ...] = ()
    # generated codec (protocol.codegen), filled in right after the table
    pack: Callable[..., bytes] = field(init=False, repr=False, compare=False)
    """``pack(v0, v1, ...)``: payload bytes of the field values, positional in table order."""
    encode: Callable[[Mapping[str, Any]], bytes] = field(init=False, repr=False, compare=False)
    """``encode(values)``: payload bytes of ``values`` (engineering units). Raises :class:`EncodeError`."""
    frame: Callable[..., bytes] = field(init=False, repr=False, compare=False)
    """``frame(seq, v0, v1, ...)``: the whole serial frame (protocol.framing) in one call."""
    frame_values: Callable[[int, Mapping[str, Any]], bytes] = field(init=False, repr=False, compare=False)
    """``frame_values(seq, values)``: the whole serial frame of ``values`` (engineering units)."""
    decode: Callable[[bytes | bytearray | memoryview], dict[str, Any]] = field(init=False, repr=False,
                                                                               compare=False)
    """``decode(payload)``: field values in engineering units. Raises :class:`DecodeError` (with ``code``)."""
    decode_message: Callable[[bytes | bytearray | memoryview, int, int], Message] = field(
        init=False, repr=False, compare=False)
    """``decode_message(payload, seq, node)``: :meth:`decode` into a :class:`Message` in one call."""
    source: str = field(init=False, repr=False, compare=False)
    """The generated Python source of the five functions above."""
    _struct: struct.Struct = field(init=False, repr=False, compare=False)
    _names: frozenset[str] = field(init=False, repr=False, compare=False)
    _offsets: tuple[int, ...] = field(init=False, repr=False, compare=False)

    @property
    def size(self) -> int:
        """Payload length in bytes."""
        return self._struct.size

    @property
    def field_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    def bit_offsets(self) -> tuple[int, ...]:
        """Start bit of every field (LSB of byte 0 is bit 0), in table order."""
        return self._offsets

    def explain_keys(self, values: Mapping[str, Any]) -> None:
        """Raise the :class:`EncodeError` that says which field names are missing or unknown."""
        missing = [n for n in self.field_names if n not in values]
        unknown = [k for k in values if k not in self._names]
        parts = []
        if missing:
            parts.append("missing field(s) " + ", ".join(missing))
        if unknown:
            parts.append("unknown field(s) " + ", ".join(map(str, unknown)))
        expected = ", ".join(self.field_names) or "none"
        raise EncodeError(f"{self.name}: {'; '.join(parts) or 'bad values'} (fields: {expected})")


def _compile(m: MessageSpec) -> None:
    gen = generate(m, Message)
    for name in ("pack", "encode", "frame", "frame_values", "decode", "decode_message", "source"):
        object.__setattr__(m, name, getattr(gen, name))
    object.__setattr__(m, "_struct", gen.struct)
    object.__setattr__(m, "_names", frozenset(m.field_names))
    object.__setattr__(m, "_offsets", gen.offsets)


# --------------------------------------------------------------------------------------
# the table
# --------------------------------------------------------------------------------------
H2F, F2H, F2B, B2F = Direction.HOST_TO_FW, Direction.FW_TO_HOST, Direction.FW_TO_BOARD, Direction.BOARD_TO_FW
CMD, REQ, STREAM, REPLY, TLM = (
    Reliability.COMMAND,
    Reliability.REQUEST,
    Reliability.STREAM,
    Reliability.REPLY,
    Reliability.TELEMETRY,
)


def _position(name: str, doc: str) -> Field:
    return Field(name, "i32", "m", POSITION_SCALE_M, -0.2, 0.2, doc + " (0.1 nm per count)")


def _identity_fields() -> tuple[Field, ...]:
    return (
        Field("protocol_version", "u8", doc="framing / frozen-message version, currently 1"),
        Field("schema_hash", "u32", doc="first 4 bytes (big endian) of SHA-256 over the canonical message table"),
        Field("role", "u8", enum=Role, doc="sender's role"),
        Field("node_id", "u8", minimum=0, maximum=63, doc="sender's node id (CAN node; 0 on serial)"),
    )


_SAW_FIELDS = (
    Field("amplitude", "i16", "V", 0.01, -300.0, 300.0,
          "signed amplitude (sign = direction of the slow rise); the board clamps to +-150 V"),
    Field("frequency", "u32", "Hz", 0.001, 0.0, 50_000.0, "sawtooth frequency; 0 holds at 0 V"),
    Field("rise_fraction", "u8", "", 0.005, 0.0, 1.0, "share of each period spent rising"),
)

_TABLE: tuple[MessageSpec, ...] = (
    # ---- frozen: handshake and acknowledgements ------------------------------------
    MessageSpec(0, "IDENTIFY", H2F | F2B, REQ, _identity_fields(),
                "Handshake request carrying the requester's identity; answered by IDENTIFY_REPLY "
                "(and by NACK SCHEMA_MISMATCH if the hashes differ). Resets the receiver's "
                "command sequence state.", replies=("IDENTIFY_REPLY",)),
    MessageSpec(1, "IDENTIFY_REPLY", F2H | B2F, REPLY, _identity_fields(),
                "Handshake answer: the responder's identity. The requester refuses a peer whose "
                "protocol_version or schema_hash differs from its own."),
    MessageSpec(2, "ACK", F2H | B2F, REPLY, (
        Field("ref_seq", "u8", doc="sequence number of the acknowledged command"),
        Field("ref_id", "u8", maximum=MAX_MSG_ID, doc="message id of the acknowledged command"),
    ), "Positive acknowledgement of a COMMAND: it was executed (or, for a duplicate, had been)."),
    MessageSpec(3, "NACK", F2H | B2F, REPLY, (
        Field("ref_seq", "u8", doc="sequence number of the refused frame"),
        Field("ref_id", "u8", doc="message id of the refused frame (any value: may be unknown)"),
        Field("error", "u8", enum=ErrorCode, doc="why (stable ErrorCode)"),
        Field("field_index", "u8", doc="index of the offending field in the message, 255 = none"),
    ), "Negative acknowledgement of a COMMAND or REQUEST: refused, nothing was applied."),
    # ---- liveness ---------------------------------------------------------------------
    MessageSpec(4, "HEARTBEAT", F2H | B2F, TLM, (
        Field("uptime", "u32", "s", 0.001, 0.0, 0xFFFF_FFFF * 0.001, "sender uptime (wraps after 49.7 days)"),
        Field("mode", "u8", doc="firmware: Mode; board: BoardMode"),
        Field("flags", "u16", doc="firmware: StatusFlag bits; board: BoardFault bits"),
    ), "Periodic liveness message of a device (default every 100 ms)."),
    # ---- board commands (firmware -> board) ---------------------------------------------
    MessageSpec(5, "DRIVE_DC", F2B, STREAM, (
        Field("volts", "i32", "V", VOLT_SCALE_V, -300.0, 300.0,
              "target output; wider than +-150 V on purpose: the board clamps and counts"),
        Field("ramp_time", "u32", "s", 1e-9, 0.0, 1.0, "reach the target linearly over this time; 0 = at the slew limit"),
    ), "DC (fine) output command; takes effect at once from the present output, also while a sawtooth runs (stop the sawtooth first for a bumpless hand-over)."),
    MessageSpec(6, "DRIVE_SAWTOOTH", F2B, STREAM, _SAW_FIELDS + (
        Field("leased", "b1", doc="the drive carries a lease of its own (lease_end); false: the board's "
                                  "drive_lease_periods applies, with LEASE"),
        Field("lease_end", "u7", "periods", doc="the completed-period count (mod 128) at which the generator parks "
                                               "at 0 V until the next drive, no fault; read within +-64 of the "
                                               "board's count (at or behind it: no new period starts)"),
    ), "Run the board's sawtooth generator; new parameters take effect at the next period boundary. A drive "
       "is a lease: with `leased`, no period starts once the board's period count has reached `lease_end`."),
    MessageSpec(7, "DRIVE_STOP", F2B, CMD, (
        Field("ramp_rate", "u32", "V/s", 1.0, 1.0, 1e8, "slope of the ramp of a DC level to 0 V"),
    ), "Stop: a sawtooth ends its period at 0 V; a DC level ramps to 0 V at ramp_rate."),
    MessageSpec(8, "ADVANCE", F2B, REQ, (
        Field("time_ns", "u64", "ns", doc="board time to integrate the plant to (lock-step); ignored in wall-clock mode"),
    ), "Advance the board to time_ns and sample the interferometer there; answered by BOARD_SAMPLE.",
        replies=("BOARD_SAMPLE",)),
    MessageSpec(9, "BOARD_SAMPLE", B2F, REPLY, (
        Field("counts", "i32", "count", doc="interferometer position in counts of 1.24 nm"),
        Field("voltage", "i16", "V", VOLT_SCALE_V, -160.0, 160.0, "amplifier output at the sample instant"),
        Field("periods", "u8", doc="sawtooth periods completed (run to their end at 0 V) since power-up, "
                                   "modulo 256; unwrap with BOARD_COUNTERS.period_count"),
        Field("valid", "b1", doc="false on an interferometer dropout"),
        Field("generator", "u2", enum=GeneratorState,
              doc="sawtooth generator: IDLE, PRE_RAMP (DC level to 0 V first), RUNNING, FINISHING (last period)"),
        Field("faults", "u4", enum=BoardFault, doc="BoardFault bits"),
        Field("index", "b1", doc="low bit of the reference mark's crossing counter: it toggles at each "
                                 "crossing (BOARD_INDEX has the counter and the latched count)"),
    ), "Interferometer sample at the time of the ADVANCE it answers, with the generator's state and the "
       "index bit; a wall-clock board started with a sample rate also sends it unrequested, on its own "
       "sample clock (seq: a free-running sample counter, modulo 256; latest wins). The slip count is not "
       "here: a real board cannot sense slips (BOARD_COUNTERS carries the emulator's)."),
    MessageSpec(10, "GET_BOARD_STATUS", F2B, REQ, (), "Ask for BOARD_STATUS, BOARD_COUNTERS and BOARD_INDEX.",
                replies=("BOARD_STATUS", "BOARD_COUNTERS", "BOARD_INDEX")),
    MessageSpec(11, "BOARD_STATUS", B2F, REPLY, (
        Field("mode", "u8", enum=BoardMode, doc="what the amplifier is doing"),
        Field("faults", "u8", enum=BoardFault, doc="BoardFault bits (CLAMPED is cleared by this read)"),
        Field("clamp_count", "u16", doc="commands clamped to +-150 V, modulo 65536"),
        Field("generator", "u8", enum=GeneratorState, doc="sawtooth generator state, as on BOARD_SAMPLE"),
    ), "Board status, part 1 (followed by BOARD_COUNTERS)."),
    MessageSpec(12, "CLEAR_BOARD_FAULT", F2B, CMD, (), "Clear latched board faults (WATCHDOG, SENSOR)."),
    # ---- firmware commands (host -> firmware) -------------------------------------------
    MessageSpec(13, "MOVE_ABS", H2F, CMD, (_position("position", "absolute target"),),
                "Move to an absolute position (modes FINE, COARSE, AUTO). Answered by MOVE_STARTED then ACK, "
                "or by NACK."),
    MessageSpec(14, "MOVE_REL", H2F, CMD, (_position("distance", "signed distance from the present target"),),
                "Move by a distance relative to the present target. Answered by MOVE_STARTED then ACK, or by "
                "NACK."),
    MessageSpec(15, "STOP", H2F, CMD, (), "Stop the move and hold the present position."),
    MessageSpec(16, "ESTOP", H2F, CMD, (),
                "Emergency stop: ramp the output to 0 V at safety.stop_ramp_rate and latch ESTOP/FAULT."),
    MessageSpec(17, "CLEAR_FAULT", H2F, CMD, (), "Clear a latched fault or emergency stop; the mode becomes IDLE."),
    MessageSpec(18, "SET_MODE", H2F, CMD, (Field("mode", "u8", enum=Mode, doc="requested mode"),),
                "Change the control mode (FAULT cannot be requested)."),
    MessageSpec(19, "OPEN_LOOP_DC", H2F, CMD, (
        Field("volts", "i16", "V", VOLT_SCALE_V, -160.0, 160.0, "DC output; the firmware refuses beyond its voltage limit"),
        Field("ramp_time", "u32", "s", 1e-9, 0.0, 1.0, "ramp time to the new level"),
    ), "Open-loop DC output (mode OPEN_LOOP)."),
    MessageSpec(20, "OPEN_LOOP_SAWTOOTH", H2F, CMD, _SAW_FIELDS, "Open-loop sawtooth (mode OPEN_LOOP)."),
    MessageSpec(21, "GET_PARAM", H2F, REQ, (Field("param_id", "u16", doc="id from the parameter table"),),
                "Read a parameter; answered by PARAM_VALUE, or NACK UNKNOWN_PARAM.", replies=("PARAM_VALUE",)),
    MessageSpec(22, "PARAM_VALUE", F2H, REPLY, (
        Field("param_id", "u16", doc="id from the parameter table"),
        Field("value", "f32", doc="value in the parameter's unit"),
    ), "A parameter's present value."),
    MessageSpec(23, "SET_PARAM", H2F, CMD, (
        Field("param_id", "u16", doc="id from the parameter table"),
        Field("value", "f32", doc="new value in the parameter's unit"),
    ), "Write a parameter; NACK UNKNOWN_PARAM / READ_ONLY / OUT_OF_RANGE leaves it unchanged."),
    MessageSpec(24, "GET_STATUS", H2F, REQ, (), "Ask for STATUS, STATUS_TARGET and STATUS_COUNTERS (in this order).",
                replies=("STATUS", "STATUS_TARGET", "STATUS_COUNTERS")),
    MessageSpec(25, "STATUS", F2H, REPLY, (
        _position("position", "measured position"),
        Field("mode", "u8", enum=Mode, doc="control mode"),
        Field("flags", "u16", enum=StatusFlag, doc="StatusFlag bits"),
        Field("last_error", "u8", enum=ErrorCode, doc="code of the most recent NACK or fault, OK if none"),
    ), "Firmware status, part 1."),
    MessageSpec(26, "STATUS_TARGET", F2H, REPLY, (
        _position("target", "present target"),
        Field("voltage", "i16", "V", VOLT_SCALE_V, -160.0, 160.0, "commanded output (DC level or sawtooth amplitude)"),
        Field("frequency", "u16", "Hz", doc="sawtooth frequency, 0 in DC"),
    ), "Firmware status, part 2."),
    MessageSpec(27, "STATUS_COUNTERS", F2H, REPLY, (
        Field("slip_events", "u16", doc="contact slips reported by the board, modulo 65536"),
        Field("faults", "u16", doc="faults latched since power-up, modulo 65536"),
        Field("tick_overruns", "u16", doc="missed ticks, modulo 65536"),
        Field("moves_done", "u16", doc="moves completed (on target), modulo 65536"),
    ), "Firmware status, part 3: wrapping counters (compare differences modulo 2^16)."),
    MessageSpec(28, "TELEMETRY", F2H, TLM, (
        Field("time_us", "u32", "us", doc="firmware time of the sample, wraps every 71.6 min"),
        _position("position", "measured position"),
    ), "Telemetry sample, part 1 (followed immediately by TELEMETRY_AUX)."),
    MessageSpec(29, "TELEMETRY_AUX", F2H, TLM, (
        Field("time_tag", "u8", doc="time_us mod 256 of the TELEMETRY it completes"),
        _position("target", "target"),
        Field("voltage", "i16", "V", VOLT_SCALE_V, -160.0, 160.0,
              "commanded output (DC level, or the sawtooth's amplitude: never a sample of the sawtooth)"),
        Field("mode", "u8", enum=Mode, doc="control mode"),
    ), "Telemetry sample, part 2; pair it with the TELEMETRY whose time_us mod 256 equals time_tag."),
    MessageSpec(30, "BOARD_COUNTERS", B2F, REPLY, (
        Field("slip_count", "u32", doc="contact slips since power-up, modulo 2^32 (the emulator's: a real "
                                       "board may report 0)"),
        Field("period_count", "u32", doc="sawtooth periods completed since power-up, modulo 2^32 "
                                         "(BOARD_SAMPLE.periods is its low byte)"),
    ), "Board status, part 2: the running counters."),
    # ---- simulation only (board -> observer) --------------------------------------------
    MessageSpec(31, "BOARD_TRUTH", Direction.BOARD_TO_OBSERVER, TLM, (
        Field("time_us", "u32", "us", doc="board time of the sample, wraps every 71.6 min"),
        _position("position", "true body position w + x_sub (contact slip + sub-step deflection)"),
    ), "Simulation only: the virtual board's ground truth, streamed to an observer (a host-side judge) "
       "on its own link after IDENTIFY, at a fixed period of board time. A real board need not implement "
       "it and the firmware never uses it: closed-loop figures are judged on it (SPEC section 6)."),
    MessageSpec(39, "BOARD_SILENCE", Direction.BOARD_TO_OBSERVER, TLM, (
        Field("time_us", "u32", "us", doc="board time of the total, wraps every 71.6 min"),
        Field("silent_us", "u32", "us", doc="board time, summed since the observer port opened, of the gaps "
                                            "between commands longer than the board's silence threshold "
                                            "T = max(2 ms, 4 sample periods), each less T / 2; wraps likewise"),
    ), "Simulation only, wall clock: how long the firmware's commands were missing (a firmware, or the "
       "board itself, that got no CPU), sent to the observer before the BOARD_TRUTH of the same instant "
       "whenever the total has grown. A wall-clock judge extends a segment's timeout by the silent time "
       "within it, as the lock-step judge adds the stalls it injects (virtual_board/observer.py)."),
    # ---- sessions and access (host <-> firmware; extended CAN ids) ----------------------
    MessageSpec(32, "SESSION", H2F, CMD, (
        Field("token_lo", "u32", doc="the stack's token, low 32 bits (0 where the firmware requires none)"),
        Field("token_hi", "u16", doc="the stack's token, high 16 bits"),
        Field("request", "u8", enum=SessionRequest, doc="what the connection asks for"),
    ), "Open or change this connection's session: present the token and ask to observe, take control, "
       "take over, release, or enter or leave the engineering level. A wrong token is NACKed "
       "TOKEN_REQUIRED and the connection closed; CONTROL while another client controls is NACKed "
       "CONTROL_HELD. Answered by SESSION_STATE then ACK, or by NACK."),
    MessageSpec(33, "SESSION_STATE", F2H, TLM, (
        Field("access", "u8", enum=Access, doc="what this connection may do now"),
        Field("engineering", "u8", maximum=1, doc="1: this connection holds the engineering level"),
        Field("reason", "u8", enum=SessionReason, doc="why this was sent"),
        Field("clients", "u8", doc="host connections the firmware serves now"),
    ), "This connection's access, sent after each change: the answer to SESSION, control granted by a "
       "first command, or control taken over by another client (TAKEN_OVER)."),
    MessageSpec(40, "MOVE_STARTED", F2H, TLM, (
        Field("ref_seq", "u8", doc="sequence number of the MOVE_ABS or MOVE_REL it answers"),
        Field("moves_done", "u16", doc="moves completed before this one, modulo 65536 (STATUS_COUNTERS.moves_done)"),
        _position("target", "the move's absolute target"),
    ), "Sent right before the ACK of an accepted MOVE_ABS or MOVE_REL: the move's target and the count of moves "
       "done before it, so that a client needs no status read to start a move (the move is done once "
       "STATUS_COUNTERS.moves_done has passed this count, MOVING is clear and ON_TARGET set). A retransmitted "
       "command is ACKed again without it."),
    # ---- open-loop stepping by a count (attocube stepu/stepd, SmarAct step) -------------------
    MessageSpec(34, "OPEN_LOOP_STEPS", H2F, CMD, (
        Field("amplitude", "i16", "V", 0.01, -150.0, 150.0,
              "signed amplitude (sign = direction of the slow rise, as OPEN_LOOP_SAWTOOTH)"),
        Field("frequency", "u16", "Hz", 1.0, 1.0, 20_000.0, "step (sawtooth) frequency"),
        Field("count", "u16", "", 1.0, 1.0, 65_535.0, "sawtooth periods (steps) to run, then stop at 0 V"),
        Field("rise_fraction", "u8", "", 0.005, 0.5, 1.0, "share of each period spent rising"),
    ), "Open-loop stepping by a count (mode OPEN_LOOP): run exactly `count` sawtooth periods, then "
       "stop at 0 V. Counted on the board's completed periods (BOARD_SAMPLE.periods); exact while "
       "the frequency is at most half the tick rate."),
    # ---- referencing (PI FRF, SmarAct find-reference; PROTOCOL.md "Referencing") ---------
    MessageSpec(35, "REFERENCE", H2F, CMD, (
        Field("direction", "i8", minimum=-1, maximum=1,
              doc="+1 search forward, -1 backward, 0 both ways (forward first, then back past the start)"),
        _position("range", "search distance from the start, per direction, >= 0 (a negative one is NACKed "
                           "OUT_OF_RANGE); 0 = parameter reference.range"),
    ), "Find the reference mark (modes COARSE, AUTO): step at reference.speed until the board's index "
       "fires, zero the position on the count latched at the mark, set REFERENCED and hold there. MOVING "
       "while it runs; moves_done counts it when found. No index within the range: MOVE_FAILED with "
       "last_error REFERENCE_NOT_FOUND (the previous zero stays). Soft limits do not stop the search."),
    MessageSpec(38, "BOARD_INDEX", B2F, REPLY, (
        Field("crossings", "u32", doc="reference mark crossings since power-up, modulo 2^32 "
                                      "(BOARD_SAMPLE.index is its low bit)"),
        Field("latched", "i32", "count", doc="interferometer count latched at the last crossing: the mark's "
                                             "position in counts of 1.24 nm (0 before any)"),
    ), "Board status, part 3: the reference mark's index channel."),
    # ---- live timing of the firmware's executive (host <-> firmware; extended CAN ids) ----------
    MessageSpec(36, "GET_TIMING", H2F, REQ, (
        Field("page", "u8", doc="0: tick counts; 1: lateness; 2 + i: task i in priority order (NACK "
                                "OUT_OF_RANGE past the last task)"),
    ), "Ask for one page of the executive's live timing: four TIMING rows.",
        replies=("TIMING", "TIMING", "TIMING", "TIMING")),
    MessageSpec(37, "TIMING", F2H, REPLY, (
        Field("item", "u8", enum=TimingItem, doc="what value is"),
        Field("task", "u8", enum=TimingTask, doc="the task the row is about (EXECUTIVE: the whole tick)"),
        Field("value_lo", "u32", doc="value, low 32 bits (counts, or ns)"),
        Field("value_hi", "u16", doc="value, high 16 bits: 48-bit counters, never modulo 65536"),
    ), "One row of a GET_TIMING page: value = value_hi * 2^32 + value_lo."),
)

for _m in _TABLE:
    _compile(_m)
save_code_cache()  # the compiled codecs for the next process (protocol.codegen._CodeCache)

MESSAGES: tuple[MessageSpec, ...] = _TABLE
_BY_ID: dict[int, MessageSpec] = {m.id: m for m in _TABLE}  # plain dicts for the hot paths
_BY_NAME: dict[str, MessageSpec] = {m.name: m for m in _TABLE}
#: msg_id -> the message's generated ``decode_message`` (what :func:`decode_frame` calls)
_DECODE_MESSAGE: dict[int, Callable[[bytes, int, int], Message]] = {m.id: m.decode_message for m in _TABLE}
BY_ID: MappingProxyType[int, MessageSpec] = MappingProxyType(_BY_ID)
BY_NAME: MappingProxyType[str, MessageSpec] = MappingProxyType(_BY_NAME)


def _check_table() -> None:
    assert len(BY_ID) == len(_TABLE) and len(BY_NAME) == len(_TABLE), "duplicate message id or name"
    for m in _TABLE:
        assert 0 <= m.id <= MAX_MSG_ID, m.name
        assert re.fullmatch(r"[A-Z][A-Z0-9_]*", m.name), m.name
        limit = MAX_PAYLOAD - 1 if m.reliability is Reliability.COMMAND else MAX_PAYLOAD
        assert m.size <= limit, f"{m.name}: {m.size} bytes > {limit}"
        for r in m.replies:
            assert r in BY_NAME, f"{m.name}: unknown reply {r}"
        assert bool(m.replies) == (m.reliability is Reliability.REQUEST), m.name


_check_table()


def schema_text(messages: Iterable[MessageSpec] = _TABLE) -> str:
    """The canonical text the schema hash is computed over (one line per message and field).

    It covers what two peers must agree on to decode each other: ids, names, direction,
    reliability, and per field name, wire type, scale, range and the enum class name
    (enum member lists are append-only and not hashed).
    """
    lines = []
    for m in sorted(messages, key=lambda s: s.id):
        lines.append(f"{m.id} {m.name} {int(m.direction)} {m.reliability.value} {','.join(m.replies)}")
        for f in m.fields:
            enum = f.enum.__name__ if f.enum else "-"
            lines.append(f"  {f.name} {f.type} {f.scale!r} {f.lo!r} {f.hi!r} {enum}")
    return "\n".join(lines) + "\n"


def _schema_hash(text: str) -> int:
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "big")


#: first 4 bytes of SHA-256 of :func:`schema_text`, as a big-endian u32
SCHEMA_HASH: int = _schema_hash(schema_text())


def _show(v: Any) -> str:
    if isinstance(v, Enum):
        return f"{type(v).__name__}.{v.name}" if v.name else f"{type(v).__name__}({v.value})"
    if isinstance(v, float):
        return f"{v:.10g}"
    return repr(v)


def spec(key: str | int) -> MessageSpec:
    """Look a message up by name or id; :class:`EncodeError` names what was asked for."""
    s = _BY_NAME.get(key) if isinstance(key, str) else _BY_ID.get(key)
    if s is None:
        raise EncodeError(f"unknown message {key!r}")
    return s


def make(name: str, /, seq: int = 0, node: int = 0, **values: Any) -> Message:
    """Build a :class:`Message`, validating the values now (raises :class:`EncodeError`)."""
    return Message(name, values, seq, node, spec(name).encode(values))


def encode(msg: Message) -> tuple[int, bytes]:
    """``(msg_id, payload)`` of a message. Raises :class:`EncodeError`."""
    s = spec(msg.name)
    return s.id, s.encode(msg.values) if msg.payload is None else msg.payload


def frame_message(msg: Message) -> bytes:
    """The serial frame (:mod:`protocol.framing`) of ``msg``, its values validated and
    encoded once (its cached payload is used when it has one). Raises :class:`EncodeError`."""
    s = _BY_NAME.get(msg.name) or spec(msg.name)  # spec() raises the EncodeError
    payload = msg.payload
    if payload is None:
        return s.frame_values(msg.seq & 0xFF, msg.values)
    return encode_frame(msg.seq & 0xFF, s.id, payload)


def decode(msg_id: int, payload: bytes | bytearray | memoryview, seq: int = 0, node: int = 0) -> Message:
    """Decode a payload. Raises :class:`DecodeError` with ``code`` UNKNOWN_MESSAGE,
    BAD_LENGTH or OUT_OF_RANGE (the NACK a receiver sends)."""
    s = _BY_ID.get(msg_id)
    if s is None:
        raise DecodeError(f"unknown message id {msg_id}", ErrorCode.UNKNOWN_MESSAGE)
    return s.decode_message(payload, seq, node)


def decode_frame(buf: bytes | bytearray, start: int = 0) -> Message | Frame | NeedMore | Skip:
    """Examine ``buf[start:]`` as :func:`~protocol.framing.parse_frame` does, and decode an
    intact frame in the same step: the receive path of a stream link.

    Returns the :class:`Message` of an intact frame whose payload decodes (its frame is
    ``MIN_FRAME + buf[start + 1]`` bytes long); the :class:`~protocol.framing.Frame` of an
    intact frame that does not decode (unknown id, wrong length, a field out of range:
    :func:`decode` of it raises the :class:`DecodeError` to NACK with); otherwise what
    ``parse_frame`` says (need more bytes, or skip some). Never raises on any content.
    """
    if len(buf) - start >= MIN_FRAME and buf[start] == SOF:
        n = buf[start + 1]
        end = start + 4 + n
        # one C call checks the frame: LEN..payload followed by its CRC leaves residue 0
        if n <= MAX_PAYLOAD and len(buf) >= end + 2 and not CRC_C(buf[start + 1 : end + 2], CRC_INIT, CRC_TABLE):
            dec = _DECODE_MESSAGE.get(buf[start + 3])
            if dec is not None:
                p = buf[start + 4 : end]
                try:
                    return dec(p if type(p) is bytes else bytes(p), buf[start + 2], 0)
                except DecodeError:
                    pass
    return parse_frame(buf, start)
