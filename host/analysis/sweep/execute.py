"""Running a study: one run function, any ``concurrent.futures.Executor``.

:func:`run_study` expands the study, skips the run ids already on disk (resume), sends
batches of runs to the executor (``None``: this process, in order; a
``ProcessPoolExecutor`` on the local cores; ``dask.distributed.Client.get_executor()`` on a
cluster) and streams every finished row to the :class:`~.results.ResultStore`. Ctrl-C
stops cleanly: batches not started are cancelled, those running are waited for (their
rows kept), and the results file is written with every finished row.

Executors are made by :func:`local_pool` (workers ignore SIGINT: the parent alone decides
what Ctrl-C does) and :func:`dask_client` (a scheduler address, or a LocalCluster here).
"""

from __future__ import annotations

import concurrent.futures as cf
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from host.analysis.sweep.results import ResultsError, ResultStore
from host.analysis.sweep.run import columns_of, run_batch
from host.analysis.sweep.study import RunSpec, Study

__all__ = ["SweepSummary", "run_study", "local_pool", "dask_client", "default_workers"]


def default_workers() -> int:
    """The local cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # (not Linux)
        return os.cpu_count() or 1


#: the LocalClusters :func:`dask_client` started, by id of their client
_CLUSTERS: dict[int, Any] = {}


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def local_pool(workers: int) -> cf.ProcessPoolExecutor:
    """A process pool of ``workers`` processes that leave Ctrl-C to the parent."""
    return cf.ProcessPoolExecutor(max_workers=workers, initializer=_ignore_sigint)


def dask_client(scheduler: str | None, workers: int) -> Any:
    """A ``dask.distributed.Client``: connected to ``scheduler`` (``tcp://HOST:PORT``), or,
    for None, to a new LocalCluster of ``workers`` single-threaded worker processes bound
    to 127.0.0.1 (closed with the client). Raises ImportError without dask.distributed."""
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        return Client(scheduler, timeout="10s")
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None)
    client = Client(cluster)
    _CLUSTERS[id(client)] = cluster  # closed by close_dask
    return client


def close_dask(client: Any) -> None:
    """Close a client of :func:`dask_client` and the LocalCluster it started, if any."""
    cluster = _CLUSTERS.pop(id(client), None)
    client.close()
    if cluster is not None:
        cluster.close()


@dataclass
class SweepSummary:
    """What :func:`run_study` did: run counts, wall-clock time (s), where the rows are."""

    total: int
    skipped: int
    ran: int
    successes: int
    wall_s: float
    interrupted: bool
    out: Path

    @property
    def runs_per_s(self) -> float:
        return self.ran / self.wall_s if self.wall_s > 0 else 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"total": self.total, "skipped": self.skipped, "ran": self.ran, "successes": self.successes,
                "wall_s": self.wall_s, "runs_per_s": self.runs_per_s, "interrupted": self.interrupted,
                "out": str(self.out)}


def _batches(specs: list[RunSpec], size: int) -> Iterator[list[RunSpec]]:
    for i in range(0, len(specs), size):
        yield specs[i:i + size]


def _progress(total: int, initial: int, enabled: bool | None) -> Any:
    if enabled is None:
        enabled = sys.stdout.isatty()
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, unit="run", dynamic_ncols=True, smoothing=0.1)


def run_study(
    study: Study,
    out: str | Path,
    *,
    executor: cf.Executor | None = None,
    workers: int = 1,
    resume: bool = False,
    progress: bool | None = None,
    batch: int | None = None,
    flush_every: int = 64,
    on_row: Callable[[dict[str, Any]], None] | None = None,
) -> SweepSummary:
    """Run every run of ``study`` not yet in ``out`` and write ``out`` (see the module
    docstring). ``executor``: where batches run (None: here, serially); ``workers``: how
    many it runs at once (sizes the batches and the work in flight); ``batch``: runs per
    task (default: about 16 tasks per worker, at most 16 runs each); ``progress``: tqdm
    bar (None: when stdout is a TTY); ``on_row``: called with each finished row (tests).
    Raises ResultsError if ``out`` holds rows that are not this study's."""
    specs = list(study.runs())
    order = {s.run_id: s.index for s in specs}
    columns = columns_of(specs[0])
    t0 = time.perf_counter()
    with ResultStore(out, columns, resume=resume, flush_every=flush_every) as store:
        known = store.known()
        stale = [rid for rid in known if rid not in order]
        if stale:
            store._closed = True  # leave the file as it is
            raise ResultsError(f"{out}: holds {len(stale)} rows that are not runs of this study "
                               f"(e.g. {stale[0]}): another study, or this one changed")
        if set(next(iter(known.values()), columns)) != set(columns):
            store._closed = True
            raise ResultsError(f"{out}: its columns are not this study's (study.keep or targets changed)")
        todo = [s for s in specs if s.run_id not in known]
        skipped = len(specs) - len(todo)
        size = batch or max(1, min(16, len(todo) // max(1, 16 * workers)))
        bar = _progress(len(specs), skipped, progress)
        ran = 0
        interrupted = False

        def take(rows: list[dict[str, Any]]) -> None:
            nonlocal ran
            for row in rows:
                store.add(row)
                ran += 1
                if bar is not None:
                    bar.update(1)
                if on_row is not None:
                    on_row(row)

        try:
            if executor is None:
                for b in _batches(todo, size):
                    take(run_batch(b))
            else:
                _run_on(executor, _batches(todo, size), max(2, 2 * workers), take)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if bar is not None:
                bar.close()
            store.close(order)
        successes = sum(1 for r in known.values() if r.get("success"))
    return SweepSummary(len(specs), skipped, ran, successes, time.perf_counter() - t0, interrupted, Path(out))


def _run_on(executor: cf.Executor, batches: Iterator[list[RunSpec]], in_flight: int,
            take: Callable[[list[dict[str, Any]]], None]) -> None:
    """Keep ``in_flight`` batches submitted; hand each finished one to ``take`` at once.
    On Ctrl-C: cancel what has not started, keep what finishes within 30 s, re-raise."""
    running: set[cf.Future[list[dict[str, Any]]]] = set()
    try:
        for b in batches:
            running.add(executor.submit(run_batch, b))
            if len(running) >= in_flight:
                done, running = cf.wait(running, return_when=cf.FIRST_COMPLETED)
                for f in done:
                    take(f.result())
        while running:
            done, running = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for f in done:
                take(f.result())
    except KeyboardInterrupt:
        for f in running:
            f.cancel()
        try:
            done, _ = cf.wait(running, timeout=30.0)
            for f in done:
                if not f.cancelled() and f.exception() is None:
                    take(f.result())
        except KeyboardInterrupt:  # a second Ctrl-C: do not wait for the running batches
            pass
        raise
