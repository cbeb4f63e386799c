"""The supervisor's acceptance campaign (issue 9): random moves on stages that are not the
firmware's model, judged on the board's truth (SPEC §6).

One case: a coarse move of random length (10 um to 5 mm, either sign), then 3-5 follow-ups
of random size (+-1 nm to +-3 um, mixed signs), on a stage drawn by
:func:`virtual_board.stage.draw_mismatch` (alpha, U0, the plant's gain and poles and the
friction variation each within +-``mismatch`` of nominal). The firmware keeps its nominal
parameters. A case passes when every target is reached on truth, each move takes at most
``max_handovers`` coarse <-> fine hand-overs, the fine loop causes no slip (re-centring
steps are coarse periods, counted apart) and a coarse move of 1 mm or more keeps an
efficiency >= 0.9. A case that fails must fail with the firmware's named reason
(MOVE_HUNTING, MOVE_NO_STEPS), never a bare timeout.

Used by ``tests/test_supervisor_campaign.py`` (a short version) and by
``benchmarks/supervisor_campaign.py`` (the full one, whose numbers go in the closing note).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from host.sim.lockstep import run_moves
from virtual_board.stage import draw_mismatch

__all__ = ["Case", "draw_case", "run_case", "CaseResult"]


@dataclass(frozen=True)
class Case:
    """One campaign case: absolute targets (m) from 0, a stage seed and its mismatch."""

    seed: int
    mismatch: float
    targets_m: tuple[float, ...]


def draw_case(seed: int, mismatch: float, *, max_coarse_m: float = 5e-3, min_coarse_m: float = 10e-6) -> Case:
    """A case drawn with numpy's seeded Generator: the coarse length log-uniform in
    [``min_coarse_m``, ``max_coarse_m``] (m), either sign; 3-5 follow-ups log-uniform in
    [1 nm, 3 um], each sign at random."""
    rng = np.random.default_rng([seed, 0xCA5E])
    first = math.exp(rng.uniform(math.log(min_coarse_m), math.log(max_coarse_m))) * rng.choice([-1.0, 1.0])
    targets = [float(first)]
    for _ in range(int(rng.integers(3, 6))):
        step = math.exp(rng.uniform(math.log(1e-9), math.log(3e-6))) * rng.choice([-1.0, 1.0])
        targets.append(targets[-1] + float(step))
    return Case(seed, mismatch, tuple(targets))


@dataclass
class CaseResult:
    """What the judge saw for one case (per target: the rows of ``sim move --json``)."""

    case: Case
    rows: list[dict[str, Any]]
    report: dict[str, Any]
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def run_case(case: Case, *, max_handovers: int = 2, min_efficiency: float = 0.9) -> CaseResult:
    """Run ``case`` in lock-step (seeded: the same case gives the same numbers) and judge it."""
    stage = draw_mismatch(case.mismatch, case.seed)
    report, _ = run_moves(list(case.targets_m), seed=case.seed, board_config=stage)
    rows = report["targets"]
    out = CaseResult(case, rows, report)
    start = 0.0
    for i, row in enumerate(rows):
        target = case.targets_m[i]
        what = f"target {i} ({target * 1e9:.1f} nm)"
        if not row.get("reached", False):
            out.problems.append(f"{what}: not reached on truth" + (f", failed {row['failed']}" if row.get("failed")
                                                                  else " and no reason given"))
        if row.get("handovers", 0) > max_handovers:
            out.problems.append(f"{what}: {row['handovers']} hand-overs > {max_handovers}")
        if row.get("fine_slip_events", 0):
            out.problems.append(f"{what}: {row['fine_slip_events']} slips while fine drove the stage")
        eff = row.get("efficiency")
        if abs(target - start) >= 1e-3 and (eff is None or eff < min_efficiency):
            out.problems.append(f"{what}: efficiency {eff} < {min_efficiency}")
        start = target
    return out
