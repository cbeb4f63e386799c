"""Issue 9's acceptance campaign, full: ``python benchmarks/supervisor_campaign.py
[--cases 200] [--mismatch 0.25] [--max-coarse 5e-3] [--first-seed 0] [--json]``.

Runs :func:`host.sim.campaign.run_case` on ``--cases`` seeded cases (a coarse move of 10 um
to ``--max-coarse`` m, either sign, then 3-5 follow-ups of +-1 nm to +-3 um, on a stage
drawn within +-``--mismatch`` of nominal) and prints the pass count, the hand-over
distribution, the failures with their reasons, and the slowest cases. Every case is
deterministic: ``--first-seed S --cases 1`` re-runs case S alone.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from host.sim.campaign import draw_case, run_case  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=200)
    ap.add_argument("--mismatch", type=float, default=0.25)
    ap.add_argument("--max-coarse", type=float, default=5e-3, help="longest first move (m)")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    handovers: collections.Counter[int] = collections.Counter()
    failures: list[dict[str, object]] = []
    reasons: collections.Counter[str] = collections.Counter()
    efficiencies: list[float] = []
    targets = 0
    for seed in range(args.first_seed, args.first_seed + args.cases):
        case = draw_case(seed, args.mismatch, max_coarse_m=args.max_coarse)
        result = run_case(case)
        for i, row in enumerate(result.rows):
            targets += 1
            handovers[int(row.get("handovers", 0))] += 1
            if row.get("failed"):
                reasons[str(row["failed"])] += 1
            if i == 0 and abs(case.targets_m[0]) >= 1e-3 and row.get("efficiency") is not None:
                efficiencies.append(float(row["efficiency"]))
        if not result.ok:
            failures.append({"seed": seed, "targets_nm": [round(t * 1e9, 1) for t in case.targets_m],
                             "problems": result.problems})
    out = {
        "cases": args.cases, "mismatch": args.mismatch, "max_coarse_m": args.max_coarse, "targets": targets,
        "cases_passed": args.cases - len(failures), "handovers_per_target": dict(sorted(handovers.items())),
        "named_failures": dict(reasons), "min_efficiency_1mm_plus": min(efficiencies) if efficiencies else None,
        "moves_1mm_plus": len(efficiencies), "failures": failures, "wall_s": round(time.monotonic() - t0, 1),
    }
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        for k, v in out.items():
            if k != "failures":
                print(f"{k}: {v}")
        for f in failures:
            print(f"FAILED seed {f['seed']}: {f['problems']}")
    return 0 if not failures else 1


if __name__ == "__main__":
    raise SystemExit(main())
