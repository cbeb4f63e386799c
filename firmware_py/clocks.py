"""Tick sources for the executive: a lock-step virtual clock and a real-time wall clock.

Both count integer nanoseconds from their own origin (t = 0 at construction). The executive
asks a source to ``wait_until(deadline_ns)`` and reads back the instant the tick actually
started; the difference is the tick's lateness (SPEC §6).

* :class:`VirtualClock` -- lock-step simulation. Waiting costs no wall time: the clock jumps
  to the deadline, optionally plus a seeded, uniform lateness in ``[0, jitter * period)``
  (``--jitter``), so tick instants are perturbed but never early and never reordered.
  Work done by tasks takes zero virtual time unless a task calls :meth:`VirtualClock.consume`
  (used to emulate a slow task when testing the missed-tick policy). Missed ticks (a
  seeded rate) and stalls (given instants and lengths: the whole firmware process
  descheduled, as a loaded machine or a debugger does) make the next tick come later.
  Bit-for-bit deterministic for a given seed.
* :class:`WallClock` -- real time on ``time.perf_counter_ns``: sleeps until shortly before
  the deadline, then spins, so lateness is the machine's true scheduling jitter. Hold
  1-2 kHz on a laptop; 20 kHz is a lock-step rate.
"""

from __future__ import annotations

import math
import random
import time
from abc import ABC, abstractmethod
from collections.abc import Iterable

__all__ = ["TickSource", "VirtualClock", "WallClock"]


def _period_ns(tick_hz: float) -> int:
    if not (tick_hz > 0.0) or tick_hz > 1e7:
        raise ValueError(f"tick_hz {tick_hz!r} outside (0, 1e7] Hz")
    return round(1e9 / tick_hz)


class TickSource(ABC):
    """A monotonic time base with a nominal tick period."""

    def __init__(self, tick_hz: float) -> None:
        self.period_ns: int = _period_ns(tick_hz)
        self.tick_hz: float = float(tick_hz)

    @property
    def period_s(self) -> float:
        """Nominal tick period, s."""
        return self.period_ns * 1e-9

    @abstractmethod
    def now_ns(self) -> int:
        """Present time, ns since the source's origin."""

    @abstractmethod
    def wait_until(self, deadline_ns: int) -> int:
        """Return no earlier than ``deadline_ns``; the result is the actual start instant, ns."""


class VirtualClock(TickSource):
    """Lock-step time: each wait lands exactly on the deadline (plus optional jitter).

    ``jitter``: lateness of each tick as a fraction of the period, uniform in
    ``[0, jitter)``, drawn from ``random.Random(seed)``; ``0 <= jitter < 1``.
    ``missed_rate``: the probability (0 <= p <= 0.5) that a tick comes one whole period
    late, so the executive skips the slot after it (a missed tick, as a loaded machine
    makes them), drawn from a stream of its own (the jitter draws do not change).
    ``stalls``: ``(t_s, duration_s)`` pairs, s: the firmware gets no CPU from ``t_s`` for
    ``duration_s``, so the first tick due at or after ``t_s`` starts no earlier than
    ``t_s + duration_s`` (the executive counts the slots in between as missed; in
    lock-step the board then integrates the whole gap with the last drive, which is what a
    stalled firmware's board does). 0 <= t_s, 0 < duration_s <= 60 s; at most 1000 of them.
    Each stall acts once and changes no random draw.
    """

    def __init__(self, tick_hz: float = 20_000.0, jitter: float = 0.0, seed: int = 0,
                 missed_rate: float = 0.0, stalls: Iterable[tuple[float, float]] = ()) -> None:
        super().__init__(tick_hz)
        if not (0.0 <= jitter < 1.0):
            raise ValueError(f"jitter {jitter!r} outside [0, 1) of a period")
        if not (0.0 <= missed_rate <= 0.5):
            raise ValueError(f"missed tick rate {missed_rate!r} outside [0, 0.5]")
        self.jitter = float(jitter)
        self.missed_rate = float(missed_rate)
        #: the stalls still to come, as (start ns, end ns), in time order
        self._stalls = _stall_windows(stalls)
        #: the stalls that have acted so far
        self.stalls_taken = 0
        self._rng = random.Random(seed)
        self._miss_rng = random.Random(seed ^ 0x4D1557ED)
        self._now_ns = 0

    def now_ns(self) -> int:
        return self._now_ns

    def wait_until(self, deadline_ns: int) -> int:
        if self.jitter > 0.0:
            deadline_ns += int(self._rng.random() * self.jitter * self.period_ns)
        if self.missed_rate > 0.0 and self._miss_rng.random() < self.missed_rate:
            deadline_ns += self.period_ns  # a whole period late: the next slot is missed
        stalls = self._stalls
        while stalls and deadline_ns >= stalls[0][0]:
            _, end_ns = stalls.pop(0)
            self.stalls_taken += 1
            if end_ns > deadline_ns:
                deadline_ns = end_ns  # the firmware had no CPU until the stall's end
        if deadline_ns > self._now_ns:  # (never earlier than now: a task may have consumed time)
            self._now_ns = deadline_ns
        return self._now_ns

    def consume(self, ns: int) -> None:
        """Advance virtual time by ``ns`` >= 0 (a task pretending to take that long)."""
        if ns < 0:
            raise ValueError("cannot consume negative time")
        self._now_ns += int(ns)


def _stall_windows(stalls: Iterable[tuple[float, float]]) -> list[tuple[int, int]]:
    """Validated stalls as (start ns, end ns), in time order (see :class:`VirtualClock`)."""
    windows: list[tuple[int, int]] = []
    for item in stalls:
        try:
            start_s, duration_s = (float(v) for v in item)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"stall {item!r} is not a (t_s, duration_s) pair") from exc
        if not (math.isfinite(start_s) and start_s >= 0.0):
            raise ValueError(f"stall start {start_s!r} s must be finite and >= 0")
        if not (math.isfinite(duration_s) and 0.0 < duration_s <= 60.0):
            raise ValueError(f"stall duration {duration_s!r} s outside (0, 60]")
        start_ns = round(start_s * 1e9)
        windows.append((start_ns, start_ns + round(duration_s * 1e9)))
        if len(windows) > 1000:
            raise ValueError("more than 1000 stalls")
    return sorted(windows)


def _set_timer_slack(ns: int) -> bool:
    """Linux: shrink this thread's timer slack (default 50 us), by which the kernel may defer a
    sleep's wake-up to batch timers. Best effort; False where it is not available."""
    try:
        import ctypes
        import ctypes.util

        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return bool(libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0) == 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


class WallClock(TickSource):
    """Real time: hybrid sleep + spin on ``time.perf_counter_ns``.

    ``spin_ns``: the final stretch before a deadline is spun rather than slept (OS sleep
    granularity is ~50-100 us on Linux); default 200 us. ``timer_slack_ns``: the thread's
    timer slack is set to this (Linux ``PR_SET_TIMERSLACK``; None: left at the OS default,
    50 us), so that a sleep ends closer to when it was asked to (``slack_set`` says whether
    it took).
    """

    def __init__(self, tick_hz: float = 1_000.0, spin_ns: int = 200_000, timer_slack_ns: int | None = None) -> None:
        super().__init__(tick_hz)
        if spin_ns < 0:
            raise ValueError("spin_ns must be >= 0")
        if timer_slack_ns is not None and timer_slack_ns < 1:
            raise ValueError("timer_slack_ns must be >= 1 ns")
        self.spin_ns = int(spin_ns)
        self.slack_set = _set_timer_slack(timer_slack_ns) if timer_slack_ns is not None else False
        self._origin = time.perf_counter_ns()

    def now_ns(self) -> int:
        return time.perf_counter_ns() - self._origin

    def wait_until(self, deadline_ns: int) -> int:
        remaining = deadline_ns - self.now_ns()
        if remaining > self.spin_ns:
            time.sleep((remaining - self.spin_ns) * 1e-9)
        now = self.now_ns()
        while now < deadline_ns:
            now = self.now_ns()
        return now
