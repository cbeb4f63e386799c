"""Codec throughput (see host/analysis/bench_codec.py): ``python benchmarks/bench_codec.py
[--seconds S] [--repeats N]`` prints JSON. ``stickslip bench --only codec`` runs the same
measurement (the framed codec, the deframer path and the struct + CRC floor, interleaved;
medians, min and max of the samples and of the per-repeat ratios)."""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from host.analysis.bench_codec import measure  # noqa: E402


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {value}")
    return value


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=0.4, help="duration of each timed sample (s)")
    ap.add_argument("--repeats", "--repeat", type=_positive_int, default=5,
                    help="interleaved repeats (the median is reported)")
    args = ap.parse_args()
    load0 = os.getloadavg()
    results = measure(args.seconds, args.repeats)
    out = {
        **results,
        "repeats": args.repeats,
        "seconds_per_sample": args.seconds,
        "loadavg_start": [round(x, 2) for x in load0],
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": "python benchmarks/bench_codec.py " + " ".join(sys.argv[1:]),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
