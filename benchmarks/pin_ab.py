"""Pinning A/B (issue 11): firmware_run at 2 kHz unpinned and with --cpu 1, interleaved, 3 repeats,
with the naive sleep loop between; prints p99 (us), missed (%) and the 100 nm settle (ms).
Run: PYTHONPATH=. python benchmarks/pin_ab.py"""
import json, statistics, sys
from host.analysis.bench_realtime import firmware_run, naive_sleep_loop as naive_run
rows = {"none": [], "cpu1": []}
naive = []
for rep in range(3):
    for name, extra in (("none", ()), ("cpu1", ("--cpu", "1"))):
        r = firmware_run(2000.0, 4.0, extra)
        rows[name].append((r["p99_us"], r["missed_fraction"], r.get("settle_ms_median")))
    naive.append(naive_run(2000.0, 2.0)["p99_us"])
for k, v in rows.items():
    print(k, "p99", [round(x[0]) for x in v], "missed", [round(x[1]*100, 2) for x in v], "settle", [x[2] and round(x[2], 2) for x in v])
print("naive p99", [round(x) for x in naive])
