"""The board bounds what it does alone (issue 10, items 1-2; issue 11, item 4): a sawtooth
drive is a lease. Its own (DRIVE_SAWTOOTH.lease, stated by the coarse loop): the board
starts at most that many periods, then parks at 0 V at the period boundary without a fault
and resumes on the next drive. The board's (``drive_lease_periods``, 100 periods, for a
drive that states none): unrefreshed, at most 100 steps (18 um) of blind travel, the board
ramps to 0 V without a slip and latches LEASE. A firmware that was only late steps on; one
that was gone long enough for the board's watchdog faults (BOARD_FAULT) instead of resuming
silently. Judged on the board's true position (SPEC §6)."""

from __future__ import annotations

import pytest

from host.sim.lockstep import build_lockstep
from protocol.enums import BoardFault, ErrorCode, GeneratorState, Mode, StatusFlag
from virtual_board import BoardConfig, VirtualBoard

LEASE = BoardConfig().drive_lease_periods
#: one full step: alpha (150 V - U0) = 180 nm
STEP = BoardConfig().alpha_m_per_v * (150.0 - BoardConfig().u0_v)


def _truth(board: VirtualBoard) -> float:
    return board.contact.w + board.plant.x_sub()


@pytest.mark.parametrize("frequency_hz", [10_000.0, 1_000.0])
def test_an_unrefreshed_sawtooth_ends_within_the_lease_without_a_slip(frequency_hz: float) -> None:
    board = VirtualBoard(BoardConfig(noise_rms_m=0.0), seed=1)
    board.drive_sawtooth(150.0, frequency_hz)
    t = 0.0
    while board.amplifier.generator != GeneratorState.IDLE and t < 1.0:
        t += 50e-6
        board.advance_to(t)
    assert board.amplifier.periods_completed == LEASE  # ended with the lease's last period
    assert t == pytest.approx(LEASE / frequency_hz, abs=2e-4)
    slips = board.contact.slip_events
    assert slips == LEASE
    board.advance_to(t + 0.1)
    assert board.contact.slip_events == slips  # 0 slips once the lease has expired
    assert board.status().faults & BoardFault.LEASE
    # at most the lease's steps (+ the friction map's 10 %)
    assert 0.9 * LEASE * STEP <= board.contact.w <= 1.1 * LEASE * STEP <= 20e-6
    assert abs(board.amplifier.v) == 0.0 and board.status().max_abs_voltage_v <= 150.0


def test_a_refreshed_drive_runs_on_and_a_dc_level_is_not_leased() -> None:
    board = VirtualBoard(BoardConfig(noise_rms_m=0.0), seed=1)
    for k in range(1, 31):  # refreshed every 1 ms (the firmware's default): 300 periods
        board.drive_sawtooth(150.0, 10_000.0)
        board.advance_to(k * 1e-3)
    assert not board.status().faults & BoardFault.LEASE
    assert board.amplifier.periods_completed >= 299
    dc = VirtualBoard(BoardConfig(noise_rms_m=0.0), seed=1)
    dc.drive_dc(100.0, 1e-4)
    dc.advance_to(0.2)  # a DC level does not step: it is the watchdog's (0.3 s), not the lease's
    assert dc.amplifier.v == 100.0 and dc.status().faults == 0
    dc.advance_to(0.4)
    assert dc.amplifier.v == 0.0 and dc.status().faults & BoardFault.WATCHDOG and dc.contact.slip_events == 0


@pytest.mark.parametrize("seconds_dead", [20e-3, 1.0])
def test_firmware_dead_mid_coarse_move_blind_travel_and_no_silent_resume(seconds_dead: float) -> None:
    """The firmware stops ticking mid-move (killed, or SIGSTOPped and continued); the board
    runs on alone, at most the last drive's lease (40 periods at 10 kHz: 4 ms), then parks
    at 0 V: blind travel <= lease x step on truth, 0 slips after it. Back after 20 ms (late,
    the board's watchdog did not trip): nothing faulted, stepping goes on to the target.
    Back after 1 s: the board's watchdog has tripped and the firmware latches FAULT with
    BOARD_FAULT; it does not resume the move."""
    with build_lockstep(seed=3, board_config=BoardConfig()) as stack:
        fw, board, ex = stack.firmware, stack.board, stack.executive
        assert fw.set_mode(Mode.AUTO) == ErrorCode.OK
        ex.advance(20)
        assert fw.move_abs(1e-3) == ErrorCode.OK
        ex.advance(2000)  # 100 ms: stepping at full speed
        assert board.amplifier.generator == GeneratorState.RUNNING
        x_dead, t_dead, periods_dead = _truth(board), board.t_s, board.amplifier.periods_completed
        left = board.amplifier.lease_periods_left  # what the last drive the board got allows
        assert left is not None and 20 <= left <= 41  # <= 40 periods (f H = 10 kHz x 4 ms) + the one running
        board.advance_to(t_dead + seconds_dead)  # the firmware is gone; board time goes on
        blind = abs(_truth(board) - x_dead)
        run = board.amplifier.periods_completed - periods_dead
        assert run == left and board.amplifier.lease_pauses == 1  # parked at the lease's end
        # (it was 539 um with the watchdog alone, <= 18 um with the board's 100-period lease)
        assert 0.9 * (run - 1) * STEP <= blind <= 1.1 * run * STEP + 200e-9
        assert not board.status().faults & BoardFault.LEASE
        slips = board.contact.slip_events
        board.advance_to(board.t_s + 10e-3)
        assert board.contact.slip_events == slips
        assert board.amplifier.v == 0.0
        # the firmware comes back (SIGCONT): its next sample carries the board's bits
        stack.clock.wait_until(int(round(board.t_s * 1e9)))
        ex.advance(int(round(board.t_s * 20_000.0)) - ex.slot + 2)
        st = fw.status()
        if seconds_dead < board.config.watchdog_timeout_s:
            assert st.mode == Mode.AUTO and st.counters.lease_trips == 0 and not st.flags & StatusFlag.FAULT
            for _ in range(2000):
                ex.advance(20)
                if fw.status().counters.moves_completed:
                    break
            assert abs(_truth(board) - 1e-3) <= 2.48e-9 and fw.status().counters.faults == 0
            assert not board.status().faults & BoardFault.LEASE
            return
        assert st.mode == Mode.FAULT and st.flags & StatusFlag.BOARD_FAULT
        assert st.last_error is ErrorCode.BOARD_FAULT and st.fault_reason == "board_fault"
        x_fault = _truth(board)
        ex.advance(4000)  # 200 ms later: still where it stopped (no stepping)
        assert abs(_truth(board) - x_fault) < 200e-9
        # the way back: clear (the board's bits go too), then a move works again
        assert fw.clear_fault() == ErrorCode.OK
        ex.advance(4)
        assert board.status().faults & (BoardFault.WATCHDOG | BoardFault.LEASE) == 0
        assert fw.set_mode(Mode.AUTO) == ErrorCode.OK and fw.move_abs(_truth(board) + 200e-9) == ErrorCode.OK
        ex.advance(400)
        assert fw.status().mode == Mode.AUTO and not fw.status().flags & StatusFlag.FAULT


def test_a_stray_wrong_schema_identify_on_the_board_link_is_recovered_from() -> None:
    """One wrong-schema IDENTIFY made the board refuse the firmware for good, and the
    firmware's fault could never be cleared (issue 10). Now the firmware identifies again."""
    from protocol.handshake import Identity, identity_message
    from protocol.messages import SCHEMA_HASH, Role

    with build_lockstep(seed=1) as stack:
        fw, board, ex, server = stack.firmware, stack.board, stack.executive, stack.server
        assert server is not None
        assert fw.set_mode(Mode.AUTO) == ErrorCode.OK
        ex.advance(40)
        stray = Identity(Role.HOST, 0, schema_hash=SCHEMA_HASH ^ 1)
        server.peer.handle(identity_message(stray, reply=False, seq=7))  # someone else's IDENTIFY on the board link
        ex.advance(10)
        port = stack.port
        assert getattr(port, "reidentified", 0) == 1
        ex.advance(100)
        st = fw.status()
        assert st.mode == Mode.AUTO and not st.flags & StatusFlag.FAULT  # the gap was 1 tick, not 0.2 s
        assert fw.move_abs(_truth(board) + 100e-9) == ErrorCode.OK
        ex.advance(400)
        assert abs(_truth(board) - fw.status().target_m) < 2.48e-9


def test_a_latched_board_watchdog_refuses_drives_until_cleared() -> None:
    """After its watchdog tripped the board stays at 0 V: a drive that arrives then (a stalled
    firmware's stale refresh) is NACKed FAULT_ACTIVE, counted by the sender as a stream NACK
    and never taken for the answer of a command; CLEAR_BOARD_FAULT re-arms it."""
    from firmware_py.board_link import LinkBoardPort

    with build_lockstep(seed=2) as stack:
        port, board = stack.port, stack.board
        assert isinstance(port, LinkBoardPort)
        board.drive_sawtooth(100.0, 1000.0, 1.0)
        board.advance_to(board.t_s + 1.0)  # nobody commanded it for 1 s: watchdog (and lease)
        assert board.status().faults & BoardFault.WATCHDOG and board.amplifier.v == 0.0
        x = _truth(board)
        peer = port.peer
        before = peer.stream_nacks
        peer.send("DRIVE_SAWTOOTH", amplitude=150.0, frequency=5000.0, rise_fraction=1.0, leased=False,
                  lease_end=0)
        peer.send("DRIVE_DC", volts=80.0, ramp_time=0.0)
        peer.pump()
        assert peer.stream_nacks - before == 2
        board.advance_to(board.t_s + 0.1)
        assert board.amplifier.v == 0.0 and abs(_truth(board) - x) < 1e-12  # refused: nothing moved
        peer.command("CLEAR_BOARD_FAULT", timeout=0.5)
        peer.send("DRIVE_DC", volts=80.0, ramp_time=0.0)
        board.advance_to(board.t_s + 0.01)
        assert board.amplifier.v == pytest.approx(80.0) and peer.stream_nacks - before == 2


@pytest.mark.parametrize("running", [False, True])
def test_a_drive_with_its_own_lease_parks_at_0v_and_the_next_drive_resumes(running: bool) -> None:
    """DRIVE_SAWTOOTH.lease_end = E: no period starts once the board's completed-period
    count has reached E; the generator parks at 0 V at the period boundary: IDLE, no fault,
    no slip after it, the stage where the steps left it. The next drive starts a period at
    once. The board does this from what it was fed alone (SPEC §2.2)."""
    board = VirtualBoard(BoardConfig(noise_rms_m=0.0), seed=4)
    f = 10_000.0
    if running:  # a period is in progress when the leased drive arrives: it runs on
        board.drive_sawtooth(150.0, f)
        board.advance_to(2.5 / f)
        assert board.amplifier.generator == GeneratorState.RUNNING
    p0 = board.amplifier.periods_completed
    board.drive_sawtooth(150.0, f, 1.0, lease_end=p0 + 6)
    assert board.amplifier.lease_periods_left == 6
    board.advance_to(board.t_s + 0.1)  # 1000 periods' time
    amp = board.amplifier
    assert amp.periods_completed == p0 + 6
    assert amp.generator == GeneratorState.IDLE and amp.v == 0.0 and amp.lease_pauses == 1
    assert board.status().faults == 0  # not the board's LEASE: a planned pause
    slips, x = board.contact.slip_events, _truth(board)
    assert slips == amp.periods_completed  # one slip per period, none after the park
    assert 0.9 * amp.periods_completed * STEP <= board.contact.w <= 1.1 * amp.periods_completed * STEP
    board.advance_to(board.t_s + 0.1)
    assert board.contact.slip_events == slips and abs(_truth(board) - x) < 1e-12
    # the next drive resumes stepping at once, with its own lease
    t = board.t_s
    board.drive_sawtooth(150.0, f, 1.0, lease_end=amp.periods_completed + 3)
    assert amp.generator == GeneratorState.RUNNING
    board.advance_to(t + 0.1)
    assert amp.periods_completed == p0 + 9 and amp.lease_pauses == 2 and board.status().faults == 0


@pytest.mark.parametrize("behind", [0, 5, 63])
def test_a_late_drive_cannot_extend_its_lease(behind: int) -> None:
    """The lease end is an absolute count: a drive that arrives when the board's count is
    already at or past it (the periods ran while it travelled) starts no period; one in
    progress finishes. Read modulo 128 within +-64, as the wire's 7 bits carry it."""
    board = VirtualBoard(BoardConfig(noise_rms_m=0.0), seed=4)
    board.drive_sawtooth(150.0, 10_000.0)
    board.advance_to(70.5e-4)  # 70 periods done, the 71st in progress
    done = board.amplifier.periods_completed
    assert done == 70
    board.drive_sawtooth(150.0, 10_000.0, 1.0, lease_end=(done - behind) % 128)
    board.advance_to(board.t_s + 0.01)
    assert board.amplifier.periods_completed == done + 1  # the one in progress, no more
    assert board.amplifier.generator == GeneratorState.IDLE and board.status().faults == 0
    board.drive_sawtooth(150.0, 10_000.0, 1.0, lease_end=(done + 1 - behind) % 128)  # parked: none starts
    board.advance_to(board.t_s + 0.01)
    assert board.amplifier.periods_completed == done + 1 and board.amplifier.v == 0.0


def test_a_bad_lease_is_refused_whole() -> None:
    """A lease end that is not a whole period count is refused (NACK OUT_OF_RANGE on the
    wire) and nothing of the drive is applied; the wire carries 7 bits."""
    board = VirtualBoard(BoardConfig(noise_rms_m=0.0), seed=1)
    for bad in (2.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="lease"):
            board.drive_sawtooth(150.0, 1_000.0, 1.0, lease_end=bad)  # type: ignore[arg-type]
    assert board.amplifier.generator == GeneratorState.IDLE and board.amplifier.lease_periods_left is None
    with build_lockstep(seed=1) as stack:
        from firmware_py.board_link import LinkBoardPort

        port = stack.port
        assert isinstance(port, LinkBoardPort)
        peer = port.peer
        before = peer.stream_nacks
        with pytest.raises(ValueError):  # the wire cannot carry it: refused at the sender
            peer.send("DRIVE_SAWTOOTH", amplitude=150.0, frequency=1000.0, rise_fraction=1.0, leased=True,
                      lease_end=128)
        peer.send("DRIVE_SAWTOOTH", amplitude=150.0, frequency=1000.0, rise_fraction=1.0, leased=True, lease_end=7)
        peer.pump()
        assert peer.stream_nacks == before and stack.board.amplifier.lease_periods_left == 7
