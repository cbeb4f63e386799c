"""Cooperative fixed-tick executive (SPEC §3.1).

Contract
--------
* **Time base.** A :class:`~firmware_py.clocks.TickSource` of period P (integer ns). Slot k
  is scheduled at S_k = k * P (the source's origin is slot 0).
* **Tasks.** Registered with a name, a callable ``fn(t_s)``, a period in ticks N >= 1, a
  phase 0 <= phi < N and a priority (lower number runs first; ties run in registration
  order). A task is *released* at the slots k with k % N == phi. In an executed slot the
  released tasks run in priority order, each to completion, each called with the slot's
  actual start time in seconds. Tasks never read the clock; time is their argument.
* **Measurements.** Per slot: lateness = actual start - S_k, in a :class:`LatenessStats`
  histogram (p50 / p99 / max). Per task: call count, execution time (mean / max, real
  ``perf_counter_ns`` time even under the virtual clock), skipped releases, and *task
  overruns*: calls that took longer than the task's budget (``budget_ns``, default one tick
  period: a task that alone takes a whole period cannot leave the slot on time).
* **Deadline.** A slot's work must end before S_{k+1}. If it does not, that is an
  *overrun* (counted, reported to ``on_overrun``).
* **Missed-tick policy: count and skip, never catch up.** When the executive gets the CPU
  back at time t >= S_{k+1} + P (one or more whole slots have passed), those slots are
  *missed*: counted in ``missed_ticks``, reported to ``on_overrun``, and never executed.
  Execution resumes at the slot m whose window [S_m, S_{m+1}) contains t (so lateness of an
  executed slot is always < P). A task whose release fell in a missed slot is counted as
  skipped and runs at its next release -- at most one call per task per slot, no burst.
* **Loud failure.** A task that raises stops the executive: :class:`TaskError` names the
  task and the slot and chains the original exception; nothing else runs in that slot.
* :meth:`Executive.run` advances the schedule by exactly ``n_slots`` slots (executed +
  missed), so a run covers ``n_slots * P`` of schedule time whatever happened.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from firmware_py.clocks import TickSource
from firmware_py.errors import TaskError

if TYPE_CHECKING:  # numpy only for histogram(): a firmware process does not load it
    import numpy as np

__all__ = [
    "Executive",
    "ExecutiveStats",
    "LatenessStats",
    "OverrunEvent",
    "TaskError",
    "TaskStats",
]


@dataclass(frozen=True, slots=True)
class OverrunEvent:
    """Reported to ``on_overrun``: ``slot`` whose work ended late (``ended_late_ns`` past the
    next slot's start), and ``missed`` slots skipped as a consequence (0 if none)."""

    slot: int
    ended_late_ns: int
    missed: int


class LatenessStats:
    """Histogram of tick lateness with exact max.

    Bins are linear, ``period / bins_per_period`` wide, over [0, ``periods`` * period);
    later values go to an overflow bin. Percentiles are the upper edge of the bin holding
    the quantile (resolution one bin, conservative) or the exact max if that is smaller.
    """

    def __init__(self, period_ns: int, bins_per_period: int = 500, periods: int = 2) -> None:
        self.bin_ns = max(1, period_ns // bins_per_period)
        # a list, not an array: one increment per tick costs 5x less on a Python int
        self._counts: list[int] = [0] * (bins_per_period * periods + 1)
        self._last = len(self._counts) - 1
        self.count = 0
        self.max_ns = 0
        self.total_ns = 0

    def record(self, lateness_ns: int) -> None:
        """Add one lateness sample (negative values count as 0)."""
        if lateness_ns <= 0:
            self._counts[0] += 1
            self.count += 1
            return
        i = lateness_ns // self.bin_ns
        self._counts[i if i < self._last else self._last] += 1
        self.count += 1
        self.total_ns += lateness_ns
        if lateness_ns > self.max_ns:
            self.max_ns = lateness_ns

    def percentile_ns(self, q: float) -> int:
        """Lateness at quantile ``q`` in [0, 100], ns (0 if nothing was recorded)."""
        if not (0.0 <= q <= 100.0):
            raise ValueError(f"quantile {q!r} outside [0, 100]")
        if self.count == 0:
            return 0
        rank = max(1, math.ceil(q / 100.0 * self.count))
        # the first bin whose running count reaches the rank (numpy's searchsorted of the
        # cumulative sum, written out: the firmware process does not load numpy for it)
        i, running = 0, 0
        for i, c in enumerate(self._counts):  # noqa: B007 - i is the result
            running += c
            if running >= rank:
                break
        return min((i + 1) * self.bin_ns, self.max_ns)

    @property
    def p50_ns(self) -> int:
        return self.percentile_ns(50.0)

    @property
    def p99_ns(self) -> int:
        return self.percentile_ns(99.0)

    @property
    def mean_ns(self) -> float:
        return self.total_ns / self.count if self.count else 0.0

    def histogram(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lower_edges_ns, counts)``; the last bin is the overflow bin."""
        import numpy as np

        edges = np.arange(len(self._counts), dtype=np.int64) * self.bin_ns
        return edges, np.asarray(self._counts, dtype=np.int64)


@dataclass(slots=True)
class TaskStats:
    """Per-task counters. Times in ns of real CPU time."""

    name: str
    period_ticks: int
    priority: int
    calls: int = 0
    skipped: int = 0  #: releases that fell in missed slots
    total_ns: int = 0
    max_ns: int = 0
    budget_ns: int = 0  #: a call longer than this is a task overrun (0: no budget)
    overruns: int = 0  #: calls longer than ``budget_ns``

    @property
    def mean_ns(self) -> float:
        return self.total_ns / self.calls if self.calls else 0.0


@dataclass(slots=True)
class _Task:
    name: str
    fn: Callable[[float], None]
    period: int
    phase: int
    priority: int
    order: int
    next_release: int
    stats: TaskStats
    budget: int  #: ns; a call longer than this is counted in stats.overruns


@dataclass(frozen=True)
class ExecutiveStats:
    """Snapshot of the executive's counters."""

    slots: int  #: schedule slots elapsed (executed + missed)
    ticks_run: int  #: slots executed
    overruns: int  #: slots whose work ended after the next slot's start
    missed_ticks: int  #: slots skipped
    lateness_p50_ns: int
    lateness_p99_ns: int
    lateness_max_ns: int
    lateness_mean_ns: float
    tasks: tuple[TaskStats, ...] = field(default_factory=tuple)


class Executive:
    """Runs registered tasks on a fixed tick from an injected :class:`TickSource`."""

    def __init__(self, clock: TickSource, on_overrun: Callable[[OverrunEvent], None] | None = None) -> None:
        self.clock = clock
        self.on_overrun = on_overrun
        self.lateness = LatenessStats(clock.period_ns)
        self._tasks: list[_Task] = []
        self._slot = 0
        self.ticks_run = 0
        self.overruns = 0
        self.missed_ticks = 0

    def add_task(
        self, name: str, fn: Callable[[float], None], period_ticks: int = 1, priority: int = 0, phase: int = 0,
        budget_ns: int | float | None = None,
    ) -> TaskStats:
        """Register ``fn(t_s)``; returns its live :class:`TaskStats`. Names must be unique.
        ``budget_ns``: the execution time (ns, >= 0; 0 = none) beyond which a call counts as
        a task overrun; default one tick period. (Annotated ``int | float`` so that a
        fractional budget is refused with this ValueError in the compiled build too, not
        with its argument check's TypeError.)"""
        if any(t.name == name for t in self._tasks):
            raise ValueError(f"task {name!r} already registered")
        if int(period_ticks) != period_ticks or period_ticks < 1:
            raise ValueError(f"task {name!r}: period_ticks {period_ticks!r} must be an integer >= 1")
        if int(phase) != phase or not (0 <= phase < period_ticks):
            raise ValueError(f"task {name!r}: phase {phase!r} outside [0, {period_ticks})")
        budget = self.clock.period_ns if budget_ns is None else budget_ns
        if int(budget) != budget or budget < 0:
            raise ValueError(f"task {name!r}: budget_ns {budget_ns!r} must be an integer >= 0")
        first = self._slot + ((phase - self._slot) % period_ticks)
        stats = TaskStats(name, int(period_ticks), int(priority), budget_ns=int(budget))
        self._tasks.append(_Task(name, fn, int(period_ticks), int(phase), int(priority), len(self._tasks), first,
                                 stats, int(budget) or (1 << 62)))
        self._tasks.sort(key=lambda t: (t.priority, t.order))
        return stats

    @property
    def task_stats(self) -> tuple[TaskStats, ...]:
        """The live :class:`TaskStats` of every task, in priority order (no copy)."""
        return tuple(t.stats for t in self._tasks)

    @property
    def slot(self) -> int:
        """Index of the next slot to be scheduled."""
        return self._slot

    def run(self, n_slots: int) -> ExecutiveStats:
        """Advance the schedule by ``n_slots`` slots (see the module contract) and return
        a snapshot of the counters."""
        self.advance(n_slots)
        return self.stats()

    def advance(self, n_slots: int) -> None:
        """:meth:`run` without the snapshot (for callers that run in many short chunks)."""
        if n_slots < 0:
            raise ValueError("n_slots must be >= 0")
        clock = self.clock
        period = clock.period_ns
        wait_until = clock.wait_until
        now_ns = clock.now_ns
        perf_ns = time.perf_counter_ns
        lateness = self.lateness
        counts = lateness._counts
        k = self._slot
        end = k + int(n_slots)
        while k < end:
            due = k * period
            actual = wait_until(due)
            late = actual - due
            if late >= period:
                # whole slots have passed: skip them (never run them late, never burst)
                missed = int(min(late // period, end - k))
                self.missed_ticks += missed
                if self.on_overrun is not None:
                    self.on_overrun(OverrunEvent(k - 1, late, missed))
                k += missed
                self._slot = k
                if k >= end:
                    break
                late = actual - k * period
            if late <= 0:  # on time (always, on a virtual clock without jitter): record(0), inlined
                counts[0] += 1
                lateness.count += 1
            else:
                lateness.record(late)
            # run the slot: the released tasks in priority order (the list is kept sorted)
            t_s = actual * 1e-9
            start = perf_ns()  # one clock read per task boundary: a task's time ends the next one's start
            for task in self._tasks:
                release = task.next_release
                if release == k and task.period == 1:
                    nxt = k + 1  # the common case: a period-1 task, due now
                else:
                    period_ticks = task.period
                    if k < release:
                        continue
                    if release < k:
                        # releases in [next_release, k) fell in missed slots: count them, do not run them
                        task.stats.skipped += (k - release + period_ticks - 1) // period_ticks
                    nxt = k + 1 + ((task.phase - (k + 1)) % period_ticks)
                    if (k - task.phase) % period_ticks != 0:
                        task.next_release = nxt
                        continue
                try:
                    task.fn(t_s)
                except Exception as exc:  # one loud path: name the task and the slot
                    raise TaskError(task.name, k, exc) from exc
                stop = perf_ns()
                spent = stop - start
                start = stop
                st = task.stats
                st.calls += 1
                st.total_ns += spent
                if spent > st.max_ns:
                    st.max_ns = spent
                if spent > task.budget:
                    st.overruns += 1
                task.next_release = nxt
            self.ticks_run += 1
            k += 1
            self._slot = k
            finished = now_ns()
            if finished > k * period:
                self.overruns += 1
                if self.on_overrun is not None:
                    self.on_overrun(OverrunEvent(k - 1, finished - k * period, 0))

    def stats(self) -> ExecutiveStats:
        """A snapshot of all counters."""
        lat = self.lateness
        return ExecutiveStats(
            slots=self._slot,
            ticks_run=self.ticks_run,
            overruns=self.overruns,
            missed_ticks=self.missed_ticks,
            lateness_p50_ns=lat.p50_ns,
            lateness_p99_ns=lat.p99_ns,
            lateness_max_ns=lat.max_ns,
            lateness_mean_ns=lat.mean_ns,
            tasks=tuple(
                TaskStats(t.stats.name, t.stats.period_ticks, t.stats.priority, t.stats.calls,
                          t.stats.skipped, t.stats.total_ns, t.stats.max_ns, t.stats.budget_ns, t.stats.overruns)
                for t in self._tasks
            ),
        )
