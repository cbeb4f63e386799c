"""The fine loop's delay compensation, a Smith predictor that places each sample on the path
of its commands by the board's output (firmware_py/fine.py, "Loop delay").

Three things it must do: predict a pure delay exactly, whatever part of a ramp the sample
lands on; leave lock-step alone (the board is on the ideal path there, jittered ticks
included); and make a streamed step settle the same whatever the phase of the board's
sample clock (the pending-voltage prediction it replaced settled 0.6 ms later at a phase that
samples mid-ramp).
"""

from __future__ import annotations

import argparse
import random
import statistics
from collections.abc import Callable
from dataclasses import replace
from types import ModuleType

import pytest

from firmware_py.feedforward import SubStepModel
from firmware_py.fine import FineConfig, FineLoop
from virtual_board import BoardConfig, VirtualBoard

MODEL = SubStepModel(0.947e-9, 5_132.0)


class _RampBoard:
    """A board that is exactly the fine loop's model: each DC command ramps from the present
    output to its level over its ramp time, from the instant it arrives; x_sub follows the
    first-order model. :meth:`at` gives (x_sub m, output V) at any instant, from the commands
    that had arrived by then (commands are (arrival s, level V, ramp s), in arrival order)."""

    def __init__(self) -> None:
        self.commands: list[tuple[float, float, float]] = []

    def at(self, t: float) -> tuple[float, float]:
        x, v, tp = 0.0, 0.0, 0.0
        for k, (ta, level, ramp) in enumerate(self.commands):
            if ta > t:
                break
            x, v = MODEL.advance(x, v, v, 0.0, ta - tp)  # held at v up to the arrival
            end = self.commands[k + 1][0] if k + 1 < len(self.commands) and self.commands[k + 1][0] <= t else t
            x, v_end = MODEL.advance(x, v, level, ramp, end - ta)
            v, tp = v_end, end
        x, v = MODEL.advance(x, v, v, 0.0, t - tp)
        return x, v


@pytest.mark.parametrize("tick_hz", [2000.0, 10_000.0])
@pytest.mark.parametrize(("delay_ticks", "age_ticks"), [(0.3, 0.0), (0.6, 0.2), (1.4, 0.5), (2.2, 0.9)])
def test_a_pure_delay_is_predicted_exactly_wherever_the_sample_lies_on_its_ramp(
        tick_hz: float, delay_ticks: float, age_ticks: float) -> None:
    """Each command reaches the board ``delay_ticks`` ticks after its tick, and the tick reads
    a sample taken ``age_ticks`` ticks before it: mid-ramp, at a fractional delay. The
    loop sees (target - error_m) the position an undelayed board, fed the same commands at
    their ticks, has at the tick, to 10 pm through a 100 nm step (the firmware takes voltages
    within the wire's 5 mV for equal, 4.7 pm of the model; at 10 kHz the rate limiter ramps
    the first commands over more than a tick, and each arrival cuts its predecessor's ramp
    short). The pending-voltage prediction it replaced was 0.7-5.1 nm off here."""
    T = 1.0 / tick_hz
    loop = FineLoop(FineConfig(kp_v_per_m=3.739e8, ki_per_s=2853.0), T)
    real, ideal = _RampBoard(), _RampBoard()
    loop.start(0.0, 0.0, 0.0, 0.0)
    loop.set_target(100e-9)
    worst = 0.0
    seen_mid_ramp = 0
    for k in range(1, 60):
        t = k * T
        s = t - age_ticks * T
        x, v = real.at(s)
        out = loop.update(t, x, v, s)
        x_ideal, v_ideal = ideal.at(t)
        worst = max(worst, abs((out.reference_m - out.error_m) - x_ideal))
        seen_mid_ramp += abs(v - v_ideal) > 1.0
        real.commands.append((t + delay_ticks * T, out.volts, out.ramp_s))
        ideal.commands.append((t, out.volts, out.ramp_s))
    assert seen_mid_ramp >= 3  # the case is a real one: samples the board's output shows behind
    assert worst < 10e-12, worst
    x_end, _ = ideal.at(60 * T)
    assert abs(x_end - 100e-9) < 2.48e-9  # and the loop got there


def test_in_lock_step_the_prediction_is_zero_with_jittered_ticks() -> None:
    """The lock-step loop: the board sampled at each tick and the command applied at it, the
    ticks jittered by up to 40 % of the period (a command ramped over one nominal tick is cut
    short or held: the board is mid-ramp at some samples). The board is on the ideal path at
    every sample, so the prediction is exactly 0 at every tick and the loop is the one
    without it, bit for bit (the pending-voltage prediction acted on such samples)."""
    T = 1.0 / 2000.0
    cfg = FineConfig(kp_v_per_m=3.739e8, ki_per_s=2853.0)
    runs = []
    for comp in (True, False):
        board = VirtualBoard(BoardConfig(noise_rms_m=1e-9), seed=3)
        loop = FineLoop(replace(cfg, delay_comp=comp), T)
        rng = random.Random(7)  # the same jitter for both
        times = [k * T + (rng.uniform(0.0, 0.4 * T) if k else 0.0) for k in range(200)]
        s = board.sample()
        loop.start(0.0, 0.0, s.position_m, s.voltage_v)
        volts, mid_ramp = [], 0
        for j, t in enumerate(times[1:]):
            if j % 25 == 0:
                loop.set_target(100e-9 if j % 50 == 0 else 0.0)  # steps up and down
            board.advance_to(t)
            s = board.sample()
            mid_ramp += abs(s.voltage_v - loop.last_volts) > 0.01
            volts.append(loop.step(t, s.position_m, s.voltage_v))
            if comp:
                assert loop._pred_m == 0.0
            board.drive_dc(volts[-1], loop.ramp_s)
        runs.append((volts, mid_ramp))
    assert runs[0][0] == runs[1][0]
    assert runs[0][1] >= 10  # jitter put samples mid-ramp


def test_a_streamed_step_settles_alike_at_every_phase_of_the_board_s_sample_clock(
        load_benchmark: Callable[[str], ModuleType]) -> None:
    """The real firmware and board on the emulated stream (benchmarks/stream_conditions.py:
    the board samples on its own clock P us after the tick, 0-60 us of latency each way),
    the stored 2 kHz wall-clock gains, 100 nm steps judged on truth every 50 us. At a phase
    that samples before the drive arrives (P = 25 us) and one that samples mid-ramp (300 us)
    the median settle is the same to 0.2 ms, under 2.9 ms, and no step overshoots 3 nm. The
    pending-voltage prediction settled in 2.55 and 3.17 ms there."""
    sc = load_benchmark("stream_conditions")
    medians = {}
    for phase_us in (25.0, 300.0):
        args = argparse.Namespace(sample_latency_us=60.0, drive_latency_us=60.0, compute_us=80.0, lateness_us=30.0,
                                  spike_rate=0.02, judge_us=50.0, phase_us=phase_us, gains=None)
        rows = sc.run({"phase", "slat", "dlat"}, "pi", 1, 12, args)
        assert all(reached for _, _, reached in rows)
        assert max(over for over, _, _ in rows) < 3.0, rows
        medians[phase_us] = statistics.median(settle for _, settle, _ in rows)
    assert max(medians.values()) < 2.9, medians
    assert abs(medians[25.0] - medians[300.0]) <= 0.2, medians
