"""Codec throughput (see host/analysis/bench_codec.py): ``python benchmarks/bench_codec.py
[--seconds S] [--repeat N]`` prints JSON. ``stickslip bench`` runs the same measurement."""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from host.analysis.bench_codec import TICK, codec_rates  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=1.0, help="duration of each timed run (s)")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per figure (best is kept)")
    args = ap.parse_args()
    results = codec_rates(args.seconds, args.repeat)
    out = {
        "unit": "frames encoded+decoded per second",
        "messages": [m.name for m in TICK],
        "codec_fps": round(results["codec"]),
        "deframer_fps": round(results["deframer"]),
        "floor_struct_crc_fps": round(results["floor"]),
        "floor_over_codec": round(results["floor"] / results["codec"], 2),
        "codec_us_per_frame": round(1e6 / results["codec"], 2),
        "tick_budget_pct_at_20kHz": round(100 * 3 * 20_000 / results["codec"], 1),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "command": "python benchmarks/bench_codec.py " + " ".join(sys.argv[1:]),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
