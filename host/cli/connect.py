"""Shared pieces of the commands that talk to a running firmware (``host.cli.motion``,
``host.cli.telemetry``, ``host.cli.params``): the exit codes, resolving ``--port`` and
connecting, the ``--port``/``--timeout``/``--json`` options, and turning the client's
exceptions into one-line :class:`CliError`.

Every command that talks to the firmware takes ``--port URL`` (default: ``$STICKSLIP_PORT``,
else the host URL a running ``stickslip up`` advertises) and ``--timeout S`` (the link's
per-command timeout, default 2 s; for ``move`` the longest wait for the move, default
twice the nominal move time plus 2 s, in the firmware's time: wall time on a wall-clock
stack, simulated time on a lock-step one). Values take unit suffixes (``200nm``, ``1.5um``,
``2mm``, ``1kHz``, ``20ms``, ``80V``); ``--json`` prints data as one JSON object
(``watch --json``: one object per line).

Exit status (errors are one line on stderr, never a traceback):

* ``0``   success (``move``: the axis reached its target and is on target)
* ``1``   the operation failed after it was accepted: a move ended in a fault, was stopped or
  timed out, or another client took control during it
* ``2``   bad input, refused before anything was sent: unreadable value or unit, unknown
  parameter, a value outside the range of the parameter table or the protocol field
* ``3``   connection failure: no stack to talk to, unreachable port, no answer, link lost,
  the session refused (no or a wrong token: ``TOKEN_REQUIRED``)
* ``4``   the firmware refused the command (one code whatever the reason, so that a script
  tells "not accepted" from "accepted but failed"); the message names its ErrorCode, e.g.
  ``SOFT_LIMIT`` (with the limits), ``FAULT_ACTIVE``, ``CONTROL_HELD``, ``LOCKED``, ``BAD_MODE``
* ``130`` interrupted (Ctrl-C; also ``watch``, which otherwise ends 0 after ``--seconds``);
  ``143`` terminated (SIGTERM, during ``move``); ``move`` stopped the axis first in both cases.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Iterator
from typing import Any

from host.cli.common import CliError
from host.client import (
    CommandRefused,
    ConnectionFailed,
    InvalidArgument,
    MoveFailed,
    MoveTimeout,
    Positioner,
    PositionerError,
    Status,
)
from host.units import UnitError, parse_quantity
from protocol.enums import ErrorCode
from protocol.errors import LinkError, ProtocolError

__all__ = ["EXIT_FAILED", "EXIT_BAD_INPUT", "EXIT_CONNECTION", "EXIT_REFUSED", "EXIT_INTERRUPTED"]

EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_CONNECTION = 3
EXIT_REFUSED = 4
EXIT_INTERRUPTED = 130

#: link timeout per command (s) unless --timeout says otherwise
_LINK_TIMEOUT_S = 2.0
#: what to tell the user next for a refusal
_HINTS = {
    ErrorCode.FAULT_ACTIVE: "a fault or emergency stop is latched; `stickslip clear` releases it",
    ErrorCode.BAD_MODE: "not allowed in the present mode (see `stickslip status`)",
    ErrorCode.NOT_CONNECTED: "the firmware has no board link",
    ErrorCode.BUSY: "another operation is in progress",
    ErrorCode.READ_ONLY: "the parameter is read-only",
    ErrorCode.CONTROL_HELD: "another client controls the axis; --take-over takes control (that client is told)",
    ErrorCode.LOCKED: "outside the parameter's safe range: `param set --unlock` enters the engineering level "
                      "(logged, shown in `status`)",
    ErrorCode.TOKEN_REQUIRED: "this stack needs its token: $STICKSLIP_TOKEN, --token, or the state file of `up`",
}


# ---------------------------------------------------------------------- formatting
def _one_line(exc: BaseException | str) -> str:
    text = (str(exc) or type(exc).__name__) if isinstance(exc, BaseException) else exc
    return " ".join(text.split())


def _root_cause(exc: BaseException) -> str:
    """The innermost reason of a chained error (``Connection refused``, not three layers
    of "cannot open ...")."""
    root = exc
    while root.__cause__ is not None:
        root = root.__cause__
    if isinstance(root, OSError) and root.strerror:
        return root.strerror
    return _one_line(root)


# ---------------------------------------------------------------------- errors and connection
def _refusal(what: str, exc: CommandRefused, detail: str = "") -> CliError:
    hint = _HINTS.get(exc.code, "")
    if exc.reason:
        detail = "; ".join(x for x in (f"the fault: {exc.reason}", detail) if x)
    tail = "; ".join(x for x in (detail, hint) if x)
    return CliError(f"{what} refused by the firmware: {exc.code.name}" + (f" ({tail})" if tail else ""),
                    EXIT_REFUSED)


@contextlib.contextmanager
def _errors(what: str) -> Iterator[None]:
    """Turn the client's exceptions into one-line :class:`CliError` with the documented code."""
    try:
        yield
    except CliError:
        raise
    except CommandRefused as exc:
        raise _refusal(what, exc) from None
    except ConnectionFailed as exc:
        raise CliError(f"{what}: {_one_line(exc)}", EXIT_CONNECTION) from None
    except InvalidArgument as exc:  # refused by the client before sending: bad input
        raise CliError(f"{what}: {_one_line(exc)}", EXIT_BAD_INPUT) from None
    except (MoveFailed, MoveTimeout) as exc:
        raise CliError(f"{what}: {_one_line(exc)}", EXIT_FAILED) from None
    except PositionerError as exc:
        raise CliError(f"{what}: {_one_line(exc)}", EXIT_FAILED) from None
    except (LinkError, ProtocolError) as exc:
        raise CliError(f"{what}: link lost: {_one_line(exc)}", EXIT_CONNECTION) from None
    except OSError as exc:
        raise CliError(f"{what}: {_one_line(exc)}", EXIT_CONNECTION) from None
    except ValueError as exc:  # UnitError included
        raise CliError(f"{what}: {_one_line(exc)}" if not isinstance(exc, UnitError) else _one_line(exc),
                       EXIT_BAD_INPUT) from None


def _port(args: argparse.Namespace) -> str:
    from host.stack.state import default_port

    url = args.port or default_port()
    if not url:
        raise CliError("no stack to talk to: start one with `stickslip up` or pass --port URL "
                       "(e.g. --port socket://127.0.0.1:7700)", EXIT_CONNECTION)
    return str(url)


def _time_arg(text: str | None, name: str, *, default: float | None, low: float = 0.0,
              high: float = 3600.0) -> float | None:
    if text is None:
        return default
    value = parse_quantity(text, "time", name=name)
    if not low < value <= high:
        raise CliError(f"{name}: {text!r} outside ({low:g} s, {high:g} s]")
    return value


def _link_timeout(args: argparse.Namespace) -> float:
    value = _time_arg(getattr(args, "timeout", None), "--timeout", default=_LINK_TIMEOUT_S)
    assert value is not None
    return value


def _connect(args: argparse.Namespace, timeout: float | None = None) -> Positioner:
    url = _port(args)
    t = timeout if timeout is not None else _link_timeout(args)
    try:
        return Positioner(url, timeout=t, token=getattr(args, "token", None),
                          take_over=bool(getattr(args, "take_over", False)))
    except ValueError as exc:  # a malformed --token or $STICKSLIP_TOKEN
        raise CliError(_one_line(exc), EXIT_BAD_INPUT) from None
    except ConnectionFailed as exc:
        if isinstance(exc.__cause__, CommandRefused):  # reached, but the session was refused
            refused = exc.__cause__
            raise CliError(f"{url}: the firmware refused the session: {refused.code.name} "
                           f"({_HINTS.get(refused.code, '')})", EXIT_CONNECTION) from None
        root: BaseException = exc
        while root.__cause__ is not None:
            root = root.__cause__
        if isinstance(root, ValueError):  # not a URL any link understands
            raise CliError(f"--port: {url!r}: {_root_cause(exc)}", EXIT_BAD_INPUT) from None
        raise CliError(f"cannot reach the firmware on {url}: {_root_cause(exc)} "
                       f"(is `stickslip up` running? check --port)", EXIT_CONNECTION) from None


def _print_json(data: dict[str, Any]) -> None:
    json.dump(data, sys.stdout, sort_keys=True)
    sys.stdout.write("\n")
    sys.stdout.flush()


def _stop_quietly(p: Positioner) -> Status | None:
    with contextlib.suppress(PositionerError, OSError, LinkError, ProtocolError):
        p.stop()
        return p.status()
    return None


# ---------------------------------------------------------------------- options
def _link_opts(p: argparse.ArgumentParser, *, json_help: str | None = "print one JSON object",
               timeout_help: str = "link timeout per command (default 2s)", control: bool = False) -> None:
    p.add_argument("--port", default=None, metavar="URL",
                   help="firmware host URL (default: $STICKSLIP_PORT or the one `stickslip up` advertises)")
    p.add_argument("--token", default=None, metavar="HEX",
                   help="the stack's 12-hex-digit token (default: $STICKSLIP_TOKEN, else the state file of "
                        "`up`; prefer the variable: other users see command lines in `ps`)")
    if control:
        p.add_argument("--take-over", action="store_true",
                       help="take control of the axis from another client (it is told and observes)")
    p.add_argument("--timeout", default=None, metavar="S", help=timeout_help)
    if json_help:
        p.add_argument("--json", action="store_true", help=json_help)
