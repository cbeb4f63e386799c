"""How long a process stack takes to start, the fixed cost of every process test and of
``stickslip up`` / ``demo``: board and firmware as two processes, until both serve.

    python benchmarks/stack_start.py [--repeats 5] [--json]

Interleaves a wall-clock stack (2 kHz, gains from ``host.cli.stack.DESIGNED_GAINS``) with a
cross-process lock-step one and, as the floor, a bare ``python -c "import protocol.messages"``
(interpreter start plus the generated codec). Prints the median and range of each (s) and
the load average, because a shared machine stretches all three alike.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from host.stack.processes import Stack  # noqa: E402


def _stack(lockstep: bool) -> Callable[[], float]:
    def run() -> float:
        t0 = time.perf_counter()
        stack = Stack(lockstep=lockstep)
        stack.start()
        started = time.perf_counter() - t0
        stack.stop()
        return started
    return run


def _floor() -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import protocol.messages"], check=True,
                   cwd=Path(__file__).resolve().parent.parent)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    cases: dict[str, Callable[[], float]] = {"wallclock": _stack(False), "lockstep": _stack(True),
                                             "import_floor": _floor}
    times: dict[str, list[float]] = {k: [] for k in cases}
    load0 = os.getloadavg()[0]
    for _ in range(args.repeats):
        for name, fn in cases.items():
            times[name].append(fn())
    out = {name: {"median_s": round(statistics.median(ts), 3), "min_s": round(min(ts), 3),
                  "max_s": round(max(ts), 3)} for name, ts in times.items()}
    out["load_1min"] = {"start": round(load0, 2), "end": round(os.getloadavg()[0], 2)}
    if args.json:
        print(json.dumps(out))
    else:
        for name in cases:
            r = out[name]
            print(f"{name:13s} median {r['median_s']:.2f} s  (min {r['min_s']:.2f}, max {r['max_s']:.2f})")
        print(f"load average {out['load_1min']['start']} -> {out['load_1min']['end']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
