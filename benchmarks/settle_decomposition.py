"""Where the 100 nm fine step's settle time on the process stack goes (issue 11, acceptance 3).

    python benchmarks/settle_decomposition.py [--tick-hz 2000] [--sample-hz 2000,4000]
                                              [--steps 30] [--repeats 3] [--json FILE]

Per repeat and per board sample rate (interleaved A B A B ..., each a fresh process stack): a
move to 0, then ``--steps`` 100 nm steps up and down, each judged on the board's ground truth
exactly as ``stickslip bench --only wallclock`` does (``host.sim.metrics.SegmentTracker``:
settle into +-2.48 nm held 5 ms, from the newest truth sample before the command), with the
same two client round trips ``Positioner.move_to`` makes (GET_STATUS, then MOVE_ABS and its
ACK). What it adds are time stamps, all in ms from the judge's start instant t0 (board
time), medians over a run's steps:

* ``t0_age``: how old the start sample was when the client began (truth streams at the
  board's sample clock, then crosses TCP);
* ``cmd_sent``: the MOVE_ABS leaves the client (after the GET_STATUS round trip, ``status_rt``);
* ``move_ack``: the MOVE_ABS round trip (firmware's host task reads it at its next tick);
* ``motion``: the first truth sample 3 nm or more from the start (the loop has acted);
* ``loop``: settle - motion, the loop's own part (the design's model step settles in 3.0 ms
  at 2 kHz with a 1-tick delay, its motion onset included).

Board time is mapped to this process's clock by the smallest (arrival - board time) over the
last 200 truth samples (both are CLOCK_MONOTONIC; the mapping is early by the smallest TCP
latency, ~50 us). The firmware's live timing (missed share, lateness p99, ticks without a
fresh sample) is printed with each run, and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from host.sim.metrics import SegmentTracker  # noqa: E402
from host.sim.truth import TruthClient  # noqa: E402
from host.stack.processes import Stack  # noqa: E402
from host.units import parse_quantity  # noqa: E402

_KEYS = ("settle", "t0_age", "status_rt", "cmd_sent", "move_ack", "motion", "loop")


def run(tick_hz: float, sample_hz: float, steps: int) -> dict[str, Any]:
    """One fresh stack at ``tick_hz`` with the board streaming at ``sample_hz`` (Hz)."""
    rows: list[dict[str, float | None]] = []
    offsets: list[float] = []
    with Stack(tick_hz=tick_hz, extra_board=("--sample-hz", f"{sample_hz:g}")) as stack, \
            stack.positioner() as axis, TruthClient(stack.truth_url) as truth:
        axis.move_to(0.0).wait(timeout=10)
        time.sleep(0.2)
        t_a = axis.timing()
        target = 0.0
        for _ in range(steps):
            target = 100e-9 if target == 0.0 else 0.0
            truth.poll()
            start = truth.latest
            assert start is not None
            w0 = time.monotonic()
            tracker = SegmentTracker(start.t_s, start.position_m, target)
            axis.status()  # what Positioner.move_to does first (_ensure_closed_loop)
            w1 = time.monotonic()
            axis._command("MOVE_ABS", position=target)
            w2 = time.monotonic()
            moved: float | None = None
            done = False
            while not done:
                now = time.monotonic()
                for s in truth.poll():
                    offsets.append(now - s.t_s)
                    if moved is None and abs(s.position_m - start.position_m) > 3e-9:
                        moved = s.t_s
                    if tracker.update(s.t_s, s.position_m):
                        done = True
                        break
                time.sleep(0.002)
            r = tracker.result()
            off = min(offsets[-200:])
            settle = r.settle_time_ms
            motion = None if moved is None else (moved - start.t_s) * 1e3
            rows.append({"settle": settle, "t0_age": (w0 - (start.t_s + off)) * 1e3,
                         "status_rt": (w1 - w0) * 1e3, "cmd_sent": (w1 - (start.t_s + off)) * 1e3,
                         "move_ack": (w2 - (start.t_s + off)) * 1e3, "motion": motion,
                         "loop": None if settle is None or motion is None else settle - motion})
            time.sleep(0.01)
        t_b = axis.timing()
    ticks, missed = t_b.ticks - t_a.ticks, t_b.missed_ticks - t_a.missed_ticks
    out: dict[str, Any] = {k: statistics.median(v for r in rows if (v := r[k]) is not None) for k in _KEYS}
    out.update(sample_hz=sample_hz, steps=len(rows), reached=sum(r["settle"] is not None for r in rows),
               missed_fraction=missed / max(1, ticks + missed), p99_us=t_b.lateness_p99_s * 1e6,
               stale_fraction=(t_b.stale_ticks - t_a.stale_ticks) / max(1, ticks), load=os.getloadavg()[0])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tick-hz", default="2000")
    ap.add_argument("--sample-hz", default="2000,4000", help="board sample rates to compare, comma-separated")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None, metavar="FILE", help="also write every run here")
    a = ap.parse_args()
    tick = parse_quantity(a.tick_hz, "frequency", name="--tick-hz")
    rates = [parse_quantity(r, "frequency", name="--sample-hz") for r in a.sample_hz.split(",")]
    if a.steps < 2 or a.repeats < 1:
        ap.error("--steps must be >= 2 and --repeats >= 1")
    runs: dict[str, list[dict[str, Any]]] = {f"{r:g}": [] for r in rates}
    for rep in range(a.repeats):
        for r in rates:
            x = run(tick, r, a.steps)
            runs[f"{r:g}"].append(x)
            print(f"repeat {rep} sample {r:g} Hz: " + " ".join(
                f"{k} {x[k]:.2f}" for k in (*_KEYS, "stale_fraction", "missed_fraction", "p99_us", "load")), flush=True)
    for name, xs in runs.items():
        print(f"sample {name} Hz, medians of {len(xs)} runs: " + " ".join(
            f"{k} {statistics.median(x[k] for x in xs):.2f}" for k in (*_KEYS, "stale_fraction", "missed_fraction",
                                                                          "p99_us")))
    if a.json:
        Path(a.json).write_text(json.dumps({"tick_hz": tick, "runs": runs}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
