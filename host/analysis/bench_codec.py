"""Codec throughput: frames encoded + decoded per second, ours against the floor.

* ``codec``: the lock-step tick's three messages (DRIVE_DC, ADVANCE, BOARD_SAMPLE) through
  the full path: field validation and fixed-point conversion (``MessageSpec.encode``),
  framing with CRC (``encode_frame``), then ``parse_frame`` (CRC check) and
  ``messages.decode`` (range checks, enums) back to a ``Message``.
* ``deframer``: the same frames concatenated and fed to a :class:`Deframer` (the receive
  path of a stream link) plus decode.
* ``floor``: the same payloads with bare ``struct.pack`` + the same crcmod CRC on encode
  and CRC check + ``struct.unpack`` on decode: no validation, no objects. The ratio says
  what the table-driven codec costs over the minimum a Python implementation must do.

Each figure is the best of ``repeat`` runs of about ``seconds`` each (best-of damps
scheduler noise on a shared machine). Used by ``stickslip bench`` and
``benchmarks/bench_codec.py``.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable

from protocol.framing import Deframer, crc16, encode_frame, parse_frame
from protocol.messages import BY_NAME, Message, decode, make

__all__ = ["TICK", "best_rate", "codec", "deframer", "floor", "codec_rates"]

TICK = [
    make("DRIVE_DC", volts=12.345, ramp_time=50e-6),
    make("ADVANCE", time_ns=123_456_789),
    make("BOARD_SAMPLE", counts=81, voltage=12.345, slip_events=3, valid=True, sawtooth_active=False, faults=0),
]


def best_rate(fn: Callable[[int], int], seconds: float, repeat: int) -> float:
    """Frames per second of ``fn(n)`` (which processes and returns a frame count)."""
    n = 1000
    while True:  # calibrate the loop count to about `seconds`
        t0 = time.perf_counter()
        fn(n)
        dt = time.perf_counter() - t0
        if dt > seconds / 4:
            break
        n *= 4
    n = max(1, int(n * seconds / dt))
    best = 0.0
    for _ in range(repeat):
        t0 = time.perf_counter()
        frames = fn(n)
        dt = time.perf_counter() - t0
        best = max(best, frames / dt)
    return best


def codec(n: int) -> int:
    specs = [(BY_NAME[m.name], m) for m in TICK]
    count = 0
    for i in range(n):
        for s, m in specs:
            frame = encode_frame(i & 0xFF, s.id, s.encode(m.values))
            fr = parse_frame(frame)
            out = decode(fr.msg_id, fr.payload, fr.seq)  # type: ignore[union-attr]
            count += 1
    assert isinstance(out, Message)
    return count


def deframer(n: int) -> int:
    d = Deframer()
    specs = [(BY_NAME[m.name], m) for m in TICK]
    count = 0
    for i in range(n):
        chunk = b"".join(encode_frame(i & 0xFF, s.id, s.encode(m.values)) for s, m in specs)
        for fr in d.feed(chunk):
            decode(fr.msg_id, fr.payload, fr.seq)
            count += 1
    return count


# the floor: what any Python implementation has to do for these three frames
_DC = struct.Struct("<BBBBiI")
_ADV = struct.Struct("<BBBBQ")
_SMP = struct.Struct("<BBBBihBB")
_CRC = struct.Struct("<H")


def floor(n: int) -> int:
    count = 0
    layouts = [
        (_DC, (0x7E, 8, 0, 5, 2469, 50000)),
        (_ADV, (0x7E, 8, 0, 8, 123_456_789)),
        (_SMP, (0x7E, 8, 0, 9, 81, 2469, 3, 1)),
    ]
    for _ in range(n):
        for st, values in layouts:
            head = st.pack(*values)
            frame = head + _CRC.pack(crc16(head[1:]))
            if crc16(frame[1:-2]) == _CRC.unpack_from(frame, len(frame) - 2)[0]:
                st.unpack_from(frame)
                count += 1
    return count


def codec_rates(seconds: float = 1.0, repeat: int = 5) -> dict[str, float]:
    """Frames per second of the three paths, measured in one run."""
    return {name: best_rate(fn, seconds, repeat) for name, fn in
            (("codec", codec), ("deframer", deframer), ("floor", floor))}
