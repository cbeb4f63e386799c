"""Host commands against a running stack: ``move``, ``status``, ``stop``, ``estop``,
``clear``, ``watch``, ``record``, ``plot`` and ``param get|set|list``.

Every command that talks to the firmware takes ``--port URL`` (default: ``$STICKSLIP_PORT``,
else the host URL a running ``stickslip up`` advertises) and ``--timeout S`` (the link's
per-command timeout, default 2 s; for ``move`` the longest wait for the move, default
twice the nominal move time plus 2 s). Values take unit suffixes (``200nm``, ``1.5um``,
``2mm``, ``1kHz``, ``20ms``, ``80V``); ``--json`` prints data as one JSON object
(``watch --json``: one object per line).

``move`` shows a live progress line (position, error, mode, state) on stdout -- updated in
place with carriage returns when stdout is a terminal, else a few plain lines; with
``--json`` it goes to stderr, and only if that is a terminal. Ctrl-C during a move sends
STOP to the axis; a move that times out is stopped too (a CLI never leaves an axis
moving behind it).

Exit status (errors are one line on stderr, never a traceback):

* ``0``   success (``move``: the axis reached its target and is on target)
* ``1``   the operation failed: a move ended in a fault, was stopped or timed out; the
  firmware refused a command (the message names its ErrorCode, e.g. ``FAULT_ACTIVE``)
* ``2``   bad input: unreadable value or unit, unknown parameter, a value outside its
  range -- also when the firmware refuses it as such (``OUT_OF_RANGE``, ``SOFT_LIMIT``)
* ``3``   connection failure: no stack to talk to, unreachable port, no answer, link lost
* ``130`` interrupted (Ctrl-C); ``move`` stopped the axis first. ``watch`` ends with 0
  on Ctrl-C, its normal way to end.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import datetime as _dt
import difflib
import json
import math
import sys
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from host.cli.common import CliError, emit
from host.client import (
    CommandRefused,
    ConnectionFailed,
    MoveFailed,
    MoveStatus,
    MoveTimeout,
    Positioner,
    PositionerError,
    Status,
    TelemetrySample,
)
from host.units import UnitError, format_length, parse_quantity
from protocol.enums import ErrorCode, Mode
from protocol.errors import LinkError, ProtocolError
from protocol.params import PARAMS, PARAMS_BY_NAME, Param

__all__ = ["register", "unwrap_time_us", "read_record", "EXIT_FAILED", "EXIT_BAD_INPUT", "EXIT_CONNECTION",
           "EXIT_INTERRUPTED"]

EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_CONNECTION = 3
EXIT_INTERRUPTED = 130

#: link timeout per command (s) unless --timeout says otherwise
_LINK_TIMEOUT_S = 2.0
#: refusals that mean "your value is out of range" (exit 2), not "cannot do it now" (exit 1)
_RANGE_CODES = (ErrorCode.OUT_OF_RANGE, ErrorCode.SOFT_LIMIT)
#: what to tell the user next for a refusal
_HINTS = {
    ErrorCode.FAULT_ACTIVE: "a fault or emergency stop is latched; `stickslip clear` releases it",
    ErrorCode.BAD_MODE: "not allowed in the present mode (see `stickslip status`)",
    ErrorCode.NOT_CONNECTED: "the firmware has no board link",
    ErrorCode.BUSY: "another operation is in progress",
    ErrorCode.READ_ONLY: "the parameter is read-only",
}
_RECORD_COLUMNS = ("time_s", "position_m", "target_m", "voltage_v", "mode")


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


def _fmt_param(p: Param, value: float) -> str:
    if p.kind == "enum" and p.choices and 0 <= int(value) < len(p.choices) and value == int(value):
        return f"{p.choices[int(value)]} ({int(value)})"
    if p.kind in ("bool", "int"):
        return str(int(value))
    if p.unit == "m":  # float32 on the wire: 6 significant digits, in a readable unit
        a = abs(value)
        scale, unit = (1e3, "mm") if a >= 1e-3 else (1e6, "um") if a >= 1e-6 else (1e9, "nm")
        return f"{value * scale:.6g} {unit}"
    return f"{value:.6g} {p.unit}".rstrip()


def _fmt_range(p: Param) -> str:
    if p.kind == "enum" and p.choices:
        return "|".join(p.choices)
    unit = f" {p.unit}" if p.unit else ""
    return f"[{p.minimum:g}, {p.maximum:g}]{unit}"


# ---------------------------------------------------------------------- errors and connection
def _refusal(what: str, exc: CommandRefused, detail: str = "") -> CliError:
    hint = _HINTS.get(exc.code, "")
    tail = "; ".join(x for x in (detail, hint) if x)
    code = EXIT_BAD_INPUT if exc.code in _RANGE_CODES else EXIT_FAILED
    return CliError(f"{what} refused by the firmware: {exc.code.name}" + (f" ({tail})" if tail else ""), code)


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
        return Positioner(url, timeout=t)
    except ConnectionFailed as exc:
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


def _stop_quietly(p: Positioner) -> Status | None:
    with contextlib.suppress(PositionerError, OSError, LinkError, ProtocolError):
        p.stop()
        return p.status()
    return None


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
        final = ms.wait(wait_s, on_progress=progress.update)
    except KeyboardInterrupt:
        progress.finish()
        stopped = _stop_quietly(p)
        where = f" at {format_length(stopped.position_m)}" if stopped is not None else ""
        if args.json and stopped is not None:
            _print_json(_move_result(stopped, target, time.monotonic() - t0, before, "interrupted"))
        print(f"stickslip: interrupted: sent STOP, the axis holds{where}", file=sys.stderr)
        return EXIT_INTERRUPTED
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
        ("flags", ", ".join(st.flag_names) or "-"),
        ("last error", st.last_error.name),
        ("voltage", f"{st.voltage_v:.3f} V"),
        ("frequency", f"{st.frequency_hz:g} Hz"),
        ("slip events", str(st.slip_events)),
        ("faults", str(st.faults)),
        ("tick overruns", str(st.tick_overruns)),
        ("moves done", str(st.moves_done)),
    ]


def _cmd_status(args: argparse.Namespace) -> int:
    with _errors("status"), _connect(args) as p:
        st = p.status()
        return emit(args, st.as_dict() | {"url": p.url}, _status_rows(st))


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


# ---------------------------------------------------------------------- telemetry: watch, record
def unwrap_time_us(raw: Iterable[int]) -> list[int]:
    """Firmware times (u32 us, wrapping every 71.6 min) as a monotonic count of us since
    the first one."""
    out: list[int] = []
    total = 0
    prev: int | None = None
    for t in raw:
        if prev is not None:
            total += (t - prev) & 0xFFFFFFFF
        prev = t
        out.append(total)
    return out


def _rate_arg(text: str, tick_hz: float) -> float:
    rate = parse_quantity(text, "frequency", name="--rate")
    if not 0.0 < rate <= tick_hz:
        raise CliError(f"--rate: {text!r} outside (0, {tick_hz:g} Hz] (the firmware tick rate)", EXIT_BAD_INPUT)
    return rate


def _cmd_watch(args: argparse.Namespace) -> int:
    with _errors("watch"):
        parse_quantity(args.rate, "frequency", name="--rate")  # refuse a bad unit before connecting
        seconds = _time_arg(args.seconds, "--seconds", default=None, high=86_400.0)
        with _connect(args) as p:
            rate = _rate_arg(args.rate, p.get_param("info.tick_hz"))
            t0: int | None = None
            elapsed_us = 0
            try:
                with contextlib.closing(p.telemetry(rate, seconds)) as samples:
                    for s in samples:
                        if t0 is not None:
                            elapsed_us += (s.time_us - t0) & 0xFFFFFFFF
                        t0 = s.time_us
                        _watch_line(args, elapsed_us * 1e-6, s)
            except KeyboardInterrupt:
                pass  # Ctrl-C is how watch ends; telemetry.rate_hz was restored on the way out
    return 0


def _watch_line(args: argparse.Namespace, t_s: float, s: TelemetrySample) -> None:
    if args.json:
        _print_json({"time_s": round(t_s, 6), "position_m": s.position_m, "target_m": s.target_m,
                     "voltage_v": s.voltage_v, "mode": s.mode.name.lower()})
        return
    print(f"{t_s:10.4f} s  {format_length(s.position_m):>14}  error {format_length(s.position_m - s.target_m, signed=True):>14}  "
          f"{s.voltage_v:8.3f} V  {s.mode.name.lower()}", flush=True)


def _csv_header(meta: list[tuple[str, str]]) -> str:
    return "".join(f"# {k}: {v}\n" for k, v in meta)


def _cmd_record(args: argparse.Namespace) -> int:
    with _errors("record"):
        out = Path(args.out)
        if not out.parent.is_dir():
            raise CliError(f"{args.out}: directory {str(out.parent)!r} does not exist", EXIT_BAD_INPUT)
        seconds = _time_arg(args.seconds, "--seconds", default=None, high=3600.0)
        assert seconds is not None  # required option
        parse_quantity(args.rate, "frequency", name="--rate")
        move_m = parse_quantity(args.move, "length", name="--move") if args.move is not None else None
        with _connect(args) as p:
            tick_hz = p.get_param("info.tick_hz")
            rate = _rate_arg(args.rate, tick_hz)
            params = {p_.name: p.get_param(p_.name) for p_ in sorted(PARAMS.values(), key=lambda q: q.id)}
            start = _dt.datetime.now(_dt.UTC)
            url = p.url
            samples, interrupted, move_error = _collect(p, rate, seconds, move_m, args.rel)
        if not samples:
            raise CliError("record: no telemetry arrived (is the firmware running?)", EXIT_FAILED)
        times_us = unwrap_time_us(s.time_us for s in samples)
        span = times_us[-1] * 1e-6
        gaps = sum(1 for a, b in zip(times_us, times_us[1:], strict=False) if (b - a) * 1e-6 > 1.5 / rate)
        measured = (len(samples) - 1) / span if span > 0 else 0.0
        meta: list[tuple[str, str]] = [
            ("stickslip record", "firmware telemetry; lines starting with # are metadata"),
            ("url", url),
            ("start_utc", start.isoformat(timespec="milliseconds").replace("+00:00", "Z")),
            ("seconds", f"{seconds:g}"),
            ("rate_hz", f"{rate:g}"),
            ("samples", str(len(samples))),
            ("measured_rate_hz", f"{measured:.2f}"),
            ("gaps", f"{gaps} (intervals longer than 1.5 / rate)"),
            ("firmware_t0_us", f"{samples[0].time_us} (u32 firmware clock of the first sample; time_s is "
                               "unwrapped from it)"),
            ("move", "none" if move_m is None else f"{'by' if args.rel else 'to'} {move_m!r} m"),
        ]
        if interrupted:
            meta.append(("interrupted", "yes (Ctrl-C): the recording is shorter than asked"))
        meta += [(f"param {name}", f"{value!r} {PARAMS_BY_NAME[name].unit}".rstrip())
                 for name, value in params.items()]
        meta.append(("columns", "time_s [s] firmware time since the first sample, position_m [m] measured, "
                                "target_m [m], voltage_v [V] commanded piezo voltage, mode (control mode)"))
        try:
            with out.open("w", newline="") as fh:
                fh.write(_csv_header(meta))
                w = csv.writer(fh, lineterminator="\n")
                w.writerow(_RECORD_COLUMNS)
                for t, s in zip(times_us, samples, strict=True):
                    w.writerow((f"{t * 1e-6:.6f}", f"{s.position_m:.12g}", f"{s.target_m:.12g}",
                                f"{s.voltage_v:.6g}", s.mode.name.lower()))
        except OSError as exc:
            raise CliError(f"record: cannot write {args.out}: {_one_line(exc)}", EXIT_FAILED) from None
        if args.json:
            _print_json({"path": str(out), "samples": len(samples), "span_s": span, "rate_hz": rate,
                         "measured_rate_hz": measured, "gaps": gaps, "interrupted": interrupted})
        else:
            print(f"wrote {out}: {len(samples)} samples over {span:.3f} s ({measured:.1f} Hz, {gaps} gaps)")
        if move_error is not None:
            raise CliError(f"record: {move_error}", EXIT_FAILED)
    return EXIT_INTERRUPTED if interrupted else 0


def _collect(p: Positioner, rate: float, seconds: float, move_m: float | None,
             rel: bool) -> tuple[list[TelemetrySample], bool, str | None]:
    """Samples for ``seconds``; with ``move_m``, a move starts after a tenth of the time
    (pre-trigger, as PI's data recorder does). Ctrl-C stops the axis and keeps what came."""
    samples: list[TelemetrySample] = []
    move_at = time.monotonic() + min(0.1 * seconds, 0.5)
    moved = False
    move_error: str | None = None
    try:
        with contextlib.closing(p.telemetry(rate, seconds)) as stream:
            for s in stream:
                samples.append(s)
                if move_m is not None and not moved and time.monotonic() >= move_at:
                    moved = True
                    try:
                        if rel:
                            p.move_by(move_m)
                        else:
                            p.move_to(move_m)
                    except CommandRefused as exc:
                        move_error = f"--move refused by the firmware: {exc.code.name}"
    except KeyboardInterrupt:
        if moved:
            _stop_quietly(p)
        return samples, True, move_error
    return samples, False, move_error


# ---------------------------------------------------------------------- plot
def read_record(path: str | Path) -> tuple[dict[str, str], dict[str, list[float]]]:
    """A CSV written by ``record``: its ``# key: value`` metadata and numeric columns.
    Raises ``ValueError`` with a one-line message if it is not such a file."""
    meta: dict[str, str] = {}
    lines: list[str] = []
    with Path(path).open(newline="") as fh:
        for line in fh:
            if line.startswith("#"):
                key, _, value = line[1:].partition(":")
                meta[key.strip()] = value.strip()
            elif line.strip():
                lines.append(line)
    rows = list(csv.reader(lines))
    if not rows:
        raise ValueError(f"{path}: no data rows")
    header = rows[0]
    need = ("time_s", "position_m", "target_m", "voltage_v")
    missing = [c for c in need if c not in header]
    if missing:
        raise ValueError(f"{path}: not a stickslip record (missing column {', '.join(missing)})")
    idx = {c: header.index(c) for c in need}
    cols: dict[str, list[float]] = {c: [] for c in need}
    for n, row in enumerate(rows[1:], start=2):
        try:
            for c, i in idx.items():
                cols[c].append(float(row[i]))
        except (ValueError, IndexError):
            raise ValueError(f"{path}: data row {n} is not numeric: {','.join(row)[:60]!r}") from None
    return meta, cols


def _cmd_plot(args: argparse.Namespace) -> int:
    from host.analysis.plots import PlotUnavailable, plot_trace

    src = Path(args.csv)
    out = args.output or str(src.with_suffix(".png"))
    try:
        meta, cols = read_record(src)
    except OSError as exc:
        raise CliError(f"plot: cannot read {args.csv}: {_one_line(exc)}", EXIT_BAD_INPUT) from None
    except ValueError as exc:
        raise CliError(f"plot: {_one_line(exc)}", EXIT_BAD_INPUT) from None
    title = args.title or f"{src.name}: {meta.get('rate_hz', '?')} Hz from {meta.get('url', '?')}"
    try:
        plot_trace(cols["time_s"], cols["position_m"], cols["target_m"], cols["voltage_v"], out, title=title)
    except PlotUnavailable as exc:
        raise CliError(str(exc), EXIT_FAILED) from None
    except OSError as exc:
        raise CliError(f"plot: cannot write {out}: {_one_line(exc)}", EXIT_FAILED) from None
    print(f"wrote {out} ({len(cols['time_s'])} samples)")
    return 0


# ---------------------------------------------------------------------- param
def _param(name: str) -> Param:
    p = PARAMS_BY_NAME.get(name)
    if p is None:
        close = difflib.get_close_matches(name, list(PARAMS_BY_NAME), n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else "; `stickslip param list` shows them all"
        raise CliError(f"unknown parameter {name!r}{hint}", EXIT_BAD_INPUT)
    return p


def _param_data(p: Param, value: float) -> dict[str, Any]:
    data: dict[str, Any] = {"name": p.name, "value": value, "unit": p.unit, "kind": p.kind, "min": p.minimum,
                            "max": p.maximum, "writable": p.writable, "doc": p.doc}
    if p.choices:
        data["choices"] = list(p.choices)
    return data


def _cmd_param_get(args: argparse.Namespace) -> int:
    p = _param(args.name)
    with _errors(f"param get {p.name}"), _connect(args) as pos:
        value = pos.get_param(p.name)
    return emit(args, _param_data(p, value), [(p.name, _fmt_param(p, value))])


def _cmd_param_set(args: argparse.Namespace) -> int:
    p = _param(args.name)
    if not p.writable:
        raise CliError(f"{p.name} is read-only", EXIT_BAD_INPUT)
    what = f"param set {p.name}"
    # check the value offline first, so a bad one fails before any connection
    if p.kind != "enum" or args.value not in p.choices:
        from host.config import UNIT_DIMENSIONS
        from protocol.params import validate_value

        try:
            number = (parse_quantity(args.value, UNIT_DIMENSIONS[p.unit], name=p.name)
                      if p.unit in UNIT_DIMENSIONS else float(args.value))
        except UnitError as exc:
            raise CliError(_one_line(exc), EXIT_BAD_INPUT) from None
        except ValueError:
            choices = f" or one of {', '.join(p.choices)}" if p.choices else ""
            raise CliError(f"{p.name}: cannot read {args.value!r} as a number{choices}", EXIT_BAD_INPUT) from None
        try:
            validate_value(p, number)
        except ValueError as exc:
            raise CliError(_one_line(exc), EXIT_BAD_INPUT) from None
    with _errors(what), _connect(args) as pos:
        try:
            value = pos.set_param(p.name, args.value)
        except CommandRefused as exc:
            raise _refusal(what, exc, f"range {_fmt_range(p)}") from None
    return emit(args, _param_data(p, value), [(p.name, _fmt_param(p, value))])


def _cmd_param_list(args: argparse.Namespace) -> int:
    with _errors("param list"), _connect(args) as pos:
        values = {p.name: pos.get_param(p.name) for p in PARAMS.values()}
    items = sorted(PARAMS.values(), key=lambda q: q.name)
    if args.json:
        _print_json({"params": [_param_data(p, values[p.name]) for p in items]})
        return 0
    rows = [(p.name, _fmt_param(p, values[p.name]), _fmt_range(p) + ("" if p.writable else "  read-only"))
            for p in items]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    for name, value, rng in rows:
        print(f"{name:<{w0}}  {value:<{w1}}  {rng}")
    return 0


# ---------------------------------------------------------------------- registration
def _link_opts(p: argparse.ArgumentParser, *, json_help: str | None = "print one JSON object",
               timeout_help: str = "link timeout per command (default 2s)") -> None:
    p.add_argument("--port", default=None, metavar="URL",
                   help="firmware host URL (default: $STICKSLIP_PORT or the one `stickslip up` advertises)")
    p.add_argument("--timeout", default=None, metavar="S", help=timeout_help)
    if json_help:
        p.add_argument("--json", action="store_true", help=json_help)


def register(sub: Any) -> None:
    p = sub.add_parser("move", help="move the axis to TARGET (e.g. 200nm, 1.5mm) and wait until on target")
    p.add_argument("target", metavar="TARGET", help="absolute target (or distance with --rel), e.g. 200nm")
    p.add_argument("--rel", action="store_true", help="TARGET is a distance from the present target")
    p.add_argument("--no-wait", action="store_true", help="start the move and return at once")
    _link_opts(p, json_help="print the final status as one JSON object",
               timeout_help="longest wait for the move (default 2x the nominal time + 2s); then STOP, exit 1")
    p.set_defaults(func=_cmd_move)

    p = sub.add_parser("status", help="one state word, flags and counters of the axis")
    _link_opts(p)
    p.set_defaults(func=_cmd_status)

    for action, text in (("stop", "stop the move and hold position"),
                         ("estop", "emergency stop: ramp to 0 V and latch until `clear`"),
                         ("clear", "clear a latched fault or emergency stop (goes to idle)")):
        p = sub.add_parser(action, help=text)
        _link_opts(p, json_help="print the status afterwards as one JSON object")
        p.set_defaults(func=_cmd_action, action=action)

    p = sub.add_parser("watch", help="live telemetry lines until Ctrl-C (or --seconds)")
    p.add_argument("--rate", default="10Hz", help="samples per second (default 10Hz; at most the tick rate)")
    p.add_argument("--seconds", default=None, help="stop after this long (default: until Ctrl-C)")
    _link_opts(p, json_help="one JSON object per sample")
    p.set_defaults(func=_cmd_watch)

    p = sub.add_parser("record", help="record telemetry to a CSV (header: units and the run's parameters)")
    p.add_argument("out", metavar="OUT.csv", help="CSV file to write")
    p.add_argument("--seconds", required=True, help="how long to record, e.g. 2s or 500ms")
    p.add_argument("--rate", default="1kHz", help="samples per second (default 1kHz; at most the tick rate)")
    p.add_argument("--move", default=None, metavar="TARGET",
                   help="start a move to TARGET after a short pre-trigger (a step response)")
    p.add_argument("--rel", action="store_true", help="--move is a distance from the present target")
    _link_opts(p, json_help="print a summary as one JSON object")
    p.set_defaults(func=_cmd_record)

    p = sub.add_parser("plot", help="plot a recorded CSV (position, target, voltage against time)")
    p.add_argument("csv", metavar="IN.csv", help="a CSV written by `stickslip record`")
    p.add_argument("-o", "--output", default=None, metavar="OUT.png", help="image file (default: IN.png)")
    p.add_argument("--title", default=None, help="figure title")
    p.set_defaults(func=_cmd_plot)

    p = sub.add_parser("param", help="read and write firmware parameters (gains, limits, on-target, watchdogs)")
    psub = p.add_subparsers(dest="param_command", required=True)
    q = psub.add_parser("get", help="read one parameter")
    q.add_argument("name", metavar="NAME", help="parameter name, e.g. fine.kp (see `param list`)")
    _link_opts(q)
    q.set_defaults(func=_cmd_param_get)
    q = psub.add_parser("set", help="write one parameter (unit suffixes accepted) and print the value read back")
    q.add_argument("name", metavar="NAME", help="parameter name, e.g. ontarget.window")
    q.add_argument("value", metavar="VALUE", help="new value, e.g. 5nm, 20ms, 1e8, or an enum name")
    _link_opts(q)
    q.set_defaults(func=_cmd_param_set)
    q = psub.add_parser("list", help="all parameters with values, units and ranges")
    _link_opts(q, json_help="print {'params': [...]} as one JSON object")
    q.set_defaults(func=_cmd_param_list)
