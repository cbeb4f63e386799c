"""Supervisor and safety: AUTO hand-over and hysteresis, stop / emergency stop, watchdogs,
soft limits, command validation (every ErrorCode, nothing half-applied), determinism."""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections.abc import Callable

import pytest
from test_firmware_fakes import STICK, FakeBoard

from firmware_py.board_port import DriveDC, DriveSawtooth
from firmware_py.clocks import VirtualClock
from firmware_py.firmware import Firmware
from protocol.enums import ErrorCode, Mode, StatusFlag
from protocol.params import param

WINDOW = 2.48e-9


def pid(name: str) -> int:
    return param(name).id


def make(params: dict[str | int, float] | None = None, noise_m: float = 0.0,
         seed: int = 0) -> tuple[Firmware, FakeBoard, VirtualClock]:
    board = FakeBoard(noise_m=noise_m, seed=seed)
    fw = Firmware(board, params=params)
    clock = VirtualClock(20_000.0)
    fw.run_for(clock, 2)
    return fw, board, clock


def run_until(fw: Firmware, clock: VirtualClock, cond: Callable[[], object], max_ticks: int = 40_000,
              chunk: int = 10) -> bool:
    for _ in range(max_ticks // chunk):
        fw.run_for(clock, chunk)
        if cond():
            return True
    return False


# ------------------------------------------------------------------ AUTO hand-over
def test_auto_move_hands_over_once_bumplessly_and_settles() -> None:
    fw, board, clock = make(noise_m=1e-9, seed=3)
    assert fw.set_mode(Mode.AUTO) == ErrorCode.OK
    assert fw.move_abs(20e-6) == ErrorCode.OK
    assert fw.status().flags & StatusFlag.MOVING
    assert run_until(fw, clock, lambda: fw.status().counters.moves_completed == 1)
    fw.run_for(clock, 100)  # hold a while
    st = fw.status()
    assert st.flags & StatusFlag.ON_TARGET and not st.flags & StatusFlag.MOVING
    assert abs(board.position - 20e-6) < WINDOW
    assert st.counters.handovers_to_fine == 1 and st.counters.handovers_to_coarse == 0
    assert st.counters.fine_slip_events == 0
    # bumpless: the fine loop never drove DC while the sawtooth was running
    sent_dc_while_saw = [
        i for i in range(1, len(board.log))
        if isinstance(board.log[i][3], DriveDC) and board.log[i - 1][2]
    ]
    assert sent_dc_while_saw == []


def test_auto_small_move_stays_fine() -> None:
    fw, board, clock = make()
    fw.set_mode(Mode.AUTO)
    fw.run_for(clock, 5)
    assert fw.move_abs(80e-9) == ErrorCode.OK
    assert run_until(fw, clock, lambda: fw.status().counters.moves_completed == 1, 2_000)
    assert fw.status().counters.handovers_to_fine == 0
    assert not any(isinstance(d, DriveSawtooth) for *_, d in board.log)
    assert board.slips == 0


def test_saturation_hands_back_to_coarse_after_saturation_time_only() -> None:
    fw, board, clock = make()
    fw.set_mode(Mode.AUTO)
    fw.move_abs(50e-9)
    run_until(fw, clock, lambda: fw.status().counters.moves_completed == 1, 2_000)
    board.w -= 1e-6  # a disturbance pushes the contact 1 um away: beyond the fine reach
    t_push = board.t
    assert run_until(fw, clock, lambda: fw.status().flags & StatusFlag.SATURATED, 200, 1)
    assert run_until(fw, clock, lambda: fw.status().counters.handovers_to_coarse == 1, 2_000, 1)
    t_back = board.t
    assert t_back - t_push >= param("handover.saturation_time").default
    assert run_until(fw, clock, lambda: fw.status().flags & StatusFlag.ON_TARGET, 20_000)
    st = fw.status()
    assert st.counters.handovers_to_fine == 1  # one coarse -> fine hand-over after the re-arrival
    assert st.counters.handovers_to_coarse == 1
    assert abs(board.position - 50e-9) < WINDOW


def test_no_hand_back_while_saturation_is_short_or_error_small() -> None:
    fw, board, clock = make({"handover.saturation_time": 0.5})
    fw.set_mode(Mode.AUTO)
    fw.move_abs(50e-9)
    fw.run_for(clock, 400)
    board.w -= 1e-6
    fw.run_for(clock, 2_000)  # 100 ms saturated < 0.5 s
    st = fw.status()
    assert st.flags & StatusFlag.SATURATED
    assert st.counters.handovers_to_coarse == 0 and st.phase == "fine"


# ------------------------------------------------------------------ stop / estop
def _voltage_slopes(board: FakeBoard, t_from: float) -> list[float]:
    return [r for t0, h, _, r in board.pieces if t0 >= t_from and h > 0]


@pytest.mark.parametrize("when", ["coarse", "fine"])
def test_estop_ramps_to_zero_within_stick_limit_and_latches(when: str) -> None:
    fw, board, clock = make()
    fw.set_mode(Mode.AUTO)
    if when == "coarse":
        fw.move_abs(50e-6)
        fw.run_for(clock, 100)
        assert fw.status().phase == "coarse" and abs(board.v) > 10.0
    else:
        fw.move_abs(110e-9)
        fw.run_for(clock, 30)
        assert fw.status().phase == "fine" and abs(board.v) > 100.0
    slips = board.slips
    t_stop = board.t
    assert fw.estop() == ErrorCode.OK
    fw.run_for(clock, 400)  # 20 ms
    rate = param("safety.stop_ramp_rate").default
    assert all(abs(r) <= rate * (1 + 1e-9) for r in _voltage_slopes(board, t_stop))
    assert board.v == 0.0 and not board.sawtooth_active
    assert board.slips == slips  # no slip
    st = fw.status()
    assert st.mode == Mode.FAULT and st.fault_reason == "estop"
    assert st.flags & StatusFlag.FAULT and st.flags & StatusFlag.ESTOP
    assert st.counters.faults == 1
    assert fw.move_abs(0.0) == ErrorCode.FAULT_ACTIVE
    assert fw.move_rel(1e-9) == ErrorCode.FAULT_ACTIVE
    assert fw.set_mode(Mode.AUTO) == ErrorCode.FAULT_ACTIVE
    assert fw.clear_fault() == ErrorCode.OK
    st = fw.status()
    assert st.mode == Mode.IDLE and not st.flags & (StatusFlag.FAULT | StatusFlag.ESTOP)
    assert fw.set_mode(Mode.AUTO) == ErrorCode.OK and fw.move_abs(0.0) == ErrorCode.OK


def test_stop_in_coarse_ends_sawtooth_at_zero_and_holds_in_fine() -> None:
    fw, board, clock = make()
    fw.set_mode(Mode.AUTO)
    fw.move_abs(50e-6)
    fw.run_for(clock, 100)
    assert fw.stop() == ErrorCode.OK
    assert run_until(fw, clock, lambda: fw.status().phase == "fine", 2_000, 1)
    # the sawtooth ended at the end of its period, at exactly 0 V, and fine took over there
    assert not board.sawtooth_active
    first_idle = next(i for i in range(len(board.log) - 1, 0, -1)
                      if board.log[i - 1][2] and not board.log[i][2])
    assert board.log[first_idle][1] == 0.0
    assert abs(board.v) < 1.0
    st = fw.status()
    assert not st.flags & StatusFlag.MOVING and st.counters.moves_completed == 0
    hold = st.target_m
    fw.run_for(clock, 200)
    assert abs(board.position - hold) < 3e-9


# ------------------------------------------------------------------ watchdogs
def test_board_watchdog_faults_and_safe_ramps() -> None:
    fw, board, clock = make()
    fw.set_mode(Mode.AUTO)
    fw.move_abs(100e-9)
    fw.run_for(clock, 20)
    n = board.n
    board.timeouts = set(range(n + 3, n + 100_000))
    fw.run_for(clock, 3)  # link alive, the drive sent at the last good tick stands
    fw.run_for(clock, 2)  # two timeouts: hold, no fault yet
    st = fw.status()
    assert st.mode == Mode.AUTO and st.counters.board_timeouts == 2 and st.flags & StatusFlag.SENSOR_INVALID
    timeout = param("watchdog.board_timeout").default
    fw.run_for(clock, round(timeout * 20_000) + 2)
    st = fw.status()
    assert st.mode == Mode.FAULT and st.flags & StatusFlag.BOARD_WATCHDOG and st.fault_reason == "board_watchdog"
    assert fw.clear_fault() == ErrorCode.NOT_CONNECTED
    board.timeouts = set()
    fw.run_for(clock, 2)
    assert fw.clear_fault() == ErrorCode.OK
    # the fault ramp went out on the first tick the link answered again
    fw.run_for(clock, 400)
    assert board.v == 0.0


def test_the_firmware_s_own_stall_is_not_the_board_s_silence() -> None:
    """After the firmware itself stood still for 1 s (a stopped or starved process), its
    board watchdog counts running time: a streaming port that needs a few ticks for a fresh
    sample is not called lost; a board that stays silent for a board_timeout of running time
    still is."""
    timeout = param("watchdog.board_timeout").default
    for silent_ticks, lost in ((40, False), (round(timeout * 20_000) + 40, True)):
        fw, board, clock = make()
        fw.set_mode(Mode.AUTO)
        fw.move_abs(100e-9)
        fw.run_for(clock, 20)
        clock.consume(1_000_000_000)  # the firmware's process stopped for 1 s
        n = board.n
        board.timeouts = set(range(n, n + silent_ticks))  # no fresh sample for a while after
        fw.run_for(clock, 20_000 + silent_ticks + 5)  # the stall's 20,000 slots are missed, not run
        st = fw.status()
        assert st.counters.board_timeouts == silent_ticks and st.counters.missed_ticks >= 19_990
        if lost:
            assert st.mode == Mode.FAULT and st.last_error is ErrorCode.BOARD_LOST, st
        else:
            assert st.mode == Mode.AUTO and not st.flags & StatusFlag.BOARD_WATCHDOG, st


def test_invalid_samples_hold_the_last_output() -> None:
    fw, board, clock = make()
    fw.set_mode(Mode.AUTO)
    fw.move_abs(60e-9)
    fw.run_for(clock, 40)
    n = board.n
    board.invalid = {n, n + 1}
    fw.run_for(clock, 2)  # exchanges n and n+1 are invalid
    assert fw.status().flags & StatusFlag.SENSOR_INVALID
    fw.run_for(clock, 1)
    # the drive computed before the dropout is re-sent while blind
    assert board.log[n][3] == board.log[n + 1][3] == board.log[n + 2][3]
    fw.run_for(clock, 1)
    st = fw.status()
    assert not st.flags & StatusFlag.SENSOR_INVALID and st.counters.invalid_samples == 2 and st.mode == Mode.AUTO


def test_host_watchdog_stops_and_holds() -> None:
    fw, board, clock = make({"watchdog.host_timeout": 5e-3})
    fw.set_mode(Mode.AUTO)
    fw.move_abs(1e-3)
    fw.run_for(clock, 50)
    assert fw.status().phase == "coarse"
    fw.run_for(clock, 200)  # 10 ms of host silence
    st = fw.status()
    assert st.flags & StatusFlag.HOST_WATCHDOG and not st.flags & StatusFlag.MOVING
    assert run_until(fw, clock, lambda: fw.status().phase == "fine", 4_000, 5)
    x = board.position
    fw.run_for(clock, 200)
    assert abs(board.position - x) < 5e-9  # holding
    assert fw.host_heartbeat() == ErrorCode.OK
    assert not fw.status().flags & StatusFlag.HOST_WATCHDOG


# ------------------------------------------------------------------ limits and open loop
def test_soft_limits() -> None:
    fw, board, clock = make({"limits.soft_min": -1e-6, "limits.soft_max": 2e-6})
    fw.set_mode(Mode.AUTO)
    assert fw.move_abs(3e-6) == ErrorCode.SOFT_LIMIT
    assert fw.move_rel(-2e-6) == ErrorCode.SOFT_LIMIT
    fw.set_mode(Mode.OPEN_LOOP)
    assert fw.open_loop_sawtooth(150.0, 5_000.0) == ErrorCode.OK
    assert run_until(fw, clock, lambda: fw.status().flags & StatusFlag.LIMIT_MAX, 4_000, 1)
    assert run_until(fw, clock, lambda: not board.sawtooth_active, 400, 1)
    assert board.w < 2e-6 + 200e-9
    assert fw.open_loop_sawtooth(100.0, 1_000.0) == ErrorCode.SOFT_LIMIT  # outward: refused
    assert fw.open_loop_sawtooth(-100.0, 1_000.0) == ErrorCode.OK  # back inside: allowed
    assert not fw.status().flags & StatusFlag.LIMIT_MAX


def test_open_loop_dc_ramp_is_honoured() -> None:
    fw, board, clock = make()
    fw.set_mode(Mode.OPEN_LOOP)
    t0 = board.t
    assert fw.open_loop_dc(80.0, 1e-3) == ErrorCode.OK
    fw.run_for(clock, 40)
    assert board.v == pytest.approx(80.0)
    slopes = [r for r in _voltage_slopes(board, t0) if r != 0.0]
    assert max(slopes) == pytest.approx(80.0 / 1e-3, rel=1e-6) and board.slips == 0
    assert fw.open_loop_sawtooth(60.0, 1_000.0) == ErrorCode.OK
    fw.run_for(clock, 10)
    assert fw.open_loop_dc(0.0) == ErrorCode.BUSY  # stop the sawtooth first
    fw.stop()
    assert run_until(fw, clock, lambda: not board.sawtooth_active, 400, 1)
    assert fw.open_loop_dc(0.0) == ErrorCode.OK


# ------------------------------------------------------------------ validation
def _state(fw: Firmware) -> tuple[object, ...]:
    st = fw.status()
    return (st.mode, st.flags, st.target_m if not math.isnan(st.target_m) else None, st.phase,
            tuple(fw.params.snapshot().items()), fw._move_pending)


def test_every_error_code_path_and_nothing_half_applied() -> None:
    fw, board, clock = make()
    before_nacks = fw.status().counters.nacks
    cases: list[tuple[str, object, ErrorCode]] = []

    def expect(name: str, call: Callable[[], object], code: ErrorCode) -> None:
        s0 = _state(fw)
        got = call()
        got = got[0] if isinstance(got, tuple) else got
        assert got == code, name
        assert _state(fw) == s0, f"{name} changed state"
        assert fw.status().last_error == code
        cases.append((name, call, code))

    # IDLE
    expect("move in idle", lambda: fw.move_abs(1e-6), ErrorCode.BAD_MODE)
    expect("open loop in idle", lambda: fw.open_loop_dc(1.0), ErrorCode.BAD_MODE)
    expect("set mode fault", lambda: fw.set_mode(Mode.FAULT), ErrorCode.BAD_MODE)
    expect("set mode 99", lambda: fw.set_mode(99), ErrorCode.OUT_OF_RANGE)
    expect("get unknown", lambda: fw.get_param(9_999), ErrorCode.UNKNOWN_PARAM)
    expect("set unknown", lambda: fw.set_param(9_999, 1.0), ErrorCode.UNKNOWN_PARAM)
    expect("set read-only", lambda: fw.set_param(pid("info.tick_hz"), 1_000.0), ErrorCode.READ_ONLY)
    expect("set out of range", lambda: fw.set_param(pid("fine.kp"), -1.0), ErrorCode.OUT_OF_RANGE)
    expect("set nan", lambda: fw.set_param(pid("fine.kp"), math.nan), ErrorCode.OUT_OF_RANGE)
    expect("set enum non-integer", lambda: fw.set_param(pid("fine.controller"), 0.5), ErrorCode.OUT_OF_RANGE)
    expect("soft min above max", lambda: fw.set_param(pid("limits.soft_min"), 0.15), ErrorCode.OUT_OF_RANGE)
    expect("ff limit above clamp", lambda: fw.set_param(pid("fine.voltage_limit"), 100.0), ErrorCode.OUT_OF_RANGE)
    # AUTO
    assert fw.set_mode(Mode.AUTO) == ErrorCode.OK
    fw.run_for(clock, 2)
    expect("move nan", lambda: fw.move_abs(math.nan), ErrorCode.OUT_OF_RANGE)
    expect("move inf rel", lambda: fw.move_rel(math.inf), ErrorCode.OUT_OF_RANGE)
    expect("beyond soft limit", lambda: fw.move_abs(0.15), ErrorCode.SOFT_LIMIT)
    assert fw.move_abs(30e-6) == ErrorCode.OK
    fw.run_for(clock, 5)
    expect("controller while moving", lambda: fw.set_param(pid("fine.controller"), 1), ErrorCode.BUSY)
    expect("open loop in auto", lambda: fw.open_loop_sawtooth(10.0, 10.0), ErrorCode.BAD_MODE)
    # FINE: target beyond the stroke around the rest position
    fw.stop()
    run_until(fw, clock, lambda: fw.status().phase == "fine", 2_000, 1)
    assert fw.set_mode(Mode.FINE) == ErrorCode.OK
    fw.run_for(clock, 2)
    expect("fine beyond stroke", lambda: fw.move_rel(1e-6), ErrorCode.OUT_OF_RANGE)
    # OPEN_LOOP
    assert fw.set_mode(Mode.OPEN_LOOP) == ErrorCode.OK
    fw.run_for(clock, 400)
    expect("dc beyond clamp", lambda: fw.open_loop_dc(151.0), ErrorCode.OUT_OF_RANGE)
    expect("negative ramp", lambda: fw.open_loop_dc(10.0, -1.0), ErrorCode.OUT_OF_RANGE)
    expect("saw too fast", lambda: fw.open_loop_sawtooth(100.0, 30_000.0), ErrorCode.OUT_OF_RANGE)
    expect("saw bad rise", lambda: fw.open_loop_sawtooth(100.0, 100.0, 0.2), ErrorCode.OUT_OF_RANGE)
    expect("saw nan amplitude", lambda: fw.open_loop_sawtooth(math.nan, 100.0), ErrorCode.OUT_OF_RANGE)
    expect("move in open loop", lambda: fw.move_abs(0.0), ErrorCode.BAD_MODE)
    # FAULT
    fw.estop()
    expect("move in fault", lambda: fw.move_abs(0.0), ErrorCode.FAULT_ACTIVE)
    expect("open loop in fault", lambda: fw.open_loop_dc(0.0), ErrorCode.FAULT_ACTIVE)
    expect("mode in fault", lambda: fw.set_mode(Mode.IDLE), ErrorCode.FAULT_ACTIVE)
    assert fw.status().counters.nacks == before_nacks + len(cases)
    # accepted writes do apply
    assert fw.clear_fault() == ErrorCode.OK
    assert fw.set_param(pid("fine.ki"), 5_000.0) == ErrorCode.OK
    assert fw.get_param(pid("fine.ki")) == (ErrorCode.OK, 5_000.0)


def test_not_connected_paths() -> None:
    board = FakeBoard()
    fw = Firmware(board)
    fw.set_mode(Mode.AUTO)
    assert fw.move_rel(1e-6) == ErrorCode.NOT_CONNECTED  # no position yet
    fw.set_mode(Mode.FINE)
    assert fw.move_abs(1e-9) == ErrorCode.NOT_CONNECTED


def test_construction_validates_overrides() -> None:
    with pytest.raises(KeyError):
        Firmware(FakeBoard(), params={"fine.kpp": 1.0})
    with pytest.raises(ValueError):
        Firmware(FakeBoard(), params={"fine.kp": -1.0})
    with pytest.raises(ValueError):
        Firmware(FakeBoard(), params={"info.tick_hz": 1.0})
    with pytest.raises(ValueError):
        Firmware(FakeBoard(), tick_hz=0.0)
    fw = Firmware(FakeBoard(), tick_hz=10_000.0, params={pid("fine.kp"): 2e8})
    assert fw.get_param(pid("info.tick_hz")) == (ErrorCode.OK, 10_000.0)
    assert fw.get_param(pid("fine.kp"))[1] == 2e8
    with pytest.raises(ValueError):
        fw.run_for(VirtualClock(20_000.0), 1)  # clock rate must match


# ------------------------------------------------------------------ determinism
def test_same_inputs_same_outputs() -> None:
    def run() -> list[tuple[float, ...]]:
        board = FakeBoard(noise_m=1e-9, seed=9, friction=0.1)
        fw = Firmware(board, params={"fine.controller": 1})
        clock = VirtualClock(20_000.0, jitter=0.2, seed=4)
        fw.run_for(clock, 2)
        fw.set_mode(Mode.AUTO)
        fw.move_abs(5e-6)
        out: list[tuple[float, ...]] = []
        for _ in range(300):
            fw.run_for(clock, 5)
            tl = fw.telemetry()
            out.append((tl.t_s, tl.position_m, tl.voltage_v, tl.board_voltage_v, tl.frequency_hz,
                        tl.p_v, tl.i_v, tl.ff_v, float(tl.flags)))
        st = fw.status()
        out.append((float(st.counters.ticks), float(st.counters.moves_completed), st.position_m))
        return out

    assert run() == run()


def test_fine_slew_never_exceeds_the_limiter_in_auto() -> None:
    fw, board, clock = make({"fine.controller": 1}, noise_m=1e-9, seed=2)
    fw.set_mode(Mode.AUTO)
    for tgt in (100e-9, -30e-9, 2e-6, 1.9e-6):
        fw.move_abs(tgt)
        run_until(fw, clock, lambda: fw.status().flags & StatusFlag.ON_TARGET, 20_000)
    limit = param("fine.rate_limit").default
    # the pieces the fine loop drove: those after an exchange that sent a DC drive
    sent = [(t, d) for t, _, _, d in board.log if d is not None]
    times = [t for t, _ in sent]
    fine_slopes = [abs(r) for t0, h, v0, r in board.pieces
                   if h > 0 and (k := bisect.bisect_right(times, t0 + 1e-15) - 1) >= 0
                   and isinstance(sent[k][1], DriveDC)]
    assert len(fine_slopes) > 50
    assert max(fine_slopes) <= limit * (1 + 1e-9) < STICK
    assert max(fine_slopes) >= 0.5 * limit  # (the moves do use the limiter)
    assert fw.status().counters.fine_slip_events == 0


def test_drives_are_never_changed_after_sending() -> None:
    """An unchanged sawtooth is re-sent as the same object; a sent drive is never
    modified afterwards (the board and the logs may keep it)."""
    fw, board, clock = make()
    fw.set_mode(Mode.AUTO)
    fw.move_abs(30e-6)
    seen: list[tuple[object, tuple[object, ...]]] = []
    for _ in range(3_000):
        fw.run_for(clock, 1)
        d = board.log[-1][3]
        seen.append((d, dataclasses.astuple(d) if d is not None else ()))
    assert all((dataclasses.astuple(d) if d is not None else ()) == values for d, values in seen)
    saws = [d for d, _ in seen if isinstance(d, DriveSawtooth)]
    assert len(saws) > 100 and len({id(d) for d in saws}) < len(saws)


def test_parameters_written_at_run_time_act_on_the_next_tick() -> None:
    """The tick reads cached copies of some parameters: every accepted write refreshes them."""
    fw, board, clock = make()
    fw.set_mode(Mode.AUTO)
    assert fw.move_abs(20e-6) == ErrorCode.OK
    fw.run_for(clock, 20)
    assert fw.status().phase == "coarse"
    # a soft limit lowered below the present position stops the outward stepping
    assert fw.set_param(pid("limits.soft_max"), board.position - 1e-6) == ErrorCode.OK
    fw.run_for(clock, 1)
    st = fw.status()
    assert st.flags & StatusFlag.LIMIT_MAX and st.phase == "coarse_stopping"
    # the host watchdog, off by default, is armed by a write and fires after the silence
    assert fw.set_param(pid("watchdog.host_timeout"), 2e-3) == ErrorCode.OK
    fw.run_for(clock, 30)
    assert not fw.status().flags & StatusFlag.HOST_WATCHDOG
    fw.run_for(clock, 20)
    assert fw.status().flags & StatusFlag.HOST_WATCHDOG
    # the stop ramp rate sets the FAULT ramp
    assert fw.set_param(pid("safety.stop_ramp_rate"), 2e5) == ErrorCode.OK
    fw.set_mode(Mode.OPEN_LOOP)
    assert run_until(fw, clock, lambda: not board.sawtooth_active, 400, 1)
    assert fw.open_loop_dc(100.0, 1e-3) == ErrorCode.OK
    fw.run_for(clock, 40)
    fw.estop()
    fw.run_for(clock, 1)
    assert board.log[-1][3] == DriveDC(0.0, abs(board.log[-2][1]) / 2e5)


def test_a_telemetry_rate_above_the_tick_rate_is_refused() -> None:
    """One sample per tick at most (issue 10: a higher rate was accepted)."""
    fw, board, clock = make()
    rate = param("telemetry.rate_hz").id
    assert fw.set_param(rate, fw.tick_hz) == ErrorCode.OK
    assert fw.set_param(rate, fw.tick_hz * 1.01) == ErrorCode.OUT_OF_RANGE
    assert fw.params["telemetry.rate_hz"] == fw.tick_hz  # nothing half-applied
