"""Timing-jitter tests (issue 11, item 5; the design card's third user), in deterministic,
seeded lock-step: injected tick jitter (0-40 % of the period), missed ticks (1 %, 5 %) and
stalls (10 ms, 50 ms; and past the board's watchdog). What must still hold, judged on the
board's true position (SPEC §6): the target is reached; the fine loop never slips; coarse
never overshoots by more than one step; a fault is raised only for a stall longer than the
board's link watchdog (0.3 s; the firmware's own board-link timeout, 0.2 s, watches the
samples, and a stalled firmware's next sample is valid).

Why these hold (issue 11, item 4): the fine limiter is in V/s of real time with the
interval clamped to two ticks (``firmware_py.fine``), and a coarse drive is a lease of at
most the periods the remaining error needs (``firmware_py.firmware``, "Lease";
``virtual_board.board``), so a late tick or a stall costs time, never position.

Moves are short (a 100 nm fine step, a 30 um coarse move with its hand-over to fine), so
the file runs in a few seconds.
"""

from __future__ import annotations

from typing import Any

import pytest

from firmware_py.clocks import VirtualClock
from firmware_py.fine import MAX_DT_TICKS, RATE_MARGIN, FineConfig, FineLoop
from host.sim.lockstep import run_moves
from virtual_board import BoardConfig

CFG = BoardConfig()
#: one full coarse step of this stage at its largest: alpha (150 V - U0) x (1 + the friction
#: map's peak variation) = 198 nm (the board model's numbers, not the firmware's)
STEP_M = CFG.alpha_m_per_v * (CFG.v_limit_v - CFG.u0_v) * (1.0 + CFG.friction_variation)
#: the on-target window, +-2 counts (SPEC §6)
WINDOW_NM = 2.48
#: the firmware's default fine.rate_limit (V/s)
LIMITER_V_PER_S = 1.0e6
#: Fig. 1.12's accuracy for the 100 nm step: the overshoot bound in fine mode (nm)
FINE_OVERSHOOT_NM = 5.0
TICK_S = 1.0 / 20_000.0

FINE = [100e-9]
COARSE = [30e-6]
MOVES = {"fine": FINE, "coarse": COARSE}


def _check(report: dict[str, Any], kind: str) -> dict[str, Any]:
    """What must hold whatever the timing: reached on truth, no fault, no fine-mode slip,
    and the overshoot bound of the kind of move. Returns the target's row."""
    (row,) = report["targets"]
    assert row["reached"], row
    assert abs(row["final_error_nm"]) <= WINDOW_NM, row
    assert report["faults"] == 0 and report["fault_reason"] == "", report
    assert report["fine_slip_events"] == 0
    assert 0.0 < report["max_fine_slew_v_per_s"] <= LIMITER_V_PER_S
    assert report["board_clamp_count"] == 0 and report["max_abs_voltage_v"] <= 150.0
    if kind == "fine":
        assert row["overshoot_nm"] <= FINE_OVERSHOOT_NM, row
    else:
        assert row["overshoot_nm"] <= STEP_M * 1e9, row
    return row


@pytest.mark.parametrize("kind", ["fine", "coarse"])
@pytest.mark.parametrize("jitter", [0.0, 0.1, 0.2, 0.4])
def test_tick_jitter(jitter: float, kind: str) -> None:
    """Uniform lateness in [0, jitter) of the period on every tick."""
    report, _ = run_moves(MOVES[kind], seed=11, jitter=jitter)
    row = _check(report, kind)
    assert report["missed_ticks"] == 0  # jitter below one period never skips a slot
    if kind == "fine":
        # settle time: the chapter's 0.9 ms (test_closed_loop) plus at most a few late ticks
        assert row["settle_time_ms"] <= 0.9 + 0.15


@pytest.mark.parametrize("kind", ["fine", "coarse"])
@pytest.mark.parametrize("missed_rate", [0.01, 0.05])
def test_missed_ticks(missed_rate: float, kind: str) -> None:
    """A random share of the ticks comes a whole period late: the slot after it is skipped
    (counted, never caught up in a burst)."""
    report, _ = run_moves(MOVES[kind], seed=12, missed_tick_rate=missed_rate)
    row = _check(report, kind)
    # the executive skipped about that share of the slots it scheduled (and counted them)
    assert 0.3 * missed_rate * report["ticks"] <= report["missed_ticks"] <= 2.5 * missed_rate * report["ticks"] + 2
    if kind == "fine":
        assert row["settle_time_ms"] <= 1.2


def _stall_instant(kind: str, seed: int, remaining_m: float) -> float:
    """Board time (s) at which the unstalled run of the same seed first comes within
    ``remaining_m`` of the target (fine: 0.3 ms after the setpoint, mid-transient, where
    the loop's demand is largest)."""
    report, trace = run_moves(MOVES[kind], seed=seed, trace_every=1)
    assert trace is not None and report["targets"][0]["reached"]
    target = MOVES[kind][0]
    for t, x, r in zip(trace.t_s, trace.position_m, trace.target_m, strict=True):
        if r != target:  # (NaN) before the setpoint change
            continue
        if kind == "fine":
            return t + 0.3e-3
        if abs(target - x) <= remaining_m:
            return t
    raise AssertionError("the run never got there")


@pytest.mark.parametrize(("kind", "remaining_m"), [("fine", 0.0), ("coarse", 5e-6), ("coarse", 1e-6)],
                         ids=["fine-mid-step", "coarse-5um-left", "coarse-1um-left"])
@pytest.mark.parametrize("stall_s", [10e-3, 50e-3])
def test_stall_shorter_than_the_watchdog(stall_s: float, kind: str, remaining_m: float) -> None:
    """The firmware gets no CPU for 10 or 50 ms mid-move; the board runs alone on the last
    drive. Fine: the held DC level cannot move the stage, and after the stall the loop
    resumes at its designed rate (before the limiter was in V/s of real time, the
    integrator's 10 ms of error went out at once: 17-23 nm of overshoot). Coarse, 5 or
    1 um from the target: the drive's lease parks the sawtooth at 0 V short of the target
    (before, the board stepped on for its 100-period lease: 13-17 um past the target).
    Nothing faults; the move is only later."""
    t_stall = _stall_instant(kind, 13, remaining_m)
    report, _ = run_moves(MOVES[kind], seed=13, stalls=((t_stall, stall_s),))
    row = _check(report, kind)
    # the stall happened: about stall_s of slots were missed (and counted)
    assert report["missed_ticks"] >= round(stall_s / TICK_S) - 2
    if kind == "fine":
        assert row["settle_time_ms"] >= stall_s * 1e3  # it settled after the stall, not before
    else:
        assert report["board_lease_pauses"] >= 1  # the board parked at the lease's end


@pytest.mark.parametrize(("kind", "remaining_m"), [("fine", 0.0), ("coarse", 5e-6)], ids=["fine", "coarse"])
@pytest.mark.parametrize("stall_s", [0.25, 0.4])
def test_a_fault_only_for_a_stall_longer_than_the_board_watchdog(stall_s: float, kind: str,
                                                                 remaining_m: float) -> None:
    """0.25 s (longer than the firmware's 0.2 s board-link timeout, shorter than the board's
    0.3 s watchdog): no fault, the move completes. 0.4 s: the board's watchdog ramps the
    output to 0 V (no slip) and latches; the firmware comes back to that and faults with
    BOARD_FAULT, never resuming the move silently. Either way no slip in fine mode and no
    coarse overshoot beyond a step: the lease parked the generator short of the target."""
    t_stall = _stall_instant(kind, 14, remaining_m)
    report, _ = run_moves(MOVES[kind], seed=14, stalls=((t_stall, stall_s),))
    watchdog_s = CFG.watchdog_timeout_s
    assert 0.2 < watchdog_s < 0.4
    if stall_s < watchdog_s:
        _check(report, kind)
        return
    (row,) = report["targets"]
    assert not row["reached"]  # the firmware faulted: nothing finishes the move
    assert report["faults"] == 1 and report["fault_reason"] == "board_fault"
    assert report["fine_slip_events"] == 0 and report["max_abs_voltage_v"] <= 150.0
    assert row["overshoot_nm"] <= (FINE_OVERSHOOT_NM if kind == "fine" else STEP_M * 1e9), row


def test_a_starved_firmware_still_finishes_a_coarse_move_on_its_leases() -> None:
    """A 2 kHz firmware gets 0.5 ms of CPU in every 5.5 ms (a 5 ms stall each time, longer than
    the 4 ms lease horizon, far shorter than the board's watchdog), all through a 1 mm move:
    at every tick it sees the board parked at the end of a lease, and the leased periods
    step the stage between two ticks. Before, no such period counted (the sample before
    showed none in progress), and the stall guard failed the moving stage with MOVE_NO_STEPS
    0.2 s in, 267 um along; four CPU burners on a shared host did the same to a process
    stack (1 move in 8). Now the move completes, judged on truth, with no fault and no overshoot beyond a
    step (the leases park the sawtooth short of the target)."""
    stalls = [(1e-3 + k * 5.5e-3, 5e-3) for k in range(1000)]
    report, _ = run_moves([1e-3], tick_hz=2_000.0, seed=15, stalls=stalls)
    (row,) = report["targets"]
    # _check's bounds, but the fine slew's: the last coarse step lands inside the window
    # here, and the fine loop, handed a settled stage, need not move the output at all
    assert row["reached"] and row["failed"] == "", row
    assert abs(row["final_error_nm"]) <= WINDOW_NM and row["overshoot_nm"] <= STEP_M * 1e9, row
    assert report["faults"] == 0 and report["fault_reason"] == "", report
    assert report["fine_slip_events"] == 0 and report["max_fine_slew_v_per_s"] <= LIMITER_V_PER_S
    assert report["board_clamp_count"] == 0 and report["max_abs_voltage_v"] <= 150.0
    assert report["missed_ticks"] >= 0.8 * row["settle_time_ms"] * 1e-3 * 2_000.0  # mostly stalled
    assert report["board_lease_pauses"] >= 100  # and the board parked at a lease's end, again and again


def test_virtual_clock_stalls_are_deterministic_and_validated() -> None:
    """A stall delays the first tick due at or after its start to its end, once; the jitter
    and missed-tick draws are unchanged by it."""
    period = 50_000  # ns at 20 kHz

    def starts(stalls: tuple[tuple[float, float], ...]) -> list[int]:
        clock = VirtualClock(20_000.0, jitter=0.3, seed=5, missed_rate=0.1, stalls=stalls)
        return [clock.wait_until(k * period) for k in range(200)]

    plain, stalled = starts(()), starts(((2.0e-3, 1.0e-3),))
    assert starts(((2.0e-3, 1.0e-3),)) == stalled  # deterministic
    k = next(i for i, t in enumerate(plain) if t >= 2_000_000)
    assert stalled[:k] == plain[:k]
    assert stalled[k] == max(plain[k], 3_000_000)  # the first tick at or after the start waits
    assert stalled[k + 40:] == [max(a, b) for a, b in zip(plain[k + 40:], stalled[k + 40:], strict=True)]
    for bad in [((-1.0, 1e-3),), ((0.0, 0.0),), ((0.0, 61.0),), ((float("nan"), 1e-3),), ((1.0,),)]:
        with pytest.raises(ValueError, match="stall"):
            VirtualClock(20_000.0, stalls=bad)  # type: ignore[arg-type]


def test_fine_limiter_is_in_volts_per_second_of_real_time() -> None:
    """The limiter grants R x (real interval), clamped to two ticks, and ramps any change
    at <= R: a tick 50 % late moves 1.5 R T (the drive is not slower than designed), a tick
    after a 10 ms stall at most 2 R T (no burst), and the integrator adds two ticks' worth
    of the error, not the stall's (no windup across the gap)."""
    rate = 2e5  # V/s: R T = 10 V at 20 kHz, so a 100 nm error (38 V of P) is rate-limited
    loop = FineLoop(FineConfig(rate_limit_v_per_s=rate), TICK_S)
    r = rate * RATE_MARGIN
    kp, ki = loop.pi.kp, loop.pi.ki

    def first_command(dt_s: float, error_m: float) -> tuple[float, float, float]:
        """(command V, ramp s, integrator V) of the first tick after a step of ``error_m``
        that came ``dt_s`` after the loop's start."""
        loop.start(0.0, 0.0, 0.0, 0.0)
        loop.set_target(error_m)
        u = loop.step(dt_s, 0.0, 0.0)
        out = loop.last_output()
        assert out is not None
        return u, loop.ramp_s, out.i_v

    u1, ramp1, _ = first_command(TICK_S, 100e-9)
    assert u1 == pytest.approx(r * TICK_S) and ramp1 == pytest.approx(TICK_S)
    u15, ramp15, _ = first_command(1.5 * TICK_S, 100e-9)
    assert u15 == pytest.approx(1.5 * r * TICK_S)  # late: the real interval's voltage
    assert u15 / ramp15 == pytest.approx(r)  # ... ramped at R, not squeezed into one tick
    u_stall, ramp_stall, _ = first_command(200 * TICK_S, 100e-9)
    assert u_stall == pytest.approx(MAX_DT_TICKS * r * TICK_S)  # a stall: no burst
    assert u_stall / ramp_stall == pytest.approx(r) and r < CFG.stick_limit_v_per_s
    # a 10 nm error (3.8 V of P, below the limit): the integrator takes two ticks of it
    # (Tustin from the error before the setpoint change, 0, to e), not the 10 ms stall's
    # 150 V
    e = 10e-9
    u_small, _, i_small = first_command(200 * TICK_S, e)
    assert i_small == pytest.approx(kp * ki * MAX_DT_TICKS * TICK_S * 0.5 * (e + 0.0))
    assert u_small == pytest.approx(kp * e + i_small)  # not limited: all of it goes out
