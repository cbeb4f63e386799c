"""Sweeps (issue 13): seeded lock-step runs over stage mismatch, noise, jitter and gains.

* :mod:`.study`: study files (TOML), validated, expanded into runs with stable ids;
* :mod:`.run`: the run function, a :class:`~.study.RunSpec` in, one flat row of SPEC §6
  metrics (judged on the board's true position) out;
* :mod:`.execute`: the same function on this process, a local process pool or a Dask
  cluster, rows streamed to disk, resumable, Ctrl-C safe;
* :mod:`.results`: Parquet (pyarrow) or CSV rows on disk;
* :mod:`.report`: success rates with Wilson intervals, quantiles, worst cases, plots.

``stickslip sweep`` (host/cli/sweep.py) is the command line.
"""

from host.analysis.sweep.execute import SweepSummary, dask_client, local_pool, run_study
from host.analysis.sweep.results import ResultsError, read_rows
from host.analysis.sweep.run import run_one
from host.analysis.sweep.study import RunSpec, Study, StudyError, load_study, parse_study

__all__ = ["Study", "RunSpec", "StudyError", "load_study", "parse_study", "run_one", "run_study",
           "SweepSummary", "local_pool", "dask_client", "ResultsError", "read_rows"]
