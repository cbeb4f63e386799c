"""Issue 9's acceptance campaign as a property-based test: random coarse moves and
follow-ups on stages that differ from the firmware's model (``--mismatch 0.25``), judged
on the board's truth (SPEC §6), seeded and in lock-step.

Hypothesis draws each case: the stage seed, a coarse move of 10 um to ``MAX_COARSE_M``
(either sign) and 3-5 follow-ups of +-1 nm to +-3 um (mixed signs). In the suite it runs a
derandomized dozen with coarse moves up to 300 um; ``STICKSLIP_CAMPAIGN=full`` runs the
acceptance campaign, 200 cases with coarse moves up to 5 mm (about 1 min):

    STICKSLIP_CAMPAIGN=full python -m pytest tests/test_supervisor_campaign.py

``benchmarks/supervisor_campaign.py`` runs the same judge over numbered seeds and prints
the distribution (hand-overs, named failures, efficiencies) for the notes.
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from host.sim.campaign import Case, draw_case, run_case

FULL = os.environ.get("STICKSLIP_CAMPAIGN") == "full"
MAX_COARSE_M = 5e-3 if FULL else 300e-6
EXAMPLES = 200 if FULL else 12

_coarse = st.floats(min_value=10e-6, max_value=MAX_COARSE_M)
_follow = st.floats(min_value=1e-9, max_value=3e-6)
_sign = st.sampled_from((-1.0, 1.0))


@st.composite
def cases(draw: st.DrawFn) -> Case:
    first = draw(_coarse) * draw(_sign)
    targets = [first]
    for _ in range(draw(st.integers(min_value=3, max_value=5))):
        targets.append(targets[-1] + draw(_follow) * draw(_sign))
    return Case(draw(st.integers(min_value=0, max_value=2**31 - 1)), 0.25, tuple(targets))


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(case=cases())
def test_every_target_is_reached_on_truth_on_a_mismatched_stage(case: Case) -> None:
    result = run_case(case)
    assert result.ok, (case, result.problems)
    assert len(result.rows) == len(case.targets_m) >= 4
    for row in result.rows:
        assert row["reached"] and abs(row["final_error_nm"]) <= 2.48  # SPEC §6 window, on truth
        assert row["handovers"] <= 2 and row["fine_slip_events"] == 0
        assert row["failed"] == ""


def test_a_1_mm_move_keeps_its_efficiency_on_a_mismatched_stage() -> None:
    case = Case(7, 0.25, (1e-3, 1e-3 + 150e-9, 1e-3 - 2e-6))
    result = run_case(case)
    assert result.ok, result.problems
    assert result.rows[0]["efficiency"] >= 0.9  # against the stage's own speed limit


def test_the_same_case_gives_the_same_numbers() -> None:
    case = draw_case(11, 0.25, max_coarse_m=50e-6)
    assert run_case(case).rows == run_case(case).rows


def test_a_stage_that_cannot_step_fails_with_a_reason_not_a_timeout() -> None:
    """U0 at 149 V: a coarse period steps at most alpha x 1 V. The move must end with the
    firmware's named reason long before the segment's SPEC §6 timeout."""
    from dataclasses import replace

    from host.sim.lockstep import run_moves
    from virtual_board import BoardConfig

    report, _ = run_moves([20e-6], seed=2, board_config=replace(BoardConfig(), u0_v=149.0))
    row = report["targets"][0]
    assert row["reached"] is False and row["failed"] == "MOVE_NO_STEPS"
    assert report["sim_time_s"] < 0.5
