"""The wall-clock part of ``stickslip bench``: the real-time firmware process against its
baselines, as ratios within one run (issue 11's acceptance; BENCHMARKS.md "Real-time firmware").

Per repeat, interleaved (A B C ... A B C ...), never grouped:

* ``firmware@R`` for every rate R in ``rates``: a fresh process stack (board and firmware over
  a pty, streamed samples) at tick R, the client moving: one 0.5 mm coarse move out and back,
  then 100 nm fine steps up and down until ``seconds`` have passed. Each fine step is judged
  on the board's ground truth (SPEC §6: settle time into +-2.48 nm, held 5 ms, from the
  command's instant mapped onto board time, early by the link's least latency:
  :mod:`host.sim.truth`; ``settle_from_sample_ms_median`` is the same settle counted from the
  newest truth sample before the command instead, the judge's start until 2026-12-24). The tick
  figures are the firmware's live timing (GET_TIMING) over the moves: missed fraction =
  missed / (run + missed), lateness p50 / p99 / max of the executed ticks.
* ``empty@R``: the firmware's own tick source (:func:`host.cli.stack.wall_tick_source`) running
  an empty task in this process for ``seconds`` at R: what the machine allows any task on
  that source.
* ``naive@R``: a naive ``time.sleep`` loop at R for ``seconds``: lateness of each wake-up
  against its schedule (it never skips, so a stall shows as lateness, not misses).

Ratios per repeat (median, min, max over repeats), at every rate against that rate's own
baselines (``by_rate``, with whether each of issue 11's lines is met; :func:`rate_ratios`):
missed(firmware@R) / missed(empty@R) (with a floor of one missed tick per run on the empty
side, so that a perfect baseline does not divide by zero), and p99(firmware@R) /
p99(naive@R). The top-level ratios are those at the default rate (``ratios_at_hz``).
``default_rate`` proposes the highest rate whose median missed fraction is at most 2 %.
"""

from __future__ import annotations

import contextlib
import math
import os
import statistics
import time
from collections.abc import Callable, Iterator, Sequence
from functools import partial
from typing import Any

__all__ = ["wallclock_part", "naive_sleep_loop", "empty_task_run", "firmware_run", "default_rate",
           "rate_ratios", "MISSED_LIMIT", "TARGETS"]

#: the default rate is the highest that misses at most this fraction of its ticks (issue 11)
MISSED_LIMIT = 0.02


def _percentile(values: Sequence[float], q: float) -> float:
    if not values:
        return 0.0
    s = sorted(values)
    return s[min(len(s) - 1, max(0, int(round(q / 100.0 * len(s) + 0.5)) - 1))]


@contextlib.contextmanager
def _pinned(cpus: Sequence[int] | None) -> Iterator[None]:
    """This process on ``cpus`` for the block (None: left alone), then back where it was."""
    if cpus is None:
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cpus)
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def naive_sleep_loop(tick_hz: float, seconds: float, cpu: int | None = None) -> dict[str, float]:
    """A ``time.sleep`` loop at ``tick_hz``: lateness (us) of each wake-up against its schedule
    (on CPU ``cpu`` alone when given: where an isolated firmware runs)."""
    period = 1.0 / tick_hz
    n = max(1, int(seconds * tick_hz))
    late: list[float] = []
    with _pinned(None if cpu is None else [cpu]):
        t0 = time.perf_counter()
        for k in range(1, n + 1):
            due = t0 + k * period
            d = due - time.perf_counter()
            if d > 0:
                time.sleep(d)
            late.append(max(0.0, time.perf_counter() - due) * 1e6)
    return {"ticks": n, "p50_us": _percentile(late, 50), "p99_us": _percentile(late, 99), "max_us": max(late)}


def empty_task_run(tick_hz: float, seconds: float, cpu: int | None = None) -> dict[str, float]:
    """The firmware's tick source running an empty task for ``seconds`` (in this process); with
    ``cpu``, the isolated firmware's: on that CPU alone, with its longer spin."""
    from firmware_py.executive import Executive
    from host.cli.stack import WALL_SPIN_NS, isolated_spin_ns, wall_tick_source

    ex = Executive(wall_tick_source(tick_hz, WALL_SPIN_NS if cpu is None else isolated_spin_ns(tick_hz)))
    ex.add_task("empty", lambda t: None)
    with _pinned(None if cpu is None else [cpu]):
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


def firmware_run(tick_hz: float, seconds: float, extra_firmware: tuple[str, ...] = (),
                 isolate: bool = False) -> dict[str, Any]:
    """A process stack at ``tick_hz`` moving for about ``seconds`` (module docstring); with
    ``isolate``, the firmware on a CPU of its own and this process (the client, the judge)
    with the board on the others."""
    from host.stack.processes import Stack

    # the board is the simulation's hardware: it runs at the firmware's scheduling class
    extra_board = tuple(a for i, a in enumerate(extra_firmware) if a == "--fifo" or (i and extra_firmware[i - 1] == "--fifo"))
    stack = Stack(tick_hz=tick_hz, extra_firmware=extra_firmware, extra_board=extra_board, isolate=isolate)
    with _pinned(stack.isolation[1] if stack.isolation is not None else None):
        return _firmware_run(stack, seconds)


def _firmware_run(stack: Any, seconds: float) -> dict[str, Any]:
    from host.client import MoveFailed, PositionerError
    from host.sim.truth import judge_move

    settles: list[float] = []
    from_sample: list[float] = []  # the same settles from the newest truth sample before the command
    reached = steps = coarse_failed = 0
    with stack, stack.positioner() as axis, stack.truth_client() as truth:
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
                from_sample.append(r.settle_time_ms + truth.start_lead_s * 1e3)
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
        "settle_from_sample_ms_median": statistics.median(from_sample) if from_sample else float("nan"),
        "sched": info.get("sched", "?"),
    }


def default_rate(missed_by_rate: dict[float, float], limit: float = MISSED_LIMIT) -> float | None:
    """The highest rate whose (median) missed fraction is at most ``limit``; None if none is."""
    held = [r for r, m in missed_by_rate.items() if m <= limit]
    return max(held) if held else None


def wallclock_part(repeats: int, seconds: float, rates: Sequence[float], default_hz: float,
                   *, interleave: Callable[..., Any], summary: Callable[[Sequence[float]], dict[str, Any]],
                   ratio_summary: Callable[..., dict[str, Any]],
                   extra_firmware: tuple[str, ...] = (), isolate: bool = False) -> dict[str, Any]:
    """Run the part (module docstring); ``interleave``, ``summary``, ``ratio_summary`` are the
    harness of :mod:`host.analysis.bench`. ``isolate``: every firmware on a CPU of its own
    (``up --isolate``), and its baselines on that CPU alone, the empty task with the same
    longer spin."""
    from host.stack.processes import isolation_cpus

    runs: dict[str, list[dict[str, Any]]] = {}
    iso = isolation_cpus() if isolate else None
    cpu = iso[0] if iso is not None else None

    def path(name: str, fn: Callable[[], dict[str, Any]]) -> tuple[str, Callable[[], float]]:
        def run() -> float:
            rec = fn()
            runs.setdefault(name, []).append(rec)
            return float(rec.get("ticks", 0))
        return name, run

    paths = []
    for r in rates:  # each rate with its own baselines, side by side in every repeat
        paths += [path(f"firmware@{r:g}", partial(firmware_run, r, seconds, extra_firmware, isolate)),
                  path(f"empty@{r:g}", partial(empty_task_run, r, seconds, cpu)),
                  path(f"naive@{r:g}", partial(naive_sleep_loop, r, seconds, cpu))]
    interleave(paths, repeats)
    out_paths = {name: {k: summary([r[k] for r in rs]) for k in rs[0] if isinstance(rs[0][k], int | float)}
                 for name, rs in runs.items()}
    by_rate = {f"{r:g}": rate_ratios(runs, r, ratio_summary) for r in rates}
    # the headline ratios: at the default rate when it was measured, else at the first rate
    at = default_hz if default_hz in rates else rates[0]
    headline = by_rate[f"{at:g}"]
    missed_by_rate = {r: by_rate[f"{r:g}"]["missed_fraction"] for r in rates}
    return {
        "default_hz": default_hz, "rates": list(rates), "seconds": seconds, "ratios_at_hz": at,
        "sched": sorted({x["sched"] for r in rates for x in runs[f"firmware@{r:g}"]}),
        "what": "firmware@R: process stack (board streams samples over a pty) at tick R, a 0.5 mm move out and "
                "back then 100 nm fine steps judged on truth, timing from GET_TIMING over the moves; empty@R: "
                "the firmware's tick source with an empty task; naive@R: a time.sleep loop; both at R, "
                "interleaved with the firmware runs"
                + (f"; isolated: each firmware on CPU {iso[0]} alone (spin 150 us, at most half a tick), the board and this process "
                   f"on {iso[1]}, the baselines on CPU {iso[0]} alone" if iso is not None else ""),
        "isolated": None if iso is None else {"firmware_cpu": iso[0], "other_cpus": iso[1]},
        "paths": out_paths,
        "missed_over_empty": headline["missed_over_empty"],
        "missed_fraction_over_empty": headline["missed_fraction_over_empty"],
        "p99_over_naive": headline["p99_over_naive"],
        "by_rate": by_rate,
        "missed_fraction_by_rate": {f"{r:g}": m for r, m in missed_by_rate.items()},
        "proposed_default_hz": default_rate(missed_by_rate),
    }


#: issue 11's acceptance lines, per rate: missed <= 2 x the empty task's, p99 lateness <=
#: 0.25 x the naive loop's, the 100 nm settle <= 3 ms (on an idle machine), missed <= 2 %
TARGETS = {"missed_over_empty": 2.0, "p99_over_naive": 0.25, "settle_ms": 3.0, "missed_fraction": MISSED_LIMIT}


def rate_ratios(runs: dict[str, list[dict[str, Any]]], rate: float,
                ratio_summary: Callable[..., dict[str, Any]]) -> dict[str, Any]:
    """One rate's figures against its own baselines, repeat by repeat (``runs``: the records
    of ``firmware@R``, ``empty@R`` and ``naive@R`` in repeat order), and whether each of
    :data:`TARGETS` is met by the median."""
    fw, empty, naive = runs[f"firmware@{rate:g}"], runs[f"empty@{rate:g}"], runs[f"naive@{rate:g}"]
    missed_over_empty = ratio_summary([f["missed_ticks"] for f in fw], [max(1, e["missed_ticks"]) for e in empty])
    fraction_over_empty = ratio_summary(
        [f["missed_fraction"] for f in fw],
        [max(e["missed_fraction"], 1.0 / max(1, e["ticks"] + e["missed_ticks"])) for e in empty])
    p99_over_naive = ratio_summary([f["p99_us"] for f in fw], [max(n["p99_us"], 1e-3) for n in naive])
    missed = statistics.median(f["missed_fraction"] for f in fw)
    def median_of(key: str) -> float:  # over the runs that reached a fine step
        values = [f[key] for f in fw if not math.isnan(f[key])]
        return statistics.median(values) if values else float("nan")

    settle = median_of("settle_ms_median")
    return {
        "missed_fraction": missed, "settle_ms_median": settle,
        "settle_from_sample_ms_median": median_of("settle_from_sample_ms_median"),
        "missed_over_empty": missed_over_empty, "missed_fraction_over_empty": fraction_over_empty,
        "p99_over_naive": p99_over_naive,
        "meets": {"missed_over_empty": fraction_over_empty["median"] <= TARGETS["missed_over_empty"],
                  "p99_over_naive": p99_over_naive["median"] <= TARGETS["p99_over_naive"],
                  "settle_ms": settle <= TARGETS["settle_ms"],
                  "missed_fraction": missed <= TARGETS["missed_fraction"]},
    }
