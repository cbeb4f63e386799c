"""The executive's live timing as the wire carries it (GET_TIMING -> four TIMING rows a page),
and the missed-tick watch behind ``stickslip up``'s warning.

A read is a snapshot: page 0 takes one (:meth:`~firmware_py.executive.Executive.stats`), the
pages after it come from the same one, so that a reader's figures agree with each other
although each page is its own request. Pages (PROTOCOL.md, GET_TIMING): 0 the tick counts (ticks run, missed, slot overruns,
number of tasks); 1 lateness p50 / p99 / max (ns) and the control ticks that found no
fresh board sample; 2 + i task i in priority order (calls, task overruns, mean and max
execution time, ns). Values are 48-bit (``value_hi:value_lo``), never modulo 65536; a
larger value (a 2.8e14 count) saturates.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_py.executive import Executive, ExecutiveStats
from protocol.enums import TimingItem, TimingTask

__all__ = ["timing_rows", "task_id", "MissedTickWatch", "VALUE_MAX"]

#: the largest value a TIMING row carries (48 bits)
VALUE_MAX = (1 << 48) - 1

#: the runtime's task names and their wire ids
_TASK_IDS = {"control": TimingTask.CONTROL, "board_out": TimingTask.BOARD_OUT, "host": TimingTask.HOST,
             "accept": TimingTask.ACCEPT, "housekeeping": TimingTask.HOUSEKEEPING, "host_in": TimingTask.HOST_IN}


def task_id(name: str) -> TimingTask:
    """The wire id of a task name (OTHER for a name the protocol has no id for)."""
    return _TASK_IDS.get(name, TimingTask.OTHER)


def timing_rows(stats: ExecutiveStats, page: int, stale_ticks: int = 0) -> list[tuple[TimingItem, TimingTask, int]]:
    """The four ``(item, task, value)`` rows of ``page`` of a snapshot (``Executive.stats()``:
    every page of one read comes from one snapshot, so they agree); ``ValueError`` past the
    last page."""
    everything = TimingTask.EXECUTIVE
    if page == 0:
        rows = [(TimingItem.TICKS, everything, stats.ticks_run), (TimingItem.MISSED, everything, stats.missed_ticks),
                (TimingItem.OVERRUNS, everything, stats.overruns), (TimingItem.TASKS, everything, len(stats.tasks))]
    elif page == 1:
        rows = [(TimingItem.LATENESS_P50_NS, everything, stats.lateness_p50_ns),
                (TimingItem.LATENESS_P99_NS, everything, stats.lateness_p99_ns),
                (TimingItem.LATENESS_MAX_NS, everything, stats.lateness_max_ns),
                (TimingItem.STALE_TICKS, TimingTask.CONTROL, stale_ticks)]
    elif 2 <= page < 2 + len(stats.tasks):
        st = stats.tasks[page - 2]
        tid = task_id(st.name)
        rows = [(TimingItem.TASK_CALLS, tid, st.calls), (TimingItem.TASK_OVERRUNS, tid, st.overruns),
                (TimingItem.TASK_MEAN_NS, tid, round(st.mean_ns)), (TimingItem.TASK_MAX_NS, tid, st.max_ns)]
    else:
        raise ValueError(f"timing page {page} outside [0, {1 + len(stats.tasks)}]")
    return [(item, task, min(VALUE_MAX, max(0, int(v)))) for item, task, v in rows]


@dataclass
class MissedTickWatch:
    """Missed ticks over windows of ``window_slots`` schedule slots (1 s of ticks): ``check``
    returns the window's missed fraction when a window has closed and it exceeded
    ``threshold`` (0..1), else None. Reads the executive's counters only."""

    executive: Executive
    window_slots: int
    threshold: float = 0.05

    def __post_init__(self) -> None:
        if self.window_slots < 1:
            raise ValueError("window_slots must be >= 1")
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold {self.threshold!r} outside [0, 1]")
        self._slot0 = self.executive.slot
        self._missed0 = self.executive.missed_ticks
        #: windows that exceeded the threshold
        self.bad_windows = 0

    def check(self) -> float | None:
        ex = self.executive
        slots = ex.slot - self._slot0
        if slots < self.window_slots:
            return None
        missed = ex.missed_ticks - self._missed0
        self._slot0, self._missed0 = ex.slot, ex.missed_ticks
        fraction = missed / slots
        if fraction > self.threshold:
            self.bad_windows += 1
            return fraction
        return None
