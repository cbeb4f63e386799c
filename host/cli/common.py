"""Pieces every ``stickslip`` command module shares: the user-error exception, JSON or
table output, and argument types. Kept apart from ``host.cli`` so that command modules
never import the entry point (which may run as ``__main__``)."""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
from collections.abc import Iterator
from typing import Any

__all__ = ["CliError", "emit", "seed_type"]


class CliError(Exception):
    """A user error: printed as one line, exit status ``code`` (2 = bad input)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


def emit(args: argparse.Namespace, data: dict[str, Any], table: list[tuple[str, str]]) -> int:
    """Print ``data`` as one JSON object with ``--json``, else ``table`` as aligned rows."""
    if getattr(args, "json", False):
        json.dump(data, sys.stdout, sort_keys=True)
        sys.stdout.write("\n")
    else:
        width = max((len(k) for k, _ in table), default=0)
        for key, value in table:
            print(f"{key:<{width}}  {value}")
    sys.stdout.flush()
    return 0


def seed_type(text: str) -> int:
    """argparse type for a seed: an integer in [0, 2^63)."""
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed must be an integer, got {text!r}") from None
    if not 0 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"seed {value} outside [0, 2^63)")
    return value


class Terminated(Exception):
    """SIGTERM arrived inside :func:`sigterm_interrupts`."""


#: exit status after SIGTERM (128 + 15, as a shell reports a process SIGTERM killed)
EXIT_TERMINATED = 143


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """Within the block SIGTERM raises :class:`Terminated`, so that a command ends the way
    Ctrl-C ends it (``move`` stops the axis; ``record`` keeps what came) rather than dying
    with the stage stepping or a file half-written. Main thread only (elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def raise_terminated(signum: int, frame: object) -> None:
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
