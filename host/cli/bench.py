"""``stickslip bench [--quick] [--only PART ...] [--json]``: see :mod:`host.analysis.bench`."""

from __future__ import annotations

import argparse
from typing import Any

from host.cli.common import emit

__all__ = ["register"]

_PARTS = ("codec", "plant", "lockstep", "wallclock")


def _cmd_bench(args: argparse.Namespace) -> int:
    from host.analysis.bench import run_bench

    data = run_bench(quick=args.quick, parts=tuple(args.only or _PARTS))
    rows: list[tuple[str, str]] = []
    if "codec" in data:
        c = data["codec"]
        rows.append(("codec", f"{c['codec_fps']:,.0f} frames/s; floor struct+CRC {c['floor_fps']:,.0f} frames/s "
                              f"(floor/codec {c['floor_over_codec']:.2f})"))
    if "plant" in data:
        p = data["plant"]
        rows.append(("plant", f"{p['modal_pieces_per_s']:,.0f} pieces/s modal; {p['expm_pieces_per_s']:,.0f} "
                              f"with expm per piece (x{p['modal_over_expm']:.1f})"))
    if "lockstep" in data:
        ls = data["lockstep"]
        rows.append(("lock-step", f"RTF {ls['protocol_rtf']:.3f} via protocol ({ls['protocol_us_per_tick']:.0f} us/tick); "
                                  f"{ls['direct_rtf']:.3f} direct (x{ls['direct_over_protocol']:.2f})"))
    if "wallclock" in data:
        w = data["wallclock"]
        rows.append(("wall clock", f"{w['tick_hz']:g} Hz firmware: lateness p50 {w['p50_us']:.0f} us, p99 "
                                   f"{w['p99_us']:.0f} us, max {w['max_us']:.0f} us, {w['missed_ticks']} missed "
                                   f"of {w['ticks'] + w['missed_ticks']}"))
        rows.append(("  baseline", f"empty task: p50 {w['baseline_p50_us']:.0f} us, p99 {w['baseline_p99_us']:.0f} us, "
                                   f"max {w['baseline_max_us']:.0f} us, {w['baseline_missed_ticks']} missed"))
    return emit(args, data, rows)


def register(sub: Any) -> None:
    p = sub.add_parser("bench", help="measure codec, plant, lock-step and wall-clock speed against baselines")
    p.add_argument("--quick", action="store_true", help="shorter runs (less precise)")
    p.add_argument("--only", action="append", choices=_PARTS, help="run only this part (repeatable)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_bench)
