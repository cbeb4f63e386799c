"""The supervisor's state machine and guards (firmware_py/supervisor.py), on the fake board
and on the virtual board: steps booked only for periods the board ran, the planned last
step, the hunting guard and the stall guard."""

from __future__ import annotations

import re

import pytest
import test_firmware_fakes as fakes
from test_firmware_fakes import FakeBoard

from firmware_py.board_port import DriveSawtooth
from firmware_py.clocks import VirtualClock
from firmware_py.coarse import CoarseConfig
from firmware_py.firmware import Firmware
from firmware_py.supervisor import (
    TRANSITIONS,
    HandoverBudget,
    Phase,
    StallGuard,
    Supervisor,
    after_coarse,
    route_move,
    should_hand_back,
)
from host.sim.lockstep import build_lockstep
from protocol.enums import ErrorCode, GeneratorState, Mode, StatusFlag
from virtual_board import BoardConfig


def _run(fw: Firmware, clock: VirtualClock, cond: object, max_ticks: int) -> int:
    for k in range(max_ticks):
        fw.run_for(clock, 1)
        if cond():  # type: ignore[operator]
            return k
    return -1


# ------------------------------------------------------------------ the table and the pure decisions
def test_every_phase_change_is_in_the_table_and_counted() -> None:
    sup = Supervisor()
    sup.go(Phase.FINE_WAIT, "set_mode")
    sup.go(Phase.FINE, "generator_idle")
    sup.go(Phase.COARSE, "saturated")
    sup.go(Phase.COARSE_STOPPING, "arrived")
    sup.go(Phase.FINE, "handover")
    assert sup.unexpected == 0
    assert sup.transitions()["coarse->coarse_stopping:arrived"] == 1
    sup.go(Phase.OPEN_DC, "saturated")  # not a way out of FINE
    assert sup.unexpected == 1
    # every way from COARSE to FINE passes COARSE_STOPPING (the generator must end first)
    assert (Phase.COARSE, Phase.FINE) not in TRANSITIONS
    assert TRANSITIONS[(Phase.COARSE_STOPPING, Phase.FINE)] == {"handover", "hold"}
    assert TRANSITIONS[(Phase.FINE, Phase.COARSE)] == {"move_out_of_reach", "saturated"}


def test_decisions() -> None:
    reach, enter = 142e-9, 120e-9
    assert route_move(True, Phase.FINE, 100e-9, reach, enter) == ("retarget", "")
    assert route_move(True, Phase.FINE, 200e-9, reach, enter) == ("coarse", "move_out_of_reach")
    assert route_move(True, Phase.OFF, 100e-9, reach, enter) == ("fine_wait", "move_in_reach")
    assert route_move(True, Phase.COARSE_STOPPING, 100e-9, reach, enter) == ("keep", "")
    assert route_move(False, Phase.OFF, 100e-9, reach, enter) == ("complete", "")
    assert route_move(False, Phase.COARSE, 100e-9, reach, enter) == ("coarse", "move_out_of_reach")
    assert after_coarse(True, False, True, 300e-9, reach, 0) == (Phase.COARSE, "recentre")
    assert after_coarse(True, False, True, 300e-9, reach, 3) == (Phase.FINE, "handover")  # re-centring is bounded
    assert after_coarse(True, False, True, 20e-9, reach, 0) == (Phase.FINE, "handover")
    assert after_coarse(True, False, True, -0.51 * reach, reach, 0) == (Phase.COARSE, "recentre")  # mid-stroke
    assert after_coarse(True, False, True, -0.49 * reach, reach, 0) == (Phase.FINE, "handover")
    assert after_coarse(True, False, False, 0.0, reach, 0) == (Phase.FINE, "hold")
    assert after_coarse(False, False, True, 0.0, reach, 0) == (Phase.OFF, "coarse_done")
    assert not should_hand_back(None, 1e-3, 1e-6, 130e-9, 120e-9)
    assert not should_hand_back(0.9e-3, 1e-3, 1e-6, 130e-9, 120e-9)
    assert not should_hand_back(2e-3, 1e-3, 100e-9, 130e-9, 120e-9)
    assert should_hand_back(1e-3, 1e-3, -131e-9, 130e-9, 120e-9)


def test_handover_budget_and_stall_guard() -> None:
    b = HandoverBudget(3)
    assert [b.spend() for _ in range(4)] == [True, True, True, False]
    b.reset()
    assert b.spend()
    g = StallGuard(max_periods=10, max_idle_s=0.05)
    g.start(0.0, 0.0)
    g.ran(9, 100e-9)
    assert not g.stalled(1e-3, 10e-9)  # 9 periods, 10 nm of 900 nm: not yet 10
    g.ran(1, 100e-9)
    assert g.stalled(1e-3, 10e-9)  # 10 periods without half their travel
    g.start(0.0, 0.0)
    g.ran(10, 100e-9)
    assert not g.stalled(1e-3, 500e-9)  # progress: counting starts again
    assert g.periods == 0 and g.rest_m == 500e-9
    assert not g.stalled(0.04, 500e-9) and g.stalled(0.051 + 1e-3, 500e-9)  # nothing ran for too long


# ------------------------------------------------------------------ on the fake board
def _auto(params: dict[str | int, float] | None = None) -> tuple[Firmware, FakeBoard, VirtualClock]:
    board = FakeBoard()
    fw = Firmware(board, params=params)
    clock = VirtualClock(20_000.0)
    fw.run_for(clock, 2)
    assert fw.set_mode(Mode.AUTO) == ErrorCode.OK
    fw.run_for(clock, 2)
    return fw, board, clock


def test_the_last_step_is_planned_so_fine_starts_mid_stroke() -> None:
    fw, board, clock = _auto()
    assert fw.move_abs(20e-6) == ErrorCode.OK
    # run until fine has taken over: the stage at rest is within the last-step window
    assert _run(fw, clock, lambda: fw.phase is Phase.FINE, 100_000) >= 0
    assert abs(20e-6 - board.w) <= 30e-9 + 1e-12
    assert board.v == 0.0  # fine starts at 0 V: +-142 nm of reach on both sides
    assert _run(fw, clock, lambda: fw.status().counters.moves_completed == 1, 20_000) >= 0
    st = fw.status()
    assert st.counters.handovers_to_fine == 1 and st.counters.handovers_to_coarse == 0
    assert abs(board.position - 20e-6) <= 2.48e-9
    # the last period's amplitude was U0 + d / alpha for the d the firmware predicted
    saws = [d for *_, d in board.log if isinstance(d, DriveSawtooth)]
    last = saws[-1]
    assert fakes.U0 < abs(last.amplitude_v) < 150.0
    assert fw.unexpected_transitions == 0


def test_a_move_that_would_hunt_fails_with_a_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    # the firmware's fine model believes 3x the real stroke: a 300 nm move is routed to fine,
    # saturates, is handed back to coarse, arrives and hands over again: the second hand-over
    # of the move is past a budget of 1
    fw, board, clock = _auto({"handover.max_per_move": 1, "fine.model_gain": 3 * fakes.G})
    assert fw.move_abs(300e-9) == ErrorCode.OK
    assert _run(fw, clock, lambda: fw.status().flags & StatusFlag.MOVE_FAILED, 40_000) >= 0
    st = fw.status()
    assert st.last_error is ErrorCode.MOVE_HUNTING
    assert not st.flags & StatusFlag.MOVING and st.counters.moves_failed == 1
    assert st.counters.handovers_to_coarse + st.counters.handovers_to_fine == 2
    fw.run_for(clock, 2_000)  # and then it holds: no more hand-overs, no stepping
    st2 = fw.status()
    assert st2.counters.handovers_to_fine + st2.counters.handovers_to_coarse == 2
    assert not board.sawtooth_active
    # a new move clears the flag
    assert fw.move_abs(board.position) == ErrorCode.OK
    fw.run_for(clock, 1)
    assert not fw.status().flags & StatusFlag.MOVE_FAILED


def test_a_stage_that_does_not_step_fails_the_move_with_a_reason(monkeypatch: pytest.MonkeyPatch,
                                                                  caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(fakes, "ALPHA", 0.0)  # the fake's contact never slips forward
    fw, board, clock = _auto()
    assert fw.move_abs(10e-6) == ErrorCode.OK
    with caplog.at_level("WARNING", logger="firmware_py.firmware"):
        ticks = _run(fw, clock, lambda: fw.status().flags & StatusFlag.MOVE_FAILED, 100_000)
    assert ticks >= 0
    st = fw.status()
    assert st.last_error is ErrorCode.MOVE_NO_STEPS
    periods = st.counters.coarse_periods
    limit = 40  # coarse.stall_periods
    assert limit <= periods <= limit + 2  # the failure comes with the 40th period, + the one finishing
    assert abs(board.w) == 0.0
    # and the firmware's log says what the guard saw: the periods it counted, the steps they
    # should have made (40 x alpha (150 V - U0) = 7,199 nm with the firmware's alpha), and how
    # far the stage went: less than half of that (42 nm: its sub-step swing, no step)
    (record,) = [r for r in caplog.records if r.name == "firmware_py.firmware"]
    m = re.search(r"MOVE_NO_STEPS at \S+ um \(target 10.0 um\): (\d+) periods counted since \S+ s ago "
                  r"\((\d+) nm of steps expected\), the stage moved (-?\d+) nm since", record.getMessage())
    assert m is not None, record.getMessage()
    counted, expected_nm, moved_nm = (int(g) for g in m.groups())
    cfg = CoarseConfig()  # what the firmware believes of the stage
    assert counted == limit and expected_nm == round(limit * cfg.alpha_m_per_v * (150.0 - cfg.u0_v) * 1e9)
    assert abs(moved_nm) < 0.5 * expected_nm


# ------------------------------------------------------------------ the wire tells the truth
def test_no_step_is_booked_for_a_pre_ramp_period() -> None:
    """Coarse started from a DC level: the board reports PRE_RAMP while it ramps to 0 V and
    no period has run; the firmware's predicted error must not count a step for it."""
    with build_lockstep(seed=4, noise_m=0.0) as stack:
        fw, board = stack.firmware, stack.board
        assert fw.set_mode(Mode.OPEN_LOOP) == ErrorCode.OK
        assert fw.open_loop_dc(120.0, 2e-4) == ErrorCode.OK
        stack.executive.advance(40)
        assert fw.set_mode(Mode.AUTO) == ErrorCode.OK
        stack.executive.advance(2)
        gens: list[int] = []
        start = board.sample().position_m
        assert fw.move_abs(start + 400e-9) == ErrorCode.OK
        for _ in range(4000):
            stack.executive.advance(1)
            gens.append(board.amplifier.generator)
            if fw.status().counters.moves_completed:
                break
        assert fw.status().counters.moves_completed == 1
        assert abs(board.sample().position_m - (start + 400e-9)) <= 2.48e-9
        assert fw.status().counters.handovers_to_fine <= 2 and fw.unexpected_transitions == 0
        assert int(GeneratorState.RUNNING) in gens


def test_the_sample_carries_generator_state_and_periods() -> None:
    with build_lockstep(seed=1, noise_m=0.0, board_config=BoardConfig(watchdog_timeout_s=0.0)) as stack:
        port, board = stack.port, stack.board
        s = port.exchange(1e-4, None)
        assert s.generator == GeneratorState.IDLE and s.periods == 0
        board.drive_dc(100.0, 1e-5)
        s = port.exchange(2e-4, None)
        s = port.exchange(2.5e-4, DriveSawtooth(150.0, 5_000.0))  # from 100 V: the board ramps first (100 us)
        assert s.generator == GeneratorState.PRE_RAMP and s.periods == 0 and 0.0 < s.voltage_v < 100.0
        s = port.exchange(3e-3, DriveSawtooth(150.0, 5_000.0))
        assert s.generator == GeneratorState.RUNNING and s.periods == board.amplifier.periods_completed > 0


# ------------------------------------------------------------------ the reason reaches the user
def test_the_client_raises_move_failed_with_the_firmware_s_reason() -> None:
    from host.client import MoveFailed, MoveStatus, Status

    class _Axis:
        def status(self) -> Status:
            return Status(position_m=5e-6, target_m=20e-6, mode=Mode.AUTO, flags=StatusFlag.MOVE_FAILED,
                          last_error=ErrorCode.MOVE_NO_STEPS, voltage_v=0.0, frequency_hz=0.0, slip_events=0,
                          faults=0, tick_overruns=0, moves_done=0)

    mv = MoveStatus(_Axis(), 20e-6, 20e-6, 0)  # type: ignore[arg-type]
    with pytest.raises(MoveFailed, match="MOVE_NO_STEPS .coarse periods ran but the stage did not step"):
        mv.poll()
    assert mv.done and _Axis().status().state == "move-failed"


def test_sim_move_reports_the_reason_and_exits_1(tmp_path: object, capsys: pytest.CaptureFixture[str]) -> None:
    import json
    from pathlib import Path

    from host.cli import main

    stage = Path(str(tmp_path)) / "nostep.toml"
    stage.write_text("[board]\nu0_v = 149.0\n")
    assert main(["sim", "move", "--target", "20um", "--stage", str(stage), "--json"]) == 1
    row = json.loads(capsys.readouterr().out)["targets"][0]
    assert row["failed"] == "MOVE_NO_STEPS" and row["reached"] is False
    assert main(["sim", "move", "--target", "20um", "--stage", str(stage)]) == 1
    assert "failed: MOVE_NO_STEPS" in capsys.readouterr().out


def test_a_failed_move_and_a_board_fault_reach_the_client_over_the_protocol() -> None:
    """STATUS carries every StatusFlag bit (it once masked off MOVE_FAILED and BOARD_FAULT)."""
    from dataclasses import replace as _replace

    from firmware_py.host_server import FirmwareServer
    from host.client import MoveFailed, Positioner
    from protocol.links.inprocess import InProcessLink

    with build_lockstep(seed=2, board_config=_replace(BoardConfig(), u0_v=149.0)) as stack:
        server = FirmwareServer(stack.firmware)
        host_end, fw_end = InProcessLink.pair("host")
        server.attach(fw_end)
        assert server.peer is not None
        fw_end.set_handler(server.peer.handle)
        p = Positioner(link=host_end, timeout=0.5)
        try:
            stack.executive.advance(20)
            mv = p.move_to("20um")
            stack.executive.advance(20_000)  # 1 s: the stall guard ends it long before
            st = p.status()
            assert st.flags & StatusFlag.MOVE_FAILED and st.state == "move-failed"
            assert st.last_error is ErrorCode.MOVE_NO_STEPS
            with pytest.raises(MoveFailed, match="MOVE_NO_STEPS"):
                mv.poll()
            # now a board fault: the firmware silent for 0.4 s, the board's watchdog trips
            stack.board.advance_to(stack.board.t_s + 0.4)
            stack.clock.wait_until(int(round(stack.board.t_s * 1e9)))  # (the stall: slots are missed)
            stack.executive.advance(int(round(stack.board.t_s * 20_000)) - stack.executive.slot + 2)
            st = p.status()
            assert st.fault and st.flags & StatusFlag.BOARD_FAULT and st.fault_reason == "BOARD_FAULT"
        finally:
            p.close()
            server.detach()
