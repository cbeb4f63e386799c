"""Codec throughput: frames encoded + decoded per second, ours against the floor.

Run: ``python benchmarks/bench_codec.py [--seconds S] [--repeat N]``. Prints JSON.

* ``codec``: the lock-step tick's three messages (DRIVE_DC, ADVANCE, BOARD_SAMPLE) through
  the full path: field validation and fixed-point conversion (``MessageSpec.encode``),
  framing with CRC (``encode_frame``), then ``parse_frame`` (CRC check) and
  ``messages.decode`` (range checks, enums) back to a ``Message``.
* ``deframer``: the same frames concatenated and fed to a :class:`Deframer` (the receive
  path of a stream link) plus decode.
* ``floor``: the same payloads with bare ``struct.pack`` + the same crcmod CRC on encode
  and CRC check + ``struct.unpack`` on decode: no validation, no objects. The ratio says
  what the table-driven codec costs over the minimum a Python implementation must do.

Each figure is the best of ``--repeat`` runs of about ``--seconds`` each (best-of damps
scheduler noise on a shared machine).
"""

from __future__ import annotations

import argparse
import json
import platform
import struct
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from protocol.framing import Deframer, crc16, encode_frame, parse_frame  # noqa: E402
from protocol.messages import BY_NAME, Message, decode, make  # noqa: E402

TICK = [
    make("DRIVE_DC", volts=12.345, ramp_time=50e-6),
    make("ADVANCE", time_ns=123_456_789),
    make("BOARD_SAMPLE", counts=81, voltage=12.345, slip_events=3, valid=True, sawtooth_active=False, faults=0),
]


def _best_rate(fn: Callable[[int], int], seconds: float, repeat: int) -> float:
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=1.0, help="duration of each timed run (s)")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per figure (best is kept)")
    args = ap.parse_args()
    results = {name: _best_rate(fn, args.seconds, args.repeat) for name, fn in
               (("codec", codec), ("deframer", deframer), ("floor", floor))}
    out = {
        "unit": "frames encoded+decoded per second",
        "messages": [m.name for m in TICK],
        "codec_fps": round(results["codec"]),
        "deframer_fps": round(results["deframer"]),
        "floor_struct_crc_fps": round(results["floor"]),
        "floor_over_codec": round(results["floor"] / results["codec"], 2),
        "codec_us_per_frame": round(1e6 / results["codec"], 2),
        "tick_budget_pct_at_20kHz": round(100 * 3 * 20_000 / results["codec"], 1),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "command": "python benchmarks/bench_codec.py " + " ".join(sys.argv[1:]),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
