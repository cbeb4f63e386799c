"""``stickslip reference``: find the reference mark and zero the position on it (PI's
``FRF``, SmarAct's find-reference; PROTOCOL.md "Referencing").

The interferometer counts from wherever the stage was at power-up; after ``reference``
positions, targets and soft limits are relative to the mark and ``status`` shows
``referenced  yes``. Exit codes as ``move`` (:mod:`host.cli.connect`): 0 found, 1 not found
(REFERENCE_NOT_FOUND), stopped, failed or timed out (the axis is stopped), 2 bad input, 3
connection failure, 130 / 143 interrupted or terminated (the axis is stopped first).
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import IO, Any

from host.cli.common import EXIT_TERMINATED, CliError, Terminated, sigterm_interrupts
from host.cli.connect import (
    _LINK_TIMEOUT_S,
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    _connect,
    _errors,
    _link_opts,
    _one_line,
    _print_json,
    _stop_quietly,
    _time_arg,
)
from host.client import REFERENCE_DIRECTIONS, MoveFailed, MoveTimeout, ReferenceStatus, Status
from host.units import format_length, parse_quantity

__all__ = ["register"]


def _cmd_reference(args: argparse.Namespace) -> int:
    with _errors("reference"):
        search = None
        if args.range is not None:
            search = parse_quantity(args.range, "length", name="--range")
            if not 0.0 < search <= 0.2:
                raise CliError(f"--range: {args.range!r} outside (0, 200 mm]", EXIT_BAD_INPUT)
        wait_s = _time_arg(args.timeout, "--timeout", default=None)
        with _connect(args, timeout=_LINK_TIMEOUT_S) as p:
            before = p.status()
            rs = p.reference(args.direction, search, wait=False)
            assert isinstance(rs, ReferenceStatus)
            if args.no_wait:
                p.release()  # detach: without this, closing the connection would stop the search
                st = p.status()
                if args.json:
                    _print_json(st.as_dict() | {"result": "started"})
                else:
                    print(f"searching for the reference mark ({args.direction}, from "
                          f"{format_length(st.position_m)}); `stickslip status` shows when it is referenced")
                return 0
            stream: IO[str] | None = sys.stdout if not args.json else None
            if stream is not None:
                print(f"searching for the reference mark ({args.direction}) from {format_length(before.position_m)}"
                      f"{' (now relative to the power-up position)' if not before.referenced else ''}",
                      file=stream, flush=True)
            t0 = time.monotonic()
            try:
                with sigterm_interrupts():
                    final = rs.wait(wait_s, stop_on_timeout=False, clock=p.firmware_clock())
            except (KeyboardInterrupt, Terminated) as exc:
                stopped = _stop_quietly(p)
                where = f" at {format_length(stopped.position_m)}" if stopped is not None else ""
                what = "terminated" if isinstance(exc, Terminated) else "interrupted"
                print(f"stickslip: {what}: sent STOP, the axis holds{where}", file=sys.stderr)
                return EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPTED
            except MoveTimeout as exc:
                stopped = _stop_quietly(p)
                if args.json and stopped is not None:
                    _print_json(_result(stopped, time.monotonic() - t0, "timeout"))
                raise CliError(f"reference: {_one_line(exc)}", EXIT_FAILED) from None
            except MoveFailed as exc:
                if args.json:
                    _print_json(_result(exc.status, time.monotonic() - t0, exc.status.state))
                raise CliError(f"reference: {_one_line(exc)}", EXIT_FAILED) from None
            elapsed = time.monotonic() - t0
            if args.json:
                _print_json(_result(final, elapsed, "referenced"))
            else:
                print(f"referenced: the zero is at the mark; now at {format_length(final.position_m)} "
                      f"in {elapsed:.3f} s ({final.mode.name.lower()})")
            return 0


def _result(st: Status, elapsed: float, result: str) -> dict[str, object]:
    return st.as_dict() | {"result": result, "elapsed_s": round(elapsed, 4)}


def register(sub: Any) -> None:
    p = sub.add_parser("reference", help="find the reference mark and zero the position on it (PI's FRF)")
    p.add_argument("--direction", choices=sorted(set(REFERENCE_DIRECTIONS) - {"+", "-"}), default="both",
                   help="search forward, backward, or both ways: forward first, then back past the start "
                        "(default both)")
    p.add_argument("--range", default=None, metavar="DIST",
                   help="search distance per direction, e.g. 1mm (default: the firmware's reference.range)")
    p.add_argument("--no-wait", action="store_true", help="start the search and return at once")
    _link_opts(p, json_help="print the final status as one JSON object",
               timeout_help="longest wait for the search (default 2x the longest search + 2s); then STOP, exit 1",
               control=True)
    p.set_defaults(func=_cmd_reference)
