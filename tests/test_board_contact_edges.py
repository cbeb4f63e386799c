"""An edge is a physical event (issue 9, item 6): a fast fall cut into short pieces slips
like the same fall unbroken, successive sawtooth periods stay separate edges, and
nothing whose slope (or mean slope) sticks ever slips."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from virtual_board import BoardConfig, VirtualBoard

CFG = BoardConfig(noise_rms_m=0.0, watchdog_timeout_s=0.0)
STEP_150_M = 1.565e-9 * (150.0 - 35.0)  # (1.18): 180 nm


def _raised(cfg: BoardConfig = CFG, seed: int = 0) -> VirtualBoard:
    """A board at rest at 150 V, reached by a ramp below the stick limit (no slip)."""
    board = VirtualBoard(cfg, seed=seed)
    board.drive_dc(150.0, 150.0 / 1e6)  # 1e6 V/s
    board.advance_to(1.2e-3)
    assert board.contact.w == 0.0 and board.contact.slip_events == 0
    return board


def _fall(levels: list[float], holds: list[float], cfg: BoardConfig = CFG, seed: int = 0,
          ramps: list[float] | None = None) -> tuple[float, int]:
    """From rest at 150 V, jump (at the slew) to each level in turn, each jump followed by
    its hold (s; with ``ramps``, a slow ramp of that slope V/s instead of a hold); then
    1 ms at rest. Returns (slip of the contact m, slip events)."""
    board = _raised(cfg, seed)
    t = board.t_s
    for k, (level, hold) in enumerate(zip(levels, holds, strict=True)):
        board.drive_dc(level, 0.0)
        t += abs(level - board.amplifier.v) / cfg.slew_v_per_s
        board.advance_to(t)
        if ramps is not None and ramps[k] != 0.0 and hold > 0.0:
            board.drive_dc(level + ramps[k] * hold, hold)
        t += hold
        board.advance_to(t)
    board.advance_to(t + 1e-3)
    return board.contact.w, board.contact.slip_events


def _unbroken(cfg: BoardConfig = CFG, seed: int = 0) -> float:
    return _fall([0.0], [0.0], cfg, seed)[0]


def test_five_30_volt_jumps_with_10_ns_holds_slip_like_the_unbroken_150_volt_fall() -> None:
    whole = _unbroken()
    nominal = _unbroken(replace(CFG, friction_variation=0.0))
    assert nominal == pytest.approx(STEP_150_M, rel=1e-9)  # 179.975 nm
    w, events = _fall([120.0, 90.0, 60.0, 30.0, 0.0], [10e-9] * 5)
    assert events == 1  # one edge
    assert w == pytest.approx(whole, rel=1e-9)  # within 10 % asked; it is the same step
    # before the fix (every hold ended an edge: contact_relax_s = 0) it did not slip at all
    w0, events0 = _fall([120.0, 90.0, 60.0, 30.0, 0.0], [10e-9] * 5, replace(CFG, contact_relax_s=0.0))
    assert (w0, events0) == (0.0, 5)


@pytest.mark.parametrize(("hold_s", "bridged"), [(1e-6, True), (4.9e-6, True), (5.1e-6, False), (20e-6, False)])
def test_holds_up_to_the_relaxation_time_bridge_longer_ones_split(hold_s: float, bridged: bool) -> None:
    w, events = _fall([120.0, 90.0, 60.0, 30.0, 0.0], [hold_s] * 5)
    if bridged:
        assert (w, events) == (pytest.approx(_unbroken(), rel=1e-9), 1)
    else:  # five edges of 30 V, each inside the dead zone U0 = 35 V
        assert (w, events) == (0.0, 5)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    weights=st.lists(st.floats(1.0, 10.0), min_size=2, max_size=10),
    holds=st.lists(st.floats(1e-9, 0.5e-6), min_size=9, max_size=9),
    ramps=st.lists(st.one_of(st.just(0.0), st.floats(-0.9 * CFG.stick_limit_v_per_s, -1e3)),
                   min_size=9, max_size=9),
    seed=st.integers(0, 50),
)
def test_any_chopped_fall_slips_within_10_percent_of_the_unbroken_one(
    weights: list[float], holds: list[float], ramps: list[float], seed: int
) -> None:
    # 2..10 fast jumps (each >= 1.6 V) from 150 V down to 0 V, separated by holds or slow
    # downward ramps (below the stick limit) of 1 ns .. 0.5 us: the edge's mean slope
    # stays above the stick limit at every hold and above gross slip at its end
    n = len(weights)
    levels = [150.0 * (1.0 - sum(weights[:k + 1]) / sum(weights)) for k in range(n)]
    levels[-1] = 0.0
    ramp_v = [r * h for r, h in zip(ramps, holds, strict=False)]
    # a slow piece must not overshoot the next level (it would be a reversal, not a chop)
    assume(all(levels[k] + ramp_v[k] > levels[k + 1] for k in range(n - 1)))
    w, events = _fall(levels, holds[:n - 1] + [0.0], seed=seed, ramps=ramps[:n - 1] + [0.0])
    whole = _unbroken(seed=seed)
    assert events == 1
    assert w == pytest.approx(whole, rel=0.10)
    assert w == pytest.approx(whole, rel=1e-6)  # in fact the same step: all 150 V count


def test_a_small_slow_prestep_is_its_own_edge_and_the_fall_still_steps() -> None:
    # 3 V at the slew then a 2 us hold average 1.4e6 V/s, below the stick limit: that is a
    # slow start (its own edge, no slip), then the 147 V fall steps alpha (147 - 35)
    cfg = replace(CFG, friction_variation=0.0)
    w, events = _fall([147.0, 0.0], [2e-6, 0.0], cfg)
    assert events == 2
    assert w == pytest.approx(1.565e-9 * (147.0 - 35.0), rel=1e-4)  # 175.3 nm (DAC: 146.9993 V)
    assert w == pytest.approx(_unbroken(cfg), rel=0.10)  # 97.4 % of the unbroken fall


def test_a_staircase_as_fast_as_gross_slip_steps_like_the_fall_it_averages() -> None:
    # 15 V every 4 us (3.75e6 V/s on average, above gross slip 3.4e6 V/s), rising
    board = VirtualBoard(CFG, seed=0)
    t = 0.0
    for k in range(1, 11):
        board.drive_dc(15.0 * k, 0.0)
        t += 4e-6
        board.advance_to(t)
    board.advance_to(t + 1e-3)
    assert board.contact.slip_events == 1
    assert board.contact.w == pytest.approx(-_unbroken(), rel=0.02)  # rising edge: backwards


def test_a_staircase_slower_than_the_stick_limit_never_slips() -> None:
    # 5 V every 4 us up to 150 V: each jump is fast, the staircase averages 1.25e6 V/s
    board = VirtualBoard(CFG, seed=0)
    for k in range(1, 31):
        board.drive_dc(5.0 * k, 0.0)
        board.advance_to(k * 4e-6)
    board.advance_to(1e-3)
    assert board.contact.w == 0.0
    assert board.contact.slip_events == 30  # thirty edges of 5 V, none merged


def test_two_sawtooth_periods_at_10_khz_are_two_steps() -> None:
    cfg = replace(CFG, friction_variation=0.0)
    for grid in (None, 5e-5, 1.7e-6):  # one advance, the 20 kHz tick grid, a fine grid
        board = VirtualBoard(cfg, seed=1)
        board.drive_sawtooth(150.0, 10_000.0)
        end = 2.5e-4  # stop inside the third period's rise: no third fall
        n = 1 if grid is None else math.ceil(end / grid)
        for k in range(1, n + 1):
            board.advance_to(min(end, k * (grid or end)))
        assert board.amplifier.periods_completed == 2
        assert board.contact.slip_events == 2
        assert board.contact.w == pytest.approx(2 * STEP_150_M, rel=1e-9)  # 360 nm


@pytest.mark.parametrize(("amplitude", "frequency"), [(150.0, 10_000.0), (75.0, 2_000.0), (150.0, 13_000.0),
                                                      (-120.0, 5_000.0), (150.0, 25_000.0)])
def test_unbroken_edges_are_bit_identical_to_the_model_without_relaxation(amplitude: float, frequency: float) -> None:
    # sawtooths (the 13 and 25 kHz rises slip too) on the 20 kHz tick grid: no edge is
    # chopped, so the relaxation time changes nothing, bit for bit
    def run(relax_s: float) -> tuple[float, int]:
        board = VirtualBoard(replace(CFG, contact_relax_s=relax_s), seed=7)
        board.drive_sawtooth(amplitude, frequency)
        for k in range(1, 201):
            board.advance_to(k * 5e-5)
        return board.contact.w, board.contact.slip_events

    assert run(CFG.contact_relax_s) == run(0.0)


def test_a_slow_ramp_with_short_holds_never_slips() -> None:
    # 0 -> 150 V at 0.99 x the stick limit in 1.5 V pieces, each followed by a 10 ns hold
    board = VirtualBoard(CFG, seed=0)
    rate = 0.99 * CFG.stick_limit_v_per_s
    t = 0.0
    for k in range(1, 101):
        board.drive_dc(1.5 * k, 1.5 / rate)
        t += 1.5 / rate
        board.advance_to(t)
        t += 10e-9
        board.advance_to(t)
    assert board.amplifier.v == pytest.approx(150.0, abs=0.01)
    assert (board.contact.w, board.contact.slip_events) == (0.0, 0)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.sampled_from([1.0, -1.0]),
       st.lists(st.tuples(st.floats(0.0, 7.0), st.floats(1e-9, 4e-6)), min_size=1, max_size=60))
@example(1.0, [(7.0, 1e-9)] * 30)  # 7 V every 4.6 us: merged by the relaxation time alone
@example(-1.0, [(2.0, 1.2e-6)] * 60)
def test_a_staircase_whose_steps_average_below_the_stick_limit_never_slips(
    direction: float, steps: list[tuple[float, float]]
) -> None:
    # each step: a jump at the slew (a fast piece), then a hold long enough that jump +
    # hold average at most 0.9 x the stick limit, and (with jumps <= 7 V) shorter than
    # the relaxation time: a slow ramp written in steps, which must not merge into a slip
    board = VirtualBoard(CFG, seed=3)
    limit = 0.9 * CFG.stick_limit_v_per_s
    t = 0.0
    for dv, hold in steps:
        target = max(-150.0, min(150.0, board.amplifier.v + direction * dv))
        jump = abs(target - board.amplifier.v)
        board.drive_dc(target, 0.0)
        t += max(jump / limit, jump / CFG.slew_v_per_s + hold)
        board.advance_to(t)
        assert board.contact.w == 0.0
