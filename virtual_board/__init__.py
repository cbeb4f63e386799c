"""The virtual driver board: piezo amplifier with sawtooth generator, the TRING-module's
stick-slip physics and an interferometer, driven only by the voltage waveform it is fed.

Time is an input: :meth:`VirtualBoard.advance_to` integrates exactly to the instant it is
given, and :meth:`VirtualBoard.read` (per tick) or :meth:`VirtualBoard.sample` (a
:class:`BoardSnapshot` with the ground truth) takes the reading there. The board knows
nothing about controllers.

The names below are imported on first use (PEP 562): a host that only reads a stage's
configuration (``virtual_board.config``, ``virtual_board.stage``) does not load the board
and numpy, ~0.1 s of every CLI command's start."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import protocol  # noqa: F401  (first: it loads the compiled build of the hot path if there is one)

if TYPE_CHECKING:
    from virtual_board.board import BoardReading, BoardSnapshot, BoardStatus, VirtualBoard
    from virtual_board.config import BoardConfig

__all__ = ["VirtualBoard", "BoardConfig", "BoardSnapshot", "BoardStatus", "BoardReading"]

_WHERE = {"VirtualBoard": "board", "BoardSnapshot": "board", "BoardStatus": "board", "BoardReading": "board",
          "BoardConfig": "config"}


def __getattr__(name: str) -> Any:
    where = _WHERE.get(name)
    if where is None:
        raise AttributeError(f"module 'virtual_board' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"virtual_board.{where}"), name)
    globals()[name] = value  # once: later lookups are plain module attributes
    return value
