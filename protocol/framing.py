"""Byte-stream framing for serial links (pty, TCP socket, UART): pure functions, no I/O.

Frame layout (all multi-byte values little endian)::

    +------+-----+-----+--------+-----------------+---------+
    | 0x7E | LEN | SEQ | MSG_ID | PAYLOAD (LEN B) | CRC16   |
    +------+-----+-----+--------+-----------------+---------+
      SOF    0..8  u8    u8       0..8 bytes        lo, hi

* ``SOF`` = 0x7E marks the start of a frame. It is not escaped: the payload and CRC may
  contain 0x7E. A receiver that loses sync (a bad length or a CRC mismatch) drops bytes up
  to the next 0x7E *after* the rejected start and tries again there, so a valid frame that
  follows garbage is always found (MAVLink-style hunting, no escaping overhead).
* ``LEN`` is the payload length, at most :data:`MAX_PAYLOAD` = 8 (one classic CAN frame),
  so a frame is :data:`MIN_FRAME` = 6 to :data:`MAX_FRAME` = 14 bytes long.
* ``CRC16`` is CRC-16/MCRF4XX (``crcmod.predefined`` name ``'crc-16-mcrf4xx'``: polynomial
  0x1021 reflected, init 0xFFFF, no final XOR, check value 0x6F91 for ``b"123456789"``; the
  CRC of Klipper and MAVLink) over ``LEN`` through the last payload byte.

:func:`parse_frame` returns one of three answers, like Klipper's ``check_packet``:
:class:`NeedMore` (a frame may start here but is incomplete), :class:`Skip` (these bytes
cannot start a valid frame: drop them) or :class:`Frame` (a valid frame of ``length``
bytes). Whether the payload length matches the message id is the codec's business
(:func:`protocol.messages.decode`), which keeps framing independent of the table.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any, Generic, NamedTuple, TypeVar

import crcmod.predefined

from protocol.errors import FrameError

__all__ = [
    "SOF",
    "MAX_PAYLOAD",
    "MIN_FRAME",
    "MAX_FRAME",
    "CRC_VARIANT",
    "CRC_CHECK",
    "crc16",
    "encode_frame",
    "parse_frame",
    "NeedMore",
    "Skip",
    "Frame",
    "Deframer",
    "DeframerStats",
]

SOF = 0x7E
MAX_PAYLOAD = 8
_HEADER = 4  # SOF LEN SEQ MSG_ID
_TRAILER = 2  # CRC16
MIN_FRAME = _HEADER + _TRAILER
MAX_FRAME = _HEADER + MAX_PAYLOAD + _TRAILER
CRC_VARIANT = "crc-16-mcrf4xx"
#: CRC of b"123456789" for :data:`CRC_VARIANT`; a second implementation checks itself with it
CRC_CHECK = 0x6F91

#: CRC-16/MCRF4XX; crcmod uses its C extension when built (tests assert that it is)
crc16 = crcmod.predefined.mkPredefinedCrcFun(CRC_VARIANT)
assert crc16(b"123456789") == CRC_CHECK


def _unwrap(fun: Callable[[bytes], int]) -> tuple[Callable[[Any, int, Any], int], int, Any]:
    """(C function, init, table) that crcmod's Python wrapper ``fun`` calls: the hot paths
    call it directly and save the wrapper's frame (a third of a frame check). Falls back to
    the wrapper if crcmod is built differently."""
    defaults = getattr(fun, "__defaults__", None)
    if defaults is not None and len(defaults) == 3 and callable(defaults[2]):
        init, table, c_fun = defaults
        if c_fun(b"123456789", init, table) == CRC_CHECK:
            return c_fun, init, table
    return (lambda data, _init, _table: fun(data)), 0, None


#: ``CRC_C(data, CRC_INIT, CRC_TABLE)`` equals ``crc16(data)``, one C call
CRC_C, CRC_INIT, CRC_TABLE = _unwrap(crc16)

_CRC = struct.Struct("<H")
_HEAD = struct.Struct("<BBB")


class NeedMore(NamedTuple):
    """The buffer holds the beginning of a possible frame: read at least ``needed`` more bytes."""

    needed: int


class Skip(NamedTuple):
    """Drop ``nbytes`` bytes: they cannot start a valid frame (``reason`` says why)."""

    nbytes: int
    reason: str


class Frame(NamedTuple):
    """A valid frame of ``length`` bytes at the start of the buffer."""

    length: int
    seq: int
    msg_id: int
    payload: bytes


_new_frame = tuple.__new__  # builds a Frame without NamedTuple's Python-level __new__ (hot path)
assert crc16(b"123456789" + _CRC.pack(CRC_CHECK)) == 0  # the residue the receiver checks for


def encode_frame(seq: int, msg_id: int, payload: bytes) -> bytes:
    """The frame carrying ``payload`` (0..8 bytes) with sequence number and message id (0..255).

    Raises :class:`FrameError` for an oversize payload or an out-of-range header byte.
    """
    n = len(payload)
    if n > MAX_PAYLOAD:
        raise FrameError(f"payload of {n} bytes exceeds the maximum of {MAX_PAYLOAD}")
    try:
        body = _HEAD.pack(n, seq, msg_id) + payload
    except struct.error as exc:
        raise FrameError(f"seq {seq!r} / msg_id {msg_id!r} must be 0..255") from exc
    return b"\x7e" + body + _CRC.pack(CRC_C(body, CRC_INIT, CRC_TABLE))


def _next_sof(buf: bytes | bytearray, start: int) -> int:
    """Bytes from ``start`` to the next SOF after it (or to the end of the buffer)."""
    nxt = buf.find(SOF, start + 1)
    return (nxt if nxt >= 0 else len(buf)) - start


def parse_frame(buf: bytes | bytearray, start: int = 0) -> NeedMore | Skip | Frame:
    """Examine ``buf[start:]``: need more bytes, skip N bad bytes, or a frame of length N.

    Never raises on any content of ``buf``.
    """
    # the common case first: a whole, intact frame starts here
    if len(buf) - start >= MIN_FRAME and buf[start] == SOF:
        n = buf[start + 1]
        end = start + _HEADER + n
        # the CRC over LEN..payload followed by its own CRC (little endian) leaves residue 0
        # (reflected CRC, no final XOR): one C call checks the frame
        if n <= MAX_PAYLOAD and len(buf) >= end + _TRAILER and not CRC_C(buf[start + 1 : end + _TRAILER], CRC_INIT,
                                                                           CRC_TABLE):
            payload = buf[start + _HEADER : end]
            return _new_frame(Frame, (MIN_FRAME + n, buf[start + 2], buf[start + 3],
                                      payload if type(payload) is bytes else bytes(payload)))
    return _examine(buf, start)


def _examine(buf: bytes | bytearray, start: int) -> NeedMore | Skip | Frame:
    """:func:`parse_frame` for everything but an intact frame: which answer, and why."""
    avail = len(buf) - start
    if avail <= 0:
        return NeedMore(1)
    if buf[start] != SOF:
        return Skip(_next_sof(buf, start), "no start of frame")
    if avail < 2:
        return NeedMore(MIN_FRAME - avail)
    n = buf[start + 1]
    if n > MAX_PAYLOAD:
        return Skip(_next_sof(buf, start), f"length {n} > {MAX_PAYLOAD}")
    length = MIN_FRAME + n
    if avail < length:
        return NeedMore(length - avail)
    end = start + _HEADER + n
    if crc16(buf[start + 1 : end + _TRAILER]):
        return Skip(_next_sof(buf, start), "CRC mismatch")
    return _new_frame(Frame, (length, buf[start + 2], buf[start + 3], bytes(buf[start + _HEADER : end])))


class DeframerStats:
    """Counters of a :class:`Deframer` (bytes, frames, and why bytes were dropped)."""

    __slots__ = ("bytes_in", "frames", "skipped_bytes", "crc_errors", "length_errors")

    def __init__(self) -> None:
        self.bytes_in = 0
        self.frames = 0
        self.skipped_bytes = 0  #: bytes dropped while hunting for a frame
        self.crc_errors = 0  #: candidate frames whose CRC failed
        self.length_errors = 0  #: candidate frames with LEN > 8

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__slots__}


#: what a :class:`Deframer`'s parse function finds: a :class:`Frame`, or a decoded message
#: (:func:`protocol.messages.decode_frame`)
F = TypeVar("F")


class Deframer(Generic[F]):
    """Incremental frame finder: :meth:`feed` bytes as they arrive, get the frames found.

    Holds at most one incomplete frame (< :data:`MAX_FRAME` bytes) between calls and never
    raises on arbitrary input bytes. ``parse`` examines the buffer at an offset, as
    :func:`parse_frame` (the default, which yields :class:`Frame` s) does; a stream link
    passes :func:`protocol.messages.decode_frame`, which checks and decodes in one step and
    yields messages. Whatever it accepts starts at the offset with its LEN byte after SOF,
    so the frame's length is read from the buffer.
    """

    def __init__(self, parse: Callable[[bytearray, int], NeedMore | Skip | F] = parse_frame) -> None:  # type: ignore[assignment]
        self._buf = bytearray()
        self._parse = parse
        self.stats = DeframerStats()

    def feed(self, data: bytes | bytearray | memoryview) -> list[F]:
        """Append ``data`` and return every complete valid frame, in order."""
        buf = self._buf
        buf += data
        self.stats.bytes_in += len(data)
        out: list[F] = []
        pos = 0
        stats = self.stats
        parse = self._parse
        while True:
            r = parse(buf, pos)
            t = type(r)
            if t is NeedMore:
                break
            if t is Skip:
                assert isinstance(r, Skip)
                pos += r.nbytes
                stats.skipped_bytes += r.nbytes
                if r.reason == "CRC mismatch":
                    stats.crc_errors += 1
                elif r.reason.startswith("length"):
                    stats.length_errors += 1
            else:
                out.append(r)  # type: ignore[arg-type]
                pos += MIN_FRAME + buf[pos + 1]
        if pos:
            del buf[:pos]
        stats.frames += len(out)
        return out

    @property
    def pending(self) -> int:
        """Bytes held back as the start of a possible frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget buffered bytes (e.g. after reopening the port)."""
        self._buf.clear()
