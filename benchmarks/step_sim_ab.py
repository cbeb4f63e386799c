"""``host.analysis.step_sim.simulate_step`` (the design's step model) against an earlier
version of it from git: the same results bit for bit, and the time of each.

    python benchmarks/step_sim_ab.py --old 171ea35~1

Four steps (2 kHz PI D = 1; 10 kHz PI D = 3 on a stage 30 % stronger; 20 kHz 2-DOF; 5 kHz
quantised, uncompensated, D = 2), each version timed over all four, 5 interleaved repeats
(median, CPU time).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from git_baseline import file_at, load

from host.analysis import step_sim as new

CASES = (
    {"kp": 4.964e8, "ki": 1864.0, "tick_hz": 2000.0, "delay_ticks": 1},
    {"kp": 7.09e8, "ki": 3951.0, "tick_hz": 10000.0, "delay_ticks": 3, "plant_gain_scale": 1.3},
    {"kp": 3.8e8, "ki": 7940.0, "tick_hz": 20000.0, "feedforward": True},
    {"kp": 5e8, "ki": 2000.0, "tick_hz": 5000.0, "quantise": True, "step_m": 150e-9, "delay_comp": False,
     "delay_ticks": 2},
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", default="171ea35~1", help="git commit of the baseline step_sim.py")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        old = load(file_at(args.old, "host/analysis/step_sim.py", Path(tmp)), "step_sim_old")
        for c in CASES:
            a, b = old.simulate_step(**c), new.simulate_step(**c)
            same = (np.array_equal(a.x_m, b.x_m) and np.array_equal(a.u_v, b.u_v)
                    and (a.settle_time_s, a.overshoot_m, a.slip_events) == (b.settle_time_s, b.overshoot_m, b.slip_events))
            print("same bit for bit" if same else "DIFFERENT", c)
        times: dict[str, list[float]] = {"old": [], "new": []}
        for _ in range(5):
            for name, mod in (("old", old), ("new", new)):
                t = time.process_time()
                for c in CASES:
                    mod.simulate_step(**c)
                times[name].append(time.process_time() - t)
        o, n = statistics.median(times["old"]), statistics.median(times["new"])
        print(f"old {o * 1e3:.0f} ms, new {n * 1e3:.0f} ms for the four steps ({o / n:.2f}x)")


if __name__ == "__main__":
    main()
