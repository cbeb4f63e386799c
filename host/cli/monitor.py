"""``stickslip monitor``: decode live traffic as a table (like ``python -m can.viewer`` or
``cantools monitor``, one line per frame), optionally logging it; and the replay behind
``stickslip protocol decode --file LOG``.

Sources::

    stickslip monitor can:virtual:bus0 [--log run.blf]           # every node on a CAN channel
    stickslip monitor --tap 7701 --to socket://127.0.0.1:7700 [--log run.csv]
    stickslip status --port socket://127.0.0.1:7701              # a client, through the tap

The tap (loopback only) relays bytes unchanged; a client connects to it instead of the
firmware. ``--duration S`` / ``--count N`` end the monitor; Ctrl-C exits 130 as every
command does. Problems (CRC errors, bad lengths, unknown ids, sequence gaps, duplicates
and retransmits, NACKs) are marked ``!!`` and shown in red on a terminal. See
``docs/monitor.md`` (formats, performance).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Any

from host.cli.common import EXIT_TERMINATED, CliError, Terminated, sigterm_interrupts

__all__ = ["register", "replay_command"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "monitor", help="decode live frames as a table: a CAN channel, or a TCP tap in front of the firmware",
        description="Decode live traffic: SOURCE is can:INTERFACE:CHANNEL (a passive listener on every "
                    "node), or use --tap LISTEN_PORT --to socket://HOST:PORT for a serial/TCP link.")
    p.add_argument("source", nargs="?", help="can:INTERFACE:CHANNEL (e.g. can:virtual:bus0, can:socketcan:vcan0), "
                                             "or the firmware's socket:// URL with --tap")
    p.add_argument("--tap", type=int, metavar="LISTEN_PORT",
                   help="relay 127.0.0.1:LISTEN_PORT to --to and decode both directions (0: any free port)")
    p.add_argument("--to", metavar="URL", help="the firmware's host port for --tap (default: SOURCE, "
                                               "$STICKSLIP_PORT or the stack `stickslip up` advertises)")
    p.add_argument("--log", metavar="FILE", help="also log: CAN .asc/.blf/.log (candump), tap .csv")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--count", type=int, metavar="N", help="stop after N rows")
    p.add_argument("--quiet", action="store_true", help="no table (log and summary only)")
    p.add_argument("--colour", "--color", choices=("auto", "always", "never"), default="auto",
                   help="highlight problems in red (default: on a terminal)")
    p.set_defaults(func=_cmd_monitor)


class _Counter:
    """Counts rows and problems; sets ``enough`` after ``limit`` rows."""

    def __init__(self, limit: int | None) -> None:
        self.rows = 0
        self.problems = 0
        self.limit = limit
        self.enough = threading.Event()

    def __call__(self, row: Any) -> None:
        self.rows += 1
        self.problems += bool(row.problem)
        if self.limit is not None and self.rows >= self.limit:
            self.enough.set()


def _colour(choice: str) -> bool | None:
    return None if choice == "auto" else choice == "always"


def _check(args: argparse.Namespace) -> None:
    if args.duration is not None and not args.duration > 0:
        raise CliError(f"--duration must be > 0 s, got {args.duration:g}")
    if args.count is not None and args.count < 1:
        raise CliError(f"--count must be >= 1, got {args.count}")


def _cmd_monitor(args: argparse.Namespace) -> int:
    _check(args)
    source = args.source
    if args.tap is None:
        if args.to is not None:
            raise CliError("--to needs --tap LISTEN_PORT (the port clients connect to)")
        if not source:
            raise CliError("give a source: can:INTERFACE:CHANNEL, or --tap LISTEN_PORT --to socket://HOST:PORT")
        if not source.startswith("can:"):
            raise CliError(f"{source!r}: a TCP or serial link cannot be sniffed; relay it with "
                           f"--tap LISTEN_PORT --to {source}")
        return _run_can(args, source)
    if source and source.startswith("can:"):
        raise CliError("--tap relays a TCP link; a CAN channel is monitored directly (drop --tap)")
    if source and args.to and source != args.to:
        raise CliError(f"two upstream URLs given: {source!r} and --to {args.to!r}")
    upstream = args.to or source
    if not upstream:
        from host.stack.state import default_port

        upstream = default_port()
        if not upstream:
            raise CliError("--tap: no firmware to relay to: pass --to socket://HOST:PORT or start `stickslip up`")
    return _run_tap(args, upstream)


def _until_done(args: argparse.Namespace, counter: _Counter, done: threading.Event | None = None) -> int:
    """Wait for --duration, --count or ``done``: 0; SIGTERM: 143 (Ctrl-C raises, exit 130)."""
    try:
        with sigterm_interrupts():
            _wait(args, counter, done)
    except Terminated:
        print("stickslip: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    return 0


def _wait(args: argparse.Namespace, counter: _Counter, done: threading.Event | None = None) -> None:
    deadline = None if args.duration is None else time.monotonic() + args.duration
    while not counter.enough.is_set() and not (done is not None and done.is_set()):
        left = None if deadline is None else deadline - time.monotonic()
        if left is not None and left <= 0:
            return
        counter.enough.wait(0.1 if left is None else min(0.1, left))


def _summary(what: str, counter: _Counter, seconds: float, extra: str = "") -> None:
    rate = counter.rows / seconds if seconds > 0 else 0.0
    print(f"monitor: {counter.rows} rows ({rate:.0f}/s) in {seconds:.2f} s, {counter.problems} with problems"
          f" on {what}{extra}", file=sys.stderr)


def _sinks(args: argparse.Namespace, counter: _Counter) -> list[Any]:
    from host.monitor.rows import TablePrinter

    sinks: list[Any] = [counter]
    if not args.quiet:
        sinks.insert(0, TablePrinter(sys.stdout, colour=_colour(args.colour)))
    return sinks


def _run_can(args: argparse.Namespace, source: str) -> int:
    import can

    from host.monitor.canbus import CanMonitor, open_bus, open_can_log

    if args.log is not None:
        try:
            open_can_log(args.log).stop()  # refuse a bad name before opening the bus
        except (ValueError, OSError) as exc:
            raise CliError(f"--log: {exc}") from None
    try:
        bus = open_bus(source)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    except (can.CanError, OSError, ImportError) as exc:
        raise CliError(f"cannot open {source!r}: {exc}", 3) from None
    counter = _Counter(args.count)
    t0 = time.monotonic()
    mon = CanMonitor(bus, sinks=_sinks(args, counter), log=args.log, max_frames=args.count)
    try:
        status = _until_done(args, counter, mon.done)
    finally:
        mon.close()
        sys.stdout.flush()
        _summary(source, counter, time.monotonic() - t0)
    if mon.errors:
        raise CliError(f"{source}: receive failed: {mon.errors[0]}", 3)
    return status


def _run_tap(args: argparse.Namespace, upstream: str) -> int:
    from host.monitor.logs import TapCsvWriter
    from host.monitor.tap import Tap, parse_socket_url

    try:
        parse_socket_url(upstream)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if not 0 <= args.tap <= 65535:
        raise CliError(f"--tap: port {args.tap} outside [0, 65535]")
    writer = None
    if args.log is not None:
        try:
            writer = TapCsvWriter(args.log)
        except (ValueError, OSError) as exc:
            raise CliError(f"--log: {exc}") from None
    counter = _Counter(args.count)
    sinks = _sinks(args, counter) + ([writer] if writer is not None else [])
    try:
        try:
            tap = Tap(upstream, args.tap, sinks=sinks)
        except OSError as exc:
            raise CliError(f"--tap: cannot listen on 127.0.0.1:{args.tap}: {exc.strerror or exc}", 3) from None
        print(f"monitor: tap {tap.url} -> {upstream}", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        try:
            status = _until_done(args, counter)
        finally:
            tap.close()
            sys.stdout.flush()
            s = tap.stats
            _summary(upstream, counter, time.monotonic() - t0,
                     f"; relayed {s.bytes_to_device} B to, {s.bytes_from_device} B from the device"
                     f"{f', {s.dropped_chunks} chunks not decoded' if s.dropped_chunks else ''}")
    finally:
        if writer is not None:
            writer.close()
    return status


def replay_command(path: str, *, colour: str = "auto") -> int:
    """``stickslip protocol decode --file LOG``: print a monitor log through the table printer."""
    from host.monitor.logs import replay
    from host.monitor.rows import TablePrinter

    printer = TablePrinter(sys.stdout, colour=_colour(colour))
    try:
        for row in replay(path):
            printer(row)
    except BrokenPipeError:  # `... | head`: the reader has seen enough
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except ValueError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"{path}: {exc.strerror or exc}") from None
    except Exception as exc:  # a python-can reader's own complaint about a damaged file
        raise CliError(f"{path}: cannot read: {exc}") from None
    sys.stdout.flush()
    print(f"{printer.rows} rows, {printer.problems} with problems", file=sys.stderr)
    return 0
