"""Fine steps on the process stack with and without the loop delay compensation: alternating
0 / 100 nm steps judged on truth (SPEC §6), variants interleaved in one run.

Each run starts a stack (board and firmware processes over a pty, 2 kHz, streamed samples),
writes the variant's parameters, sets AUTO and judges ``--steps`` setpoint changes with
:func:`host.sim.truth.judge_move`. A variant (``--variants``, comma-separated) is
``COMP-GAINS[-2dof]``: COMP ``comp`` (``fine.delay_comp`` 1, the default) or ``plain`` (0);
GAINS ``new`` (the stored 2 kHz gains), ``old`` (2.611e8 V/m, 2307 1/s: those stored before
the compensation), ``static`` (1.928e8 V/m, 3106 1/s: those of its first, static version),
``d0`` (3.729e8, 2850: the design's for no extra delay) or ``s115`` (6.744e8, 1926: scored
on a stage 15 % rather than 30 % stronger than the model); ``-2dof`` selects the 2-DOF
controller; ``-seq`` makes the client read the status
and wait for it before each move, as it did before it pipelined the move behind the status
(its ``last_status`` is forgotten before each move). ``plain-old`` is the firmware as it
was on 2026-12-21 before the compensation, ``comp-new`` the defaults.

``--burners N`` runs N busy loops (``python3 -c 'while 1: pass'``) for the whole run and
kills them at the end. One JSON line per run; a summary per variant at the end.

    python benchmarks/fine_step_delay.py --repeats 2 --steps 30
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from typing import Any

from host.sim.truth import judge_move
from host.stack.processes import Stack

#: 2 kHz gains (Kp V/m, Ki 1/s) other than the stored ones: ``old``, stored before the
#: compensation; ``static``, stored with its first (static-gain) version
GAINS = {"old": (261095553.7830096, 2306.5422945057817), "static": (192814595.59712362, 3106.3723619080997),
         # the design's pick for no extra delay (lock-step's), and the pick scored on a stage
         # 15 % (not 30 %) stronger than the model: 2026-12-24's comparison (BENCHMARKS.md)
         "d0": (372931354.674489, 2850.2812477267244), "s115": (674428471.9392116, 1926.2697071135085)}


def run(variant: str, steps: int, step_m: float) -> dict[str, Any]:
    comp, gains, *options = variant.split("-")
    results = []
    with Stack() as s, s.positioner() as p, s.truth_client() as truth:
        p.set_param("fine.delay_comp", 1 if comp == "comp" else 0)
        if gains in GAINS:
            p.set_param("fine.kp", GAINS[gains][0])
            p.set_param("fine.ki", GAINS[gains][1])
        if "2dof" in options:
            p.set_param("fine.controller", "2dof")
        p.set_mode("auto")
        p.status()
        for k in range(steps):
            target = step_m if k % 2 == 0 else 0.0
            if "seq" in options:
                p.last_status = None  # the client's slow way: status, then the move
            results.append(judge_move(truth, lambda t=target: p.move_to(t), target))
            time.sleep(0.05)
        timing = p.timing()
    settle = sorted(r.settle_time_ms if r.reached else float("inf") for r in results)
    over = sorted(r.overshoot_nm for r in results)
    return {
        "variant": variant, "steps": steps, "reached": sum(r.reached for r in results),
        "overshoot_over_20nm": sum(o > 20.0 for o in over), "overshoot_nm_median": over[steps // 2],
        "overshoot_nm_max": over[-1], "settle_ms_median": settle[steps // 2],
        "settle_ms_p90": settle[int(0.9 * steps)], "settle_ms_max": settle[-1],
        "missed_ticks": timing.missed_ticks, "ticks": timing.ticks,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", default="plain-old,comp-new")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--step-nm", type=float, default=100.0)
    ap.add_argument("--burners", type=int, default=0)
    args = ap.parse_args()
    variants = args.variants.split(",")
    burners = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(args.burners)]
    rows: list[dict[str, Any]] = []
    try:
        for _ in range(args.repeats):
            for v in variants:
                row = run(v, args.steps, args.step_nm * 1e-9)
                print(json.dumps(row), flush=True)
                rows.append(row)
    finally:
        for b in burners:
            b.kill()
            b.wait()
    for v in variants:
        mine = [r for r in rows if r["variant"] == v]
        print(f"{v:10s} reached {sum(r['reached'] for r in mine)}/{sum(r['steps'] for r in mine)}, "
              f"> 20 nm overshoot in {[r['overshoot_over_20nm'] for r in mine]}, "
              f"overshoot median {[round(r['overshoot_nm_median'], 1) for r in mine]} nm, "
              f"settle median {[round(r['settle_ms_median'], 1) for r in mine]} ms, "
              f"max {[round(r['settle_ms_max'], 1) for r in mine]} ms, "
              f"missed {statistics.mean(r['missed_ticks'] / r['ticks'] for r in mine):.1%}")


if __name__ == "__main__":
    main()
