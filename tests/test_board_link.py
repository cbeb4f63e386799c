"""The firmware's protocol port to the board: drives, samples and the slip counter."""

from __future__ import annotations

import pytest

from firmware_py.board_link import LinkBoardPort
from firmware_py.board_port import DriveDC, DriveSawtooth, DriveStop
from host.sim.lockstep import connect_board
from protocol.links.inprocess import InProcessLink
from protocol.messages import Message, Role
from protocol.peer import Peer
from virtual_board import BoardConfig, VirtualBoard
from virtual_board.server import BoardServer


def _port() -> tuple[LinkBoardPort, VirtualBoard, BoardServer]:
    board = VirtualBoard(BoardConfig(noise_rms_m=0.0, watchdog_timeout_s=0.0, drive_lease_periods=0), seed=1)
    fw_end, board_end = InProcessLink.pair("t")
    server = BoardServer(board, board_end)

    def deliver(msg: Message) -> None:
        server.peer.handle(msg)

    board_end.set_handler(deliver)
    port = LinkBoardPort(Peer(fw_end, role=Role.FIRMWARE))
    port.handshake()
    return port, board, server


def test_period_count_survives_gaps_that_wrap_the_8_bit_counter() -> None:
    port, board, server = _port()
    try:
        port.exchange(0.0, DriveSawtooth(150.0, 10_000.0))
        # 50 ms without a sample: 500 periods, the 8-bit counter wraps almost twice
        s = port.exchange(0.05, DriveSawtooth(150.0, 10_000.0))
        assert board.amplifier.periods_completed == 500 == board.contact.slip_events
        assert s.periods == 500 and s.slip_events == 500  # (the slip count is read with the anchor)
        for k in range(1, 200):  # then per-tick unwrapping at 20 kHz
            s = port.exchange(0.05 + k * 5e-5, DriveSawtooth(150.0, 10_000.0))
            assert s.periods == board.amplifier.periods_completed
        assert s.periods == 599
        assert s.slip_events == 500  # not refreshed per tick: the next anchor (100 ms) or resync()
        port.resync()
        s = port.exchange(0.05 + 200 * 5e-5, DriveSawtooth(150.0, 10_000.0))
        assert s.slip_events == board.contact.slip_events == 600
    finally:
        port.close()
        server.close()


def test_drives_reach_the_board_and_samples_come_back() -> None:
    port, board, server = _port()
    try:
        port.exchange(0.0, DriveDC(100.0, 1e-4))
        s = port.exchange(1e-3, None)
        assert s.voltage_v == 100.0 and s.valid and not s.sawtooth_active
        assert s.counts == round(board.sample().position_m / 1.24e-9)
        s = port.exchange(2e-3, DriveStop(1e6))
        assert s.voltage_v == 0.0 and s.slip_events == 0
    finally:
        port.close()
        server.close()


def test_unchanged_drives_are_refreshed_not_resent_and_change_nothing() -> None:
    """An unchanged drive (the same object) goes out once per refresh period; every repeat
    would have been a no-op on the board, so the motion is bit-identical to a port that
    sends every tick, with >10x fewer drive frames during a constant-command coarse move."""
    from host.sim.lockstep import build_lockstep
    from protocol.enums import ErrorCode, Mode

    runs = []
    for refresh in (0.0, 1e-3):
        with build_lockstep(seed=3, drive_refresh_s=refresh) as stack:
            assert stack.firmware.set_mode(Mode.AUTO) is ErrorCode.OK
            stack.executive.run(20)
            assert stack.firmware.move_abs(300e-6) is ErrorCode.OK
            trace = []
            for _ in range(60):  # 60 ms of a 0.3 mm move, mostly at the saturated command
                stack.executive.run(20)
                trace.append((stack.board.contact.w, stack.board.plant.x_sub(), stack.board.amplifier.v))
            port = stack.port
            assert isinstance(port, LinkBoardPort)
            runs.append((trace, port.drives_sent, port.drives_skipped, stack.board.contact.slip_events))
    (every, sent0, skipped0, slips0), (refreshed, sent1, skipped1, slips1) = runs
    assert refreshed == every and slips1 == slips0 > 50
    assert skipped0 == 0 and sent0 == 1219  # 1220 exchanges; the first carries no drive yet
    assert sent1 * 10 < sent0  # 80 of 1219 here: an unchanged drive goes out every 20th tick
    assert sent1 + skipped1 == sent0


def test_advance_into_the_past_is_refused_and_changes_nothing() -> None:
    from protocol.enums import ErrorCode
    from protocol.errors import NackError

    board = VirtualBoard(seed=2)
    peer, server = connect_board(board)
    try:
        (sample,) = peer.request("ADVANCE", time_ns=2_000_000)
        assert board.t_s == 2e-3 and sample.name == "BOARD_SAMPLE"
        with pytest.raises(NackError) as err:
            peer.request("ADVANCE", time_ns=1_000_000)
        assert err.value.code is ErrorCode.OUT_OF_RANGE and err.value.field_index == 0
        assert board.t_s == 2e-3
    finally:
        peer.close()
        server.close()


def test_the_board_sends_its_heartbeat_every_100_ms_of_board_time() -> None:
    """PROTOCOL.md lists HEARTBEAT as board -> firmware; the board never sent one (issue 10)."""
    from host.sim.lockstep import build_lockstep
    from protocol.enums import BoardMode

    with build_lockstep(seed=0) as stack:
        assert isinstance(stack.port, LinkBoardPort)
        beats: list[float] = []
        original = stack.port._on_heartbeat

        def count(msg: Message) -> None:
            beats.append(msg["uptime"])
            original(msg)

        stack.port.handlers["HEARTBEAT"] = count
        stack.port.peer.register({"HEARTBEAT": count})
        stack.executive.advance(20_000 * 1 // 2)  # 0.5 s
        assert len(beats) == 5 and beats == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4], abs=1e-4)
        assert stack.port.board_heartbeat is not None
        assert stack.port.board_heartbeat[1] == BoardMode.DC and stack.port.board_heartbeat[2] == 0
