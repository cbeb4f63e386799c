"""``stickslip bench``: speed of each layer, each measured against a baseline in the same run.

Timed tests are never used for speed (they would be flaky on a shared machine); these
numbers go into BENCHMARKS.md with the command that produced them.

* codec: frames encoded+decoded per second, table-driven codec vs bare struct + CRC.
* plant: linear voltage pieces integrated per second, modal exact update vs a fresh
  ``scipy.linalg.expm`` of the augmented matrix per piece (what a naive exact
  integrator would do).
* lock-step: real-time factor (simulated s per wall s) of a closed-loop 1 mm move at
  20 kHz through the in-process protocol link, vs the same run calling the board
  directly (the cost of keeping firmware and board on a link).
* wall clock: tick lateness of the firmware process at its wall-clock rate during a move
  (board and firmware processes over a pty), vs the bare sleep+spin tick source running
  an empty task in this process for the same time (what the OS gives before any work).
"""

from __future__ import annotations

import platform
import re
import time
from typing import Any

import numpy as np

__all__ = ["run_bench"]


def _plant(seconds: float) -> dict[str, float]:
    from scipy.linalg import expm

    from virtual_board.plant import SubStepPlant, state_space

    rng = np.random.default_rng(1)
    pieces = [(float(rng.uniform(1e-6, 5e-5)), float(rng.uniform(-150, 150)), float(rng.uniform(-1e6, 1e6)))
              for _ in range(4096)]
    plant = SubStepPlant()

    def modal(n: int) -> None:
        for i in range(n):
            h, u0, r = pieces[i & 4095]
            plant.advance(h, u0, r)

    a, b, _, _ = state_space()
    m = np.zeros((6, 6))
    m[:4, :4] = a
    m[:4, 4] = b[:, 0]
    m[4, 5] = 1.0
    x = np.zeros(6)

    def naive(n: int) -> None:
        nonlocal x
        for i in range(n):
            h, u0, r = pieces[i & 4095]
            x[4], x[5] = u0, r
            x = expm(m * h) @ x

    def rate(fn: Any, n0: int) -> float:
        n = n0
        while True:
            t0 = time.perf_counter()
            fn(n)
            dt = time.perf_counter() - t0
            if dt > seconds or n > 10_000_000:
                return n / dt
            n *= 2

    fast = rate(modal, 2_000)
    slow = rate(naive, 200)
    return {"modal_pieces_per_s": fast, "expm_pieces_per_s": slow, "modal_over_expm": fast / slow}


def _lockstep() -> dict[str, float]:
    from host.sim.lockstep import run_moves

    out: dict[str, float] = {}
    for name, via in (("protocol", True), ("direct", False)):
        t0 = time.perf_counter()
        report, _ = run_moves([1e-3], seed=1, via_protocol=via)
        wall = time.perf_counter() - t0
        out[f"{name}_rtf"] = report["sim_time_s"] / wall
        out[f"{name}_us_per_tick"] = wall / report["ticks"] * 1e6
        out[f"{name}_sim_s"] = report["sim_time_s"]
    out["direct_over_protocol"] = out["direct_rtf"] / out["protocol_rtf"]
    return out


_STATS = re.compile(r"firmware: (\d+) ticks, (\d+) missed, (\d+) overruns, lateness p50 ([\d.]+) us "
                    r"p99 ([\d.]+) us max ([\d.]+) us")


def _wallclock(seconds: float) -> dict[str, float]:
    from firmware_py.clocks import WallClock
    from firmware_py.executive import Executive
    from host.cli.stack import WALL_TICK_HZ
    from host.client import Positioner
    from host.stack.processes import Stack

    stack = Stack()
    with stack, Positioner(stack.host_url) as axis:
        t_end = time.monotonic() + seconds
        target = 1e-3
        while time.monotonic() < t_end:
            axis.move_to(target).wait(timeout=10)
            target = -target
    match = None
    for line in stack.logs.get("firmware", "").splitlines():
        match = _STATS.search(line) or match
    if match is None:
        raise RuntimeError("the firmware printed no statistics")
    ticks, missed, overruns = (int(match.group(i)) for i in (1, 2, 3))
    p50, p99, mx = (float(match.group(i)) for i in (4, 5, 6))
    ex = Executive(WallClock(WALL_TICK_HZ, spin_ns=100_000))
    ex.add_task("empty", lambda t: None)
    st = ex.run(int(seconds * WALL_TICK_HZ))
    return {
        "tick_hz": WALL_TICK_HZ, "seconds": seconds, "ticks": ticks, "missed_ticks": missed,
        "overruns": overruns, "missed_fraction": missed / max(1, ticks + missed),
        "p50_us": p50, "p99_us": p99, "max_us": mx,
        "baseline_p50_us": st.lateness_p50_ns / 1e3, "baseline_p99_us": st.lateness_p99_ns / 1e3,
        "baseline_max_us": st.lateness_max_ns / 1e3, "baseline_missed_ticks": st.missed_ticks,
    }


def run_bench(*, quick: bool = False, parts: tuple[str, ...] = ("codec", "plant", "lockstep", "wallclock")
              ) -> dict[str, Any]:
    """Run the selected measurements; ``quick`` shortens each (less precise)."""
    from host.analysis.bench_codec import codec_rates

    out: dict[str, Any] = {"python": platform.python_version(), "machine": platform.machine(),
                           "quick": quick}
    if "codec" in parts:
        rates = codec_rates(0.3 if quick else 1.0, 2 if quick else 5)
        out["codec"] = {"codec_fps": rates["codec"], "floor_fps": rates["floor"],
                        "deframer_fps": rates["deframer"], "floor_over_codec": rates["floor"] / rates["codec"]}
    if "plant" in parts:
        out["plant"] = _plant(0.3 if quick else 1.0)
    if "lockstep" in parts:
        out["lockstep"] = _lockstep()
    if "wallclock" in parts:
        out["wallclock"] = _wallclock(2.0 if quick else 6.0)
    return out
