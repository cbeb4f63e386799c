"""``stickslip bench [--quick] [--only PART ...] [--repeats N] [--json]``: see :mod:`host.analysis.bench`."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from host.cli.common import CliError, emit
from host.units import parse_quantity

__all__ = ["register"]

_PARTS = ("codec", "plant", "lockstep", "wallclock")


def _repeats_type(text: str) -> int:
    """argparse type for ``--repeats``: an integer >= 1."""
    try:
        value = int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {value}")
    return value


def _m(s: dict[str, Any], fmt: str, scale: float = 1.0) -> str:
    """``median [min-max]`` of a summary."""
    return f"{s['median'] * scale:{fmt}} [{s['min'] * scale:{fmt}}-{s['max'] * scale:{fmt}}]"


def _load(avg: list[float]) -> str:
    return f"{avg[0]:g}" if avg else "?"


def _steal(shares: dict[str, float]) -> str:
    """``, CPU steal 12 %`` (the hypervisor's share over the run), or nothing where unknown."""
    return f", CPU steal {shares['steal'] * 100:.0f} %" if "steal" in shares else ""


def _rows(data: dict[str, Any]) -> list[tuple[str, str]]:
    rows: list[tuple[str, str]] = [
        ("run", f"{data['date_utc']}, python {data['python']}, {data['cpu_count']} CPUs, load "
                f"{_load(data['loadavg_start'])} -> {_load(data['loadavg_end'])} (1-min)"
                f"{_steal(data.get('cpu_shares', {}))}"
                f"{', QUICK' if data['quick'] else ''}; medians [min-max] of interleaved repeats")]
    if "codec" in data:
        c, p = data["codec"], data["codec"]["paths"]
        rows.append(("codec", f"{p['codec']['fps']['median']:,.0f} frames/s, floor {p['floor']['fps']['median']:,.0f}, "
                              f"deframer {p['deframer']['fps']['median']:,.0f}; codec/floor "
                              f"{_m(c['codec_over_floor'], '.3f')} (floor/codec {c['floor_over_codec']['median']:.2f}; "
                              f"target >= {c['acceptance']['codec_over_floor_min']:g}); n={c['repeats']}, load "
                              f"{_load(c['loadavg_start'])}->{_load(c['loadavg_end'])}"))
    if "plant" in data:
        pl, p = data["plant"], data["plant"]["paths"]
        ivp = p["ivp"]
        rows.append(("plant", f"modal {p['modal']['pieces_per_s']['median']:,.0f} pieces/s (err "
                              f"{p['modal']['max_error_m']:.1e} m); expm {p['expm']['pieces_per_s']['median']:,.0f} "
                              f"with {pl['blas_threads']} BLAS thread, x{_m(pl['modal_over_expm'], '.1f')}; "
                              f"solve_ivp {ivp['method']} rtol {ivp['rtol']:.0e} {ivp['pieces_per_s']['median']:,.1f} "
                              f"(err {ivp['max_error_m']:.1e} m, "
                              f"{'equal accuracy' if ivp['equal_accuracy'] else 'NOT equally accurate'}), "
                              f"x{_m(pl['modal_over_ivp'], ',.0f')}; n={pl['repeats']}, load "
                              f"{_load(pl['loadavg_start'])}->{_load(pl['loadavg_end'])}"))
    if "lockstep" in data:
        ls, p = data["lockstep"], data["lockstep"]["paths"]

        def one(name: str) -> str:
            q = p[name]
            return (f"{name} RTF {q['rtf']['median']:.3f} (CPU RTF {q['cpu_rtf']['median']:.3f}), "
                    f"{q['wall_us_per_tick']['median']:.1f} us/tick wall, {q['cpu_us_per_tick']['median']:.1f} CPU")
        nat = ls["native"]
        rows.append(("lock-step", f"{one('protocol')}; {one('direct')}; direct/protocol "
                                  f"x{_m(ls['direct_over_protocol'], '.2f')}; {ls['ticks']} ticks, n={ls['repeats']}, "
                                  f"load {_load(ls['loadavg_start'])}->{_load(ls['loadavg_end'])}; compiled build "
                                  f"{'active' if nat['active'] else 'not active (' + nat['reason'] + ')'}"))
        if "protocol_pure_python" in p:
            rows.append(("pure Python", f"{one('protocol_pure_python')} (a child process, no build); compiled/pure "
                                        f"CPU x{_m(ls['native_over_pure_python_cpu'], '.2f')}; reports "
                                        f"{'identical' if ls['pure_python_identical'] else 'DIFFERENT'}"))
    if "wallclock" in data:
        w, p = data["wallclock"], data["wallclock"]["paths"]
        for r in w["rates"]:
            f = p[f"firmware@{r:g}"]
            rows.append((f"firmware {r / 1e3:g} kHz",
                         f"missed {100 * f['missed_fraction']['median']:.2f} % ({_m(f['missed_fraction'], '.3f')}), "
                         f"lateness p99 {_m(f['p99_us'], '.0f')} us, control {f['control_mean_us']['median']:.0f} us "
                         f"mean, stale {100 * f['stale_fraction']['median']:.0f} %, 100 nm settle "
                         f"{f['settle_ms_median']['median']:.2f} ms median (worst run {f['settle_ms_max']['max']:.2f}; "
                         f"{w['by_rate'][f'{r:g}']['settle_from_sample_ms_median']:.2f} from the newest truth sample "
                         f"before the command)"))
        for r in w["rates"]:
            e, n, b = p[f"empty@{r:g}"], p[f"naive@{r:g}"], w["by_rate"][f"{r:g}"]
            met = ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in b["meets"].items())
            rows.append((f"baselines {r / 1e3:g} kHz",
                         f"empty task missed {100 * e['missed_fraction']['median']:.2f} %, p99 "
                         f"{e['p99_us']['median']:.0f} us; naive sleep loop p99 {n['p99_us']['median']:.0f} us; "
                         f"missed / empty x{_m(b['missed_fraction_over_empty'], '.2f')} (target <= 2), p99 / naive "
                         f"x{_m(b['p99_over_naive'], '.2f')} (target <= 0.25); {met}"))
        rows.append(("ratios", f"at {w['ratios_at_hz'] / 1e3:g} kHz (the default {w['default_hz'] / 1e3:g} kHz): "
                               f"missed / empty x{_m(w['missed_fraction_over_empty'], '.2f')} (target <= 2); "
                               f"p99 / naive x{_m(w['p99_over_naive'], '.2f')} (target <= 0.25); proposed default "
                               f"{w['proposed_default_hz']} Hz; n={w['repeats']}, load "
                               f"{_load(w['loadavg_start'])}->{_load(w['loadavg_end'])}, sched {','.join(w['sched'])}"
                               + (f"; isolated: firmware on CPU {w['isolated']['firmware_cpu']} alone"
                                  if w.get("isolated") else "")))
    notes = sorted({data[part]["note"] for part in data["parts"] if not data[part]["enough_repeats"]})
    rows.extend(("note", n) for n in notes)
    return rows


def _cmd_bench(args: argparse.Namespace) -> int:
    import importlib.util

    missing = [m for m in ("threadpoolctl", "mpmath") if importlib.util.find_spec(m) is None]
    if missing:
        raise CliError(f"stickslip bench needs {' and '.join(missing)}: pip install 'stickslip[bench]'", 1)
    from host.analysis.bench import run_bench

    command = "stickslip " + " ".join(sys.argv[1:])
    rates = None
    if args.rates:
        try:
            rates = [parse_quantity(r, "frequency", name="--rates") for r in args.rates.split(",")]
        except ValueError as exc:
            raise CliError(str(exc)) from None
        if not all(100.0 <= r <= 20_000.0 for r in rates):
            raise CliError(f"--rates: {args.rates!r}: each rate in [100 Hz, 20 kHz]")
    extra = ("--fifo", str(args.fifo)) if args.fifo is not None else ()
    try:
        data = run_bench(quick=args.quick, parts=tuple(args.only or _PARTS), repeats=args.repeats, command=command,
                         rates=rates, extra_firmware=extra, isolate=args.isolate)
    except ValueError as exc:
        raise CliError(f"--isolate: {exc}") from None
    return emit(args, data, _rows(data))


def register(sub: Any) -> None:
    p = sub.add_parser("bench", help="measure codec, plant, lock-step and wall-clock speed against baselines")
    p.add_argument("--quick", action="store_true", help="shorter runs and fewer repeats (less precise)")
    p.add_argument("--only", action="append", choices=_PARTS, help="run only this part (repeatable)")
    p.add_argument("--repeats", type=_repeats_type, default=None, metavar="N",
                   help="interleaved repeats of every part (default 5, wall clock 3; --quick 3, wall clock 1)")
    p.add_argument("--rates", default=None, metavar="R[,R...]",
                   help="wall clock: firmware tick rates to measure (default 2kHz,5kHz,10kHz)")
    p.add_argument("--fifo", type=int, default=None, metavar="PRIO",
                   help="wall clock: run the firmware SCHED_FIFO at this priority (reported if refused)")
    p.add_argument("--isolate", action="store_true",
                   help="wall clock: each firmware on a CPU of its own with a 150 us spin (up --isolate), the "
                        "board and the client on the others; its baselines on that CPU alone (needs 2 CPUs)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_bench)
