"""The ``stickslip`` console script.

Each command group lives in its own module (``host/cli/*.py``) exposing
``register(subparsers)``; this module only assembles them and owns error handling, so a
bad value exits 2 with one line on stderr and never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import select
import sys
from collections.abc import Sequence
from typing import Any

from host.cli.common import CliError
from host.units import UnitError

__all__ = ["main", "CliError", "version"]

#: command modules, imported lazily so that a missing optional dependency only affects
#: the command that needs it.
_COMMAND_MODULES = (
    "host.cli.sim",
    "host.cli.protocol",
    "host.cli.design",
    "host.cli.stack",
    "host.cli.motion",
    "host.cli.reference",
    "host.cli.telemetry",
    "host.cli.params",
    "host.cli.demo",
    "host.cli.bench",
    "host.cli.sweep",
    "host.cli.monitor",
    "host.cli.native",
)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors, and negative quantities (``-150V``, ``-0.5mm``)
    read as values rather than as unknown options."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?[a-zA-Zµ/]*$")

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"stickslip: error: {message}\n")


def version() -> str:
    """The installed distribution's version (``pyproject.toml``), or ``unknown`` when run
    from a checkout that was never installed."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("stickslip")
    except PackageNotFoundError:
        return "unknown"


class _VersionAction(argparse.Action):
    """``--version``, looked up only when asked for (importlib.metadata costs ~20 ms of
    every command's start)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS,
                         help="show the installed version and exit")

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        print(f"stickslip {version()}")  # on stdout, as argparse's own version action
        parser.exit(0)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="stickslip", description="Software-in-the-loop stick-slip positioner stack")
    parser.add_argument("--version", action=_VersionAction)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except (CliError, UnitError) as exc:
        print(f"stickslip: error: {exc}", file=sys.stderr)
        return exc.code if isinstance(exc, CliError) else 2
    except KeyboardInterrupt:
        print("stickslip: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        if not _stdout_gone():
            raise  # a pipe of ours that is not stdout: a real error, with its traceback
        # `stickslip ... | head`: the reader has what it wanted. stdout goes to /dev/null so
        # that the interpreter's flush at exit does not fail again; exit as a tool that
        # SIGPIPE ended (128 + 13), as the shell reports it
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    return int(result or 0)


def _stdout_gone() -> bool:
    """Is stdout a pipe or socket whose reader has closed it (poll reports an error)?"""
    try:
        watch = select.poll()
        watch.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in watch.poll(0))
    except (OSError, ValueError, AttributeError):
        return False

