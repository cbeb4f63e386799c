"""The virtual driver board: piezo amplifier with sawtooth generator, the TRING-module's
stick-slip physics and an interferometer, driven only by the voltage waveform it is fed.

Time is an input: :meth:`VirtualBoard.advance_to` integrates exactly to the instant it is
given, and :meth:`VirtualBoard.read` (per tick) or :meth:`VirtualBoard.sample` (a
:class:`BoardSnapshot` with the ground truth) takes the reading there. The board knows
nothing about controllers."""

from virtual_board.board import BoardReading, BoardSnapshot, BoardStatus, VirtualBoard
from virtual_board.config import BoardConfig

__all__ = ["VirtualBoard", "BoardConfig", "BoardSnapshot", "BoardStatus", "BoardReading"]
