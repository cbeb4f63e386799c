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
  the deadline, then spins, so lateness is the machine's true scheduling jitter. How long
  before is fixed, or learnt (``max_spin_ns``): the 99th percentile of this machine's own
  sleep overshoot (:class:`OvershootQuantile`), which is 5-150 us depending on the host.
  Hold 1-2 kHz on a laptop; 20 kHz is a lock-step rate.
"""

from __future__ import annotations

import math
import random
import time
from abc import ABC, abstractmethod
from collections.abc import Iterable

__all__ = ["TickSource", "VirtualClock", "WallClock", "OvershootQuantile"]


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


class OvershootQuantile:
    """A running estimate of a high quantile of a sleep's overshoot (ns): how much later than
    asked a ``time.sleep`` returns on this machine (timer slack, a hypervisor's timer, a
    wake-up that waits for a busy CPU).

    Stochastic approximation: each observation above the estimate raises it by ``step_ns *
    q``, each at or below lowers it by ``step_ns * (1 - q)``, so it settles where a fraction
    ``q`` of the observations lie below it, and follows a machine whose load changes (one
    outlier moves it by ``step_ns`` at most). Bounded to ``[low_ns, high_ns]``. No clock, no
    randomness: the same observations give the same estimate."""

    def __init__(self, q: float = 0.99, step_ns: float = 2_000.0, low_ns: float = 0.0,
                 high_ns: float = 1e9, start_ns: float | None = None) -> None:
        if not 0.5 <= q < 1.0:
            raise ValueError(f"quantile {q!r} outside [0.5, 1)")
        if not (step_ns > 0.0 and 0.0 <= low_ns <= high_ns):
            raise ValueError("need step_ns > 0 and 0 <= low_ns <= high_ns")
        self.q = float(q)
        self._up = float(step_ns) * self.q
        self._down = float(step_ns) * (1.0 - self.q)
        self.low_ns = float(low_ns)
        self.high_ns = float(high_ns)
        self.value_ns = min(self.high_ns, max(self.low_ns, self.low_ns if start_ns is None else float(start_ns)))
        self.count = 0

    def observe(self, overshoot_ns: float) -> float:
        """Take one overshoot (ns) and return the new estimate (ns)."""
        v = self.value_ns + self._up if overshoot_ns > self.value_ns else self.value_ns - self._down
        self.value_ns = v = min(self.high_ns, max(self.low_ns, v))
        self.count += 1
        return v


class WallClock(TickSource):
    """Real time: hybrid sleep + spin on ``time.perf_counter_ns``.

    ``spin_ns``: the final stretch before a deadline is spun rather than slept (OS sleep
    granularity is ~50-100 us on Linux); default 200 us. ``max_spin_ns`` (> ``spin_ns``): the
    stretch is learnt instead, between the two: the 99th percentile of this clock's own
    sleep overshoots (:class:`OvershootQuantile`, ``spin`` says what it is now), plus 5 us, so
    that ~99 % of the wake-ups come before the deadline whatever this host's timers do; the
    price is the CPU the spin takes. ``timer_slack_ns``: the thread's timer slack is set to
    this (Linux ``PR_SET_TIMERSLACK``; None: left at the OS default, 50 us), so that a sleep
    ends closer to when it was asked to (``slack_set`` says whether it took).
    """

    #: the learnt spin covers the overshoot's estimate plus this (ns)
    SPIN_GUARD_NS = 5_000

    def __init__(self, tick_hz: float = 1_000.0, spin_ns: int = 200_000, timer_slack_ns: int | None = None,
                 max_spin_ns: int | None = None) -> None:
        super().__init__(tick_hz)
        if spin_ns < 0:
            raise ValueError("spin_ns must be >= 0")
        if timer_slack_ns is not None and timer_slack_ns < 1:
            raise ValueError("timer_slack_ns must be >= 1 ns")
        if max_spin_ns is not None and not spin_ns < max_spin_ns < self.period_ns:
            raise ValueError(f"max_spin_ns {max_spin_ns!r} must lie between spin_ns and the period")
        self.spin_ns = int(spin_ns)
        self.max_spin_ns = None if max_spin_ns is None else int(max_spin_ns)
        self._overshoot = None if max_spin_ns is None else OvershootQuantile(
            low_ns=max(0, spin_ns - self.SPIN_GUARD_NS), high_ns=max_spin_ns - self.SPIN_GUARD_NS)
        self.slack_set = _set_timer_slack(timer_slack_ns) if timer_slack_ns is not None else False
        self._origin = time.perf_counter_ns()

    @property
    def spin(self) -> int:
        """The stretch before a deadline spun now (ns): ``spin_ns``, or the learnt one."""
        o = self._overshoot
        return self.spin_ns if o is None else int(o.value_ns) + self.SPIN_GUARD_NS

    def now_ns(self) -> int:
        return time.perf_counter_ns() - self._origin

    def wait_until(self, deadline_ns: int) -> int:
        o = self._overshoot
        spin = self.spin_ns if o is None else int(o.value_ns) + self.SPIN_GUARD_NS
        remaining = deadline_ns - self.now_ns()
        if remaining > spin:
            wake = deadline_ns - spin
            time.sleep((remaining - spin) * 1e-9)
            now = self.now_ns()
            if o is not None:
                o.observe(now - wake)
        now = self.now_ns()
        while now < deadline_ns:
            now = self.now_ns()
        return now
