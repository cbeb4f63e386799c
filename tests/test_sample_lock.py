"""The wall-clock tick locked to the board's sample clock (firmware_py/sample_lock.py): the
loop filter's arithmetic, the executive's schedule shift, the tick source's arrival timing,
and on a process stack the lock's counters."""

from __future__ import annotations

import os
import threading
import time

import pytest

from firmware_py.clocks import VirtualClock, WallClock
from firmware_py.executive import Executive
from firmware_py.sample_lock import MAX_TARGET_FRACTION, TARGET_NS, SampleLock

T_NS = 500_000  # 2 kHz


def test_the_lock_moves_the_tick_toward_the_target_by_at_most_one_percent() -> None:
    lock = SampleLock(T_NS)
    assert lock.target_ns == TARGET_NS == 120_000 and lock.max_step_ns == 5_000 and lock.gain == 0.1
    assert lock.update(170_000) == 5_000  # 50 us late: 0.1 x 50 us = 5 us later
    assert lock.update(130_000) == 1_000
    assert lock.update(450_000) == 5_000  # clamped to 1 % of the period
    assert lock.update(90_000) == -3_000  # early: earlier
    assert lock.update(TARGET_NS) == 0
    # an arrival during the tick's work is a bound: it moves the tick only when below the target
    assert lock.update(70_000, bound=True) == -5_000
    assert lock.update(150_000, bound=True) == 0
    assert lock.update(None) == 0  # none came: nothing moves
    assert (lock.timed, lock.bounded, lock.missing) == (5, 2, 1)
    assert lock.shifted_ns == 5_000 + 1_000 + 5_000 - 3_000 - 5_000 == 3_000
    assert lock.moved_ns == 19_000 and lock.last_phase_ns == TARGET_NS


def test_a_constant_phase_converges_to_the_target_and_stays() -> None:
    """The closed loop on an ideal arrival stream: the board's samples every period at a
    fixed instant, the tick moved by what the lock says; from any starting phase the arrival
    settles at the target within period / step ticks, then no more moves."""
    for start in (0, 60_000, 119_000, 121_000, 300_000, 499_000):
        lock = SampleLock(T_NS)
        offset = 0  # the tick schedule's offset
        arrival = 37_000  # the board's samples arrive at 37 us + k T (its own clock)
        for _ in range(200):
            tick = offset + start
            phase = (arrival - tick) % T_NS
            work = 80_000  # what the tick itself takes: arrivals before its end are bounds
            offset += lock.update(phase, bound=phase < work) if phase >= 0 else 0
        final = (arrival - (offset + start)) % T_NS
        assert abs(final - TARGET_NS) <= 10_000, (start, final)  # within 2 steps of the target


def test_refused_settings() -> None:
    with pytest.raises(ValueError, match="target_ns"):
        SampleLock(200_000)  # 5 kHz: the 120 us target is past a quarter of the period
    assert not SampleLock.enabled_for(200_000) and SampleLock.enabled_for(T_NS) and SampleLock.enabled_for(1_000_000)
    assert MAX_TARGET_FRACTION == 0.25
    for bad in ({"gain": 0.0}, {"gain": 1.5}, {"max_step_ns": 0}):
        with pytest.raises(ValueError):
            SampleLock(T_NS, **bad)  # type: ignore[arg-type]


def test_the_executive_schedule_shifts_within_an_eighth_of_a_period() -> None:
    clock = VirtualClock(2_000.0)
    ex = Executive(clock)
    starts: list[float] = []
    ex.add_task("t", starts.append)
    ex.run(2)
    ex.shift(40_000)  # 40 us later from the next slot on
    ex.run(2)
    ex.shift(-62_500)  # P / 8 earlier: allowed
    ex.run(1)
    assert [round(s * 1e9) for s in starts] == [0, 500_000, 1_040_000, 1_540_000, 1_977_500]
    st = ex.stats()
    assert st.ticks_run == 5 and st.missed_ticks == 0 and st.lateness_max_ns == 0  # on the shifted schedule
    for bad in (62_501, -62_501):
        with pytest.raises(ValueError, match="P / 8"):
            ex.shift(bad)
    assert ex.offset_ns == 40_000 - 62_500


def test_the_wall_clock_times_an_arrival_on_a_watched_descriptor() -> None:
    """A wall-clock test, bounded (three waits of 20 ms): data written from a thread 5 ms
    into a wait is timed no earlier than it was written and not long after; data already
    there when a wait starts gives a bound at the wait's start; a quiet wait times nothing."""
    r, w = os.pipe()
    try:
        clock = WallClock(1_000.0, spin_ns=30_000)
        clock.watch(r)
        start = clock.now_ns()
        written: list[int] = []

        def write_later() -> None:
            time.sleep(0.005)
            written.append(clock.now_ns())
            os.write(w, b"x")

        th = threading.Thread(target=write_later)
        th.start()
        clock.wait_until(start + 20_000_000)
        th.join()
        assert clock.arrival_ns is not None and not clock.arrival_bound
        assert written[0] <= clock.arrival_ns < written[0] + 15_000_000  # woken by it (loaded machine: late)
        begun = clock.now_ns()
        clock.wait_until(begun + 20_000_000)  # the byte is still unread: found at the start
        assert clock.arrival_bound and clock.arrival_ns is not None and clock.arrival_ns - begun < 15_000_000
        os.read(r, 16)
        clock.wait_until(clock.now_ns() + 20_000_000)
        assert clock.arrival_ns is None and not clock.arrival_bound
        clock.watch(None)
        os.write(w, b"y")
        clock.wait_until(clock.now_ns() + 1_000_000)
        assert clock.arrival_ns is None  # not watching
    finally:
        os.close(r)
        os.close(w)
