"""The virtual board on a link: the protocol's board side (SPEC §2.5, PROTOCOL.md).

:class:`BoardServer` answers the firmware's messages with a :class:`VirtualBoard`:
DRIVE_DC / DRIVE_SAWTOOTH (stream), DRIVE_STOP and CLEAR_BOARD_FAULT (commands),
ADVANCE -> BOARD_SAMPLE and GET_BOARD_STATUS -> BOARD_STATUS (requests). Every valid
message feeds the board's link watchdog.

Two time bases, chosen at construction, never inside the physics:

* lock-step (``clock=None``): board time moves only on ADVANCE, to the instant it names
  (the firmware's virtual clock): bit-for-bit deterministic for a seed;
* wall clock (``clock`` given, seconds): before any message is applied the board is
  integrated to ``clock()``, ADVANCE samples at ``clock()`` and ignores its time field,
  and :meth:`BoardServer.housekeeping` keeps integrating while the link is quiet so the
  watchdog fires on time. Real scheduling jitter then reaches the plant.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from protocol.enums import ErrorCode
from protocol.errors import NackError
from protocol.links.base import Link
from protocol.messages import Message, Role, make
from protocol.peer import HandlerResult, Peer
from virtual_board.board import VirtualBoard

__all__ = ["BoardServer"]


class BoardServer:
    """Serve ``board`` on ``link`` (see the module docstring)."""

    def __init__(
        self,
        board: VirtualBoard,
        link: Link[Any],
        *,
        clock: Callable[[], float] | None = None,
        node_id: int = 0,
    ) -> None:
        self.board = board
        self.clock = clock
        self.peer = Peer(link, role=Role.BOARD, node_id=node_id, handler=self.handle)
        self.messages = 0

    @property
    def lockstep(self) -> bool:
        return self.clock is None

    def _catch_up(self) -> None:
        if self.clock is not None:
            now = self.clock()
            if now > self.board.t_s:
                self.board.advance_to(now)

    def handle(self, msg: Message) -> HandlerResult:
        """Apply one message to the board; the protocol's handler contract."""
        board = self.board
        self._catch_up()
        board.note_command()
        self.messages += 1
        name = msg.name
        try:
            if name == "DRIVE_DC":
                board.drive_dc(msg["volts"], msg["ramp_time"])
            elif name == "DRIVE_SAWTOOTH":
                board.drive_sawtooth(msg["amplitude"], msg["frequency"], msg["rise_fraction"])
            elif name == "DRIVE_STOP":
                board.drive_stop(float(msg["ramp_rate"]))
            elif name == "CLEAR_BOARD_FAULT":
                board.clear_faults()
            elif name == "ADVANCE":
                if self.lockstep:
                    t = msg["time_ns"] * 1e-9
                    if t < board.t_s:
                        raise NackError("ADVANCE into the past", ErrorCode.OUT_OF_RANGE, 0)
                    board.advance_to(t)
                s = board.sample()
                return make("BOARD_SAMPLE", counts=s.counts, voltage=max(-160.0, min(160.0, s.voltage_v)),
                            slip_events=s.slip_events & 0xFF, valid=s.valid,
                            sawtooth_active=s.sawtooth_active, faults=s.faults)
            elif name == "GET_BOARD_STATUS":
                st = board.status()
                board.clear_clamped()
                return make("BOARD_STATUS", mode=st.mode, faults=st.faults, clamp_count=st.clamp_count & 0xFFFF,
                            slip_count=st.slip_events & 0xFFFFFFFF)
            else:
                return ErrorCode.UNKNOWN_MESSAGE
        except ValueError as exc:  # a value the board refuses (e.g. rise fraction): never half-applied
            raise NackError(f"{name}: {exc}", ErrorCode.OUT_OF_RANGE, 0) from exc
        return None

    def housekeeping(self) -> None:
        """Integrate to the present (wall-clock mode): lets the watchdog act on a quiet link."""
        self._catch_up()

    def serve(self, stop: Callable[[], bool], *, poll_s: float = 0.005) -> None:
        """Serve until ``stop()`` is true: dispatch arrivals, integrate between them."""
        while not stop():
            self.peer.poll(poll_s)
            self.housekeeping()

    def close(self) -> None:
        self.peer.close()


def wall_clock() -> Callable[[], float]:
    """A board clock: monotonic seconds since this call."""
    t0 = time.monotonic()
    return lambda: time.monotonic() - t0
