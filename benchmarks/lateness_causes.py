"""Why the wall-clock firmware's ticks are late (issue 11, acceptance 2): a per-tick trace.

    python benchmarks/lateness_causes.py [--tick-hz 2000] [--seconds 4] [--threshold-us 100]
                                         [--repeats 1] [--fifo PRIO] [--json FILE]

Runs the same process stack and moves as ``stickslip bench --only wallclock`` (its
``firmware_run``), with a tracing shim in the firmware process only: a ``sitecustomize``
module on the children's ``PYTHONPATH`` (this tool's temporary directory; nothing in the
project is changed) that replaces ``WallClock.wait_until`` by a copy recording, per tick, when
the wait began, when the sleep returned and when the tick started, plus the thread's
voluntary / involuntary context switches (``getrusage(RUSAGE_THREAD)``), and wraps every
executive task to record its wall time and thread CPU time. The trace is written when the
firmware exits and classified here (the first second, start-up, is left out):

* ``woke_late``: the sleep ended after the tick's due instant: the thread was runnable but
  got no CPU in time (timer slack is 1 us), i.e. descheduled by the other processes;
* ``work_overran/cpu``: the previous slot's tasks were still running at the due instant and
  used >= 70 % of that wall time on the CPU (the firmware's own compute; which task used the
  most CPU in such a slot is counted in ``cpu_overruns_by_heaviest_task``);
* ``work_overran/preempted``: ... but mostly off the CPU (descheduled inside a task);
* ``spin_preempted``: slept in time, then lost the CPU while spinning.

It prints the lateness percentiles of the trace (the tracing adds ~2-4 us per tick), the
count of each class among ticks later than ``--threshold-us``, the sleep's wake-up delay
percentiles, and each task's wall and CPU time (p50 / p99 / max, us).
"""

from __future__ import annotations

import argparse
import bisect
import collections
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

_SHIM = r'''
import os, sys
if os.environ.get("LATENESS_TRACE") and "firmware" in sys.argv:
    import atexit, json, resource, time
    import firmware_py.clocks as clocks
    import firmware_py.executive as executive
    _W, _T = [], []
    _ru, _RT, _tt = resource.getrusage, resource.RUSAGE_THREAD, time.thread_time_ns

    def wait_until(self, deadline_ns):
        enter = self.now_ns()
        r0 = _ru(_RT)
        remaining = deadline_ns - enter
        slept = remaining > self.spin_ns
        if slept:
            time.sleep((remaining - self.spin_ns) * 1e-9)
        after = now = self.now_ns()
        while now < deadline_ns:
            now = self.now_ns()
        r1 = _ru(_RT)
        _W.append((deadline_ns, enter, after, now, slept, r1.ru_nivcsw - r0.ru_nivcsw))
        return now

    clocks.WallClock.wait_until = wait_until
    _add = executive.Executive.add_task

    def add_task(self, name, fn, *a, **k):
        clk = self.clock

        def traced(t_s, fn=fn, name=name):
            s, c = clk.now_ns(), _tt()
            fn(t_s)
            _T.append((s, name, clk.now_ns() - s, _tt() - c))
        return _add(self, name, traced, *a, **k)

    executive.Executive.add_task = add_task

    def _dump():
        with open(os.environ["LATENESS_TRACE"] + f".{os.getpid()}", "w") as f:
            json.dump({"wait": _W, "tasks": _T, "spin_ns": None}, f)
    atexit.register(_dump)
'''


def _pct(xs: list[int], q: float) -> float:
    return xs[min(len(xs) - 1, int(q / 100.0 * len(xs)))] / 1e3 if xs else float("nan")


def classify(trace: dict[str, Any], tick_hz: float, threshold_us: float, spin_ns: int) -> dict[str, Any]:
    """The figures of one trace (module docstring); times in us."""
    skip = int(tick_hz)  # start-up
    waits = trace["wait"][skip:]
    tasks = trace["tasks"]
    starts = [t[0] for t in tasks]
    late = sorted(w[3] - w[0] for w in waits)
    classes: collections.Counter[str] = collections.Counter()
    heaviest: collections.Counter[str] = collections.Counter()  # the task with most CPU in an overrun slot
    thr = threshold_us * 1e3
    for i in range(1, len(waits)):
        due, enter, after, start, slept, invol = waits[i]
        if start - due < thr:
            continue
        if enter >= due:
            lo, hi = bisect.bisect_left(starts, waits[i - 1][3]), bisect.bisect_left(starts, enter)
            wall = sum(t[2] for t in tasks[lo:hi])
            cpu = sum(t[3] for t in tasks[lo:hi])
            classes["work_overran/cpu" if cpu >= 0.7 * wall else "work_overran/preempted"] += 1
            if cpu >= 0.7 * wall and hi > lo:
                heaviest[max(tasks[lo:hi], key=lambda t: t[3])[1]] += 1
        elif slept and after > due:
            classes["woke_late"] += 1
        elif invol:
            classes["spin_preempted"] += 1
        else:
            classes["other"] += 1
    delays = sorted(w[2] - (w[0] - spin_ns) for w in waits if w[4])
    by: dict[str, list[tuple[int, int]]] = collections.defaultdict(list)
    first = trace["wait"][skip][0] if len(trace["wait"]) > skip else 0
    for t in tasks:
        if t[0] >= first:
            by[t[1]].append((t[2], t[3]))
    task_stats = {}
    for name, xs in by.items():
        wall = sorted(x[0] for x in xs)
        cpu = sorted(x[1] for x in xs)
        task_stats[name] = {"calls": len(xs), "wall_p50": _pct(wall, 50), "wall_p99": _pct(wall, 99),
                            "wall_max": wall[-1] / 1e3, "cpu_p50": _pct(cpu, 50), "cpu_p99": _pct(cpu, 99),
                            "cpu_max": cpu[-1] / 1e3}
    return {"ticks": len(waits), "lateness_p50": _pct(late, 50), "lateness_p90": _pct(late, 90),
            "lateness_p99": _pct(late, 99), "lateness_max": late[-1] / 1e3 if late else float("nan"),
            "threshold_us": threshold_us, "late_ticks_by_cause": dict(classes.most_common()),
            "cpu_overruns_by_heaviest_task": dict(heaviest.most_common()),
            "wakeup_delay_p50": _pct(delays, 50), "wakeup_delay_p90": _pct(delays, 90),
            "wakeup_delay_p99": _pct(delays, 99), "tasks": task_stats}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tick-hz", type=float, default=2000.0)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--threshold-us", type=float, default=100.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--json", default=None, metavar="FILE")
    ap.add_argument("--fifo", type=int, default=0, metavar="PRIO",
                    help="board and firmware SCHED_FIFO at PRIO (as stickslip bench --fifo; 0: SCHED_OTHER)")
    a = ap.parse_args()
    if not (100.0 <= a.tick_hz <= 20_000.0) or a.seconds <= 0 or a.repeats < 1 or a.threshold_us <= 0:
        ap.error("--tick-hz in [100, 20000], --seconds > 0, --repeats >= 1, --threshold-us > 0")
    from host.analysis.bench_realtime import firmware_run
    from host.cli.stack import WALL_SPIN_NS

    out = []
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "sitecustomize.py").write_text(_SHIM)
        root = str(Path(__file__).resolve().parent.parent)
        os.environ["PYTHONPATH"] = os.pathsep.join([tmp, root, *filter(None, [os.environ.get("PYTHONPATH")])])
        for rep in range(a.repeats):
            prefix = str(Path(tmp) / f"trace{rep}")
            os.environ["LATENESS_TRACE"] = prefix
            load0 = os.getloadavg()[0]
            bench = firmware_run(a.tick_hz, a.seconds, ("--fifo", str(a.fifo)) if a.fifo else ())
            files = sorted(Path(tmp).glob(f"trace{rep}.*"))
            if not files:
                print("no trace written (did the firmware exit normally?)", file=sys.stderr)
                return 1
            fig = classify(json.loads(files[-1].read_text()), a.tick_hz, a.threshold_us, WALL_SPIN_NS)
            fig.update(load=[load0, os.getloadavg()[0]],
                       bench={k: bench[k] for k in ("missed_fraction", "p99_us", "stale_fraction",
                                                    "settle_ms_median")})
            out.append(fig)
            print(json.dumps(fig, indent=1), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps({"tick_hz": a.tick_hz, "runs": out}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
