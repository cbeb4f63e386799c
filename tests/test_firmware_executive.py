"""Executive: ordering, periods, lateness statistics, the count-and-skip overrun policy."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import pytest

from firmware_py.clocks import VirtualClock, WallClock
from firmware_py.executive import Executive, ExecutiveStats, LatenessStats, OverrunEvent, TaskError

P_NS = 50_000  # 20 kHz


def test_priority_order_then_registration_order() -> None:
    clock = VirtualClock(20_000.0)
    ex = Executive(clock)
    calls: list[str] = []
    ex.add_task("low", lambda t: calls.append("low"), priority=5)
    ex.add_task("high", lambda t: calls.append("high"), priority=0)
    ex.add_task("high2", lambda t: calls.append("high2"), priority=0)
    ex.run(2)
    assert calls == ["high", "high2", "low"] * 2


def test_periods_phases_and_time_argument() -> None:
    clock = VirtualClock(20_000.0)
    ex = Executive(clock)
    every: list[float] = []
    third: list[float] = []
    ex.add_task("every", every.append)
    ex.add_task("third", third.append, period_ticks=3, phase=1)
    stats = ex.run(10)
    assert every == [k * 50e-6 for k in range(10)]
    assert third == [k * 50e-6 for k in (1, 4, 7)]
    assert stats.slots == 10 and stats.ticks_run == 10
    assert stats.overruns == 0 and stats.missed_ticks == 0
    assert stats.lateness_max_ns == 0 and stats.lateness_p99_ns == 0
    assert [t.calls for t in stats.tasks] == [10, 3]


def test_bad_registrations_refused() -> None:
    ex = Executive(VirtualClock())
    ex.add_task("a", lambda t: None)
    with pytest.raises(ValueError):
        ex.add_task("a", lambda t: None)
    with pytest.raises(ValueError):
        ex.add_task("b", lambda t: None, period_ticks=0)
    with pytest.raises(ValueError):
        ex.add_task("c", lambda t: None, period_ticks=2, phase=2)
    with pytest.raises(ValueError):
        VirtualClock(jitter=1.0)


def test_jitter_lateness_statistics_and_determinism() -> None:
    def run(seed: int) -> tuple[list[float], ExecutiveStats]:
        clock = VirtualClock(20_000.0, jitter=0.2, seed=seed)
        ex = Executive(clock)
        seen: list[float] = []
        ex.add_task("t", seen.append)
        return seen, ex.run(5000)

    seen, stats = run(7)
    seen2, stats2 = run(7)
    assert seen == seen2
    # execution times are real CPU time; everything else is deterministic
    assert dataclasses.replace(stats, tasks=()) == dataclasses.replace(stats2, tasks=())
    assert stats.lateness_max_ns < 0.2 * P_NS
    # uniform in [0, 0.2 P): median 0.1 P = 5 us, p99 ~ 0.198 P; bins are P/500 = 100 ns
    assert abs(stats.lateness_p50_ns - 5_000) <= 400
    assert 9_500 <= stats.lateness_p99_ns <= 10_000
    assert all(0 <= t - k * 50e-6 < 0.2 * 50e-6 for k, t in enumerate(seen))
    assert run(8)[0] != seen


def test_histogram_and_percentiles() -> None:
    h = LatenessStats(P_NS, bins_per_period=500)
    for v in (0, 100, 200, 300, 10_000_000):
        h.record(v)
    edges, counts = h.histogram()
    assert counts.sum() == 5 and counts[-1] == 1  # overflow bin
    assert edges[1] == 100
    assert h.max_ns == 10_000_000
    assert h.p50_ns == 300  # third value's bin [200, 300) upper edge
    with pytest.raises(ValueError):
        h.percentile_ns(101)


def test_overrun_counts_and_skips_never_catches_up() -> None:
    clock = VirtualClock(20_000.0)
    events: list[OverrunEvent] = []
    ex = Executive(clock, on_overrun=events.append)
    slots: list[int] = []
    slow_at = {5}

    def task(t: float) -> None:
        k = round(t * 1e9) // P_NS
        slots.append(k)
        if k in slow_at:
            clock.consume(int(2.5 * P_NS))  # this tick takes 2.5 periods

    quarter: list[float] = []
    ex.add_task("fast", task)
    ex.add_task("quarter", quarter.append, period_ticks=4, phase=3, priority=1)
    stats = ex.run(20)
    # slot 5 ended at 7.5 P, inside slot 7's window [7P, 8P): slot 6 (wholly passed) is
    # missed and never run; slot 7 runs 0.5 P late
    assert 6 not in slots
    assert slots == [0, 1, 2, 3, 4, 5, 7, *range(8, 20)]
    assert stats.missed_ticks == 1
    assert stats.overruns == 1  # slot 5's work ended after slot 6's start
    assert stats.slots == 20 and stats.ticks_run == 19
    assert stats.lateness_max_ns == P_NS // 2  # slot 7 started 0.5 P late
    # the period-4 task (releases 3, 7, 11, ...) runs once per release, slot 7 late, no burst
    assert [round(t / 50e-6, 6) for t in quarter] == [3.0, 7.5, 11.0, 15.0, 19.0]
    assert {e.missed for e in events} == {0, 1}


def test_long_stall_skips_whole_slots_and_counts_skipped_releases() -> None:
    clock = VirtualClock(1_000.0)
    ex = Executive(clock)
    seen: list[float] = []

    def stall(t: float) -> None:
        if len(seen) == 2:
            clock.consume(10_000_000)  # 10 periods
        seen.append(t)

    st_every = ex.add_task("stall", stall)
    st_even = ex.add_task("even", lambda t: None, period_ticks=2)
    stats = ex.run(30)
    assert stats.slots == 30
    assert stats.missed_ticks == 9  # slots 3..11 passed; slot 12 runs (t = 12 ms exactly)
    assert stats.ticks_run == 21
    assert st_every.calls == 21
    assert stats.overruns == 1
    assert st_even.skipped == 4  # releases 4, 6, 8, 10 fell in missed slots
    assert seen[3] == pytest.approx(12e-3)


def test_task_exception_is_loud() -> None:
    ex = Executive(VirtualClock())

    def boom(t: float) -> None:
        raise RuntimeError("sensor on fire")

    ex.add_task("boom", boom)
    with pytest.raises(TaskError) as info:
        ex.run(3)
    assert info.value.task == "boom" and info.value.slot == 0
    assert isinstance(info.value.__cause__, RuntimeError)


@pytest.mark.wallclock
def test_wall_clock_holds_1khz_roughly() -> None:
    clock = WallClock(1_000.0)
    ex = Executive(clock)
    seen: list[float] = []
    ex.add_task("t", seen.append)
    stats = ex.run(100)
    assert stats.slots == 100 and stats.ticks_run + stats.missed_ticks == 100
    assert seen[-1] >= 0.09 - 1e-9
    assert stats.lateness_p50_ns < 1_000_000  # tolerant: half a period would already be bad


def test_period_one_tasks_count_missed_releases_and_join_mid_run() -> None:
    """The common case (period-1 tasks) has its own fast path: it must keep the contract --
    releases in missed slots are counted as skipped when the task next runs, a task added
    between runs starts at the next slot, and a failing task is not marked as run."""
    clock = VirtualClock(20_000.0)
    ex = Executive(clock)
    seen: list[tuple[str, int]] = []

    def task(name: str, stall_at: int = -1) -> Callable[[float], None]:
        def fn(t: float) -> None:
            k = round(t * 1e9) // P_NS
            seen.append((name, k))
            if k == stall_at:
                clock.consume(3 * P_NS + P_NS // 2)  # ends at k + 3.5 P: slots k+1, k+2 pass
        return fn

    a = ex.add_task("a", task("a", stall_at=4))
    b = ex.add_task("b", task("b"), priority=1)
    ex.run(5)  # slots 0..4; slot 4 stalls
    assert a.skipped == b.skipped == 0
    c = ex.add_task("c", task("c"), priority=2)
    stats = ex.run(10)  # slots 5..14: 5 and 6 missed, 7 runs late
    assert stats.missed_ticks == 2 and stats.slots == 15
    assert a.skipped == b.skipped == 2 and c.skipped == 2  # c was due from slot 5
    assert [k for n, k in seen if n == "c"] == list(range(7, 15))
    assert a.calls == b.calls == 5 + 8 and c.calls == 8

    boom = Executive(VirtualClock(20_000.0))
    fails = [True]

    def flaky(t: float) -> None:
        if fails.pop(0) if fails else False:
            raise RuntimeError("once")

    st = boom.add_task("flaky", flaky)
    with pytest.raises(TaskError):
        boom.run(3)
    assert st.calls == 0 and boom.slot == 0
    boom.run(2)  # the failed slot runs again, the task with it
    assert st.calls == 2 and st.skipped == 0
