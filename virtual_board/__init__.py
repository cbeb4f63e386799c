"""The virtual driver board: piezo amplifier with sawtooth generator, the TRING-module's
stick-slip physics and an interferometer, driven only by the voltage waveform it is fed.

Time is an input: :meth:`VirtualBoard.advance_to` integrates exactly to the instant it is
given. The board knows nothing about controllers."""

from virtual_board.board import BoardSample, BoardStatus, VirtualBoard
from virtual_board.config import BoardConfig

__all__ = ["VirtualBoard", "BoardConfig", "BoardSample", "BoardStatus"]
