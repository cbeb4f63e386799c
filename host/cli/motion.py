"""Motion commands against a running stack: ``move``, ``status``, ``stop``, ``estop`` and
``clear`` (connection, options and exit codes: :mod:`host.cli.connect`).

``move`` shows a live progress line (position, error, mode, state) on stdout -- updated in
place with carriage returns when stdout is a terminal, else a few plain lines; with
``--json`` it goes to stderr, and only if that is a terminal. Ctrl-C during a move sends
STOP to the axis; a move that times out is stopped too (a CLI never leaves an axis
moving behind it).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import IO, Any

from host.cli.common import EXIT_TERMINATED, CliError, Terminated, emit, sigterm_interrupts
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
    _refusal,
    _stop_quietly,
    _time_arg,
)
from host.cli.params import _fmt_param
from host.client import (
    CommandRefused,
    MoveFailed,
    MoveStatus,
    MoveTimeout,
    Positioner,
    Status,
    Timing,
)
from host.units import format_length, parse_quantity
from protocol.enums import ErrorCode, Mode
from protocol.params import PARAMS_BY_NAME

__all__ = ["register"]


# ---------------------------------------------------------------------- move
class _Progress:
    """The live progress line of a move: in place on a terminal, a few plain lines otherwise."""

    def __init__(self, stream: IO[str] | None, target_m: float) -> None:
        self.stream = stream
        self.live = bool(stream is not None and stream.isatty())
        self.target_m = target_m
        self.t0 = time.monotonic()
        self._last = -math.inf
        self._width = 0
        self._pending = False
        self._mode: Mode | None = None

    def _line(self, st: Status) -> str:
        return (f"{format_length(st.position_m)}  error {format_length(st.position_m - self.target_m, signed=True)}  "
                f"{st.mode.name.lower()}  {st.state}  {time.monotonic() - self.t0:.2f} s")

    def start(self, st: Status) -> None:
        if self.stream is None or self.live:
            return
        self.stream.write(f"moving to {format_length(self.target_m)} from {format_length(st.position_m)}\n")
        self.stream.flush()

    def update(self, st: Status) -> None:
        if self.stream is None:
            return
        now = time.monotonic()
        changed = st.mode != self._mode
        self._mode = st.mode
        if self.live:
            if now - self._last < 0.05:
                return
            line = self._line(st)
            self.stream.write("\r" + line.ljust(self._width))
            self._width = len(line)
            self._pending = True
        else:
            if now - self._last < 0.5 and not (changed and now - self._last > 0.1):
                return
            self.stream.write(self._line(st) + "\n")
        self.stream.flush()
        self._last = now

    def finish(self) -> None:
        """End an in-place line (the result follows on its own line)."""
        if self.stream is not None and self._pending:
            self.stream.write("\n")
            self.stream.flush()
            self._pending = False


def _move_result(st: Status, target_m: float, elapsed: float, before: Status, result: str) -> dict[str, Any]:
    return st.as_dict() | {
        "result": result, "requested_target_m": target_m, "error_m": st.position_m - target_m,
        "elapsed_s": round(elapsed, 4), "move_slips": (st.slip_events - before.slip_events) % 65536,
    }


def _cmd_move(args: argparse.Namespace) -> int:
    with _errors("move"):
        value = parse_quantity(args.target, "length", name="TARGET")
        if not math.isfinite(value) or abs(value) > 0.2:
            raise CliError(f"TARGET: {args.target!r} outside +-200 mm", EXIT_BAD_INPUT)
        wait_s = _time_arg(args.timeout, "--timeout", default=None)
        with _connect(args, timeout=_LINK_TIMEOUT_S) as p:
            before = p.status()
            try:
                ms = p.move_by(value) if args.rel else p.move_to(value)
            except CommandRefused as exc:
                detail = ""
                if exc.code is ErrorCode.SOFT_LIMIT:
                    lo, hi = p.get_param("limits.soft_min"), p.get_param("limits.soft_max")
                    goal = before.target_m + value if args.rel else value
                    lim = PARAMS_BY_NAME["limits.soft_min"]
                    detail = (f"target {format_length(goal)} outside the soft limits "
                              f"[{_fmt_param(lim, lo)}, {_fmt_param(lim, hi)}]")
                raise _refusal("move", exc, detail) from None
            return _wait_move(args, p, ms, before, wait_s)


def _wait_move(args: argparse.Namespace, p: Positioner, ms: MoveStatus, before: Status,
               wait_s: float | None) -> int:
    target = ms.target_m
    if args.no_wait:
        p.release()  # detach: without this, closing the connection would stop the move
        st = p.status()
        if args.json:
            _print_json(st.as_dict() | {"result": "started", "requested_target_m": target})
        else:
            print(f"moving to {format_length(target)} (now at {format_length(st.position_m)}, {st.state}); "
                  f"`stickslip status` shows progress")
        return 0
    stream: IO[str] | None = sys.stdout if not args.json else (sys.stderr if sys.stderr.isatty() else None)
    progress = _Progress(stream, target)
    progress.start(before)
    t0 = time.monotonic()
    try:
        with sigterm_interrupts():
            # in the firmware's time: the same on a lock-step stack as on the wall clock (we stop it below)
            final = ms.wait(wait_s, on_progress=progress.update, stop_on_timeout=False, clock=p.firmware_clock())
    except (KeyboardInterrupt, Terminated) as exc:
        progress.finish()
        stopped = _stop_quietly(p)
        where = f" at {format_length(stopped.position_m)}" if stopped is not None else ""
        if args.json and stopped is not None:
            _print_json(_move_result(stopped, target, time.monotonic() - t0, before, "interrupted"))
        what = "terminated" if isinstance(exc, Terminated) else "interrupted"
        print(f"stickslip: {what}: sent STOP, the axis holds{where}", file=sys.stderr)
        return EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPTED
    except MoveTimeout as exc:
        progress.finish()
        stopped = _stop_quietly(p)
        if args.json and stopped is not None:
            _print_json(_move_result(stopped, target, time.monotonic() - t0, before, "timeout"))
        where = f"; stopped the axis at {format_length(stopped.position_m)}" if stopped is not None else ""
        raise CliError(f"move: {_one_line(exc)}{where}", EXIT_FAILED) from None
    except MoveFailed as exc:
        progress.finish()
        if args.json:
            _print_json(_move_result(exc.status, target, time.monotonic() - t0, before, exc.status.state))
        raise CliError(f"move: {_one_line(exc)}", EXIT_FAILED) from None
    elapsed = time.monotonic() - t0
    progress.finish()
    data = _move_result(final, target, elapsed, before, "on-target")
    if args.json:
        _print_json(data)
    else:
        print(f"on target: {format_length(final.position_m)}  error {format_length(data['error_m'], signed=True)}  "
              f"in {elapsed:.3f} s  ({final.mode.name.lower()}, {data['move_slips']} slips)")
    return 0


# ---------------------------------------------------------------------- status, stop, estop, clear
def _status_rows(st: Status) -> list[tuple[str, str]]:
    return [
        ("state", st.state),
        ("position", format_length(st.position_m)),
        ("target", format_length(st.target_m)),
        ("error", format_length(st.position_m - st.target_m, signed=True)),
        ("mode", st.mode.name.lower()),
        ("reference", "referenced (positions relative to the reference mark)" if st.referenced
         else "not referenced (positions relative to the power-up position; `stickslip reference`)"),
        ("flags", ", ".join(st.flag_names) or "-"),
        ("last error", st.last_error.name),
        ("voltage", f"{st.voltage_v:.3f} V"),
        ("frequency", f"{st.frequency_hz:g} Hz"),
        ("slip events", str(st.slip_events)),
        ("faults", str(st.faults)),
        ("tick overruns", str(st.tick_overruns)),
        ("moves done", str(st.moves_done)),
    ]


def _timing_rows(tm: Timing) -> list[tuple[str, str]]:
    us = 1e6
    rows = [
        ("ticks", f"{tm.ticks} run, {tm.missed_ticks} missed ({tm.missed_fraction * 100:.2f} %), "
                  f"{tm.overruns} overran"),
        ("lateness", f"p50 {tm.lateness_p50_s * us:.1f} us, p99 {tm.lateness_p99_s * us:.1f} us, "
                     f"max {tm.lateness_max_s * us:.1f} us"),
        ("stale ticks", f"{tm.stale_ticks} (no fresh board sample)"),
    ]
    for t in tm.tasks:
        rows.append((f"task {t.name}", f"{t.calls} calls, {t.overruns} over budget, mean {t.mean_s * us:.1f} us, "
                                       f"max {t.max_s * us:.1f} us"))
    return rows


def _cmd_status(args: argparse.Namespace) -> int:
    with _errors("status"), _connect(args) as p:
        st = p.status(timing=args.timing)
        rows = _status_rows(st) + (_timing_rows(st.timing) if st.timing is not None else [])
        return emit(args, st.as_dict() | {"url": p.url}, rows)


def _cmd_action(args: argparse.Namespace) -> int:
    action = args.action
    with _errors(action), _connect(args) as p:
        {"stop": p.stop, "estop": p.estop, "clear": p.clear}[action]()
        st = p.status()
        if args.json:
            _print_json(st.as_dict() | {"action": action})
        elif action == "stop":
            print(f"stopped: {st.state} at {format_length(st.position_m)}")
        elif action == "estop":
            print(f"emergency stop latched: {st.state}, output ramps to 0 V; `stickslip clear` releases it")
        else:
            print(f"cleared: {st.state} at {format_length(st.position_m)} (the next move switches to auto)")
    return 0


# ---------------------------------------------------------------------- registration
def register(sub: Any) -> None:
    p = sub.add_parser("move", help="move the axis to TARGET (e.g. 200nm, 1.5mm) and wait until on target")
    p.add_argument("target", metavar="TARGET", help="absolute target (or distance with --rel), e.g. 200nm")
    p.add_argument("--rel", action="store_true", help="TARGET is a distance from the present target")
    p.add_argument("--no-wait", action="store_true", help="start the move and return at once")
    _link_opts(p, json_help="print the final status as one JSON object",
               timeout_help="longest wait for the move (default 2x the nominal time + 2s); then STOP, exit 1",
               control=True)
    p.set_defaults(func=_cmd_move)

    p = sub.add_parser("status", help="one state word, flags and counters of the axis")
    _link_opts(p)
    p.add_argument("--timing", action="store_true",
                   help="also the firmware's live timing: lateness p50/p99/max, missed ticks, overruns and "
                        "execution time per task")
    p.set_defaults(func=_cmd_status)

    for action, text in (("stop", "stop the move and hold position"),
                         ("estop", "emergency stop: ramp to 0 V and latch until `clear`"),
                         ("clear", "clear a latched fault or emergency stop (goes to idle)")):
        p = sub.add_parser(action, help=text)
        _link_opts(p, json_help="print the status afterwards as one JSON object", control=action == "clear")
        p.set_defaults(func=_cmd_action, action=action)
