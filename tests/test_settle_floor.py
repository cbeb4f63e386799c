"""benchmarks/settle_floor.py: the fine controller's 100 nm settle on a fine truth record
against the tick grid the judges see (issue 11's floor)."""

from __future__ import annotations

from collections.abc import Callable
from types import ModuleType

import pytest

from host.sim.lockstep import run_moves


def test_the_tick_grid_figure_is_the_lock_step_judge_s_and_the_fine_record_is_never_later(
        load_benchmark: Callable[[str], ModuleType]) -> None:
    floor = load_benchmark("settle_floor")
    fine, grid = floor.run(2000.0, "pi", "lockstep", 4, 10e-6, 0)
    # recording between ticks does not change the run: its first step is the lock-step
    # judge's first target, to the tick (the same seed, pre-roll and board path)
    report, _ = run_moves([100e-9], tick_hz=2000.0, via_protocol=False)
    assert grid[0] == pytest.approx(report["targets"][0]["settle_time_ms"], abs=1e-6)
    period_ms = 0.5
    for f, g in zip(fine, grid, strict=True):
        assert g / period_ms == pytest.approx(round(g / period_ms), abs=1e-6)  # on the grid
        assert g - period_ms - 1e-9 <= f <= g + 1e-9  # the grid is late by less than a tick
    assert sum(g - f > 0.05 for f, g in zip(fine, grid, strict=True)) >= 2  # and here it is late (0.46 ms at most)


def test_the_2dof_controller_s_floor_is_below_the_pi_s_at_2_khz(load_benchmark: Callable[[str], ModuleType]) -> None:
    floor = load_benchmark("settle_floor")
    pi, _ = floor.run(2000.0, "pi", "lockstep", 2, 10e-6, 0)
    two, _ = floor.run(2000.0, "2dof", "lockstep", 2, 10e-6, 0)
    assert max(two) < min(pi) - 0.5  # feedforward: 1.3 ms against 2.4-2.7 ms
