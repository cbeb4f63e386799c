"""The board's own exception, in a module of its own: ``virtual_board.board`` may be
compiled (``protocol.native``), and a compiled module cannot define a subclass of a
built-in exception; this one stays Python and the board re-exports it."""

from __future__ import annotations

__all__ = ["DriveRefused"]


class DriveRefused(RuntimeError):
    """A drive command while the board's link watchdog is latched: like a real driver board
    after a watchdog trip, it stays at 0 V until CLEAR_BOARD_FAULT (never resumed by the
    next drive that happens to arrive, e.g. a stalled firmware's stale refresh)."""
