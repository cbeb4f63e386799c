"""Pinning A/B (issue 11): ``firmware_run`` at 2 kHz unpinned and with ``--cpu 1``, interleaved,
3 repeats, with the naive sleep loop between; prints p99 lateness (us), missed ticks (%) and
the median 100 nm settle on truth (ms). Run: ``PYTHONPATH=. python benchmarks/pin_ab.py``."""

from __future__ import annotations

from host.analysis.bench_realtime import firmware_run, naive_sleep_loop


def main() -> None:
    rows: dict[str, list[tuple[float, float, float | None]]] = {"none": [], "cpu1": []}
    naive: list[float] = []
    for _ in range(3):
        for name, extra in (("none", ()), ("cpu1", ("--cpu", "1"))):
            r = firmware_run(2000.0, 4.0, extra)
            rows[name].append((r["p99_us"], r["missed_fraction"], r.get("settle_ms_median")))
        naive.append(naive_sleep_loop(2000.0, 2.0)["p99_us"])
    for name, v in rows.items():
        print(name, "p99", [round(x[0]) for x in v], "missed", [round(x[1] * 100, 2) for x in v],
              "settle", [None if x[2] is None else round(x[2], 2) for x in v])
    print("naive p99", [round(x) for x in naive])


if __name__ == "__main__":
    main()
