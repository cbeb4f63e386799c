"""The process stack on a host whose hypervisor takes back CPU time (``steal`` in /proc/stat).

Three measurements, each printed as one JSON line with the host's CPU shares over it
(:func:`host.analysis.cpu_time.cpu_shares`, steal included):

* ``idle``: a wall-clock stack left alone for ``--seconds``, SCHED_OTHER (``--fifo 0``) and
  SCHED_FIFO (``--fifo 10``) interleaved; the firmware's tick statistics at exit.
* ``demo``: :func:`host.cli.demo.run_demo`, per target reached on truth, settle time and the
  silent time the judge added to its timeout (BOARD_SILENCE, virtual_board/observer.py).
* ``fine``: ``--steps`` 100 nm steps up and down on one stack, each judged on truth with
  :func:`host.sim.truth.judge_move`: settle time, silent time, and how long the client's
  ``move_to`` took.

    python benchmarks/stolen_cpu.py idle --repeats 3
    python benchmarks/stolen_cpu.py demo --repeats 6
    python benchmarks/stolen_cpu.py fine --steps 20

``--burners N`` runs N CPU burners (``python3 -c 'while 1: pass'``) beside it, killed at
the end.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

from host.analysis.cpu_time import cpu_shares, cpu_ticks


def _shares(before: list[int]) -> dict[str, float]:
    return {k: round(100.0 * v, 1) for k, v in cpu_shares(before, cpu_ticks()).items()}  # percent


def idle(args: argparse.Namespace) -> None:
    from host.stack.processes import Stack

    for _ in range(args.repeats):
        for fifo in ("0", "10"):
            before = cpu_ticks()
            with Stack(extra_board=("--fifo", fifo), extra_firmware=("--fifo", fifo)) as stack:
                time.sleep(args.seconds)
            line = [ln for ln in stack.logs["firmware"].splitlines() if ln.startswith("firmware: ")][-1]
            ticks, missed = (int(w) for w in line.split()[1:4:2])
            print(json.dumps({"what": "idle", "fifo": int(fifo), "ticks_run": ticks, "missed": missed,
                              "missed_share": round(missed / (ticks + missed), 3), "stats": line,
                              "cpu": _shares(before)}), flush=True)


def demo(args: argparse.Namespace) -> None:
    from host.cli.demo import run_demo

    for _ in range(args.repeats):
        before = cpu_ticks()
        report = run_demo()
        rows = report["targets"]
        print(json.dumps({"what": "demo", "reached": [r["reached"] for r in rows],
                          "settle_ms": [None if r["settle_time_ms"] is None else round(r["settle_time_ms"], 1)
                                        for r in rows],
                          "silent_ms": [round(r["silent_ms"], 1) for r in rows],
                          "tick_overruns": report["tick_overruns"], "wall_s": round(report["wall_time_s"], 1),
                          "cpu": _shares(before)}), flush=True)


def fine(args: argparse.Namespace) -> None:
    from host.sim.truth import judge_move
    from host.stack.processes import Stack

    before = cpu_ticks()
    with Stack() as stack, stack.positioner() as p, stack.truth_client() as truth:
        p.set_mode("auto")
        home = p.position
        for k in range(args.steps):
            target = home + (100e-9 if k % 2 == 0 else 0.0)
            truth.poll()
            silent0 = truth.silent_s
            took: list[float] = []

            def command(target: float = target, took: list[float] = took) -> None:
                t = time.monotonic()
                p.move_to(target)
                took.append(time.monotonic() - t)

            r = judge_move(truth, command, target)
            silent = truth.silent_s - silent0
            print(json.dumps({"what": "fine", "reached": r.reached,
                              "settle_ms": None if r.settle_time_ms is None else round(r.settle_time_ms, 1),
                              "silent_ms": round(silent * 1e3, 1), "move_to_ms": round(took[0] * 1e3, 1)}),
                  flush=True)
            time.sleep(0.05)
    print(json.dumps({"what": "fine", "cpu": _shares(before)}), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=("idle", "demo", "fine"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--burners", type=int, default=0)
    args = ap.parse_args()
    run: Callable[[argparse.Namespace], Any] = {"idle": idle, "demo": demo, "fine": fine}[args.what]
    burners = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(args.burners)]
    try:
        run(args)
    finally:
        for b in burners:
            b.kill()
            b.wait()


if __name__ == "__main__":
    main()
