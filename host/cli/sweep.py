"""``stickslip sweep``: seeded lock-step studies on all local cores or a Dask cluster.

    stickslip sweep STUDY.toml [--out PATH] [--workers N] [--scheduler tcp://HOST:PORT | --dask] [--resume]
    stickslip sweep --rerun RUN_ID --study STUDY.toml [--out RESULTS] [--plot PNG] [--json]
    stickslip sweep report RESULTS [--study STUDY.toml] [--plot PREFIX] [--map X Y] [--worst N]
                                   [--traces N] [--metric COLUMN] [--json]

The study file's format is in :mod:`host.analysis.sweep.study`. A bad file or option is
one line on stderr and exit 2; Ctrl-C (or SIGTERM) stops a study cleanly, keeps the
finished rows and exits 130 (``--resume`` finishes it).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from host.cli.common import CliError, emit

__all__ = ["register"]


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM ends a study the way Ctrl-C does (rows kept), main thread only."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _load(path: str, seeds: int | None = None) -> Any:
    """The study at ``path``; ``seeds`` replaces its seeds per point (a small version of a
    study: its run ids are a subset of the full study's, so ``--resume`` grows it)."""
    import dataclasses

    from host.analysis.sweep.study import StudyError, load_study

    try:
        study = load_study(path)
    except StudyError as exc:
        raise CliError(str(exc)) from None
    return study if seeds is None else dataclasses.replace(study, seeds=seeds)


def _cmd_run(args: argparse.Namespace) -> int:
    from host.analysis.sweep.execute import close_dask, dask_client, default_workers, local_pool, run_study
    from host.analysis.sweep.results import ResultsError, default_out

    study = _load(args.study, args.seeds)
    out = Path(args.out) if args.out else default_out(args.study)
    workers = args.workers or default_workers()
    client = None
    executor = None
    try:
        if args.dask or args.scheduler:
            try:
                client = dask_client(args.scheduler, workers)
            except ImportError:
                raise CliError("--dask/--scheduler need dask.distributed: pip install 'stickslip[sweep]'") from None
            except (OSError, TimeoutError) as exc:
                raise CliError(f"--scheduler {args.scheduler}: cannot connect ({exc})") from None
            workers = max(1, len(client.scheduler_info().get("workers", {})))
            executor = client.get_executor()
        elif workers > 1:
            executor = local_pool(workers)
        with _sigterm_as_interrupt():
            summary = run_study(study, out, executor=executor, workers=workers, resume=args.resume,
                                progress=False if args.json else None, batch=args.batch)
    except ResultsError as exc:
        raise CliError(str(exc)) from None
    finally:
        if client is not None:
            close_dask(client)
        elif executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)
    where = "dask" if client is not None else f"pool of {workers}" if workers > 1 else "serial"
    data = summary.as_dict() | {"study": study.name, "executor": where, "workers": workers}
    emit(args, data, [
        ("study", f"{study.name}: {summary.total} runs ({len(study) // study.seeds} points x {study.seeds} seeds)"),
        ("ran", f"{summary.ran} in {summary.wall_s:.2f} s ({summary.runs_per_s:.1f} runs/s, {where}); "
                f"{summary.skipped} already done"),
        ("success", f"{summary.successes}/{summary.skipped + summary.ran} finished runs"),
        ("results", f"{out}" + ("  (interrupted: --resume to finish)" if summary.interrupted else "")),
        ("report", f"stickslip sweep report {out} --study {args.study}"),
    ])
    return 130 if summary.interrupted else 0


def _differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    from host.analysis.sweep.run import TIMING

    def same(x: Any, y: Any) -> bool:
        return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))

    return [k for k in a if k not in TIMING and not same(a.get(k), b.get(k))]


def _plot_trace(spec: Any, path: str) -> None:
    from host.analysis.plots import plot_trace
    from host.analysis.sweep.run import trace_of

    trace = trace_of(spec)
    plot_trace(trace.t_s, trace.position_m, trace.target_m, trace.voltage_v, path,
               title=f"sweep run {spec.run_id} (seed {spec.seed}): " +
                     ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in spec.point))


def _cmd_rerun(args: argparse.Namespace) -> int:
    from host.analysis.sweep.run import run_one
    from host.analysis.sweep.study import StudyError

    if not args.study_file:
        raise CliError("--rerun needs --study STUDY.toml (the study the run id belongs to)")
    study = _load(args.study_file, args.seeds)
    try:
        spec = study.find(args.rerun)
    except StudyError as exc:
        raise CliError(str(exc)) from None
    row = run_one(spec)
    verdict = ""
    if args.out:
        from host.analysis.sweep.results import ResultsError, read_rows

        try:
            rows, _ = read_rows(args.out)
        except ResultsError as exc:
            raise CliError(str(exc)) from None
        stored = next((r for r in rows if r["run_id"] == args.rerun), None)
        if stored is None:
            raise CliError(f"--out {args.out}: has no row {args.rerun}")
        diff = _differences(row, stored)
        verdict = "identical to the stored row" if not diff else "DIFFERS in " + ", ".join(diff)
    if args.plot:
        _plot_trace(spec, args.plot)
    data = dict(row) | ({"check": verdict} if verdict else {})
    table = [(k, "-" if v is None else f"{v:.6g}" if isinstance(v, float) else str(v)) for k, v in row.items()]
    if verdict:
        table.append(("check", verdict))
    emit(args, data, table)
    return 1 if verdict.startswith("DIFFERS") else 0


def _cmd_report(args: argparse.Namespace) -> int:
    from host.analysis.sweep.report import format_summary, plot_settle, plot_success_map, summarize
    from host.analysis.sweep.results import ResultsError, read_rows

    if not args.results:
        raise CliError("sweep report needs RESULTS (a .parquet or .csv file of stickslip sweep)")
    try:
        rows, _ = read_rows(args.results)
    except ResultsError as exc:
        raise CliError(str(exc)) from None
    if not rows:
        raise CliError(f"{args.results}: no rows")
    if args.worst < 0:
        raise CliError(f"--worst: {args.worst} must be >= 0")
    if args.traces < 0:
        raise CliError(f"--traces: {args.traces} must be >= 0")
    if args.metric not in rows[0] or not args.metric.endswith("_ms"):
        raise CliError(f"--metric: {args.metric!r} is not a settle-time column (ms) of {args.results}")
    s = summarize(rows, worst=args.worst, settle=args.metric)
    axes = s["axes"]
    chosen = list(args.map) if args.map else [a for p in [axes] for a in p
                                               if len({q[a] for q in s["points"]}) > 1][:2]
    for a in chosen:
        if a not in axes:
            raise CliError(f"--map: {a!r} is not an axis of {args.results} (axes: {', '.join(axes) or 'none'})")
    plots = []
    if args.plot:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise CliError("--plot needs matplotlib: pip install 'stickslip[plot]'") from None
        if len(chosen) == 2:
            plot_success_map(s, chosen[0], chosen[1], f"{args.plot}-success.png")
            plots.append(f"{args.plot}-success.png")
        plot_settle(rows, chosen[0] if chosen else None, f"{args.plot}-settle.png", args.metric)
        plots.append(f"{args.plot}-settle.png")
        if args.study_file:  # the worst cases' traces, re-run from the study
            from host.analysis.sweep.study import StudyError

            study = _load(args.study_file)
            for w in s["worst"][:args.traces]:
                try:
                    spec = study.find(w["run_id"])
                except StudyError as exc:
                    raise CliError(f"--study: {exc}") from None
                _plot_trace(spec, f"{args.plot}-worst-{w['run_id']}.png")
                plots.append(f"{args.plot}-worst-{w['run_id']}.png")
    if args.json:
        json.dump(s | {"plots": plots}, sys.stdout, sort_keys=True, default=str)
        sys.stdout.write("\n")
        return 0
    for line in format_summary(s, args.study_file or "STUDY.toml"):
        print(line)
    for p in plots:
        print(f"plot: {p}")
    return 0


def _cmd(args: argparse.Namespace) -> int:
    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers: {args.workers} must be >= 1")
    if args.seeds is not None and not 1 <= args.seeds <= 1_000_000:
        raise CliError(f"--seeds: {args.seeds} outside [1, 1000000]")
    if args.batch is not None and args.batch < 1:
        raise CliError(f"--batch: {args.batch} must be >= 1")
    if args.dask and args.scheduler:
        raise CliError("--dask and --scheduler: give one (--dask starts a local cluster)")
    if args.scheduler and not args.scheduler.startswith(("tcp://", "tls://", "inproc://", "ws://", "wss://")):
        raise CliError(f"--scheduler: {args.scheduler!r} is not a scheduler address (tcp://HOST:PORT)")
    if args.study == "report":
        return _cmd_report(args)
    if args.rerun:
        if args.study:
            raise CliError("--rerun takes the study as --study STUDY.toml, not as a positional")
        return _cmd_rerun(args)
    if not args.study:
        raise CliError("sweep needs STUDY.toml (or `report RESULTS`, or --rerun RUN_ID --study STUDY.toml)")
    if args.results:
        raise CliError(f"unexpected argument {args.results!r}")
    return _cmd_run(args)


def register(sub: Any) -> None:
    """Add the ``sweep`` command."""
    p = sub.add_parser("sweep", help="seeded lock-step studies (robustness, tuning) on all cores or Dask",
                       description=__doc__.split("\n\n")[1] if __doc__ else None,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", nargs="?", metavar="STUDY.toml|report", help="the study file, or `report`")
    p.add_argument("results", nargs="?", metavar="RESULTS", help="with report: the results file")
    p.add_argument("--out", metavar="PATH", help="results file, .parquet or .csv (default: STUDY's stem, "
                   ".parquet with pyarrow, else .csv); with --rerun: compare the re-run with its row there")
    p.add_argument("--workers", type=int, metavar="N", help="processes (default: all local cores; 1 = serial)")
    p.add_argument("--scheduler", metavar="URL", help="run on a Dask cluster: tcp://HOST:PORT")
    p.add_argument("--dask", action="store_true", help="run on a local Dask cluster of --workers processes")
    p.add_argument("--resume", action="store_true", help="skip the runs already in --out")
    p.add_argument("--seeds", type=int, metavar="N", help="seeds per point instead of the study's (a small "
                   "version; its rows are the full study's, --resume grows it)")
    p.add_argument("--batch", type=int, metavar="N", help="runs per task (default: automatic)")
    p.add_argument("--rerun", metavar="RUN_ID", help="re-run one row alone (same numbers)")
    p.add_argument("--study", dest="study_file", metavar="STUDY.toml", help="with --rerun or report: the study")
    p.add_argument("--plot", metavar="PATH", help="report: PNG prefix; --rerun: a PNG of the run's trace")
    p.add_argument("--map", nargs=2, metavar=("X", "Y"), help="report: the two axes of the success-rate map")
    p.add_argument("--worst", type=int, default=5, metavar="N", help="report: worst cases listed (default 5)")
    p.add_argument("--traces", type=int, default=3, metavar="N",
                   help="report with --plot and --study: draw the N worst cases' traces, re-run (default 3)")
    p.add_argument("--metric", default="settle_max_ms", metavar="COLUMN",
                   help="report: the settle-time column ranked (default settle_max_ms, the slowest "
                        "target; e.g. t1.settle_time_ms)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd)
