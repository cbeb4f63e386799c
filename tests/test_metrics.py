"""SPEC §6 figures on synthetic trajectories whose answers are known."""

from __future__ import annotations

import pytest

from host.sim.metrics import V_MAX_M_PER_S, SegmentTracker, segment_timeout_s


def test_v_max_and_timeout() -> None:
    assert pytest.approx(1.79975e-3) == V_MAX_M_PER_S
    assert segment_timeout_s(1e-3) == pytest.approx(2e-3 / 1.79975e-3 + 0.05)


def test_first_order_approach_settles_when_it_enters_the_window() -> None:
    # x(t) = 100 nm (1 - e^{-t/tau}); |e| <= 2.48 nm once t >= tau ln(100/2.48)
    import math

    tau = 1e-4
    tr = SegmentTracker(0.0, 0.0, 100e-9)
    t = 0.0
    while not tr.update(t, 100e-9 * (1 - math.exp(-t / tau))):
        t += 1e-6
    r = tr.result()
    assert r.reached
    assert r.settle_time_ms == pytest.approx(tau * math.log(100 / 2.48) * 1e3, abs=2e-3)
    assert r.overshoot_nm == 0.0
    assert abs(r.final_error_nm) < 2.48
    assert r.efficiency == pytest.approx((100e-9 / V_MAX_M_PER_S) / (r.settle_time_ms * 1e-3))


def test_overshoot_and_leaving_the_window_restart_the_settle_clock() -> None:
    tr = SegmentTracker(0.0, 0.0, 100e-9, dwell_s=1e-3)
    samples = [(1e-4, 50e-9), (2e-4, 106e-9), (3e-4, 100e-9), (4e-4, 104e-9), (5e-4, 101e-9)]
    for t, x in samples:
        tr.update(t, x)
    t = 5e-4
    while not tr.update(t, 101e-9):
        t += 1e-5
    r = tr.result()
    assert r.overshoot_nm == pytest.approx(6.0)
    assert r.settle_time_ms == pytest.approx(0.5)


def test_timeout_means_not_reached_and_negative_moves_count_overshoot_downwards() -> None:
    tr = SegmentTracker(0.0, 0.0, -50e-9)
    t = 0.0
    while not tr.update(t, -60e-9):  # stuck 10 nm past the target
        t += 1e-4
    r = tr.result()
    assert not r.reached and r.settle_time_ms is None and r.efficiency is None
    assert r.overshoot_nm == pytest.approx(10.0)
    assert r.final_error_nm == pytest.approx(10.0)
    assert t == pytest.approx(segment_timeout_s(50e-9), abs=1e-4)
