"""The demo's first target on fresh process stacks: how long ``move_to`` takes and how long
the 100 nm step takes to settle on truth (SPEC §6), with the firmware's tick figures.

Each repeat starts a stack, sets 1 kHz telemetry and AUTO as ``stickslip demo`` does, and
judges one 100 nm step with :func:`host.sim.truth.judge_move`. ``--no-auto`` leaves the
firmware IDLE, so that ``move_to`` switches the mode inside the judged segment (the demo
before 2026-12-21).

    python benchmarks/first_target.py --repeats 8
"""

from __future__ import annotations

import argparse
import statistics
import time
from functools import partial

from host.client import Positioner
from host.sim.truth import judge_move
from host.stack.processes import Stack


def _timed_move(p: Positioner, took: list[float]) -> None:
    t = time.monotonic()
    p.move_to(100e-9)
    took.append(time.monotonic() - t)


def _drain(p: Positioner) -> None:
    p.pending_telemetry()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=8)
    ap.add_argument("--no-auto", action="store_true", help="leave the firmware IDLE before the step")
    args = ap.parse_args()
    settles: list[float] = []
    misses = 0
    for rep in range(args.repeats):
        with Stack() as stack, stack.positioner() as p, stack.truth_client() as truth:
            stack.info()
            p.set_param("telemetry.rate_hz", 1000.0)
            if not args.no_auto:
                p.set_mode("auto")
            p.status()
            took: list[float] = []
            r = judge_move(truth, partial(_timed_move, p, took), 100e-9, on_poll=partial(_drain, p))
            tm = p.timing()
            control = tm.tasks[0]
            if r.settle_time_ms is None:
                misses += 1
            else:
                settles.append(r.settle_time_ms)
            print(f"repeat {rep}: move_to {took[0] * 1e3:.1f} ms, reached {r.reached}, settle "
                  f"{'-' if r.settle_time_ms is None else f'{r.settle_time_ms:.1f} ms'}; firmware so far: "
                  f"{tm.ticks} ticks, {tm.missed_ticks} missed, control mean {control.mean_s * 1e6:.0f} us",
                  flush=True)
    if settles:
        print(f"settle median {statistics.median(settles):.1f} ms [{min(settles):.1f}-{max(settles):.1f}], "
              f"{misses} of {args.repeats} not reached")


if __name__ == "__main__":
    main()
