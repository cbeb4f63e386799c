"""Fine mode: PI discretisation, anti-windup, clamp, rate limiter, 2-DOF feedforward.

Most tests run the FineLoop on ``test_firmware_fakes.FakeBoard``, whose plant is the
first-order model the 2-DOF controller itself uses; those isolate the controller's own
arithmetic. The ``*_on_the_virtual_board`` tests run the same FineLoop against the real
emulator (``virtual_board.VirtualBoard``: the chapter's fourth-order sub-step plant, DAC,
slew, stick/slip contact, interferometer) and judge it on the board's true position.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_firmware_fakes import FakeBoard

from firmware_py.board_port import COUNT_M, BoardPort, DriveDC
from firmware_py.feedforward import SubStepModel, plan_profile
from firmware_py.fine import MAX_DT_TICKS, RATE_MARGIN, FineConfig, FineLoop, FineOutput
from host.sim.lockstep import DirectBoardPort
from protocol.enums import FineController
from virtual_board import BoardConfig, VirtualBoard
from virtual_board.plant import SubStepPlant

TS = 50e-6
KP, KI = 383_749_529.0, 7_940.0
WINDOW = 2.48e-9


def closed_loop(loop: FineLoop, board: BoardPort, target: float, n: int,
                truth: Callable[[], float] | None = None) -> tuple[np.ndarray, np.ndarray, list[FineOutput]]:
    """Run ``n`` ticks: tick k exchanges the drive computed at k-1 (the BoardPort contract).
    ``truth`` gives the board's true position per tick (default: the fake's ``position``)."""
    position = truth if truth is not None else (lambda: board.position)  # type: ignore[attr-defined]
    s = board.exchange(0.0, None)
    loop.start(0.0, 0.0, s.counts * COUNT_M, s.voltage_v)
    loop.set_target(target)
    drive: DriveDC | None = None
    ts, xs, outs = [], [], []
    for k in range(1, n + 1):
        t = k * TS
        s = board.exchange(t, drive)
        out = loop.update(t, s.counts * COUNT_M, s.voltage_v)
        drive = DriveDC(out.volts, out.ramp_s)
        ts.append(t)
        xs.append(position())
        outs.append(out)
    return np.array(ts), np.array(xs), outs


def settle_time(ts: np.ndarray, xs: np.ndarray, target: float) -> float:
    """Time from the setpoint change (t = 0) until |x - target| <= WINDOW for good (inf: not settled)."""
    outside = np.nonzero(np.abs(xs - target) > WINDOW)[0]
    if len(outside) == 0:
        return 0.0
    return float(ts[outside[-1] + 1]) if outside[-1] + 1 < len(ts) else math.inf


@dataclass
class BoardRun:
    """A FineLoop step on the virtual board: per tick the time, the board's true position
    (w + x_sub, SPEC §6) and the loop's output; the board at the end."""

    ts: np.ndarray
    xs: np.ndarray
    outs: list[FineOutput]
    board: VirtualBoard
    max_slope_v_per_s: float

    def overshoot(self, target: float) -> float:
        """Largest excursion past ``target`` (the step starts at 0), m, >= 0."""
        return max(0.0, float(np.max((self.xs - target) * math.copysign(1.0, target))))


def board_closed_loop(cfg: FineConfig, target: float, n: int, *, noise_m: float, seed: int) -> BoardRun:
    """``closed_loop`` on a seeded VirtualBoard (default stage, watchdog off) through a
    BoardPort; tick k exchanges the drive computed at k-1."""
    board = VirtualBoard(replace(BoardConfig(), noise_rms_m=noise_m, watchdog_timeout_s=0.0), seed=seed)
    board.amplifier.take_max_rate()
    ts, xs, outs = closed_loop(FineLoop(cfg, TS), DirectBoardPort(board), target, n,
                               truth=lambda: board.contact.w + board.plant.x_sub())
    return BoardRun(ts, xs, outs, board, board.amplifier.take_max_rate())


def test_pi_discretisation_numbers() -> None:
    """u_k = Kp e_k + I_k, I_k = I_{k-1} + Kp Ki T (e_k + e_{k-1})/2 (Tustin)."""
    loop = FineLoop(FineConfig(), TS)
    loop.start(0.0, 0.0, 0.0, 0.0)  # e_{-1} = 0
    loop.set_target(1e-9)
    u = 0.0
    expected_i = 0.0
    e_prev = 0.0
    for k in range(1, 6):
        out = loop.update(k * TS, 0.0, u)  # position frozen: open-loop integrator check
        expected_i += KP * KI * TS * (1e-9 + e_prev) / 2
        e_prev = 1e-9
        assert out.p_v == pytest.approx(KP * 1e-9, rel=1e-12)
        assert out.i_v == pytest.approx(expected_i, rel=1e-12)
        assert out.volts == pytest.approx(KP * 1e-9 + expected_i, rel=1e-12)
        u = out.volts
    # first increment is half a sample (trapezoid from e = 0), then full samples
    assert expected_i == pytest.approx(KP * KI * TS * 1e-9 * 4.5)


def test_pi_uses_measured_interval() -> None:
    loop = FineLoop(FineConfig(), TS)
    loop.start(0.0, 1e-9, 0.0, 0.0)
    # bumpless start: I = v - Kp e; then a late tick integrates 1.5 T
    loop.update(1.5 * TS, 0.0, 0.0)
    assert loop.pi.integrator_v == pytest.approx(-KP * 1e-9 + KP * KI * 1.5 * TS * 1e-9)


def test_pi_step_100nm_chapter_gains() -> None:
    ts, xs, outs = closed_loop(FineLoop(FineConfig(), TS), FakeBoard(), 100e-9, 80)
    # first command: Kp * 100 nm + half a trapezoid step
    assert outs[0].volts == pytest.approx(KP * 100e-9 + KP * KI * TS * 50e-9, rel=1e-9)
    st_ = settle_time(ts, xs, 100e-9)
    assert 0.8e-3 <= st_ <= 1.1e-3  # measured 0.95 ms; acceptance is <= 1.5 ms
    assert xs.max() - 100e-9 < 2e-9  # overshoot
    assert abs(xs[-1] - 100e-9) < 0.5e-9
    assert max(abs(o.volts) for o in outs) < 110.0


def test_two_dof_step_100nm_settles_within_half_a_millisecond_without_slip() -> None:
    """On the fake, whose plant *is* the controller's model (first order, 0.947 nm/V,
    5,132 rad/s, no DAC; counts of 1.24 nm): shows that the planned profile
    alone carries the step, the feedback seeing only quantisation, and that the
    feedforward's steady level is target / model gain. It does not show the behaviour on
    the real plant (fourth order, other poles, DAC, contact): see
    ``test_two_dof_step_100nm_on_the_virtual_board``."""
    board = FakeBoard()
    cfg = FineConfig(controller=FineController.TWO_DOF)
    ts, xs, outs = closed_loop(FineLoop(cfg, TS), board, 100e-9, 40)
    assert settle_time(ts, xs, 100e-9) <= 0.5e-3
    assert xs.max() - 100e-9 < 1e-9
    assert board.slips == 0
    assert max(abs(o.volts) for o in outs) <= 145.0 + 1e-9
    # with an exact model the feedback only sees the 1.24 nm quantisation (Kp x 0.62 nm = 0.24 V)
    assert max(abs(o.p_v) + abs(o.i_v) for o in outs) < 1.0
    assert outs[-1].ff_v == pytest.approx(100e-9 / 0.947e-9)


def test_two_dof_residual_with_model_error() -> None:
    """10 % model gain error against the fake's exact first-order plant: the PI on the
    residual still converges, no slip. The same on the real plant:
    ``test_two_dof_with_model_error_on_the_virtual_board``."""
    board = FakeBoard()
    cfg = FineConfig(controller=FineController.TWO_DOF, model_gain_m_per_v=1.04e-9)
    ts, xs, _ = closed_loop(FineLoop(cfg, TS), board, 100e-9, 60)
    assert abs(xs[-1] - 100e-9) < 1e-9
    assert board.slips == 0


@pytest.mark.parametrize(("noise_m", "seed"), [(0.0, 0), (1e-9, 1), (1e-9, 2), (1e-9, 3)])
def test_two_dof_step_100nm_on_the_virtual_board(noise_m: float, seed: int) -> None:
    """The 2-DOF FineLoop against the real emulator, figures on the true position.

    Settles within 0.5 ms (measured 0.45 ms = the 8-tick profile + the one-tick drive
    delay, every seed) and no sooner than the rate-limited profile's 0.4 ms; twice as
    fast as the PI alone on the same board and seed (0.90-0.95 ms). Overshoot measured
    0.81 nm without noise, 0.74-1.01 nm with 1 nm RMS: below one count (1.24 nm) without
    noise, inside the on-target window with it. No slip, slope below the rate limit.
    Without noise the loop comes to rest within half a count (measured -0.20 nm), and the
    feedback adds at most 1.33 V to the feedforward's 143 V peak (< 2 V asserted; the PI
    alone needs 108 V): the first-order model explains the fourth-order plant."""
    target = 100e-9
    two_dof = board_closed_loop(FineConfig(controller=FineController.TWO_DOF), target, 200,
                                noise_m=noise_m, seed=seed)
    pi = board_closed_loop(FineConfig(), target, 200, noise_m=noise_m, seed=seed)
    settle = settle_time(two_dof.ts, two_dof.xs, target)
    assert 0.4e-3 <= settle <= 0.5e-3
    assert settle < settle_time(pi.ts, pi.xs, target)
    assert two_dof.overshoot(target) < (1.24e-9 if noise_m == 0.0 else WINDOW)
    assert two_dof.board.contact.slip_events == 0 and two_dof.board.contact.w == 0.0
    assert two_dof.max_slope_v_per_s <= FineConfig().rate_limit_v_per_s
    status = two_dof.board.status()
    assert status.max_abs_voltage_v <= 150.0 and status.clamp_count == 0
    assert abs(two_dof.xs[-1] - target) <= (0.62e-9 if noise_m == 0.0 else WINDOW)
    if noise_m == 0.0:
        assert max(abs(o.p_v) + abs(o.i_v) for o in two_dof.outs) < 2.0
    assert two_dof.outs[-1].ff_v == pytest.approx(target / FineConfig().model_gain_m_per_v)


def test_two_dof_with_model_error_on_the_virtual_board() -> None:
    """Model gain 1.04 nm/V against the plant's 0.947 (+10 %): the feedforward falls 9 %
    short, the PI on the residual makes it up. Measured (no noise): settles in 0.65 ms,
    overshoot 0.05 nm, at rest -0.19 nm, no slip."""
    target = 100e-9
    run = board_closed_loop(FineConfig(controller=FineController.TWO_DOF, model_gain_m_per_v=1.04e-9),
                            target, 200, noise_m=0.0, seed=0)
    assert settle_time(run.ts, run.xs, target) <= 1.0e-3
    assert run.overshoot(target) < 1.24e-9
    assert abs(run.xs[-1] - target) <= 0.62e-9
    assert run.board.contact.slip_events == 0
    assert run.max_slope_v_per_s <= FineConfig().rate_limit_v_per_s


def test_rate_limit_disabled_sends_bare_jumps_that_slip() -> None:
    board = FakeBoard()
    cfg = FineConfig(rate_limit_enabled=False)
    _, _, outs = closed_loop(FineLoop(cfg, TS), board, 100e-9, 5)
    assert outs[0].ramp_s == 0.0 and outs[0].volts > 35.0
    assert board.slips >= 1


def test_clamp_and_anti_windup() -> None:
    """Unreachable target: clamped at the limit; the integrator stops (conditional
    integration), so the output leaves saturation as soon as the error reverses."""
    loop = FineLoop(FineConfig(voltage_limit_v=100.0), TS)
    board = FakeBoard()
    ts, xs, outs = closed_loop(loop, board, 1e-6, 200)
    assert max(abs(o.volts) for o in outs) == pytest.approx(100.0)
    assert outs[-1].saturated
    i_end = outs[-1].i_v
    assert abs(i_end) <= 100.0
    # integrator frozen while clamped against a growing demand
    assert outs[-1].i_v == pytest.approx(outs[-50].i_v)
    # now ask for a reachable point: output leaves the clamp at once
    loop.set_target(50e-9)
    s = board.exchange(201 * TS, DriveDC(outs[-1].volts, TS))
    out = loop.update(201 * TS, s.counts * COUNT_M, s.voltage_v)
    assert out.volts < 100.0 and not out.saturated


def test_fine_loop_start_is_bumpless() -> None:
    for kind in FineController:
        loop = FineLoop(FineConfig(controller=kind), TS)
        loop.start(0.0, 40e-9, 40e-9, 42.0)
        out = loop.update(TS, 40e-9, 42.0)
        assert out.volts == pytest.approx(42.0, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    kind=st.sampled_from(list(FineController)),
    rate=st.floats(1e4, 1.5e6),
    targets=st.lists(st.floats(-200e-9, 200e-9), min_size=1, max_size=4),
    noise=st.floats(0.0, 20e-9),
    seed=st.integers(0, 1000),
)
def test_rate_limit_never_exceeded(kind: FineController, rate: float, targets: list[float], noise: float,
                                   seed: int) -> None:
    """|u_k - v_k| <= R dt_k (the real interval, clamped to MAX_DT_TICKS ticks) and a ramp at
    <= R for every command, whatever the targets and the sensor do."""
    rng = np.random.default_rng(seed)
    loop = FineLoop(FineConfig(controller=kind, rate_limit_v_per_s=rate), TS)
    board = FakeBoard()
    s = board.exchange(0.0, None)
    loop.start(0.0, 0.0, 0.0, 0.0)
    drive: DriveDC | None = None
    k = 0
    t_prev = 0.0
    for tgt in targets:
        loop.set_target(tgt)
        for _ in range(15):
            k += 1
            t = k * TS * (1.0 + 0.2 * rng.random() - 0.1)  # jittered instants
            t = max(t, board.t + 1e-9)
            s = board.exchange(t, drive)
            x = s.counts * COUNT_M + noise * rng.standard_normal()
            out = loop.update(t, x, s.voltage_v)
            assert abs(out.volts) <= 150.0
            # (+ 1e-12 V: the difference of two voltages near 150 V carries ~1e-14 V of
            # rounding, which matters when the interval is a nanosecond, as it is here when
            # a jittered instant falls before the board's time)
            change = abs(out.volts - s.voltage_v)
            assert change <= rate * min(t - t_prev, MAX_DT_TICKS * TS) * RATE_MARGIN * (1 + 1e-12) + 1e-12
            assert out.ramp_s >= TS and change <= rate * out.ramp_s * (1 + 1e-12) + 1e-12
            t_prev = t
            drive = DriveDC(out.volts, out.ramp_s)
    # the board saw no piece steeper than the limit
    assert all(abs(r) <= rate * (1 + 1e-9) for _, h, _, r in board.pieces if h > 0)
    assert board.slips == 0


@settings(max_examples=80, deadline=None)
@given(
    u0=st.floats(-140.0, 140.0),
    target=st.floats(-145e-9, 145e-9),
    rate=st.floats(1e5, 1.5e6),
)
def test_profile_respects_limits_and_lands_exactly(u0: float, target: float, rate: float) -> None:
    """The planner's own contract, checked with its own model (SubStepModel.advance): rate
    and voltage limits hold and the *model* lands exactly. Whether the real plant lands is
    ``test_profile_lands_the_real_plant``."""
    model = SubStepModel(0.947e-9, 5_132.0)
    m0 = model.gain_m_per_v * u0  # at rest
    samples, exact = plan_profile(model, u0, m0, target, TS, rate, 145.0, max_ticks=100)
    prev = u0
    m, v = m0, u0
    for u in samples:
        assert abs(u) <= 145.0 + 1e-9
        assert abs(u - prev) <= rate * TS * (1 + 1e-9) + 1e-12
        m, v = model.advance(m, v, u, TS, TS)
        prev = u
    if exact:
        assert m == pytest.approx(target, abs=1e-13)
        assert (samples[-1] if samples else u0) == pytest.approx(target / 0.947e-9, abs=1e-6)
    else:
        assert abs(target / 0.947e-9) > 145.0 or len(samples) >= 1


@settings(max_examples=60, deadline=None)
@given(
    u0=st.floats(-140.0, 140.0),
    target=st.floats(-145e-9, 145e-9),
    rate=st.floats(1e5, 1.5e6),
)
def test_profile_lands_the_real_plant(u0: float, target: float, rate: float) -> None:
    """The profile planned on the first-order model, played open loop into the real
    fourth-order sub-step plant (at rest at u0) as the board plays it (one linear ramp per
    tick): one tick after the profile ends x_sub is within 0.01 nm of the target, and at
    rest within 0.002 nm. The residue is the model's: the plant's static gain 0.946991
    nm/V against 0.947 (1.3 pm at 145 V) and its fast poles (-194,086 rad/s: e^-9.7 of
    their lag left after a tick). Measured over 3000 random draws: 0.0036 nm and 0.0013
    nm; at the profile's last sample itself the lag is up to 0.18 nm."""
    model = SubStepModel(0.947e-9, 5_132.0)
    samples, exact = plan_profile(model, u0, model.gain_m_per_v * u0, target, TS, rate, 145.0, max_ticks=100)
    plant = SubStepPlant()
    plant.advance(0.05, u0)  # 256 time constants: at rest at u0
    prev = u0
    for u in samples:
        plant.advance(TS, prev, (u - prev) / TS)
        prev = u
    plant.advance(TS, prev)
    if exact:
        assert abs(plant.x_sub() - target) <= 0.01e-9
        plant.advance(0.02, prev)
        assert abs(plant.x_sub() - target) <= 0.002e-9
    else:  # the fallback ramp: to the voltage limit if the target is beyond it, else to U_ss
        u_ss = target / model.gain_m_per_v
        assert prev == pytest.approx(math.copysign(min(abs(u_ss), 145.0), u_ss))


def test_a_two_dof_setpoint_plans_without_numpy_in_the_tick() -> None:
    """The planner runs in the firmware's tick at every 2-DOF setpoint. It once imported
    numpy there: the first 2-DOF move of a firmware process (which never loads numpy) stalled
    its loop ~0.25 s, and each plan cost 130-240 us of a 500 us tick at 2 kHz. In a fresh
    interpreter: a 2 kHz 2-DOF loop plans 100 nm, steps through it, and numpy is still not
    loaded; the plan is the rise-hold-fall of the module docstring, landing on the model."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from firmware_py.fine import FineConfig, FineLoop\n"
        "from protocol.enums import FineController\n"
        "loop = FineLoop(FineConfig(controller=FineController.TWO_DOF), 5e-4)\n"
        "loop.start(0.0, 0.0, 0.0, 0.0)\n"
        "loop.set_target(100e-9)\n"
        "n = len(loop._profile)\n"
        "v = [loop.step(k * 5e-4, 0.0, 0.0) for k in range(1, 6)]\n"
        "print(n, 'numpy' in sys.modules, loop._ff_cmd)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    n, numpy_loaded, ff_final = r.stdout.split()
    assert numpy_loaded == "False"
    assert int(n) == 2  # 100 nm at 2 kHz: rise, then fall to the static voltage, 1 ms
    assert float(ff_final) == pytest.approx(100e-9 / 0.947e-9, abs=1e-9)


def test_switching_the_delay_compensation_carries_no_stale_prediction() -> None:
    """The prediction z comes from the ideal path (the commands' own history, kept whether
    ``fine.delay_comp`` is on or off) and from the model on the board's path up to the
    sample. It once came from a state that was not kept up while off, and switched on again
    it started from the z of before (a stale bump). Now: 3 ticks with the board not following
    build z up; off, it is gone (the measured position itself); on again with the board
    holding the last command, z is the stage's lag behind the model and decays to 0 as the
    stage settles (the model's 195 us time constant), nothing left from before."""
    cfg = FineConfig(kp_v_per_m=5e8, ki_per_s=2000.0)
    loop = FineLoop(cfg, 5e-4)
    loop.start(0.0, 0.0, 0.0, 0.0)
    loop.set_target(100e-9)
    t = 0.0
    for _ in range(3):  # the board never follows: 3 ticks of pending voltage build z up
        t += 5e-4
        out = loop.update(t, 0.0, 0.0)
    assert out.error_m < 100e-9 - 10e-9  # z > 10 nm: the loop counts the commands in flight
    loop.configure(replace(cfg, delay_comp=False))
    t += 5e-4
    out = loop.update(t, 20e-9, 0.0)
    assert out.error_m == 100e-9 - 20e-9  # off: the measured position itself
    loop.configure(cfg)
    zs = []
    for _ in range(12):  # the board at the last command (the clamp, 150 V), held
        t += 5e-4
        out = loop.update(t, 20e-9, loop.last_volts)
        assert out.volts == 150.0 and out.saturated
        zs.append((100e-9 - 20e-9) - out.error_m)
    assert 0.0 < zs[0] < 0.947e-9 * 150.0  # the lag: positive, less than the whole step
    assert all(b < a for a, b in zip(zs, zs[1:], strict=False) if a > 1e-15), zs  # decaying
    assert abs(zs[-1]) < 1e-13, zs  # settled: the measured position itself


def test_substep_model_is_exact_for_ramps() -> None:
    model = SubStepModel(0.947e-9, 5_132.0)
    m, _ = model.advance(0.0, 0.0, 100.0, 100e-6, 300e-6)
    # fine explicit integration as the reference
    x, dt = 0.0, 1e-8
    for i in range(30_000):
        t = (i + 0.5) * dt
        u = min(100.0, 1e6 * t)
        x += dt * 5_132.0 * (0.947e-9 * u - x)
    assert m == pytest.approx(x, rel=1e-5)
    assert math.isclose(model.advance(1e-9, 5.0, 5.0, 0.0, 0.0)[0], 1e-9)


@pytest.mark.parametrize("kind", list(FineController))
def test_step_is_update_without_the_output_object(kind: FineController) -> None:
    """The firmware's per-tick ``step`` computes exactly what ``update`` returns; the
    FineOutput is built on demand from the last step (and None before the first)."""
    cfg = FineConfig(controller=kind, voltage_limit_v=120.0)
    a, b = FineLoop(cfg, TS), FineLoop(cfg, TS)
    assert a.last_output() is None
    board = FakeBoard(noise_m=2e-9, seed=5)
    s = board.exchange(0.0, None)
    for loop in (a, b):
        loop.start(0.0, 0.0, s.counts * COUNT_M, s.voltage_v)
        loop.set_target(80e-9)
    for k in range(1, 120):
        if k == 60:
            for loop in (a, b):
                loop.set_target(1e-6)  # beyond the reach: clamp and anti-windup
        x, v = s.counts * COUNT_M, s.voltage_v
        out = a.update(k * TS, x, v)
        volts = b.step(k * TS, x, v)
        assert volts == out.volts and b.ramp_s == out.ramp_s and b.saturated == out.saturated
        assert b.last_output() == out == a.last_output()
        s = board.exchange(k * TS, DriveDC(volts, b.ramp_s))
    assert out.saturated
