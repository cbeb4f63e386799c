"""Lock-step speed of two checkouts of stickslip, interleaved in fresh processes.

    git worktree add /tmp/before 1d3758a
    python benchmarks/compare_trees.py /tmp/before . --rounds 5

Each round runs ``run_moves([1e-3], seed=1)`` through the protocol and directly, in its own
process, alternating the trees (A B A B ...), and the script prints the median [min-max]
of wall and CPU microseconds per tick and the real-time factor per tree and wiring. The
editable install of the present tree is bypassed for the other one, so each process
imports only the tree it measures.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

_CHILD = r"""
import json, sys, time
root = sys.argv[1]
sys.meta_path = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
sys.path.insert(0, root)
try:
    from host.sim.lockstep import run_moves
except ImportError:  # trees from before host/ had sub-packages
    from host.lockstep import run_moves
via = sys.argv[2] == "protocol"
t, c = time.perf_counter(), time.process_time()
report, _ = run_moves([1e-3], seed=1, via_protocol=via)
wall, cpu = time.perf_counter() - t, time.process_time() - c
n = report["ticks"]
print(json.dumps({"wall_us": wall / n * 1e6, "cpu_us": cpu / n * 1e6, "rtf": report["sim_time_s"] / wall}))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trees", nargs=2, type=Path, help="two checkouts (for example before and after)")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds (>= 1)")
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error("--rounds must be >= 1")
    results: dict[tuple[str, str], list[dict[str, float]]] = {}
    for _ in range(args.rounds):
        for tree in args.trees:
            for via in ("protocol", "direct"):
                out = subprocess.run([sys.executable, "-c", _CHILD, str(tree.resolve()), via], capture_output=True,
                                     text=True, check=True, cwd=str(tree.resolve()))
                results.setdefault((str(tree), via), []).append(json.loads(out.stdout.strip().splitlines()[-1]))
    for (tree, via), runs in results.items():
        cells = []
        for key in ("wall_us", "cpu_us", "rtf"):
            vals = [r[key] for r in runs]
            cells.append(f"{key} {statistics.median(vals):.3f} [{min(vals):.3f}-{max(vals):.3f}]")
        print(f"{tree} {via}: " + ", ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
