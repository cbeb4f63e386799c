"""The real-time firmware's pieces that run without the wall clock (deterministic, seeded):
per-task budgets, the GET_TIMING wire form, the missed-tick watch, the streaming board
port's bookkeeping, the firmware on a repeated sample (held, or the fine loop on its
prediction), the design's loop delay and the CLI's refusals. The wall-clock side is tests/test_realtime.py."""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest

from firmware_py.board_link import StreamBoardPort
from firmware_py.board_port import BoardPort, BoardSample, Drive, DriveDC
from firmware_py.clocks import VirtualClock
from firmware_py.executive import Executive
from firmware_py.feedforward import SubStepModel
from firmware_py.fine import FineConfig
from firmware_py.firmware import Firmware
from firmware_py.runtime import FirmwareRuntime
from firmware_py.timing import VALUE_MAX, MissedTickWatch, timing_rows
from host.analysis.loop_models import (
    delay_comp_model,
    discrete_closed_loop_poles,
    discrete_loop_response,
    discretise_plant,
)
from host.analysis.margins import discrete_margins
from host.analysis.step_sim import ON_TARGET_M, simulate_step
from host.sim.axis import SimulatedAxis
from host.sim.lockstep import DirectBoardPort
from protocol.enums import ErrorCode, Mode, TimingItem, TimingTask
from protocol.links import open_link
from protocol.links.pty import open_pty
from protocol.messages import Role, spec
from protocol.params import param
from protocol.peer import Peer
from virtual_board import BoardConfig, VirtualBoard
from virtual_board.server import BoardServer


def _spin(ns: int) -> None:
    end = time.perf_counter_ns() + ns
    while time.perf_counter_ns() < end:
        pass


# ---------------------------------------------------------------------- executive budgets
def test_task_budget_counts_every_call_longer_than_it() -> None:
    ex = Executive(VirtualClock(10_000.0))
    slow = ex.add_task("slow", lambda t: _spin(20_000), budget_ns=1_000)  # 20 us of work, 1 us budget
    quick = ex.add_task("quick", lambda t: None, budget_ns=10_000_000)
    free = ex.add_task("free", lambda t: _spin(20_000), budget_ns=0)  # 0: no budget
    ex.run(50)
    assert (slow.calls, slow.overruns) == (50, 50)
    assert (quick.calls, quick.overruns) == (50, 0)
    assert (free.calls, free.overruns) == (50, 0)
    assert ex.stats().tasks[0].overruns == 50  # the snapshot carries it too
    assert ex.task_stats[0].budget_ns == 1_000


def test_default_budget_is_one_period_and_bad_budgets_are_refused() -> None:
    ex = Executive(VirtualClock(5_000.0))
    assert ex.add_task("a", lambda t: None).budget_ns == 200_000
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="budget_ns"):
            ex.add_task(f"b{bad}", lambda t: None, budget_ns=bad)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- GET_TIMING rows
def test_timing_pages_carry_the_executive_counters() -> None:
    ex = Executive(VirtualClock(20_000.0, missed_rate=0.05, seed=3))
    ex.add_task("control", lambda t: None)
    ex.add_task("host", lambda t: None, priority=10)
    ex.run(4_000)
    p0 = timing_rows(ex.stats(), 0)
    assert [r[0] for r in p0] == [TimingItem.TICKS, TimingItem.MISSED, TimingItem.OVERRUNS, TimingItem.TASKS]
    ticks, missed, _, tasks = (r[2] for r in p0)
    assert ticks == ex.ticks_run and missed == ex.missed_ticks and tasks == 2
    assert ticks + missed == 4_000 and missed > 0
    p1 = timing_rows(ex.stats(), 1, stale_ticks=7)
    assert [r[2] for r in p1] == [ex.lateness.p50_ns, ex.lateness.p99_ns, ex.lateness.max_ns, 7]
    control = timing_rows(ex.stats(), 2)
    assert {r[1] for r in control} == {TimingTask.CONTROL}
    assert control[0] == (TimingItem.TASK_CALLS, TimingTask.CONTROL, ticks)
    assert timing_rows(ex.stats(), 3)[0][1] is TimingTask.HOST
    with pytest.raises(ValueError, match="page 4"):
        timing_rows(ex.stats(), 4)


def test_timing_values_are_48_bit_on_the_wire_and_saturate() -> None:
    ex = Executive(VirtualClock(20_000.0))
    ex.add_task("control", lambda t: None)
    ex.missed_ticks = 5 * 2**32 + 7  # a count no 32-bit field holds
    assert timing_rows(ex.stats(), 0)[1][2] == 5 * 2**32 + 7
    ex.ticks_run = 2**60
    assert timing_rows(ex.stats(), 0)[0][2] == VALUE_MAX
    with SimulatedAxis() as sim:
        sim.stack.executive.missed_ticks = 3 * 2**32 + 70_000
        tm = sim.axis.timing()
    assert tm.missed_ticks == 3 * 2**32 + 70_000  # not modulo 65536, not modulo 2**32


def test_client_timing_agrees_with_the_executive() -> None:
    with SimulatedAxis(seed=2) as sim:
        sim.axis.move_to(100e-9).wait(timeout=1)
        st = sim.axis.status(timing=True)
        ex = sim.stack.executive
        tm = st.timing
        assert tm is not None
        # the request itself runs in a host task of a slot: at most that slot apart
        assert abs(tm.ticks - ex.ticks_run) <= 1 and tm.missed_ticks == 0 and tm.overruns == 0
        assert [t.name for t in tm.tasks] == ["host_in", "control", "host"]
        control = tm.task("control")
        assert control is not None and abs(control.calls - tm.ticks) <= 1
        assert 0.0 < control.mean_s <= control.max_s
        assert tm.lateness_p50_s == tm.lateness_p99_s == tm.lateness_max_s == 0.0  # virtual clock, no jitter
        assert st.as_dict()["timing"]["tasks"]["control"]["calls"] == control.calls


# ---------------------------------------------------------------------- missed-tick watch
def test_missed_tick_watch_flags_windows_over_the_threshold() -> None:
    ex = Executive(VirtualClock(10_000.0, missed_rate=0.1, seed=5))  # ~9 % of slots missed
    ex.add_task("control", lambda t: None)
    watch = MissedTickWatch(ex, window_slots=10_000, threshold=0.05)
    flagged = []
    for _ in range(30):
        ex.run(1_000)
        f = watch.check()
        if f is not None:
            flagged.append(f)
    assert len(flagged) == watch.bad_windows == 3  # 30 000 slots: three 1 s windows
    assert all(0.05 < f < 0.15 for f in flagged)
    quiet = Executive(VirtualClock(10_000.0))
    quiet.add_task("control", lambda t: None)
    calm = MissedTickWatch(quiet, window_slots=10_000)
    quiet.run(30_000)
    assert calm.check() is None and calm.bad_windows == 0
    with pytest.raises(ValueError):
        MissedTickWatch(quiet, window_slots=0)


# ---------------------------------------------------------------------- the streaming port
def _stream_pair() -> tuple[int, StreamBoardPort, object]:
    pty = open_pty()
    link = open_link(pty.name)
    return pty.master_fd, StreamBoardPort(Peer(link, role=Role.FIRMWARE)), pty


def _feed(fd: int, *frames: bytes) -> None:
    for f in frames:
        os.write(fd, f)


def _exchange_fresh(port: StreamBoardPort, t_s: float, before: int) -> BoardSample:
    deadline = time.monotonic() + 2.0  # the pty hands bytes over asynchronously
    while True:
        s = port.exchange(t_s, None)
        if port.samples > before or time.monotonic() > deadline:
            return s
        time.sleep(0.001)


def test_stream_port_unwraps_periods_counts_gaps_and_repeats_when_nothing_is_new() -> None:
    fd, port, pty = _stream_pair()
    sample = spec("BOARD_SAMPLE")
    try:
        with pytest.raises(TimeoutError, match="no board sample yet"):
            port.exchange(0.0, None)
        _feed(fd, sample.frame(1, 100, 1.0, 250, True, 2, 0, False))
        s1 = _exchange_fresh(port, 1e-4, 0)
        assert (s1.counts, s1.periods, s1.generator) == (100, 250, 2)
        # four samples, one lost on the way (seq 4 missing); the 8-bit count wraps 254 -> 3
        _feed(fd, sample.frame(2, 101, 1.0, 252, True, 2, 0, False), sample.frame(3, 102, 1.0, 254, True, 2, 0, False),
              sample.frame(5, 103, 1.0, 3, True, 2, 0, False))
        s2 = _exchange_fresh(port, 2e-4, 1)
        while port.samples < 4:
            s2 = _exchange_fresh(port, 2e-4, port.samples)
        assert (s2.counts, s2.periods) == (103, 256 + 3)
        assert port.samples_lost == 1
        stale_before = port.stale_ticks
        again = port.exchange(3e-4, None)
        assert again is s2 and port.stale_ticks == stale_before + 1  # nothing new: the same object
        # BOARD_COUNTERS re-anchors on the 32-bit count (2 periods completed after the last sample)
        _feed(fd, spec("BOARD_COUNTERS").frame(9, 17, 1024 + 5))
        deadline = time.monotonic() + 2.0
        while port._slips != 17 and time.monotonic() < deadline:
            port.exchange(4e-4, None)
            time.sleep(0.001)
        _feed(fd, sample.frame(6, 104, 1.0, 5, True, 2, 0, True))  # the index bit toggled: the mark was crossed
        s3 = _exchange_fresh(port, 5e-4, port.samples)
        assert s3.periods == 1024 + 5 and s3.slip_events == 17 and s3.index == 1 and s2.index == 0
        # BOARD_INDEX (GET_BOARD_STATUS's third reply) is the reference latch the referencing reads
        _feed(fd, spec("BOARD_INDEX").frame(9, 3, -41_935))
        deadline = time.monotonic() + 2.0
        while port.index_state() != (3, -41_935) and time.monotonic() < deadline:
            port.exchange(6e-4, None)
            time.sleep(0.001)
        assert port.index_state() == (3, -41_935)
    finally:
        port.close()
        pty.close()  # type: ignore[attr-defined]


def test_stream_port_posts_a_drive_once_and_refreshes_it() -> None:
    fd, port, pty = _stream_pair()
    try:
        d = DriveDC(1.0, 1e-4)
        port.post(0.0, d)
        port.post(0.0002, d)  # unchanged within refresh_s (1 ms): not sent again
        port.post(0.0015, d)  # due for its refresh
        assert (port.drives_sent, port.drives_skipped) == (2, 1)
    finally:
        port.close()
        pty.close()  # type: ignore[attr-defined]


# ---------------------------------------------------------------------- the firmware holds
class _RepeatingPort(BoardPort):
    """Hands out a scripted list of samples; ``None`` entries repeat the previous object."""

    def __init__(self, samples: list[BoardSample | None]) -> None:
        self.samples = samples
        self.last: BoardSample | None = None
        self.drives: list[Drive | None] = []

    def exchange(self, t_s: float, drive: Drive | None) -> BoardSample:
        self.drives.append(drive)
        nxt = self.samples.pop(0) if self.samples else None
        if nxt is not None:
            self.last = nxt
        assert self.last is not None
        return self.last

    def clear_faults(self) -> None:
        pass


def _held_sample(k: int, valid: bool = True) -> BoardSample:
    """The scripted sample of tick k at 10 kHz: at rest at 0, 0 V."""
    return BoardSample(k * 1e-4, 0, valid, 0.0, 0, 0)


def _stepping_towards_100nm(delay_comp: bool = True) -> tuple[Firmware, _RepeatingPort]:
    """A 10 kHz firmware in fine mode on scripted samples, two ticks into a 100 nm step."""
    port = _RepeatingPort([_held_sample(k) for k in range(22)])
    fw = Firmware(port, tick_hz=10_000.0)
    assert fw.set_param(param("fine.delay_comp").id, 1.0 if delay_comp else 0.0) is ErrorCode.OK
    assert fw.set_mode(Mode.FINE).name == "OK"
    for k in range(20):
        fw.tick(k * 1e-4)
    assert fw.move_abs(100e-9).name == "OK"
    fw.tick(20 * 1e-4)
    fw.tick(21 * 1e-4)
    return fw, port


@pytest.mark.parametrize("delay_comp", [False, True])
def test_a_repeated_sample_holds_the_output_or_runs_the_fine_loop_on_its_prediction(delay_comp: bool) -> None:
    """A tick without a fresh sample (a streaming port repeats the object) takes nothing in
    twice. Without the delay compensation the output holds; with it (the default) the fine
    loop runs on the held sample, whose prediction counts the commands sent since: the error
    the loop sees shrinks tick by tick although the sample does not change, and no such
    tick is a bad sample or a board timeout."""
    fw, port = _stepping_towards_100nm(delay_comp)
    before = fw.drive
    assert isinstance(before, DriveDC) and before.volts > 10.0  # stepping towards 100 nm
    port.samples = [None, None, None]  # three ticks with nothing new
    out = fw._fine.last_output()
    assert out is not None
    errors = [out.error_m]
    for k in range(22, 25):
        fw.tick(k * 1e-4)
        drive = fw.drive
        assert isinstance(drive, DriveDC)
        if delay_comp:
            assert drive is not before and 0.0 < drive.volts <= 150.0
            out = fw._fine.last_output()
            assert out is not None
            errors.append(out.error_m)
        else:
            assert drive is before  # held: the fine loop did not run on the old sample again
        assert not fw.status().flags & 512  # SENSOR_INVALID: a repeat is not a bad sample
    if delay_comp:  # the prediction: the same sample, a smaller error each tick
        assert errors[0] > errors[1] > errors[2] > errors[3] > 0.0, errors
        assert errors[3] < 0.8 * errors[0], errors
    port.samples = [_held_sample(25)]
    fw.tick(25 * 1e-4)
    assert fw.drive is not before  # the next fresh sample runs the loop again
    assert fw.status().counters.board_timeouts == 0


def test_a_repeated_invalid_sample_holds_the_fine_loop() -> None:
    """The fine loop runs on a held sample only when that sample was valid: repeated, an
    invalid one holds the output (and the sensor flag stays set)."""
    fw, port = _stepping_towards_100nm()
    port.samples = [_held_sample(22, valid=False), None, None]
    fw.tick(22 * 1e-4)
    held = fw.drive
    for k in (23, 24):
        fw.tick(k * 1e-4)
        assert fw.drive is held
        assert fw.status().flags & 512  # SENSOR_INVALID, from the invalid sample


# ---------------------------------------------------------------------- the design's delay
def test_loop_delay_in_the_model() -> None:
    kp, ki, hz = 2.6e8, 3400.0, 5_000.0
    w = np.array([2e3, 8e3])
    base = discrete_loop_response(kp, ki, hz, w)
    late = discrete_loop_response(kp, ki, hz, w, delay_ticks=2, delay_comp=False)
    assert np.allclose(np.abs(late), np.abs(base))  # a pure delay: same gain
    assert np.allclose(np.angle(late / base), np.angle(np.exp(-2j * w / hz)))  # phase -2 w T
    assert len(discrete_closed_loop_poles(kp, ki, hz, delay_ticks=2, delay_comp=False)) == 8
    assert len(discrete_closed_loop_poles(kp, ki, hz, delay_ticks=2)) == 10  # + the model state, its input
    assert np.allclose(np.sort_complex(discrete_closed_loop_poles(kp, ki, hz)),
                       np.sort_complex(discrete_closed_loop_poles(kp, ki, hz, delay_ticks=0)))
    m0, m2 = discrete_margins(kp, ki, hz), discrete_margins(kp, ki, hz, delay_ticks=2, delay_comp=False)
    assert m2.phase_margin_deg < m0.phase_margin_deg and m2.stable
    # with the firmware's delay compensation the PI sees y + z, z the first-order model M
    # driven by u[k-1] - u[k-1-D]: L = C(z) [z^-D P(z) + M(z) z^-1 (1 - z^-D)], the same loop
    # for D = 0; M(1) is the model's gain, and M is what FineLoop's model does with a ramp
    z = np.exp(1j * w / hz)
    c_z = base / discretise_plant(hz).response(w)
    comp = discrete_loop_response(kp, ki, hz, w, delay_ticks=2)
    a, b0, b1 = delay_comp_model(hz)
    cfg = FineConfig()
    assert (b0 + b1) / (1.0 - a) == pytest.approx(cfg.model_gain_m_per_v, rel=1e-12)
    model = SubStepModel(cfg.model_gain_m_per_v, cfg.model_pole_rad_s)
    m1, _ = model.advance(0.3e-9, 2.0, 5.0, 1.0 / hz, 1.0 / hz)
    assert m1 == pytest.approx(a * 0.3e-9 + b0 * 2.0 + b1 * 5.0, rel=1e-12)
    assert np.allclose(comp, c_z * (late / c_z + (b1 + b0 / z) / (1.0 - a / z) * (1.0 - z**-2.0) / z))
    assert np.allclose(discrete_loop_response(kp, ki, hz, w, delay_ticks=0, delay_comp=False), base)
    # the state-space poles and the frequency response describe one loop: the compensated
    # loop loses stability where its gain margin says (the test of tests/test_design.py)
    mc = discrete_margins(kp, ki, hz, delay_ticks=2)
    k = 10.0 ** (mc.gain_margin_db / 20.0)
    # (and the predictor gives the delayed loop back the delay-free one's margins, to 1 deg
    # and 1 dB: 84.7 deg / 21.3 dB at D = 2 against 84.7 / 21.0 at D = 0, 65.3 / 10.1 plain)
    assert mc.stable and abs(mc.phase_margin_deg - m0.phase_margin_deg) < 1.0
    assert abs(mc.gain_margin_db - m0.gain_margin_db) < 1.0 and m2.gain_margin_db < m0.gain_margin_db - 5.0
    assert np.max(np.abs(discrete_closed_loop_poles(kp * k * 0.98, ki, hz, delay_ticks=2))) < 1.0
    assert np.max(np.abs(discrete_closed_loop_poles(kp * k * 1.02, ki, hz, delay_ticks=2))) > 1.0
    for bad in (-1, 9, 1.5, True):
        with pytest.raises(ValueError, match="delay_ticks"):
            discrete_loop_response(kp, ki, hz, w, delay_ticks=bad)  # type: ignore[arg-type]


def _stored_gain_keys() -> list[tuple[float, int]]:
    from host.cli.stack import DESIGNED_GAINS

    return sorted(DESIGNED_GAINS)


@pytest.mark.parametrize("key", _stored_gain_keys(), ids=lambda k: f"{k[0]:g}Hz-D{k[1]}")
def test_every_stored_wall_gain_is_the_designs(key: tuple[float, int]) -> None:
    """Each stored entry is what ``propose_fine_gains`` gives (one test per entry: the
    designs take 2-5 s each and run on both workers)."""
    from host.analysis.design import propose_fine_gains
    from host.cli.stack import DESIGNED_GAINS

    hz, delay = key
    pk, pi, margins = propose_fine_gains(hz, delay_ticks=delay)
    skp, ski = DESIGNED_GAINS[key]
    assert math.isclose(skp, pk, rel_tol=1e-9) and math.isclose(ski, pi, rel_tol=1e-9), (key, pk, pi)
    assert margins.phase_margin_deg >= 60.0 and margins.gain_margin_db >= 10.0


def test_the_wall_firmware_runs_the_stored_design_and_it_settles_across_its_delays() -> None:
    from host.cli.stack import DESIGNED_GAINS, WALL_TICK_HZ, firmware_gains, wall_delay_ticks

    d = wall_delay_ticks(WALL_TICK_HZ)
    kp, ki = DESIGNED_GAINS[(WALL_TICK_HZ, d)]
    assert firmware_gains(WALL_TICK_HZ, d) == {"fine.kp": kp, "fine.ki": ki}
    # the modelled 100 nm step over the delay range the design scores (D - 1 ... D + 2: a
    # loaded machine runs the streamed loop later), compensated: within the on-target window
    # all the way; at the idle machine's delay D settled in 4.19 ms at 2 kHz and 2.38 ms at
    # 5 kHz (the acceptance's 3 ms, modelled, holds at 5 kHz: the 2 kHz design that allows
    # 2.56 ms overshoots 14-29 nm on a stage 30 % stronger than its model), <= 5.2 / 2.8 ms
    # at D + 2
    for hz, bound_d, bound_all in ((WALL_TICK_HZ, 4.2e-3, 5.2e-3), (5_000.0, 3e-3, 2.8e-3)):
        dd = wall_delay_ticks(hz)
        kp2, ki2 = DESIGNED_GAINS[(hz, dd)]
        for delay in range(dd - 1, dd + 3):
            st = simulate_step(kp2, ki2, hz, duration_s=0.05, delay_ticks=delay)
            assert st.settle_time_s is not None and st.settle_time_s <= bound_all, (hz, delay, st.summary())
            assert st.overshoot_m <= ON_TARGET_M and st.slip_events == 0
            if delay == dd:
                assert st.settle_time_s <= bound_d


def test_delay_compensation_keeps_a_late_loop_from_ringing() -> None:
    """Lock-step 100 nm steps with the drive reaching the board D whole ticks late (2 kHz,
    the stored wall-clock gains): compensated (the default), the step is the on-time one
    shifted by the delay, to two substeps, and overshoots by <= 0.35 nm up to 7 ticks late;
    the plain PI overshoots by ~42 nm from D = 2 and has not settled after 50 ms from D = 3
    (the slow-host failures of the process tests)."""
    from host.cli.stack import DESIGNED_GAINS, WALL_TICK_HZ, wall_delay_ticks

    kp, ki = DESIGNED_GAINS[(WALL_TICK_HZ, wall_delay_ticks(WALL_TICK_HZ))]
    t = 1.0 / WALL_TICK_HZ
    on_time = simulate_step(kp, ki, WALL_TICK_HZ, duration_s=0.05)
    assert on_time.settle_time_s is not None
    for late in range(2, 8):
        comp = simulate_step(kp, ki, WALL_TICK_HZ, duration_s=0.05, delay_ticks=late)
        plain = simulate_step(kp, ki, WALL_TICK_HZ, duration_s=0.05, delay_ticks=late, delay_comp=False)
        assert comp.overshoot_m <= 0.35e-9 and comp.settle_time_s is not None, (late, comp.summary())
        shift = comp.settle_time_s - on_time.settle_time_s
        assert abs(shift - late * t) <= t / 4 + 1e-12 and comp.slip_events == 0, (late, shift)
        assert plain.overshoot_m >= 40e-9, (late, plain.summary())
        assert (plain.settle_time_s is None) == (late >= 3), (late, plain.summary())  # in 50 ms
    # on time (D = 0) the two are the same loop, bit for bit
    a = simulate_step(kp, ki, WALL_TICK_HZ, duration_s=0.01)
    b = simulate_step(kp, ki, WALL_TICK_HZ, duration_s=0.01, delay_comp=False)
    assert np.array_equal(a.x_m, b.x_m) and np.array_equal(a.u_v, b.u_v)
    # the 2-DOF controller is compensated too: 0.8 ms on time, + 0.5 ms a tick of delay
    ff0 = simulate_step(kp, ki, WALL_TICK_HZ, duration_s=0.05, feedforward=True)
    ff5 = simulate_step(kp, ki, WALL_TICK_HZ, duration_s=0.05, feedforward=True, delay_ticks=5)
    plain5 = simulate_step(kp, ki, WALL_TICK_HZ, duration_s=0.05, feedforward=True, delay_ticks=5, delay_comp=False)
    assert ff0.settle_time_s is not None and ff5.settle_time_s is not None
    assert ff5.overshoot_m <= ff0.overshoot_m + 1e-12  # 0.54 nm on time: the 2-DOF step's own
    assert abs(ff5.settle_time_s - ff0.settle_time_s - 5 * t) <= t / 4 + 1e-12
    assert plain5.settle_time_s is None and plain5.overshoot_m >= 40e-9


class _LateDrivePort(BoardPort):
    """The virtual board called directly (:class:`DirectBoardPort`, held: it may be compiled,
    and a Python class cannot inherit from a compiled one), each drive reaching it ``late``
    ticks after the firmware sent it (a streamed loop on a slow machine); samples are fresh."""

    def __init__(self, board: VirtualBoard, late: int) -> None:
        self.direct = DirectBoardPort(board)
        self.queue: list[Drive | None] = [None] * late

    def exchange(self, t_s: float, drive: Drive | None) -> BoardSample:
        self.queue.append(drive)
        return self.direct.exchange(t_s, self.queue.pop(0))

    def clear_faults(self) -> None:
        self.direct.clear_faults()


@pytest.mark.parametrize("comp", [1, 0])
def test_firmware_fine_step_with_late_drives_judged_on_truth(comp: int) -> None:
    """The firmware itself (parameter ``fine.delay_comp``), 2 kHz, the stored wall-clock
    gains, each drive 4 ticks late: a 100 nm fine step judged on the board's true position.
    Compensated it settles as :func:`simulate_step` says (0.5 nm, 6.0 ms; the model 0.0 nm,
    5.6 ms: the firmware starts from a hold and its counts are quantised); plain it rings
    (42 nm, still out of the window at 99.5 ms; the model never settles)
    """
    from host.cli.stack import DESIGNED_GAINS, WALL_TICK_HZ, wall_delay_ticks

    board = VirtualBoard(BoardConfig(noise_rms_m=0.0), seed=3)
    fw = Firmware(_LateDrivePort(board, late=4), tick_hz=WALL_TICK_HZ)
    kp, ki = DESIGNED_GAINS[(WALL_TICK_HZ, wall_delay_ticks(WALL_TICK_HZ))]
    for name, value in (("fine.kp", kp), ("fine.ki", ki), ("fine.delay_comp", comp)):
        assert fw.set_param(param(name).id, value).name == "OK"
    t = 1.0 / WALL_TICK_HZ
    assert fw.set_mode(Mode.FINE).name == "OK"
    for k in range(20):
        fw.tick(k * t)
    x0 = board.sample().position_m
    assert fw.move_abs(fw.status().position_m + 100e-9).name == "OK"
    target = x0 + 100e-9
    xs = []
    for k in range(20, 20 + 200):  # 100 ms
        fw.tick(k * t)
        xs.append(board.sample().position_m)
    err = np.array(xs) - target
    outside = np.nonzero(np.abs(err) > ON_TARGET_M)[0]
    settled_ms = (outside[-1] + 1) * t * 1e3 if outside.size else 0.0
    overshoot_nm = max(0.0, float(np.max(err))) * 1e9
    assert board.contact.slip_events == 0
    if comp:
        assert overshoot_nm <= 1.0 and settled_ms <= 6.5 and outside[-1] < len(xs) - 1, (overshoot_nm, settled_ms)
    else:
        assert overshoot_nm >= 40.0 and settled_ms >= 90.0, (overshoot_nm, settled_ms)  # rings to the end


# ---------------------------------------------------------------------- boundaries
def test_board_server_refuses_a_stream_it_cannot_run() -> None:
    from protocol.links.inprocess import InProcessLink

    a, b = InProcessLink.pair()
    try:
        with pytest.raises(ValueError, match="lock-step"):
            BoardServer(VirtualBoard(), a, sample_hz=5_000.0)
        for bad in (50.0, 30_000.0, -1.0):
            with pytest.raises(ValueError, match="sample_hz"):
                BoardServer(VirtualBoard(), a, clock=lambda: 0.0, sample_hz=bad)
    finally:
        a.close()
        b.close()


def test_a_board_behind_its_sample_clock_still_reads_its_drives() -> None:
    """Every pass of the streaming loop finds a sample due (a clock that moves 1 ms a look,
    two periods at 2 kHz): the board still handles the drives that arrived, at the first
    pass, rather than streaming on until its own watchdog trips (the observer-port flood
    of test_fault_matrix did this: 210-300 ms without a drive read)."""
    from protocol.links.inprocess import InProcessLink

    a, b = InProcessLink.pair()
    now = [0.0]

    def behind() -> float:
        now[0] += 1e-3
        return now[0]

    try:
        server = BoardServer(VirtualBoard(), a, clock=behind, sample_hz=2_000.0)
        fw = Peer(b, role=Role.FIRMWARE)
        a.set_handler(server.peer.handle)  # the handshake synchronously, then back to queued
        b.set_handler(fw.handle)
        fw.handshake()
        a.set_handler(None)
        b.set_handler(None)
        handled, passes = [], [0]

        def stop() -> bool:
            passes[0] += 1
            handled.append(server.messages)
            return passes[0] > 6

        for k in range(3):  # three drives wait unread when the loop starts
            fw.send("DRIVE_DC", volts=1.0 + k, ramp_time=0.5e-3)
        server.serve(stop)
        assert handled[:2] == [0, 3]  # all three at the first pass, before its first sample
        assert server.samples_sent == 6 and server.samples_skipped >= 6  # one a pass: it streamed on, behind
        st = server.board.status()
        assert st.voltage_v == pytest.approx(3.0, abs=0.01)  # the newest drive, ramped to its end
        assert st.faults == 0 and st.slip_events == 0
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize(("args", "needle"), [
    (["board", "--lockstep", "--sample-hz", "5kHz"], "--sample-hz"),
    (["board", "--sample-hz", "50Hz"], "--sample-hz"),
    (["board", "--fifo", "-1"], "--fifo"),
    (["firmware", "--lockstep", "--board-io", "stream", "--board", "/dev/null"], "--board-io"),
    (["firmware", "--cpu", "99", "--board", "/dev/null"], "--cpu"),
    (["firmware", "--cpu", "x", "--board", "/dev/null"], "--cpu"),
    (["firmware", "--fifo", "100", "--board", "/dev/null"], "--fifo"),
    (["firmware", "--slice-us", "50", "--board", "/dev/null"], "--slice-us"),
    (["firmware", "--slice-us", "nan", "--board", "/dev/null"], "--slice-us"),
    (["firmware", "--spin-us", "300", "--board", "/dev/null"], "--spin-us"),  # over half the 500 us tick
    (["firmware", "--spin-us", "-1", "--board", "/dev/null"], "--spin-us"),
    (["firmware", "--spin-us", "x", "--board", "/dev/null"], "--spin-us"),
    (["firmware", "--lockstep", "--spin-us", "30", "--board", "/dev/null"], "--spin-us"),
    (["board", "--cpu", "99"], "--cpu"),
    (["up", "--isolate", "--lockstep"], "--isolate"),
    (["up", "--isolate", "--can", "virtual:x"], "--isolate"),
    (["up", "--fifo", "100"], "--fifo"),
    (["up", "--can", "virtual:x", "--fifo", "5"], "--fifo"),
])
def test_cli_refuses_bad_realtime_options(args: list[str], needle: str) -> None:
    r = subprocess.run([sys.executable, "-m", "host.cli", *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr


def test_stream_port_masks_latched_bits_only_until_the_clear_is_answered() -> None:
    fd, port, pty = _stream_pair()
    sample = spec("BOARD_SAMPLE")
    try:
        _feed(fd, sample.frame(1, 0, 0.0, 0, True, 0, 1, False))  # WATCHDOG latched
        assert _exchange_fresh(port, 1e-4, 0).faults == 1
        port.clear_faults()
        port.exchange(2e-4, None)  # CLEAR_BOARD_FAULT goes out, not waited for
        seq = port._clearing
        assert seq is not None
        # a sample the board sent before it executed the clear: the bit is not taken as a new fault
        _feed(fd, sample.frame(2, 0, 0.0, 0, True, 0, 1 | 4, False))
        s = _exchange_fresh(port, 3e-4, 1)
        assert s.faults == 4  # WATCHDOG masked, SENSOR (not latched) kept
        # the ACK, then a sample that still has it: after the answer the bit counts again
        _feed(fd, spec("ACK").frame(seq, seq, spec("CLEAR_BOARD_FAULT").id), sample.frame(3, 0, 0.0, 0, True, 0, 1, False))
        s = _exchange_fresh(port, 4e-4, 2)
        assert s.faults == 1 and port._clearing is None
        # a clear the sender cannot send yet (its window full): masked while it waits
        port.clear_faults()
        full = port.peer.sender.can_submit
        port.peer.sender.can_submit = lambda: False  # type: ignore[method-assign]
        _feed(fd, sample.frame(4, 0, 0.0, 0, True, 0, 1, False))
        s = _exchange_fresh(port, 5e-4, 3)
        assert s.faults == 0 and port._clearing is None and port._clear_pending
        port.peer.sender.can_submit = full  # type: ignore[method-assign]
        port.exchange(6e-4, None)  # now it goes out
        seq = port._clearing
        assert seq is not None and not port._clear_pending
        # unanswered, a sample from before the clear arrives 0.2 s later (ticks of 1 ms, none
        # fresh): still the old fault
        for k in range(1, 200):
            port.exchange(6e-4 + k * 1e-3, None)
        _feed(fd, sample.frame(5, 0, 0.0, 0, True, 0, 1, False))
        assert _exchange_fresh(port, 0.2006, 4).faults == 0
        # after the mask's 0.25 s without an answer the bits count again
        for k in range(1, 60):
            port.exchange(0.2006 + k * 1e-3, None)
        _feed(fd, sample.frame(6, 0, 0.0, 0, True, 0, 1, False))
        assert _exchange_fresh(port, 0.2606, 5).faults == 1 and port._clearing is None
    finally:
        port.close()
        pty.close()  # type: ignore[attr-defined]


@contextlib.contextmanager
def _bare_runtime() -> Iterator[FirmwareRuntime]:
    """A firmware runtime on in-process links, its collector state restored afterwards
    (:meth:`FirmwareRuntime.realtime` freezes and disables it)."""
    import gc

    from firmware_py.runtime import HostListener
    from protocol.links.inprocess import InProcessLink

    a, b = InProcessLink.pair()
    port = _RepeatingPort([BoardSample(0.0, 0, True, 0.0, 0, 0)])
    try:
        yield FirmwareRuntime(Firmware(port, tick_hz=10_000.0), VirtualClock(10_000.0), HostListener(link=a))
    finally:
        gc.enable()
        gc.unfreeze()
        a.close()
        b.close()


def test_shutdown_ramps_the_output_to_0_v_and_stops_once_the_board_shows_it() -> None:
    """The shutdown ramp (ESTOP) ran a fixed 2 ms + 400 slots (0.2 s at 2 kHz) whatever the
    output; it ends once the board's samples show 0 V and the generator idle. Judged on the
    board's own amplifier output, and bounded by the fixed count when that never happens."""
    from firmware_py.board_link import LinkBoardPort
    from firmware_py.runtime import FirmwareRuntime, HostListener
    from host.sim.lockstep import connect_board
    from protocol.links.inprocess import InProcessLink

    rate = 1e4  # V/s: safety.stop_ramp_rate at its safe minimum, so that a ramp spans many slots
    for volts in (60.0, -120.0, 0.0):
        board = VirtualBoard(seed=3)
        fw_peer, server = connect_board(board)
        port = LinkBoardPort(fw_peer)
        port.handshake()
        a, b = InProcessLink.pair()
        fw = Firmware(port, tick_hz=2_000.0, params={"safety.stop_ramp_rate": rate})
        rt = FirmwareRuntime(fw, VirtualClock(2_000.0), HostListener(link=a))
        try:
            assert fw.set_mode(Mode.OPEN_LOOP) is ErrorCode.OK and fw.open_loop_dc(volts) is ErrorCode.OK
            rt.executive.run(40)  # 20 ms: the board has ramped to the level
            assert board.amplifier.v == pytest.approx(volts, abs=0.01)
            slots0 = rt.executive.slot
            rt.shutdown()
            ran = rt.executive.slot - slots0
            assert abs(board.amplifier.v) <= 0.01 and board.amplifier.generator == 0  # at rest, on the board
            ramp = math.ceil(abs(volts) / rate * 2_000.0)  # slots the board's ramp takes
            # the ramp, then the first sample that shows 0 V (a chunk of 4 slots); never
            # fewer than 8 slots; not the 404 of the fixed count
            assert max(8, ramp) <= ran <= max(8, ramp + 5), (volts, ran)
        finally:
            server.close()
            b.close()
    # a board that never shows 0 V: the fixed bound still ends it
    port2 = _RepeatingPort([BoardSample(0.0, 0, True, 50.0, 0, 0)])
    a, b = InProcessLink.pair()
    fw2 = Firmware(port2, tick_hz=2_000.0)
    rt2 = FirmwareRuntime(fw2, VirtualClock(2_000.0), HostListener(link=a))
    try:
        rt2.executive.run(2)
        slots0 = rt2.executive.slot
        rt2.shutdown()
        assert rt2.executive.slot - slots0 == 404
    finally:
        b.close()


def test_realtime_reports_what_the_os_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    import gc

    def refuse(*args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    with _bare_runtime() as rt:
        with pytest.raises(ValueError, match="priority"):
            rt.realtime(fifo_priority=0)
        report = rt.realtime(cpus=[0], fifo_priority=10)
        assert report.sched == "other" and report.cpus is None and report.gc_frozen > 0
        assert len(report.refused) == 2
        assert "SCHED_FIFO refused" in report.refused[1] and "running SCHED_OTHER" in report.refused[1]
        assert "CPU pinning" in report.refused[0]
        assert "sched=other" in report.line() and not gc.isenabled()
        rt.executive.run(1_000)  # the collector runs in the housekeeping task, not on its own
        assert rt.executive.task_stats[-1].name == "housekeeping" and rt.executive.task_stats[-1].calls == 2


def test_the_housekeeping_collects_the_young_generation_and_all_of_them_every_100th(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A full collection every 50 ms walked everything that survived since start-up (120 us
    on average at 2 kHz, 240-260 us at 5 kHz: more than a tick). Now the youngest
    generation each call, the middle one every 10th, all every 100th; and a reference cycle
    made after the freeze is still freed by the next call."""
    import gc
    import weakref

    from firmware_py.runtime import GC_FULL_EVERY, GC_MIDDLE_EVERY

    class Node:
        other: object = None

    with _bare_runtime() as rt:
        rt.realtime()
        a, b = Node(), Node()
        a.other, b.other = b, a
        alive = weakref.ref(a)
        del a, b
        rt._housekeeping(0.0)
        assert alive() is None  # the cycle was garbage, and the young collection freed it
        asked: list[int] = []
        monkeypatch.setattr(gc, "collect", lambda generation=2: asked.append(generation) or 0)
        for _ in range(2 * GC_FULL_EVERY - 1):
            rt._housekeeping(0.0)
        # calls 2 .. 200 of the runtime: full at 100 and 200, the middle one at the other tenths
        assert asked.count(2) == 2 and asked[GC_FULL_EVERY - 2] == 2 and asked[-1] == 2
        assert asked.count(1) == 2 * GC_FULL_EVERY // GC_MIDDLE_EVERY - 2
        assert asked.count(0) == len(asked) - asked.count(1) - 2


def test_realtime_asks_for_a_short_slice_only_while_sched_other(monkeypatch: pytest.MonkeyPatch) -> None:
    import firmware_py.runtime as runtime

    asked: list[int] = []

    def grant(ns: int) -> int:
        asked.append(ns)
        return ns

    def ignore(ns: int) -> int:
        raise OSError("the kernel ignored the slice (it reports 0 ns; EEVDF slices need Linux >= 6.12)")

    with _bare_runtime() as rt:
        with pytest.raises(ValueError, match="slice"):
            rt.realtime(slice_ns=50_000)
        monkeypatch.setattr(runtime, "set_sched_slice", grant)
        report = rt.realtime(slice_ns=100_000)
        assert asked == [100_000] and report.slice_ns == 100_000 and report.refused == ()
        assert report.line().endswith("gc=frozen slice_us=100")
        # under SCHED_FIFO the slice is not asked for (sched_setattr to OTHER would end FIFO)
        monkeypatch.setattr(os, "sched_setscheduler", lambda *args: None)
        report = rt.realtime(fifo_priority=10, slice_ns=100_000)
        assert report.sched == "fifo" and report.slice_ns is None and asked == [100_000]
        monkeypatch.setattr(runtime, "set_sched_slice", ignore)
        report = rt.realtime(slice_ns=100_000)
        assert report.slice_ns is None and len(report.refused) == 1 and "not granted" in report.refused[0]
        assert "slice_us" not in report.line()


def test_set_sched_slice_is_granted_or_refused_loudly() -> None:
    # the real call, in a child (the slice would stay on this test process): granted and read
    # back on Linux >= 6.12, else an OSError naming why; never silently ignored
    code = ("from firmware_py.runtime import set_sched_slice\n"
            "try:\n    print('granted', set_sched_slice(200_000))\n"
            "except OSError as exc:\n    print('refused', exc)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    word, _, rest = r.stdout.strip().partition(" ")
    assert word in ("granted", "refused"), r.stdout
    if word == "granted":
        assert rest == "200000"
    with pytest.raises(ValueError, match="slice"):
        from firmware_py.runtime import set_sched_slice

        set_sched_slice(99_999)


def _fifo_permitted() -> bool:
    """Whether this user may switch a process to SCHED_FIFO (tried in a child, which exits)."""
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60).returncode == 0


@pytest.mark.wallclock
def test_a_stack_runs_sched_fifo_only_when_asked_and_where_permitted() -> None:
    """Board and firmware stay SCHED_OTHER unless ``--fifo PRIO`` asks (``--fifo 0``: none);
    asked, they run SCHED_FIFO at PRIO where the OS permits, else SCHED_OTHER with the
    refusal on stderr. Checked on the processes themselves, not only on their ready lines."""
    from host.stack.processes import Stack

    permitted = _fifo_permitted()
    asked = ("--fifo", "10")
    want, prio, name = ((os.SCHED_FIFO, 10, "fifo") if permitted else (os.SCHED_OTHER, 0, "other"))
    with Stack(extra_board=asked, extra_firmware=asked) as fifo, Stack() as default:
        assert [os.sched_getscheduler(pid) for pid in fifo.pids] == [want, want]
        assert [os.sched_getparam(pid).sched_priority for pid in fifo.pids] == [prio, prio]
        assert fifo.board is not None and fifo.firmware is not None
        assert (fifo.board.ready["sched"], fifo.firmware.ready["sched"]) == (name, name)
        assert [os.sched_getscheduler(pid) for pid in default.pids] == [os.SCHED_OTHER] * 2
        assert default.board is not None and default.firmware is not None
        assert (default.board.ready["sched"], default.firmware.ready["sched"]) == ("other", "other")
    if not permitted:
        assert "SCHED_FIFO refused" in fifo.logs["firmware"] and "SCHED_FIFO refused" in fifo.logs["board"]
    assert "SCHED_FIFO" not in default.logs["firmware"] + default.logs["board"]
    with Stack(extra_board=("--fifo", "0"), extra_firmware=("--fifo", "0")) as none:
        assert [os.sched_getscheduler(pid) for pid in none.pids] == [os.SCHED_OTHER] * 2


@pytest.mark.parametrize("read_before_control", [True, False])
def test_a_setpoint_read_before_control_acts_in_the_tick_it_arrived_before(read_before_control: bool) -> None:
    """The runtime's host_in task (firmware_py/runtime.py) reads a MOVE_ABS that arrived
    since the last tick before the control tick runs, so that tick's drive already steers to
    it; read only after control (the order before), the drive of that tick is still the hold's."""
    from firmware_py.host_server import FirmwareServer
    from host.sim.lockstep import build_lockstep
    from protocol.links.inprocess import InProcessLink

    hz = 2_000.0
    stack = build_lockstep(seed=4, tick_hz=hz)
    server = FirmwareServer(stack.firmware)
    ex = stack.executive
    if read_before_control:
        server.add_tasks(ex)  # host_in and host, as the firmware process
    else:
        ex.add_task("host", server.tick, period_ticks=1, priority=10)
    host_end, fw_end = InProcessLink.pair("t")  # queued: a frame waits for a host task to read it
    server.attach(fw_end)
    host = Peer(host_end, role=Role.HOST)
    try:
        host.command_nowait("SET_MODE", mode=Mode.AUTO)
        ex.run(40)  # holding where it is
        fw = stack.firmware
        hold = fw.drive
        assert isinstance(hold, DriveDC) and fw.status().mode == Mode.AUTO
        host.command_nowait("MOVE_ABS", position=fw.status().target_m + 100e-9)
        ex.run(1)
        drive = fw.drive
        assert isinstance(drive, DriveDC)
        # the step's first drive: ~Kp x 100 nm, which the limiter (R T = 500 V) leaves alone
        if read_before_control:
            assert drive.volts - hold.volts > 20.0, (hold, drive)
        else:
            assert abs(drive.volts - hold.volts) < 1.0, (hold, drive)
            ex.run(1)
            later = fw.drive
            assert isinstance(later, DriveDC) and later.volts - hold.volts > 20.0  # one tick later
    finally:
        host.close()
        server.detach()
        stack.close()
