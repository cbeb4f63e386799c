"""Closed-loop acceptance (issue 4) in deterministic lock-step: firmware and board over the
in-process protocol link, default noise 1 nm RMS, figures on the true position (SPEC §6)."""

from __future__ import annotations

import json
import random
from typing import Any

import pytest

from firmware_py.firmware import Phase
from host.sim.lockstep import build_lockstep, run_moves
from host.sim.metrics import segment_timeout_s
from protocol.enums import ErrorCode, Mode, StatusFlag
from virtual_board import BoardConfig

LIMITER_V_PER_S = 1.0e6  # the firmware's default fine.rate_limit


#: the chapter's PI answers a 100 nm step with Kp x 100 nm = 38.4 V before any integration
FIRST_PI_COMMAND_V = 383_749_529.0 * 100e-9


def _check_arrivals(report: dict[str, Any], *, coarse: bool) -> None:
    """Every target reached with |final error| <= 2.5 nm, both on the board's true position
    (SPEC §6: the tracker is fed w + x_sub). With the +-2.48 nm window a reached target
    implies the 2.5 nm bound; the figures that do not follow from ``reached`` are the
    voltage ones: the board's own record of its largest |output| (kept by the amplifier
    on every piece it produces) stays within the +-150 V clamp, the firmware never asked
    the board for more (the board counts every clamped command), and the record is live:
    a coarse move runs its sawtooth at exactly the clamp, a fine step at least at the PI's
    first command. The hold after the on-target flag is checked on the true position by
    :func:`test_on_target_flag_agrees_with_the_true_position`."""
    for r in report["targets"]:
        assert r["reached"], r
        assert abs(r["final_error_nm"]) <= 2.5, r
    assert report["board_clamp_count"] == 0
    if coarse:
        assert report["max_abs_voltage_v"] == 150.0
    else:
        assert FIRST_PI_COMMAND_V < report["max_abs_voltage_v"] <= 150.0


def _check_fine_step(report: dict[str, Any], settle_ms: float = 1.5) -> None:
    _check_arrivals(report, coarse=False)
    (r,) = report["targets"]
    assert r["settle_time_ms"] <= settle_ms
    assert r["overshoot_nm"] <= 5.0
    assert report["fine_slip_events"] == 0
    assert 0.0 < report["max_fine_slew_v_per_s"] <= LIMITER_V_PER_S


def test_100nm_step_with_the_chapters_gains() -> None:
    report, _ = run_moves([100e-9], seed=1)
    _check_fine_step(report)
    # the chapter's PI settles in ~0.9 ms (Fig. 1.12a is "quasi-instantaneous")
    assert report["targets"][0]["settle_time_ms"] == pytest.approx(0.9, abs=0.15)


def test_without_the_rate_limiter_the_board_slips() -> None:
    report, _ = run_moves([100e-9], seed=1, rate_limit=False)
    assert report["fine_slip_events"] > 0
    assert report["max_fine_slew_v_per_s"] > BoardConfig().stick_limit_v_per_s


def test_100nm_step_with_tick_jitter() -> None:
    report, _ = run_moves([100e-9], seed=2, jitter=0.2)
    _check_fine_step(report)


def test_two_dof_fine_controller_settles_in_half_a_millisecond() -> None:
    report, _ = run_moves([100e-9], seed=1, fine_controller="2dof")
    _check_fine_step(report, settle_ms=0.5)


@pytest.mark.parametrize("controller", ["uf", "bc"])
def test_coarse_moves_1mm_and_minus_3mm(controller: str, record_property: pytest.RecordProperty) -> None:
    report, _ = run_moves([1e-3, -3e-3], controller=controller, seed=3)
    _check_arrivals(report, coarse=True)
    for r in report["targets"]:
        assert r["efficiency"] >= 0.8
    # exactly one coarse -> fine hand-over per arrival, never back: no hunting
    assert report["handovers_to_fine"] == 2
    assert report["handovers_to_coarse"] == 0
    assert report["fine_slip_events"] == 0
    for r in report["targets"]:
        record_property(f"{controller}_{r['target_nm']:.0f}nm_settle_ms", r["settle_time_ms"])
        record_property(f"{controller}_{r['target_nm']:.0f}nm_final_error_nm", r["final_error_nm"])


def test_breguet_clavel_compared_with_uf() -> None:
    """Both laws reach 1 mm; B-C steps full size to the end, U/f shrinks its steps. We record
    the comparison: with the firmware's step prediction both arrive within 1 % of each other."""
    uf, _ = run_moves([1e-3], controller="uf", seed=4)
    bc, _ = run_moves([1e-3], controller="bc", seed=4)
    _check_arrivals(uf, coarse=True)
    _check_arrivals(bc, coarse=True)
    a, b = uf["targets"][0], bc["targets"][0]
    assert b["settle_time_ms"] == pytest.approx(a["settle_time_ms"], rel=0.01)


@pytest.mark.slow
def test_ten_seeded_random_targets_within_5mm_all_reached() -> None:
    rng = random.Random(2026)
    targets = [rng.uniform(-5e-3, 5e-3) for _ in range(10)]
    report, _ = run_moves(targets, seed=5)
    assert len(report["targets"]) == 10
    _check_arrivals(report, coarse=True)
    assert report["handovers_to_coarse"] == 0 and report["fine_slip_events"] == 0


def test_same_seed_gives_identical_json() -> None:
    a, _ = run_moves([100e-9, 20e-6], seed=7, jitter=0.1)
    b, _ = run_moves([100e-9, 20e-6], seed=7, jitter=0.1)
    c, _ = run_moves([100e-9, 20e-6], seed=8, jitter=0.1)
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    assert json.dumps(a, sort_keys=True) != json.dumps(c, sort_keys=True)


@pytest.mark.parametrize(("target", "seed"), [(100e-9, 1), (20e-6, 3)])  # a fine step / a coarse move
def test_on_target_flag_agrees_with_the_true_position(target: float, seed: int) -> None:
    """The firmware raises ON_TARGET from its noisy interferometer reading; judged on the
    board's true position it is within 2.5 nm when the flag rises and stays there for a
    20 ms hold, without slipping, and the board never output (or was asked for) more
    than 150 V. Measured (seeds as here): |e| at the flag 1.03 nm / 0.32 nm, over the hold
    at most 1.17 nm / 0.87 nm."""
    with build_lockstep(seed=seed) as stack:
        fw, board, ex = stack.firmware, stack.board, stack.executive
        assert fw.set_mode(Mode.AUTO) is ErrorCode.OK
        ex.run(20)
        assert fw.move_abs(target) is ErrorCode.OK
        for _ in range(int(segment_timeout_s(target) * 20_000)):
            ex.run(1)
            if fw.status().flags & StatusFlag.ON_TARGET:
                break
        else:
            pytest.fail("no ON_TARGET within the SPEC §6 segment timeout")
        errors_m = [target - (board.contact.w + board.plant.x_sub())]
        w, slips = board.contact.w, board.contact.slip_events
        for _ in range(400):  # 20 ms of hold
            ex.run(1)
            errors_m.append(target - (board.contact.w + board.plant.x_sub()))
        assert max(abs(e) for e in errors_m) <= 2.5e-9
        assert board.contact.w == w and board.contact.slip_events == slips
        assert fw.status().flags & StatusFlag.ON_TARGET
        status = board.status()
        assert status.clamp_count == 0
        assert FIRST_PI_COMMAND_V < status.max_abs_voltage_v <= 150.0


@pytest.mark.parametrize("when_ms", [0.3, 150.0])  # mid fine step / mid coarse move
def test_emergency_stop_mid_move(when_ms: float) -> None:
    target = 100e-9 if when_ms < 1 else 1e-3
    with build_lockstep(seed=9) as stack:
        fw, board, ex = stack.firmware, stack.board, stack.executive
        assert fw.set_mode(Mode.AUTO) is ErrorCode.OK
        ex.run(20)
        assert fw.move_abs(target) is ErrorCode.OK
        ex.run(int(when_ms * 20))
        assert abs(board.amplifier.v) > 10.0  # the stop really starts from a driven output
        slips_before = board.contact.slip_events
        board.amplifier.take_max_rate()
        assert fw.estop() is ErrorCode.OK
        ex.run(400)  # 20 ms
        assert board.amplifier.v == 0.0
        assert board.amplifier.take_max_rate() <= board.config.stick_limit_v_per_s
        assert board.contact.slip_events == slips_before
        st = fw.status()
        assert st.mode is Mode.FAULT and st.flags & StatusFlag.FAULT and st.flags & StatusFlag.ESTOP
        assert fw.move_abs(0.0) is ErrorCode.FAULT_ACTIVE
        assert fw.status().mode is Mode.FAULT  # nothing half-applied
        assert fw.clear_fault() is ErrorCode.OK
        assert fw.set_mode(Mode.AUTO) is ErrorCode.OK
        assert fw.move_abs(board.contact.w + 50e-9) is ErrorCode.OK
        ex.run(100)
        assert fw.phase in (Phase.FINE, Phase.FINE_WAIT)


def test_sim_move_cli_json_and_plot(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:  # type: ignore[no-untyped-def]
    from host.cli import main

    png = tmp_path / "step.png"
    assert main(["sim", "move", "--target", "100nm", "--seed", "1", "--json", "--plot", str(png)]) == 0
    data = json.loads(capsys.readouterr().out)
    (r,) = data["targets"]
    assert set(r) >= {"target_nm", "reached", "settle_time_ms", "overshoot_nm", "final_error_nm",
                      "move_time_ms", "efficiency"}
    assert set(data) >= {"max_abs_voltage_v", "max_fine_slew_v_per_s", "fine_slip_events", "faults"}
    assert r["target_nm"] == pytest.approx(100.0)
    _check_arrivals(data, coarse=False)
    assert png.stat().st_size > 10_000
    assert main(["sim", "move", "--target", "300mm"]) == 2
    assert "outside" in capsys.readouterr().err


def test_a_lockstep_stack_below_10_khz_runs_the_gains_designed_for_its_rate() -> None:
    """One tick rate, one controller: the in-process lock-step stack (and ``sim move``) gets
    the gains ``stickslip up --lockstep --tick-hz`` gives its firmware. With the chapter's
    20 kHz gains a 100 nm step at 2 kHz overshot by 31 nm and settled in 10 ms."""
    from host.analysis.gains import DESIGNED_GAINS
    from protocol.params import param

    kp, ki = DESIGNED_GAINS[(2_000.0, 0)]
    with build_lockstep(tick_hz=2_000.0) as stack:
        assert (stack.firmware.params["fine.kp"], stack.firmware.params["fine.ki"]) == (kp, ki)
    with build_lockstep(tick_hz=2_000.0, params={param("fine.kp").id: 2e8}) as stack:  # by id: the caller's wins
        assert (stack.firmware.params["fine.kp"], stack.firmware.params["fine.ki"]) == (2e8, ki)
    with build_lockstep(tick_hz=20_000.0) as stack:
        chapter = {"fine.kp": stack.firmware.params["fine.kp"], "fine.ki": stack.firmware.params["fine.ki"]}
    assert chapter["fine.kp"] != kp
    for seed in range(3):
        report, _ = run_moves([100e-9], tick_hz=2_000.0, seed=seed)
        (r,) = report["targets"]
        assert r["reached"] and r["overshoot_nm"] < 5.0 and r["settle_time_ms"] <= 4.0, r
        chapter_run, _ = run_moves([100e-9], tick_hz=2_000.0, seed=seed, params=chapter)
        assert chapter_run["targets"][0]["overshoot_nm"] > 20.0  # what the rule is for


@pytest.mark.parametrize("tick_hz", [2_000.0, 1_000.0])
def test_wall_clock_tick_rates_in_lockstep_reach_every_target(tick_hz: float) -> None:
    """The firmware process runs at 1-2 kHz with gains designed for that rate; at such
    ticks a 1-10 kHz sawtooth runs several periods per sample, so the coarse loop caps its
    travel per tick and estimates x_sub from the periodic response (no aliasing)."""
    report, _ = run_moves([100e-9, 1e-3, 0.5e-3, 0.0, -2e-3, 10e-6], tick_hz=tick_hz, seed=1)  # designed gains
    assert len(report["targets"]) == 6
    _check_arrivals(report, coarse=True)
    assert report["handovers_to_fine"] == 5 and report["handovers_to_coarse"] == 0
    assert report["fine_slip_events"] == 0
