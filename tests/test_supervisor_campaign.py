"""Issue 9's acceptance campaign, short: random coarse moves and follow-ups on stages that
differ from the firmware's model (``--mismatch 0.25``), judged on the board's truth.

The full campaign (>= 200 cases, coarse moves up to 5 mm) is
``python benchmarks/supervisor_campaign.py``; this runs a seeded handful in lock-step with
coarse moves up to 300 um so that it stays inside the suite's time budget. Hypothesis draws
the case seeds (derandomized: the same cases every run).
"""

from __future__ import annotations

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from host.sim.campaign import draw_case, run_case


@settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(min_value=0, max_value=2**31 - 1))
def test_every_target_is_reached_on_truth_on_a_mismatched_stage(seed: int) -> None:
    case = draw_case(seed, 0.25, max_coarse_m=300e-6)
    result = run_case(case)
    assert result.ok, result.problems
    assert len(result.rows) == len(case.targets_m) >= 4
    for row in result.rows:
        assert row["reached"] and abs(row["final_error_nm"]) <= 2.48  # SPEC §6 window, on truth
        assert row["handovers"] <= 2 and row["fine_slip_events"] == 0


def test_a_1_mm_move_keeps_its_efficiency_on_a_mismatched_stage() -> None:
    case = draw_case(7, 0.25)
    case = type(case)(case.seed, case.mismatch, (1e-3, 1e-3 + 150e-9, 1e-3 - 2e-6))
    result = run_case(case)
    assert result.ok, result.problems
    assert result.rows[0]["efficiency"] >= 0.9  # against the stage's own speed limit


def test_the_same_case_gives_the_same_numbers() -> None:
    case = draw_case(11, 0.25, max_coarse_m=50e-6)
    assert run_case(case).rows == run_case(case).rows
