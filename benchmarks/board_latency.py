"""Why the wall-clock firmware streams rather than pipelines (issue 11, item 1): the board round
trip over a pty, and the age of a streamed sample, between two real processes.

    python benchmarks/board_latency.py [--tick-hz 5000] [--seconds 2]

* ``advance``: a board process started with ``--sample-hz 0``; this process sends ADVANCE every
  tick and waits for the BOARD_SAMPLE (the old blocking tick, and what a pipelined tick would
  wait for one tick later). Prints the round trip's p10 / p50 / p90 / p99 in us and the share
  of round trips longer than one tick period (a pipelined tick would not have its sample).
* ``stream``: a board process streaming at the tick rate; this process runs the firmware's
  ``StreamBoardPort`` on its tick source for the same time and prints the share of ticks that
  found a fresh sample and the port's cost per exchange (us of CPU, ``thread_time``).

Both runs are interleaved ``--repeats`` times; the load average is printed with them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from host.cli.firmware_server import _connect_board  # noqa: E402
from host.cli.stack import wall_tick_source  # noqa: E402
from host.stack.processes import Stack  # noqa: E402


def _board(sample_hz: float) -> tuple[Stack, object, str]:
    st = Stack()
    child = st._spawn("board", ["board", "--listen", "pty", "--seed", "0", "--sample-hz", f"{sample_hz:g}"])
    url = st._wait_ready(child, "BOARD_READY", 10)["url"]
    return st, child, url


def _stop(child: object) -> None:
    proc = child.proc  # type: ignore[attr-defined]
    proc.terminate()
    proc.wait(5)
    for pipe in (proc.stdin, proc.stdout):
        if pipe is not None:
            pipe.close()
    child.stderr.close()  # type: ignore[attr-defined]


def advance(tick_hz: float, seconds: float) -> dict[str, float]:
    _, child, url = _board(0.0)
    port = _connect_board(url, 5, stream=False, lockstep=False)
    period = 1.0 / tick_hz
    rtt: list[float] = []
    try:
        end = time.monotonic() + seconds
        k = 0
        while time.monotonic() < end:
            t0 = time.perf_counter()
            with contextlib.suppress(TimeoutError):
                port.exchange(k * period, None)
            rtt.append(time.perf_counter() - t0)
            k += 1
            time.sleep(max(0.0, period - rtt[-1]))
    finally:
        port.close()
        _stop(child)
    rtt.sort()
    n = len(rtt)
    return {"n": n, **{f"p{q}_us": rtt[min(n - 1, int(n * q / 100))] * 1e6 for q in (10, 50, 90, 99)},
            "over_one_period": sum(r > period for r in rtt) / n}


def stream(tick_hz: float, seconds: float) -> dict[str, float]:
    from firmware_py.executive import Executive

    _, child, url = _board(tick_hz)
    port = _connect_board(url, 5, stream=True, lockstep=False)
    cpu = [0]

    def tick(t_s: float) -> None:
        c0 = time.thread_time_ns()
        with contextlib.suppress(TimeoutError):
            port.exchange(t_s, None)
        cpu[0] += time.thread_time_ns() - c0

    try:
        ex = Executive(wall_tick_source(tick_hz))
        ex.add_task("control", tick)
        st = ex.run(int(seconds * tick_hz))
    finally:
        port.close()
        _stop(child)
    return {"ticks": st.ticks_run, "missed_fraction": st.missed_ticks / max(1, st.slots),
            "fresh_fraction": 1.0 - port.stale_ticks / max(1, st.ticks_run),
            "samples_lost": port.samples_lost, "cpu_us_per_exchange": cpu[0] / max(1, st.ticks_run) / 1e3}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tick-hz", type=float, default=5000.0)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    out: dict[str, list[dict[str, float]]] = {"advance": [], "stream": []}
    load0 = os.getloadavg()[0]
    for _ in range(args.repeats):
        out["advance"].append(advance(args.tick_hz, args.seconds))
        out["stream"].append(stream(args.tick_hz, args.seconds))
    print(json.dumps({"tick_hz": args.tick_hz, "seconds": args.seconds, "load": [load0, os.getloadavg()[0]],
                      **out}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
