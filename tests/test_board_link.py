"""The firmware's protocol port to the board: drives, samples and the slip counter."""

from __future__ import annotations

from firmware_py.board_link import LinkBoardPort
from firmware_py.board_port import DriveDC, DriveSawtooth, DriveStop
from protocol.links.inprocess import InProcessLink
from protocol.messages import Message, Role
from protocol.peer import Peer
from virtual_board import BoardConfig, VirtualBoard
from virtual_board.server import BoardServer


def _port() -> tuple[LinkBoardPort, VirtualBoard, BoardServer]:
    board = VirtualBoard(BoardConfig(noise_rms_m=0.0, watchdog_timeout_s=0.0), seed=1)
    fw_end, board_end = InProcessLink.pair("t")
    server = BoardServer(board, board_end)

    def deliver(msg: Message) -> None:
        server.peer.handle(msg)

    board_end.set_handler(deliver)
    port = LinkBoardPort(Peer(fw_end, role=Role.FIRMWARE))
    port.handshake()
    return port, board, server


def test_slip_count_survives_gaps_that_wrap_the_8_bit_counter() -> None:
    port, board, server = _port()
    try:
        port.exchange(0.0, DriveSawtooth(150.0, 10_000.0))
        # 50 ms without a sample: 500 slips, the 8-bit counter wraps almost twice
        s = port.exchange(0.05, DriveSawtooth(150.0, 10_000.0))
        assert board.contact.slip_events == 500
        assert s.slip_events == board.contact.slip_events
        for k in range(1, 200):  # then per-tick unwrapping at 20 kHz
            s = port.exchange(0.05 + k * 5e-5, DriveSawtooth(150.0, 10_000.0))
        assert s.slip_events == board.contact.slip_events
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
