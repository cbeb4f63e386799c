"""The real-time firmware on the wall clock: few, bounded tests that assert invariants, never
microseconds, so that they hold on a loaded machine (issue 11, item 5's wall-clock part).

* the executive on the real tick source: a stall is detected and counted (slot overrun,
  task overrun, missed ticks), the slots after it are skipped, never run in a burst, and the
  statistics add up to the schedule;
* the process stack (the board streaming its samples over a pty): the live timing read
  with GET_TIMING is consistent with itself and with the tick count; a stopped firmware
  (SIGSTOP, a stall as a loaded machine makes one) comes back counting the missed ticks
  without a burst, and `stickslip up` warns about it in one line;
* a 100 nm fine step on that stack ends on target on the board's ground truth, without a slip
  (its settle time is a benchmark's business, BENCHMARKS.md, not a test's).
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from firmware_py.executive import Executive
from host.cli.stack import wall_tick_source
from host.sim.truth import TruthClient, judge_move
from host.stack.processes import Stack

pytestmark = pytest.mark.wallclock

RATE = 5_000.0


def test_a_stall_is_counted_and_skipped_never_caught_up() -> None:
    clock = wall_tick_source(RATE)
    ex = Executive(clock)
    period = clock.period_ns
    slots_seen: list[int] = []

    def control(t_s: float) -> None:
        slots_seen.append(ex.slot)
        if len(slots_seen) == 200:
            time.sleep(20 * period * 1e-9)  # a 4 ms stall inside one task

    stats = ex.add_task("control", control, budget_ns=period)
    n = 2_000
    st = ex.run(n)
    assert st.ticks_run + st.missed_ticks == n == st.slots  # every slot is run or counted missed
    assert stats.calls == st.ticks_run == len(slots_seen)
    assert stats.overruns >= 1 and st.overruns >= 1  # the stalled call and its slot
    assert st.missed_ticks >= 19  # the stall's slots (a loaded machine adds its own)
    # after the stall: the next call is at least the stall's length of slots later, and no
    # slot is ever run twice or out of order (no burst catch-up)
    i = 199
    assert slots_seen[i + 1] - slots_seen[i] >= 20
    assert all(b > a for a, b in zip(slots_seen, slots_seen[1:], strict=False))
    assert st.lateness_max_ns < period  # an executed slot starts within its own window
    assert 0 <= st.lateness_p50_ns <= st.lateness_p99_ns <= st.lateness_max_ns


@pytest.fixture
def stack() -> Iterator[Stack]:
    with Stack(tick_hz=RATE) as s:
        yield s


def test_live_timing_is_consistent_and_a_fine_step_is_reached_on_truth(stack: Stack) -> None:
    assert stack.firmware is not None and stack.firmware.ready["board_io"] == "stream"
    assert stack.firmware.ready["gc"] == "frozen"
    with stack.positioner() as axis, TruthClient(stack.truth_url) as truth:
        t0 = axis.timing()
        slips0 = axis.status().slip_events
        axis.move_to(100e-9).wait(timeout=5)
        truth.poll(0.05)
        t1 = axis.timing()
        slips1 = axis.status().slip_events
    # judged on the ground truth: there, and without a slip (fine mode; the settle time is a
    # benchmark's figure: a loaded machine stretches it)
    assert truth.latest is not None and abs(truth.latest.position_m - 100e-9) <= 5e-9, truth.latest
    assert slips1 == slips0
    period_s = 1.0 / RATE
    for tm in (t0, t1):
        names = [t.name for t in tm.tasks]
        assert names == ["host_in", "control", "board_out", "host", "accept", "housekeeping"]
        host_in, control, out, host = (tm.task(n) for n in ("host_in", "control", "board_out", "host"))
        assert host_in is not None and control is not None and out is not None and host is not None
        # one snapshot, taken inside the host task that read the request (host_in before
        # control, or host after it; its own call is not yet counted): the tasks of period 1
        # ran in every executed slot, and those before the answering one in this slot too
        # (not yet counted a tick)
        calls = [t.calls - tm.ticks for t in (host_in, control, out, host)]
        assert calls in ([0, 0, 0, 0], [1, 1, 1, 0]), calls
        assert 0.0 <= tm.lateness_p50_s <= tm.lateness_p99_s <= tm.lateness_max_s < period_s
        assert 0 <= tm.stale_ticks <= control.calls
        assert 0.0 < control.mean_s <= control.max_s
        assert 0.0 <= tm.missed_fraction < 1.0
    # counters only grow; ticks and missed together follow the schedule's slots
    assert t1.ticks > t0.ticks and t1.missed_ticks >= t0.missed_ticks and t1.overruns >= t0.overruns


def test_a_stopped_firmware_comes_back_without_a_burst(stack: Stack) -> None:
    assert stack.firmware is not None
    pid = stack.firmware.proc.pid
    with stack.positioner() as axis:
        axis.move_to(50e-9).wait(timeout=5)
        # the wall time brackets both snapshots: taken before the first request leaves, so a
        # reply that reaches a loaded client late cannot make the firmware look ahead of it
        w0 = time.monotonic()
        before = axis.timing()
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(0.15)
        finally:
            os.kill(pid, signal.SIGCONT)
        # the slot the signal stopped finishes first (a request already queued may be answered
        # in it, before the executive sees the lost time): the stall counts from the next slot,
        # which a loaded machine may schedule well after SIGCONT. So ask until it has run
        # (once seen in a loaded suite: a fixed 50 ms wait read the counters before it)
        deadline = time.monotonic() + 5.0
        after = axis.timing()
        while after.missed_ticks - before.missed_ticks < 0.1 * RATE and time.monotonic() < deadline:
            time.sleep(0.02)
            after = axis.timing()
        wall = time.monotonic() - w0
        st = axis.status()
    slots = (after.ticks + after.missed_ticks) - (before.ticks + before.missed_ticks)
    assert after.missed_ticks - before.missed_ticks >= 0.1 * RATE  # the stall is counted...
    assert after.ticks - before.ticks <= (wall - 0.14) * RATE + 50  # ...and not run late in a burst
    assert slots <= wall * RATE + 50  # the schedule never runs ahead of the wall clock
    assert not st.fault  # 0.15 s of silence is within the board's link watchdog (0.3 s)


def _read_until(stream: object, needle: str, timeout_s: float) -> str:
    fd = stream.fileno()  # type: ignore[attr-defined]
    buf = ""
    deadline = time.monotonic() + timeout_s
    while needle not in buf and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            break
        chunk = os.read(fd, 4096).decode(errors="replace")
        if not chunk:
            break
        buf += chunk
    return buf


def test_up_warns_in_one_line_when_ticks_are_missed(tmp_path: Path) -> None:
    state = tmp_path / "state.json"
    env = dict(os.environ, STICKSLIP_STATE=str(state), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "host.cli", "up", "--host-port", "0", "--tick-hz", "5kHz"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stderr is not None
        assert proc.stdout.readline().startswith("stickslip up: host socket://127.0.0.1:")
        fw_pid = json.loads(state.read_text())["pids"][1]
        os.kill(fw_pid, signal.SIGSTOP)  # 0.2 s of a 1 s window: 20 % missed
        try:
            time.sleep(0.2)
        finally:
            os.kill(fw_pid, signal.SIGCONT)
        err = _read_until(proc.stderr, "warning", 5.0)
        warnings = [ln for ln in err.splitlines() if "warning" in ln]
        assert warnings, err
        assert "missed" in warnings[0] and "%" in warnings[0] and "status --timing" in warnings[0]
    finally:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        for pipe in (proc.stdout, proc.stderr):
            if pipe is not None:
                pipe.close()


def test_an_isolated_stack_gives_the_firmware_a_cpu_of_its_own() -> None:
    """``Stack(isolate=True)`` (``up --isolate``): the firmware pinned to the highest CPU this
    process may use, with the 150 us spin, the board on the others, and the stack works: a
    100 nm step ends on target on truth. A machine with one CPU (or a cpuset of one) refuses
    it before anything starts."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        with pytest.raises(ValueError, match="needs 2 CPUs"):
            Stack(isolate=True)
        return
    with Stack(isolate=True) as stack, stack.positioner() as axis, stack.truth_client() as truth:
        assert stack.isolation == (cpus[-1], cpus[:-1])
        assert stack.firmware is not None and stack.board is not None
        assert os.sched_getaffinity(stack.firmware.proc.pid) == {cpus[-1]}
        assert os.sched_getaffinity(stack.board.proc.pid) == set(cpus[:-1])
        assert stack.firmware.ready["spin_us"] == "150" and stack.firmware.ready["cpus"] == str(cpus[-1])
        axis.move_to(0.0).wait(timeout=10)
        r = judge_move(truth, lambda: axis.move_to(100e-9), 100e-9)  # frames: both the power-up one
        assert r.reached and abs(r.final_error_nm) <= 2.48, r
    with pytest.raises(ValueError, match="lock-step"):
        Stack(isolate=True, lockstep=True)
