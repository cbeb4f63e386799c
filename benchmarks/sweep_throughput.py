"""Issue 13's throughput benchmark: the same study serially, on a process pool and on a
Dask LocalCluster, rows checked equal.

    python benchmarks/sweep_throughput.py [--study FILE.toml] [--seeds N] [--workers 2] [--json]

Without ``--study`` it runs a built-in study of 240 short runs (a 100 nm and a 150 nm fine
move on stages mismatched 0..40 %, 48 seeds per point, ~30 ms each). Prints runs per
second for each executor, the speed-up over serial, and the overhead per run of the pool
and of Dask: ``workers x wall / runs - bare``, with ``bare`` the serial wall time per run
(s), split into the runs' own slow-down (their in-run wall time, which grows when other
processes take the cores) and the executor's share (``workers x wall / runs - in-run``). The acceptance (issue 13) wants >= 1.7 x with the pool and >= 1.5 x with Dask on two
idle cores; a loaded machine shows less, so say what else ran (``uptime``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from host.analysis.sweep import load_study, parse_study, read_rows, run_study  # noqa: E402
from host.analysis.sweep.execute import local_pool  # noqa: E402
from host.analysis.sweep.run import TIMING  # noqa: E402

BUILTIN: dict[str, Any] = {
    "study": {"name": "throughput", "seeds": 48},
    "scenario": {"targets": ["100nm", "150nm"]},
    "axes": {"mismatch": [0.0, 0.1, 0.2, 0.3, 0.4]},
}


def _mean_wall(path: Path) -> float:
    """Mean in-run wall time (s) of a results file's rows: the run itself, without the
    executor; on a loaded machine it grows with the contention, not with the executor."""
    walls = [r["wall_s"] for r in read_rows(path)[0]]
    return sum(walls) / len(walls)


def _strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", help="a study file (default: the built-in 240 runs)")
    ap.add_argument("--seeds", type=int, help="seeds per point instead of the study's")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    study = load_study(args.study) if args.study else parse_study(BUILTIN)
    if args.seeds:
        study = dataclasses.replace(study, seeds=args.seeds)
    n = len(study)
    out: dict[str, Any] = {"study": study.name, "runs": n, "workers": args.workers,
                           "loadavg_before": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        run_study(study, Path(tmp, "serial.csv"), progress=False)
        serial = time.perf_counter() - t
        reference = _strip(read_rows(Path(tmp, "serial.csv"))[0])
        inrun = {"serial": _mean_wall(Path(tmp, "serial.csv"))}
        with local_pool(args.workers) as pool:
            t = time.perf_counter()
            run_study(study, Path(tmp, "pool.csv"), executor=pool, workers=args.workers, progress=False)
            pooled = time.perf_counter() - t  # (the pool's start-up is inside: a study pays it once)
        assert _strip(read_rows(Path(tmp, "pool.csv"))[0]) == reference, "pool rows differ from serial"
        inrun["pool"] = _mean_wall(Path(tmp, "pool.csv"))
        dask_s = None
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            pass
        else:
            with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                              dashboard_address=None) as cluster, Client(cluster) as client:
                t = time.perf_counter()  # (the cluster's start-up is not: it is started once for many studies)
                run_study(study, Path(tmp, "dask.csv"), executor=client.get_executor(), workers=args.workers,
                          progress=False)
                dask_s = time.perf_counter() - t
            assert _strip(read_rows(Path(tmp, "dask.csv"))[0]) == reference, "dask rows differ from serial"
            inrun["dask"] = _mean_wall(Path(tmp, "dask.csv"))
    bare = serial / n
    out.update({
        "serial_s": serial, "serial_runs_per_s": n / serial, "bare_run_s": bare,
        "pool_s": pooled, "pool_runs_per_s": n / pooled, "pool_speedup": serial / pooled,
        "pool_overhead_per_run_s": args.workers * pooled / n - bare,
        "dask_s": dask_s, "dask_runs_per_s": n / dask_s if dask_s else None,
        "dask_speedup": serial / dask_s if dask_s else None,
        "dask_overhead_per_run_s": args.workers * dask_s / n - bare if dask_s else None,
        "in_run_s": inrun,
        # what the executor adds to each run beyond the run's own (contended) time
        "pool_executor_overhead_per_run_s": args.workers * pooled / n - inrun["pool"],
        "dask_executor_overhead_per_run_s": args.workers * dask_s / n - inrun["dask"] if dask_s else None,
        "loadavg_after": os.getloadavg(), "rows_equal": True,
    })
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{study.name}: {n} runs, bare run {bare * 1e3:.1f} ms (load {out['loadavg_before'][0]:.1f})")
        print(f"  serial   {serial:7.2f} s  {n / serial:6.1f} runs/s")
        print(f"  pool {args.workers}   {pooled:7.2f} s  {n / pooled:6.1f} runs/s  x{serial / pooled:.2f}  "
              f"overhead {out['pool_overhead_per_run_s'] * 1e3:+.1f} ms/run (in-run {inrun['pool'] * 1e3:.1f} ms, "
              f"executor {out['pool_executor_overhead_per_run_s'] * 1e3:+.1f} ms)")
        if dask_s:
            print(f"  dask {args.workers}   {dask_s:7.2f} s  {n / dask_s:6.1f} runs/s  x{serial / dask_s:.2f}  "
                  f"overhead {out['dask_overhead_per_run_s'] * 1e3:+.1f} ms/run (in-run {inrun['dask'] * 1e3:.1f} ms, "
                  f"executor {out['dask_executor_overhead_per_run_s'] * 1e3:+.1f} ms)")
        print("  rows equal to serial: yes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
