"""The wall-clock part of ``stickslip bench``: the real-time firmware process against its
baselines, as ratios within one run (issue 11's acceptance; BENCHMARKS.md "Real-time firmware").

Per repeat, interleaved (A B C ... A B C ...), never grouped:

* ``firmware@R`` for every rate R in ``rates``: a fresh process stack (board and firmware over
  a pty, streamed samples) at tick R, the client moving: one 0.5 mm coarse move out and back,
  then 100 nm fine steps up and down until ``seconds`` have passed. Each fine step is judged
  on the board's ground truth (SPEC §6: settle time into +-2.48 nm, held 5 ms). The tick
  figures are the firmware's live timing (GET_TIMING) over the moves: missed fraction =
  missed / (run + missed), lateness p50 / p99 / max of the executed ticks.
* ``empty``: the firmware's own tick source (:func:`host.cli.stack.wall_tick_source`) running
  an empty task in this process for ``seconds`` at the default rate: what the machine
  allows any task on that source.
* ``naive``: a naive ``time.sleep`` loop at the default rate for ``seconds``: lateness of each
  wake-up against its schedule (it never skips, so a stall shows as lateness, not misses).

Ratios per repeat (median, min, max over repeats): missed(firmware@default) / missed(empty)
(with a floor of one missed tick per run on the empty side, so that a perfect baseline does
not divide by zero), and p99(firmware@default) / p99(naive). ``default_rate`` proposes the
highest rate whose median missed fraction is at most 2 %.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

__all__ = ["wallclock_part", "naive_sleep_loop", "empty_task_run", "firmware_run", "default_rate",
           "MISSED_LIMIT"]

#: the default rate is the highest that misses at most this fraction of its ticks (issue 11)
MISSED_LIMIT = 0.02


def _percentile(values: Sequence[float], q: float) -> float:
    if not values:
        return 0.0
    s = sorted(values)
    return s[min(len(s) - 1, max(0, int(round(q / 100.0 * len(s) + 0.5)) - 1))]


def naive_sleep_loop(tick_hz: float, seconds: float) -> dict[str, float]:
    """A ``time.sleep`` loop at ``tick_hz``: lateness (us) of each wake-up against its schedule."""
    period = 1.0 / tick_hz
    n = max(1, int(seconds * tick_hz))
    late: list[float] = []
    t0 = time.perf_counter()
    for k in range(1, n + 1):
        due = t0 + k * period
        d = due - time.perf_counter()
        if d > 0:
            time.sleep(d)
        late.append(max(0.0, time.perf_counter() - due) * 1e6)
    return {"ticks": n, "p50_us": _percentile(late, 50), "p99_us": _percentile(late, 99), "max_us": max(late)}


def empty_task_run(tick_hz: float, seconds: float) -> dict[str, float]:
    """The firmware's tick source running an empty task for ``seconds`` (in this process)."""
    from firmware_py.executive import Executive
    from host.cli.stack import wall_tick_source

    ex = Executive(wall_tick_source(tick_hz))
    ex.add_task("empty", lambda t: None)
    st = ex.run(max(1, int(seconds * tick_hz)))
    return {"ticks": st.ticks_run, "missed_ticks": st.missed_ticks,
            "missed_fraction": st.missed_ticks / max(1, st.ticks_run + st.missed_ticks),
            "p50_us": st.lateness_p50_ns / 1e3, "p99_us": st.lateness_p99_ns / 1e3, "max_us": st.lateness_max_ns / 1e3}


def _clear_if_faulted(axis: Any) -> None:
    """Clear a latched fault so the run goes on; a refused clear (the board still lost) is
    left to the next move, which fails and is counted, instead of ending the benchmark."""
    from host.client import PositionerError

    try:
        if axis.status().fault:
            axis.clear()
    except PositionerError:
        pass


def firmware_run(tick_hz: float, seconds: float, extra_firmware: tuple[str, ...] = ()) -> dict[str, Any]:
    """A process stack at ``tick_hz`` moving for about ``seconds`` (module docstring)."""
    from host.client import MoveFailed, PositionerError
    from host.sim.truth import TruthClient, judge_move
    from host.stack.processes import Stack

    settles: list[float] = []
    reached = steps = coarse_failed = 0
    # the board is the simulation's hardware: it runs at the firmware's scheduling class
    extra_board = tuple(a for i, a in enumerate(extra_firmware) if a == "--fifo" or (i and extra_firmware[i - 1] == "--fifo"))
    with Stack(tick_hz=tick_hz, extra_firmware=extra_firmware, extra_board=extra_board) as stack, stack.positioner() as axis, \
            TruthClient(stack.truth_url) as truth:
        t0 = axis.timing()
        end = time.monotonic() + seconds
        for target in (0.5e-3, 0.0):
            try:
                axis.move_to(target).wait(timeout=10)
            except (MoveFailed, TimeoutError):
                coarse_failed += 1  # counted, reported: a loaded machine's coarse moves may fail
                _clear_if_faulted(axis)
        target = 0.0
        while time.monotonic() < end:
            target = 100e-9 if target == 0.0 else 0.0
            try:
                r = judge_move(truth, partial(axis.move_to, target), target)
            except PositionerError:
                _clear_if_faulted(axis)
                steps += 1
                continue
            steps += 1
            if r.reached and r.settle_time_ms is not None:
                reached += 1
                settles.append(r.settle_time_ms)
        t1 = axis.timing()
        info = stack.info()
    ticks, missed = t1.ticks - t0.ticks, t1.missed_ticks - t0.missed_ticks
    control = t1.task("control")
    return {
        "ticks": ticks, "missed_ticks": missed, "missed_fraction": missed / max(1, ticks + missed),
        "p50_us": t1.lateness_p50_s * 1e6, "p99_us": t1.lateness_p99_s * 1e6, "max_us": t1.lateness_max_s * 1e6,
        "overruns": t1.overruns - t0.overruns, "stale_fraction": (t1.stale_ticks - t0.stale_ticks) / max(1, ticks),
        "control_mean_us": control.mean_s * 1e6 if control else float("nan"),
        "fine_steps": steps, "fine_reached": reached, "coarse_failed": coarse_failed,
        "settle_ms_median": statistics.median(settles) if settles else float("nan"),
        "settle_ms_max": max(settles) if settles else float("nan"),
        "sched": info.get("sched", "?"),
    }


def default_rate(missed_by_rate: dict[float, float], limit: float = MISSED_LIMIT) -> float | None:
    """The highest rate whose (median) missed fraction is at most ``limit``; None if none is."""
    held = [r for r, m in missed_by_rate.items() if m <= limit]
    return max(held) if held else None


def wallclock_part(repeats: int, seconds: float, rates: Sequence[float], default_hz: float,
                   *, interleave: Callable[..., Any], summary: Callable[[Sequence[float]], dict[str, Any]],
                   ratio_summary: Callable[..., dict[str, Any]],
                   extra_firmware: tuple[str, ...] = ()) -> dict[str, Any]:
    """Run the part (module docstring); ``interleave``, ``summary``, ``ratio_summary`` are the
    harness of :mod:`host.analysis.bench`."""
    runs: dict[str, list[dict[str, Any]]] = {}

    def path(name: str, fn: Callable[[], dict[str, Any]]) -> tuple[str, Callable[[], float]]:
        def run() -> float:
            rec = fn()
            runs.setdefault(name, []).append(rec)
            return float(rec.get("ticks", 0))
        return name, run

    paths = [path(f"firmware@{r:g}", partial(firmware_run, r, seconds, extra_firmware)) for r in rates]
    paths += [path("empty", lambda: empty_task_run(default_hz, seconds)),
              path("naive", lambda: naive_sleep_loop(default_hz, seconds))]
    interleave(paths, repeats)
    out_paths = {name: {k: summary([r[k] for r in rs]) for k in rs[0] if isinstance(rs[0][k], int | float)}
                 for name, rs in runs.items()}
    fw = runs[f"firmware@{default_hz:g}"] if f"firmware@{default_hz:g}" in runs else runs[f"firmware@{rates[0]:g}"]
    empty, naive = runs["empty"], runs["naive"]
    missed_by_rate = {r: statistics.median(x["missed_fraction"] for x in runs[f"firmware@{r:g}"]) for r in rates}
    return {
        "default_hz": default_hz, "rates": list(rates), "seconds": seconds,
        "sched": sorted({x["sched"] for r in rates for x in runs[f"firmware@{r:g}"]}),
        "what": "firmware@R: process stack (board streams samples over a pty) at tick R, a 0.5 mm move out and "
                "back then 100 nm fine steps judged on truth, timing from GET_TIMING over the moves; empty: "
                "the firmware's tick source with an empty task; naive: a time.sleep loop; both at the default "
                "rate, interleaved with the firmware runs",
        "paths": out_paths,
        "missed_over_empty": ratio_summary([f["missed_ticks"] for f in fw],
                                           [max(1, e["missed_ticks"]) for e in empty]),
        "missed_fraction_over_empty": ratio_summary(
            [f["missed_fraction"] for f in fw],
            [max(e["missed_fraction"], 1.0 / max(1, e["ticks"] + e["missed_ticks"])) for e in empty]),
        "p99_over_naive": ratio_summary([f["p99_us"] for f in fw], [max(n["p99_us"], 1e-3) for n in naive]),
        "missed_fraction_by_rate": {f"{r:g}": m for r, m in missed_by_rate.items()},
        "proposed_default_hz": default_rate(missed_by_rate),
    }
