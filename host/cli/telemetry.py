"""Telemetry commands against a running stack: ``watch`` (live lines), ``record`` (a CSV
with the run's parameters in its header, optionally around a step move) and ``plot`` (an
image of such a CSV; offline). Connection, options and exit codes: :mod:`host.cli.connect`.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import datetime as _dt
import io
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from host.cli.common import EXIT_TERMINATED, CliError, Terminated, sigterm_interrupts
from host.cli.connect import (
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
from host.client import CommandRefused, Positioner, TelemetrySample
from host.files import write_atomically
from host.units import format_length, parse_quantity
from protocol.params import PARAMS, PARAMS_BY_NAME

__all__ = ["register", "unwrap_time_us", "read_record"]

_RECORD_COLUMNS = ("time_s", "position_m", "target_m", "voltage_v", "mode")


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
            if not args.json:  # what the columns are, and the rate really asked for
                print(f"# {p.url}: telemetry at {rate:g} Hz (firmware tick {p.get_param('info.tick_hz'):g} Hz); "
                      f"Ctrl-C stops", flush=True)
                print(f"{'time':>12}  {'position':>14}  {'error':>20}  {'voltage':>10}  mode", flush=True)
            try:
                with contextlib.closing(p.telemetry(rate, seconds)) as samples:
                    for s in samples:
                        if t0 is not None:
                            elapsed_us += (s.time_us - t0) & 0xFFFFFFFF
                        t0 = s.time_us
                        _watch_line(args, elapsed_us * 1e-6, s)
            except KeyboardInterrupt:
                # telemetry.rate_hz was restored on the way out; 130 as for every Ctrl-C
                # (README): a script can tell "stopped by the user" from "--seconds ran out"
                return EXIT_INTERRUPTED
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
            meta.append(("interrupted", f"yes ({interrupted}): the recording is shorter than asked"))
        meta += [(f"param {name}", f"{value!r} {PARAMS_BY_NAME[name].unit}".rstrip())
                 for name, value in params.items()]
        meta.append(("columns", "time_s [s] firmware time since the first sample, position_m [m] measured, "
                                "target_m [m], voltage_v [V] commanded piezo voltage, mode (control mode)"))
        body = io.StringIO()
        body.write(_csv_header(meta))
        w = csv.writer(body, lineterminator="\n")
        w.writerow(_RECORD_COLUMNS)
        for t, s in zip(times_us, samples, strict=True):
            w.writerow((f"{t * 1e-6:.6f}", f"{s.position_m:.12g}", f"{s.target_m:.12g}",
                        f"{s.voltage_v:.6g}", s.mode.name.lower()))
        try:  # all or nothing: a kill while writing keeps any earlier recording whole
            with sigterm_interrupts():
                write_atomically(out, body.getvalue())
        except OSError as exc:
            raise CliError(f"record: cannot write {args.out}: {_one_line(exc)}", EXIT_FAILED) from None
        if args.json:
            _print_json({"path": str(out), "samples": len(samples), "span_s": span, "rate_hz": rate,
                         "measured_rate_hz": measured, "gaps": gaps, "interrupted": bool(interrupted),
                         "interrupted_by": interrupted or None})
        else:
            print(f"wrote {out}: {len(samples)} samples over {span:.3f} s ({measured:.1f} Hz, {gaps} gaps)")
        if move_error is not None:
            raise CliError(f"record: {move_error}", EXIT_FAILED)
    if interrupted == "SIGTERM":
        return EXIT_TERMINATED
    return EXIT_INTERRUPTED if interrupted else 0


def _collect(p: Positioner, rate: float, seconds: float, move_m: float | None,
             rel: bool) -> tuple[list[TelemetrySample], str, str | None]:
    """Samples for ``seconds``; with ``move_m``, a move starts after a tenth of the time
    (pre-trigger, as PI's data recorder does). Ctrl-C or SIGTERM stops the axis and keeps
    what came; the second value says which ("" if neither)."""
    samples: list[TelemetrySample] = []
    move_at = time.monotonic() + min(0.1 * seconds, 0.5)
    moved = False
    move_error: str | None = None
    try:
        with sigterm_interrupts(), contextlib.closing(p.telemetry(rate, seconds)) as stream:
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
    except (KeyboardInterrupt, Terminated) as exc:
        if moved:
            _stop_quietly(p)
        return samples, "SIGTERM" if isinstance(exc, Terminated) else "Ctrl-C", move_error
    return samples, "", move_error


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
        plot_trace(cols["time_s"], cols["position_m"], cols["target_m"], cols["voltage_v"], out, title=title,
                   position_label="position (interferometer, via telemetry)",
                   drive_label="drive as commanded (DC level; sawtooth: its amplitude)")
    except PlotUnavailable as exc:
        raise CliError(str(exc), EXIT_FAILED) from None
    except OSError as exc:
        raise CliError(f"plot: cannot write {out}: {_one_line(exc)}", EXIT_FAILED) from None
    print(f"wrote {out} ({len(cols['time_s'])} samples)")
    return 0


# ---------------------------------------------------------------------- registration
def register(sub: Any) -> None:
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
