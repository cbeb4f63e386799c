"""The 2-DOF planner (``firmware_py.feedforward.plan_profile``) against an earlier version
of it from git: time per plan, the first plan in a fresh interpreter, and whether the two
give the same plans bit for bit on random moves.

    python benchmarks/plan_profile.py --old bb58e72~1

``--old`` is the commit whose ``firmware_py/feedforward.py`` is the baseline (before
``bb58e72`` it planned with numpy). Each timing is the median of 5 interleaved repeats of
200 plans; the first-plan figure runs each version in its own fresh interpreter.
"""

from __future__ import annotations

import argparse
import math
import random
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

from git_baseline import REPO, file_at, load

CASES = (  # (tick s, max_ticks as the firmware sets it, target m): from rest at 0 V
    (5e-4, 10, 100e-9), (5e-4, 10, 130e-9), (2e-4, 25, 100e-9), (5e-5, 100, 100e-9), (5e-5, 100, 1e-9))
RATE = 0.9 * 1e6 * 0.999  # fine.ff_rate_fraction x fine.rate_limit x RATE_MARGIN, V/s


def per_plan_us(mod: ModuleType, tick: float, max_ticks: int, target: float, n: int = 200) -> float:
    model = mod.SubStepModel(0.947e-9, 5132.0)
    t = time.perf_counter()
    for _ in range(n):
        mod.plan_profile(model, 0.0, 0.0, target, tick, RATE, 145.0, max_ticks=max_ticks)
    return (time.perf_counter() - t) / n * 1e6


def first_plan_ms(path: Path) -> float:
    code = ("import importlib.util, sys, time\n"
            f"spec = importlib.util.spec_from_file_location('ff', {str(path)!r})\n"
            "m = importlib.util.module_from_spec(spec); sys.modules['ff'] = m; spec.loader.exec_module(m)\n"
            "t = time.perf_counter()\n"
            f"m.plan_profile(m.SubStepModel(0.947e-9, 5132.0), 0.0, 0.0, 100e-9, 5e-4, {RATE!r}, 145.0, max_ticks=10)\n"
            "print((time.perf_counter() - t) * 1e3)\n")
    return float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)


def same_plans(old: ModuleType, new: ModuleType, draws: int, seed: int = 1) -> tuple[int, int]:
    rng = random.Random(seed)
    same = searched = 0
    for _ in range(draws):
        g = rng.choice([0.947e-9, rng.uniform(0.5e-9, 1.5e-9)])
        p = rng.choice([5132.0, rng.uniform(2000, 20000)])
        tick = rng.choice([5e-5, 1e-4, 2e-4, 5e-4, 1e-3])
        u0 = rng.uniform(-140, 140)
        m0 = g * u0 + rng.choice([0.0, rng.uniform(-20e-9, 20e-9)])
        target = rng.choice([g * u0 + rng.uniform(-150e-9, 150e-9), rng.uniform(-150e-9, 150e-9), g * u0])
        rate = rng.choice([RATE, rng.uniform(1e4, 2e6)])
        v_max = rng.choice([145.0, 150.0, rng.uniform(50, 150)])
        max_ticks = rng.choice([10, 25, 100, 200, max(2, min(200, math.ceil(5e-3 / tick)))])
        args = (u0, m0, target, tick, rate, v_max)
        a = old.plan_profile(old.SubStepModel(g, p), *args, max_ticks=max_ticks)
        b = new.plan_profile(new.SubStepModel(g, p), *args, max_ticks=max_ticks)
        same += a == b
        searched += bool(b[0]) and b[1]
    return same, searched


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", default="bb58e72~1", help="git commit of the baseline planner")
    ap.add_argument("--draws", type=int, default=20000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        old_path = file_at(args.old, "firmware_py/feedforward.py", Path(tmp))
        new_path = REPO / "firmware_py" / "feedforward.py"
        old, new = load(old_path, "ff_old"), load(new_path, "ff_new")
        print(f"first plan in a fresh interpreter: old {first_plan_ms(old_path):.1f} ms, "
              f"new {first_plan_ms(new_path):.1f} ms")
        for tick, max_ticks, target in CASES:
            o, n = [], []
            for _ in range(5):
                o.append(per_plan_us(old, tick, max_ticks, target))
                n.append(per_plan_us(new, tick, max_ticks, target))
            print(f"{1 / tick:6.0f} Hz, {target * 1e9:5.0f} nm: old {statistics.median(o):7.1f} us, "
                  f"new {statistics.median(n):6.1f} us a plan ({statistics.median(o) / statistics.median(n):.1f}x)")
        same, searched = same_plans(old, new, args.draws)
        print(f"same plans bit for bit: {same} of {args.draws} random moves ({searched} of them exact plans found "
              "by the search, the rest fallback ramps or no move)")


if __name__ == "__main__":
    main()
