"""The board bounds what it does alone (issue 10, items 1-2): a drive is a lease of
``drive_lease_s`` (5 ms) of board time; a firmware that stops refreshing it (killed,
stalled) leaves at most ~9 um of blind travel, the board ramps to 0 V without a slip and
latches LEASE, and the firmware faults on it (BOARD_FAULT) instead of resuming silently.
Judged on the board's true position (SPEC §6)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from host.sim.lockstep import build_lockstep
from protocol.enums import BoardFault, ErrorCode, GeneratorState, Mode, StatusFlag
from virtual_board import BoardConfig, VirtualBoard

LEASE = BoardConfig().drive_lease_s
#: full speed: 10 kHz x alpha (150 V - U0) = 1.8 mm/s
V_MAX = 1e4 * BoardConfig().alpha_m_per_v * (150.0 - BoardConfig().u0_v)


def _truth(board: VirtualBoard) -> float:
    return board.contact.w + board.plant.x_sub()


def test_an_unrefreshed_sawtooth_ends_within_the_lease_without_a_slip() -> None:
    board = VirtualBoard(BoardConfig(noise_rms_m=0.0), seed=1)
    board.drive_sawtooth(150.0, 10_000.0)
    board.advance_to(1e-3)
    assert board.amplifier.generator == GeneratorState.RUNNING
    start_w, t = board.contact.w, 1e-3
    while board.amplifier.v != 0.0 or board.amplifier.generator != GeneratorState.IDLE or t < 2 * LEASE:
        t += 50e-6
        board.advance_to(t)
    slips_after = board.contact.slip_events
    board.advance_to(t + 0.1)
    assert board.contact.slip_events == slips_after  # 0 slips once the lease has expired
    assert board.status().faults & BoardFault.LEASE
    travel = board.contact.w - start_w
    # at most the lease's worth of steps at full speed (from the last command at t = 0)
    assert 0.0 < travel <= V_MAX * LEASE + 200e-9
    assert abs(board.amplifier.v) == 0.0 and board.status().max_abs_voltage_v <= 150.0


def test_a_refreshed_drive_runs_on_and_an_idle_board_never_faults() -> None:
    board = VirtualBoard(BoardConfig(noise_rms_m=0.0), seed=1)
    for k in range(1, 31):  # refreshed every 1 ms (the firmware's default): 30 ms of stepping
        board.drive_sawtooth(150.0, 10_000.0)
        board.advance_to(k * 1e-3)
    assert not board.status().faults & BoardFault.LEASE
    assert board.amplifier.periods_completed >= 299
    idle = VirtualBoard(BoardConfig(noise_rms_m=0.0, watchdog_timeout_s=0.0), seed=1)
    idle.drive_stop()
    idle.advance_to(1.0)  # nothing driven: nothing to end
    assert idle.status().faults == 0


def test_an_unrefreshed_dc_level_ramps_to_zero_below_the_stick_limit() -> None:
    board = VirtualBoard(BoardConfig(noise_rms_m=0.0), seed=1)
    board.drive_dc(100.0, 1e-4)
    board.advance_to(LEASE * 0.9)
    assert board.amplifier.v == 100.0
    board.amplifier.take_max_rate()
    board.advance_to(LEASE + 1e-3)
    assert board.amplifier.v == 0.0 and board.status().faults & BoardFault.LEASE
    assert board.amplifier.take_max_rate() <= board.config.safe_ramp_v_per_s * (1 + 1e-9)
    assert board.contact.slip_events == 0


@pytest.mark.parametrize("seconds_dead", [10e-3, 1.0])
def test_firmware_dead_mid_coarse_move_blind_travel_and_no_silent_resume(seconds_dead: float) -> None:
    """The firmware stops ticking mid-move (killed, or SIGSTOPped and continued); the board
    runs on alone. Blind travel <= 20 um on truth; when the firmware comes back it sees
    the board's LEASE bit and faults with BOARD_FAULT, it does not resume the move."""
    cfg = replace(BoardConfig(), watchdog_timeout_s=60.0)  # only the lease acts here
    with build_lockstep(seed=3, board_config=cfg) as stack:
        fw, board, ex = stack.firmware, stack.board, stack.executive
        assert fw.set_mode(Mode.AUTO) == ErrorCode.OK
        ex.advance(20)
        assert fw.move_abs(1e-3) == ErrorCode.OK
        ex.advance(2000)  # 100 ms: stepping at full speed
        assert board.amplifier.generator == GeneratorState.RUNNING
        x_dead, t_dead = _truth(board), board.t_s
        board.advance_to(t_dead + seconds_dead)  # the firmware is gone; board time goes on
        blind = abs(_truth(board) - x_dead)
        assert blind <= 20e-6
        slips = board.contact.slip_events
        board.advance_to(board.t_s + 10e-3)
        assert board.contact.slip_events == slips
        assert board.amplifier.v == 0.0
        # the firmware comes back (SIGCONT): its next sample carries LEASE
        stack.clock.wait_until(int(round(board.t_s * 1e9)))
        ex.advance(int(round(board.t_s * 20_000.0)) - ex.slot + 2)
        st = fw.status()
        assert st.mode == Mode.FAULT and st.flags & StatusFlag.BOARD_FAULT
        assert st.last_error is ErrorCode.BOARD_FAULT and st.fault_reason == "board_fault"
        x_fault = _truth(board)
        ex.advance(4000)  # 200 ms later: still where it stopped (safe ramp, no stepping)
        assert abs(_truth(board) - x_fault) < 200e-9
        # the way back: clear (the board's bit goes too), then a move works again
        assert fw.clear_fault() == ErrorCode.OK
        ex.advance(4)
        assert not board.status().faults & BoardFault.LEASE
        assert fw.set_mode(Mode.AUTO) == ErrorCode.OK and fw.move_abs(_truth(board) + 200e-9) == ErrorCode.OK
        ex.advance(400)
        assert fw.status().mode == Mode.AUTO and not fw.status().flags & StatusFlag.FAULT
