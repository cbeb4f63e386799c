"""What the monitor shows: one :class:`Row` per frame (or per run of bad bytes), the
decoders that make rows from serial byte streams and CAN frames, and the table printer.

Decoding is the project's own: :class:`protocol.framing.Deframer` with
:func:`protocol.messages.decode_frame` for byte streams, :func:`protocol.can.decode_can`
for CAN. Problems a row names (its ``problem`` column, highlighted in a terminal):

* ``CRC mismatch``, ``length N > 8``, ``N junk bytes``: bytes the deframer dropped;
* ``UNKNOWN_MESSAGE``, ``BAD_LENGTH``, ``OUT_OF_RANGE``: an intact frame that does not
  decode (the NACK a receiver would answer with, and why);
* ``gap``, ``duplicate``, ``retransmit``: the ``SEQ`` of a COMMAND frame is not the next
  one of its commander (PROTOCOL.md §4; IDENTIFY starts a new session, any ``SEQ`` then);
* ``NACK <error>``: a refusal.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import Enum
from typing import Any, TextIO

from protocol.can import decode_can, split_can_id
from protocol.errors import DecodeError
from protocol.framing import Deframer, Frame, NeedMore, Skip
from protocol.messages import BY_ID, Message, Reliability, decode, decode_frame

__all__ = ["Row", "SeqTracker", "StreamDecoder", "CanDecoder", "TablePrinter", "format_fields", "HEADER"]

#: the two directions of a serial tap (client -> device, device -> client)
TO_DEVICE = "host>fw"
FROM_DEVICE = "fw>host"


@dataclass(frozen=True, slots=True)
class Row:
    """One line of the table.

    ``time``: s (Unix time live; the log's timestamps on replay). ``link``: ``tcp#N`` (the
    tap's N-th client connection), ``NODE:ID`` on CAN (node, identifier in hex: 3 digits
    standard, 8 extended). ``direction``: which way the message travels (the tap's
    direction; on CAN the message table's). ``name``: message name, ``?`` if none.
    ``seq``: the frame's SEQ (CAN: COMMAND frames only). ``fields``: decoded values with
    units. ``problem``: empty when all is well. ``data``: the serial frame (or the dropped
    bytes), or the CAN data field.
    """

    time: float
    link: str
    direction: str
    name: str
    seq: int | None
    fields: str
    problem: str
    data: bytes

    def key(self) -> tuple[str, str, str, int | None, str, str, bytes]:
        """Everything but the time (what a replayed log must reproduce exactly)."""
        return (self.link, self.direction, self.name, self.seq, self.fields, self.problem, self.data)


def _show(v: Any) -> str:
    if isinstance(v, Enum):
        return v.name or str(int(v.value))
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float):
        return f"{v:.10g}"
    return str(v)


#: per message name: field name -> the unit shown after its value ("" for none)
_UNITS = {s.name: {f.name: "" if f.unit == "count" else f.unit for f in s.fields} for s in BY_ID.values()}


def format_fields(msg: Message) -> str:
    """``position=1e-06 m, mode=AUTO``: the values in engineering units."""
    units = _UNITS[msg.name]
    parts = []
    for k, v in msg.values.items():
        unit = units.get(k, "")
        parts.append(f"{k}={_show(v)} {unit}" if unit and not isinstance(v, Enum) else f"{k}={_show(v)}")
    return ", ".join(parts)


class SeqTracker:
    """Checks the SEQ of one commander's COMMAND frames (PROTOCOL.md §4: 0, 1, ... 255, 0
    without gaps; go-back-N resends the unacknowledged ones in order)."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.high: int | None = None

    def reset(self) -> None:
        """A new session (IDENTIFY): the next command may start anywhere."""
        self.last = self.high = None

    def check(self, seq: int) -> str:
        """The problem with ``seq`` (0..255), or ``""``."""
        last, high = self.last, self.high
        self.last = seq
        if last is None or high is None:
            self.high = seq
            return ""
        if seq == last:
            return f"duplicate seq {seq}"
        ahead = (seq - high) & 0xFF  # relative to the highest seen
        if ahead == 1:
            self.high = seq
            return ""
        if 1 < ahead < 128:
            self.high = seq
            return f"gap: expected seq {(high + 1) & 0xFF}, {ahead - 1} missing"
        return f"retransmit seq {seq}"  # at or behind the highest: go-back-N resends


def _problem_of(msg: Message) -> str:
    if msg.name == "NACK":
        err = msg.values["error"]
        return f"NACK {getattr(err, 'name', err)} (seq {msg.values['ref_seq']}, id {msg.values['ref_id']})"
    return ""


class StreamDecoder:
    """Rows of one direction of a byte stream (a serial tap). Feed it the bytes in order."""

    def __init__(self, direction: str, tracker: SeqTracker | None = None, link: str = "") -> None:
        self.direction = direction
        self.link = link or direction
        self.tracker = tracker
        self._found: list[tuple[bytes, object]] = []
        self.deframer: Deframer[Any] = Deframer(self._parse)

    def _parse(self, buf: bytearray, pos: int) -> Any:
        r = decode_frame(buf, pos)
        t = type(r)
        if t is Skip:
            assert isinstance(r, Skip)
            self._found.append((bytes(buf[pos:pos + r.nbytes]), r))
        elif t is not NeedMore:
            self._found.append((bytes(buf[pos:pos + 6 + buf[pos + 1]]), r))
        return r

    def feed(self, data: bytes, t: float) -> list[Row]:
        """Rows of the frames completed by ``data`` (received at ``t``, s)."""
        self.deframer.feed(data)
        found, self._found = self._found, []
        return [self.row(raw, r, t) for raw, r in found]

    def row(self, raw: bytes, r: object, t: float) -> Row:
        """The row of ``raw``: what :func:`decode_frame` said of it (``r``)."""
        d, link = self.direction, self.link
        if isinstance(r, Skip):
            problem = f"{len(raw)} junk bytes" if r.reason == "no start of frame" else r.reason
            return Row(t, link, d, "?", None, "", problem, raw)
        if isinstance(r, Frame):
            try:
                msg = decode(r.msg_id, r.payload, r.seq)
            except DecodeError as exc:
                s = BY_ID.get(r.msg_id)
                return Row(t, link, d, s.name if s else f"id {r.msg_id}", r.seq, r.payload.hex(" "),
                           f"{exc.code.name}: {exc}", raw)
        else:
            assert isinstance(r, Message)
            msg = r
        problem = _problem_of(msg)
        if self.tracker is not None:
            if msg.name == "IDENTIFY":
                self.tracker.reset()
            elif msg.spec.reliability is Reliability.COMMAND:
                problem = self.tracker.check(msg.seq) or problem
        return Row(t, link, d, msg.name, msg.seq, format_fields(msg), problem, raw)

    def decode_whole(self, raw: bytes, t: float, recorded_problem: str = "") -> Row:
        """The row of one recorded chunk (a log line): a whole frame decodes afresh, dropped
        bytes keep the problem recorded with them (they need not parse on their own)."""
        r = decode_frame(raw, 0)
        if isinstance(r, (Message, Frame)) and 6 + raw[1] == len(raw):
            return self.row(raw, r, t)
        problem = recorded_problem or (r.reason if isinstance(r, Skip) else "incomplete frame")
        return Row(t, self.link, self.direction, "?", None, "", problem, raw)


#: message id -> its direction(s) as the table shows them (``fw>host|board>fw``)
_DIRECTIONS = {i: s.direction.describe().replace("->", ">").replace(", ", "|").replace("board>observer", "board>obs")
               for i, s in BY_ID.items()}


def _direction_text(msg_id: int) -> str:
    return _DIRECTIONS.get(msg_id, "?")


class CanDecoder:
    """Rows of CAN frames of every node; one :class:`SeqTracker` per node's commands."""

    def __init__(self) -> None:
        self.trackers: dict[int, SeqTracker] = {}

    def row(self, arbitration_id: int, data: bytes, extended: bool, t: float, *,
            error_frame: bool = False, remote: bool = False) -> Row:
        """The row of one frame (``t``: its timestamp, s)."""
        link = f"{arbitration_id >> (8 if extended else 5) & 0x3F}:{arbitration_id:08X}" if extended else \
            f"{arbitration_id >> 5 & 0x3F}:{arbitration_id:03X}"
        if error_frame or remote:
            return Row(t, link, "?", "?", None, data.hex(" "), "error frame" if error_frame else "remote frame", data)
        node, msg_id = split_can_id(arbitration_id & (0x1FFFFFFF if extended else 0x7FF), extended)
        try:
            msg = decode_can(arbitration_id, data, extended)
        except DecodeError as exc:
            s = BY_ID.get(msg_id)
            name = s.name if s is not None and (msg_id >= 32) == extended else f"id {msg_id}"
            return Row(t, link, _direction_text(msg_id), name, None, data.hex(" "), f"{exc.code.name}: {exc}", data)
        problem = _problem_of(msg)
        s = msg.spec
        seq: int | None = None
        if msg.name == "IDENTIFY":
            self.trackers.pop(node, None)
        elif s.reliability is Reliability.COMMAND:
            seq = msg.seq
            problem = self.trackers.setdefault(node, SeqTracker()).check(seq) or problem
        return Row(t, link, _direction_text(s.id), msg.name, seq, format_fields(msg), problem, data)

    def message_row(self, m: Any) -> Row:
        """The row of a ``can.Message``."""
        return self.row(m.arbitration_id, bytes(m.data), bool(m.is_extended_id), float(m.timestamp),
                        error_frame=bool(m.is_error_frame), remote=bool(m.is_remote_frame))


HEADER = f"{'time/s':>12}  {'link':<13} {'direction':<17} {'seq':>3}  {'message':<18} fields"


class TablePrinter:
    """Writes rows as an aligned table; problems in red on a terminal and after ``!!``.

    Times are shown relative to the first row (s, 6 digits). ``out``: the stream (default
    stdout); ``colour``: None = when ``out`` is a terminal."""

    def __init__(self, out: TextIO | None = None, *, colour: bool | None = None, header: bool = True) -> None:
        self.out = out if out is not None else sys.stdout
        isatty = getattr(self.out, "isatty", None)
        self.colour = bool(isatty and isatty()) if colour is None else colour
        self.t0: float | None = None
        self.rows = 0
        self.problems = 0
        if header:
            self.out.write(HEADER + "\n")

    def format(self, row: Row) -> str:
        if self.t0 is None:
            self.t0 = row.time
        seq = "" if row.seq is None else str(row.seq)
        line = f"{row.time - self.t0:12.6f}  {row.link:<13} {row.direction:<17} {seq:>3}  {row.name:<18} {row.fields}"
        if row.problem:
            text = f"!! {row.problem}" + (f" [{row.data.hex(' ')}]" if row.name == "?" else "")
            line = f"{line}  {text}" if row.fields else f"{line}{text}"
            if self.colour:
                line = f"\x1b[31;1m{line}\x1b[0m"
        return line

    def __call__(self, row: Row) -> None:
        self.rows += 1
        self.problems += bool(row.problem)
        self.out.write(self.format(row) + "\n")

    def write_all(self, rows: Iterable[Row]) -> None:
        for row in rows:
            self(row)
        self.out.flush()


#: where rows go: a printer, a logger, a list's append
RowSink = Callable[[Row], None]
