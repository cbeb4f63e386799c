"""Codec throughput: frames encoded + decoded per second, ours against the floor.

* ``codec``: the lock-step tick's three messages (DRIVE_DC, ADVANCE, BOARD_SAMPLE), each
  through :func:`framed_roundtrip`, the one function that IS the measured framed codec
  path: field values to a frame with CRC (the message's generated ``frame_values``: range
  checks, fixed point, header, CRC in one function), then checked and decoded to a
  ``Message`` in one step (``messages.decode_frame``: CRC check, range checks, enums;
  what a stream link's deframer calls). The same scope as the floor: values in, values
  out.
* ``deframer``: the same, but the tick's three frames are concatenated and fed to a
  :class:`Deframer` with ``decode_frame`` (the receive path of a stream link), each
  frame sent as a link sends it (``frame_message`` of a made message),
  :func:`deframed_roundtrip`.
* ``floor``: the same frames with bare ``struct.pack`` + the same CRC on encode and CRC
  check + ``struct.unpack`` on decode, :func:`floor_roundtrip`: no validation, no
  objects. The ratio says what the codec costs over the minimum a Python implementation
  must do for these frames.

The three paths run interleaved (codec, deframer, floor, codec, ...) ``repeats`` times,
each sample about ``sample_s`` long; each figure is the median (min, max) of its samples
and each ratio the median (min, max) of the per-repeat ratios. Used by ``stickslip bench``
and ``benchmarks/bench_codec.py``.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from protocol.framing import Deframer, crc16
from protocol.messages import Message, MessageSpec, decode_frame, encode, frame_message, make, spec

__all__ = ["TICK", "CODEC_OVER_FLOOR_TARGET", "framed_roundtrip", "deframed_roundtrip", "floor_roundtrip",
           "codec", "deframer", "floor", "measure"]

TICK = [
    make("DRIVE_DC", volts=12.345, ramp_time=50e-6),
    make("ADVANCE", time_ns=123_456_789),
    make("BOARD_SAMPLE", counts=81, voltage=12.345, periods=3, valid=True, generator=2, faults=0, index=False),
]
_TICK_VALUES: list[tuple[str, dict[str, Any]]] = [(m.name, dict(m.values)) for m in TICK]
_TICK_SPECS: list[tuple[MessageSpec, dict[str, Any]]] = [(spec(name), values) for name, values in _TICK_VALUES]

#: acceptance number: the framed codec at >= 0.5 x the bare struct + CRC floor
CODEC_OVER_FLOOR_TARGET = 0.5


# ---------------------------------------------------------------------------- the measured paths
def framed_roundtrip(seq: int, s: MessageSpec, values: Mapping[str, Any]) -> Message:
    """THE framed codec path: field values -> frame -> parse -> message, through the public
    API (given the message's spec, as the floor is given its ``struct.Struct``): the message's generated ``frame_values`` (range checks, fixed point, header and CRC
    in one function, what :func:`~protocol.messages.frame_message` and so a stream link
    use) and ``decode_frame`` (CRC check, range checks, enums, a ``Message``: what a stream
    link's deframer calls)."""
    m = decode_frame(s.frame_values(seq, values))
    if type(m) is not Message:
        raise RuntimeError(f"frame of {s.name} did not decode: {m}")
    return m


def deframed_roundtrip(d: Deframer[Any], seq: int, tick: Sequence[tuple[str, Mapping[str, Any]]]) -> list[Any]:
    """The stream link's path: a tick's messages made and framed as a link sends them,
    concatenated, and fed to ``d`` (a ``Deframer(decode_frame)``), which decodes them."""
    return d.feed(b"".join([frame_message(make(name, seq=seq, **values)) for name, values in tick]))


_DC = struct.Struct("<BBBBiI")
_ADV = struct.Struct("<BBBBQ")
_SMP = struct.Struct("<BBBBihBB")
_CRC = struct.Struct("<H")
_FLOOR: list[tuple[struct.Struct, int, tuple[int, ...]]] = [  # raw fixed-point values of TICK
    (_DC, spec("DRIVE_DC").id, (2469, 50000)),
    (_ADV, spec("ADVANCE").id, (123_456_789,)),
    (_SMP, spec("BOARD_SAMPLE").id, (81, 2469, 3, 1 | 2 << 1)),
]


def floor_roundtrip(seq: int, st: struct.Struct, msg_id: int, raw: tuple[int, ...]) -> tuple[Any, ...]:
    """The floor: bare struct pack + CRC, CRC check + unpack (no validation, no objects)."""
    head = st.pack(0x7E, st.size - 4, seq, msg_id, *raw)
    frame = head + _CRC.pack(crc16(head[1:]))
    if crc16(frame[1:-2]) != _CRC.unpack_from(frame, len(frame) - 2)[0]:
        raise RuntimeError("CRC mismatch")
    return st.unpack_from(frame)


# ---------------------------------------------------------------------------- n ticks of each
def codec(n: int) -> int:
    """``n`` ticks through :func:`framed_roundtrip`; returns the frame count."""
    tick = _TICK_SPECS
    for i in range(n):
        seq = i & 0xFF
        for s, values in tick:
            framed_roundtrip(seq, s, values)
    return n * len(tick)


def deframer(n: int) -> int:
    d = Deframer(decode_frame)
    count = 0
    for i in range(n):
        count += len(deframed_roundtrip(d, i & 0xFF, _TICK_VALUES))
    return count


def floor(n: int) -> int:
    layouts = _FLOOR
    for i in range(n):
        seq = i & 0xFF
        for st, msg_id, raw in layouts:
            floor_roundtrip(seq, st, msg_id, raw)
    return n * len(layouts)


def _check_paths() -> None:
    """The three paths carry the same frames (so the ratio compares like with like)."""
    for (name, values), (st, msg_id, raw) in zip(_TICK_VALUES, _FLOOR, strict=True):
        msg = make(name, **values)
        mid, payload = encode(msg)
        if (mid, payload) != (msg_id, st.pack(0x7E, st.size - 4, 0, msg_id, *raw)[4:]):
            raise AssertionError(f"the floor's {name} frame differs from the codec's")
        if framed_roundtrip(0, spec(name), values).values != msg.values:
            raise AssertionError(f"{name} did not survive the framed codec path")


def measure(sample_s: float = 0.4, repeats: int = 5) -> dict[str, Any]:
    """Frames per second of the three paths, interleaved ``repeats`` times; see the module doc."""
    from host.analysis.bench import calibrate, interleave, ratio_summary, summary

    _check_paths()
    fns = {"codec": codec, "deframer": deframer, "floor": floor}
    counts = {name: calibrate(fn, sample_s, 100) for name, fn in fns.items()}
    def sample(fn: Callable[[int], int], n: int) -> Callable[[], float]:
        return lambda: float(fn(n))

    runs = interleave([(name, sample(fn, counts[name])) for name, fn in fns.items()], repeats)
    rates = {name: [t.rate for t in ts] for name, ts in runs.items()}
    cpu = {name: [t.cpu_rate for t in ts] for name, ts in runs.items()}
    out: dict[str, Any] = {
        "unit": "frames encoded+decoded per second",
        "messages": [m.name for m in TICK],
        "paths": {name: {"fps": summary(rates[name]), "cpu_fps": summary(cpu[name]),
                         "us_per_frame": summary([1e6 / r for r in rates[name]]),
                         "frames_per_sample": runs[name][0].units}
                  for name in fns},
        "codec_over_floor": ratio_summary(rates["codec"], rates["floor"]),
        "floor_over_codec": ratio_summary(rates["floor"], rates["codec"]),
        "codec_over_floor_cpu": ratio_summary(cpu["codec"], cpu["floor"]),
        "deframer_over_floor": ratio_summary(rates["deframer"], rates["floor"]),
    }
    med = out["codec_over_floor"]["median"]
    out["acceptance"] = {"codec_over_floor_min": CODEC_OVER_FLOOR_TARGET, "met": med >= CODEC_OVER_FLOOR_TARGET}
    out["tick_budget_pct_at_20kHz"] = 100 * 3 * 20_000 / out["paths"]["codec"]["fps"]["median"]
    return out
