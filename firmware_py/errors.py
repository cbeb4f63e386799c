"""The executive's exception, in a module of its own: ``firmware_py.executive`` may be
compiled (``protocol.native``), and a compiled module cannot define a subclass of a
built-in exception; this one stays Python and the executive re-exports it."""

from __future__ import annotations

__all__ = ["TaskError"]


class TaskError(RuntimeError):
    """A task raised; the executive stopped. ``task`` and ``slot`` say where."""

    def __init__(self, task: str, slot: int, cause: BaseException) -> None:
        super().__init__(f"task {task!r} raised in slot {slot}: {cause!r}")
        self.task = task
        self.slot = slot
        # set here as well as by ``raise ... from cause``: compiled code does not set it
        self.__cause__ = cause
