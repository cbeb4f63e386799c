"""The reference mark (issue 12, item 3): the virtual stage's index channel, REFERENCE in the
firmware, ``Positioner.reference`` and ``stickslip reference``.

Judged on the board's ground truth in named frames (virtual_board/index.py): ``powerup``
(relative to the power-up position, the raw interferometer's frame), ``mark`` (relative to
the reference mark, a referenced firmware's frame). Lock-step and seeded, except the one
process test at the end.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from host.client import CommandRefused, InvalidArgument, MoveFailed, Positioner
from host.sim.axis import SimulatedAxis
from protocol.enums import ErrorCode, Mode, StatusFlag
from protocol.errors import DecodeError
from protocol.messages import spec
from virtual_board import BoardConfig, VirtualBoard
from virtual_board.index import frame_origins, powerup_position

COUNT_M = 1.24e-9
WINDOW_M = 2.48e-9  # the on-target window (2 counts)
NOISE_M = 1e-9  # the interferometer's RMS noise (the default board's)
#: the zero's error: the latched count carries one draw of the interferometer's noise (bounded
#: here at 4 sigma) and the count's rounding (half a count)
ZERO_TOL_M = 4 * NOISE_M + COUNT_M / 2
#: a referenced move's landing on truth in the mark frame: the on-target window plus the zero's error
LANDING_TOL_M = WINDOW_M + ZERO_TOL_M
#: one reading against truth in the mark frame: the zero's error plus the reading's own noise
READING_TOL_M = ZERO_TOL_M + 4 * NOISE_M + COUNT_M / 2


def _fixed(powerup_m: float, mark_m: float = 0.0, **kw: float) -> BoardConfig:
    """A stage that powers up at exactly ``powerup_m`` (stage frame) with its mark at ``mark_m``."""
    return BoardConfig(powerup_m=powerup_m, powerup_span_m=0.0, reference_mark_m=mark_m, **kw)


# ---------------------------------------------------------------------- the board
def test_the_powerup_position_is_drawn_per_seed_within_the_span_and_counts_start_at_0() -> None:
    cfg = BoardConfig()
    draws = [powerup_position(cfg, seed) for seed in range(40)]
    assert len(set(draws)) == 40 and all(abs(x) <= 0.5e-3 for x in draws)  # +-span/2 = +-0.5 mm
    assert max(draws) - min(draws) > 0.8e-3  # spread over the span, not clustered
    assert powerup_position(cfg, 7) == draws[7]  # the same seed, the same stage
    for seed in (0, 7):
        board = VirtualBoard(cfg, seed=seed)
        assert board.index.powerup_m == draws[seed]
        assert board.true_position("stage") == pytest.approx(draws[seed], abs=1e-15)
        assert board.true_position("powerup") == 0.0
        assert board.true_position("mark") == pytest.approx(draws[seed] - cfg.reference_mark_m, abs=1e-15)
    fixed = VirtualBoard(_fixed(12e-6, noise_rms_m=0.0), seed=3)
    assert fixed.index.powerup_m == 12e-6 and fixed.read()[0] == 0  # the interferometer is relative
    assert frame_origins(12e-6, 0.0) == fixed.frame_origins() == {"powerup": 0.0, "stage": -12e-6, "mark": -12e-6}
    with pytest.raises(ValueError, match="unknown truth frame 'lab'"):
        fixed.true_position("lab")
    for bad in ({"powerup_span_m": -1e-3}, {"reference_mark_m": 0.5}, {"powerup_m": math.nan}):
        with pytest.raises(ValueError, match="outside"):
            BoardConfig(**bad)


def test_the_mark_does_not_change_a_seeded_run() -> None:
    """The index channel draws from its own generator: readings are bit-identical whatever
    the mark, so every seeded figure from before the mark stays what it was."""
    runs = []
    for cfg in (BoardConfig(), _fixed(0.0, 3e-6), _fixed(0.0, 50e-3)):
        board = VirtualBoard(cfg, seed=4)
        board.drive_sawtooth(150.0, 2000.0)
        out = []
        for k in range(1, 400):
            board.advance_to(k * 50e-6)
            out.append(board.read())
        runs.append((out, board.index.crossings))
    assert runs[0][0] == runs[1][0] == runs[2][0]
    # the mark was crossed in one run only: an odd count (a step's back-and-forth may cross it twice more)
    assert [crossings % 2 for _, crossings in runs] == [0, 1, 0] and runs[0][1] == runs[2][1] == 0


@pytest.mark.parametrize("amplitude", [75.0, 150.0, -150.0])
def test_the_index_latches_the_marks_count_whatever_the_step(amplitude: float) -> None:
    """Open-loop stepping across the mark: 63 nm or 180 nm steps, either way; the latched
    count is the mark's, not where the step that crossed it ended."""
    mark = 0.1e-6 if amplitude > 0 else -0.1e-6
    board = VirtualBoard(_fixed(-2.5e-6, mark - 2.5e-6, noise_rms_m=0.0), seed=1)
    assert board.index.mark_m == pytest.approx(mark) and board.index_state() == (0, 0)
    board.drive_sawtooth(amplitude, 1000.0)
    for k in range(1, 80):
        board.advance_to(k * 0.5e-3)
        board.read()
    crossings, latched = board.index_state()
    assert crossings % 2 == 1  # it is past the mark (a step's back-and-forth may cross it twice more)
    assert latched == round(mark / COUNT_M)  # noise 0: the mark's count exactly
    assert abs(board.true_position("mark")) > 2e-6  # far past it: the step size does not matter


def test_the_index_comes_from_the_position_alone() -> None:
    """A slow DC ramp (no slip: sub-step deflection only) crosses a mark 50 nm away and back;
    the sawtooth generator is never used."""
    board = VirtualBoard(_fixed(0.0, 50e-9), seed=2)
    bits = []
    for volts, t_end in ((100.0, 2e-3), (0.0, 4e-3)):
        board.drive_dc(volts, 1e-3)
        t = board.t_s
        while t < t_end - 1e-12:
            t += 50e-6
            board.advance_to(t)
            board.read()
            bits.append(board.index.crossings & 1)
        if volts:
            assert board.true_position("powerup") > 80e-9 and board.index.crossings == 1
    assert board.contact.slip_events == 0 and board.index.crossings == 2 and bits[-1] == 0
    assert abs(board.index_state()[1] * COUNT_M - 50e-9) < 4 * COUNT_M  # the mark, with 1 nm noise


def test_the_judge_picks_its_frame_explicitly() -> None:
    """judge_move judges in the frame it is told (default: power-up), with origins the board
    advertises; a frame it was not given is refused by name."""
    from host.sim.truth import TruthClient, TruthSample, judge_move
    from protocol.links.inprocess import InProcessLink

    origins = frame_origins(-300e-6, 0.0)  # powered up 300 um before the mark

    class Stream:  # the part of a TruthClient judge_move uses: a stage resting at mark + 20 um
        url = "fake"
        latest: TruthSample | None = None
        t = 0.0

        def origin(self, frame: str) -> float:
            return {"powerup": 0.0, **origins}[frame]

        def clock(self) -> float:
            return 0.0

        def board_time(self, t_s: float) -> float | None:
            return None  # a lock-step stream: the segment starts at the newest sample

        def poll(self, timeout_s: float = 0.0) -> list[TruthSample]:
            self.t += 1e-3
            self.latest = TruthSample(self.t, origins["mark"] + 20e-6)
            return [self.latest]

    in_mark = judge_move(Stream(), lambda: None, 20e-6, frame="mark", poll_s=0.0)  # type: ignore[arg-type]
    assert in_mark.reached and abs(in_mark.final_error_nm) < 1e-6
    in_powerup = judge_move(Stream(), lambda: None, 20e-6, poll_s=0.0)  # type: ignore[arg-type]
    assert not in_powerup.reached and in_powerup.final_error_nm == pytest.approx(-300e3, rel=1e-9)
    a, b = InProcessLink.pair("truth")
    with pytest.raises(ValueError, match="unknown truth frame"):
        TruthClient(link=a, origins={"lab": 0.0})
    a.close()
    b.close()


# ---------------------------------------------------------------------- firmware and client (lock-step)
@pytest.mark.parametrize(("powerup_m", "direction"), [(-300e-6, "forward"), (250e-6, "backward"), (120e-6, "both")])
def test_reference_finds_the_mark_from_either_side_and_zeroes_on_it(powerup_m: float, direction: str) -> None:
    with SimulatedAxis(seed=3, board_config=_fixed(powerup_m)) as sim:
        axis = sim.axis
        before = axis.status()
        assert not before.referenced and before.as_dict()["referenced"] is False
        assert abs(before.position_m) < 3 * COUNT_M  # counts start where the stage powered up
        t0 = sim.time_s()
        final = axis.reference(direction, "300um" if direction == "both" else None, timeout=10)
        took = sim.time_s() - t0
        fw, board = sim.stack.firmware, sim.stack.board
        assert final.referenced and axis.referenced and axis.is_referenced and not final.moving
        assert final.flags & StatusFlag.REFERENCED and final.last_error is ErrorCode.OK
        # the firmware's zero is the mark: its offset is the mark's position in counts
        assert abs(fw.reference_offset_m - board.index.mark_m) <= ZERO_TOL_M
        assert abs(final.position_m - board.true_position("mark")) <= READING_TOL_M
        assert abs(board.true_position("mark")) < 1e-6  # it stopped within a step or so of the mark
        # the search speed: 1 mm/s (reference.speed) over the distance (both ways: 300 um out and back first)
        travelled = abs(powerup_m) + (2 * 300e-6 if direction == "both" else 0.0)
        assert travelled / took == pytest.approx(1e-3, rel=0.15)
        axis.move_to("20um").wait(timeout=2)
        assert abs(board.true_position("mark") - 20e-6) <= LANDING_TOL_M
        assert abs(board.true_position("stage") - 20e-6) <= LANDING_TOL_M  # (the mark is at stage 0)
        assert fw.unexpected_transitions == 0


def _search_stalled(stalls: list[tuple[float, float]]) -> tuple[float, float, int]:
    """A forward search from 100 um before the mark, 2 kHz lock-step, the firmware stalled as
    given: (the board's time at the first crossing s, truth past the mark at the end m, the
    firmware's lease trips)."""
    from host.sim.lockstep import build_lockstep

    stack = build_lockstep(tick_hz=2_000, seed=3, board_config=_fixed(-100e-6), stalls=stalls)
    fw, board = stack.firmware, stack.board
    stack.executive.run(20)
    assert fw.set_mode(Mode.AUTO) is ErrorCode.OK and fw.reference(1) is ErrorCode.OK
    t_cross = math.nan
    for _ in range(2_000):  # 1 s
        stack.executive.run(1)
        if math.isnan(t_cross) and board.index.crossings:
            t_cross = board.t_s
        if fw.referenced:
            break
    assert fw.referenced and abs(fw.reference_offset_m - board.index.mark_m) <= ZERO_TOL_M
    return t_cross, board.true_position("mark"), fw.status().counters.lease_trips


def test_a_search_stalled_as_it_crosses_the_mark_stops_within_its_lease() -> None:
    """The search's drives carry a lease of their own, counted from the sample they were
    planned from (firmware_py/referencing.py): a firmware that gets no CPU for 30 ms while
    the stage crosses the mark leaves the board at most the lease horizon's periods of blind
    steps (5.5 kHz x 4 ms = 22 steps, 4 um), judged on truth. With the board's own 100-period
    lease instead (before this), the same stalls ran it 12-18 um past with a LEASE trip."""
    t_cross, past, trips = _search_stalled([])
    assert 0.0 < past < 1e-6 and trips == 0  # unstalled: within a step or so (test above)
    lease_m = 22 * 180e-9 + 180e-9  # the lease's periods, and the period in progress
    worst = 0.0
    for lead_ms in (-5.0, -3.0, -1.5, -0.5, 0.0):  # the stall begins this long before the crossing
        _, past, trips = _search_stalled([(t_cross + lead_ms * 1e-3, 30e-3)])
        assert trips == 0, lead_ms
        worst = max(worst, past)
    assert 2e-6 < worst < lease_m  # (2.56 um at -1.5 ms .. 0 ms: the stall did strike mid-lease)


def test_different_seeds_power_up_in_different_places_and_reference_to_the_same_mark() -> None:
    """Seeds 6 and 8 power up 99 um and 40 um before the mark (at 0): the raw frames differ,
    the referenced ones agree, judged on truth."""
    landed = []
    for seed in (6, 8):
        with SimulatedAxis(seed=seed) as sim:
            axis = sim.axis
            board = sim.stack.board
            assert board.index.powerup_m == powerup_position(BoardConfig(), seed)
            axis.move_to("10um").wait(timeout=2)  # allowed before referencing: relative to power-up
            assert abs(sim.true_position_m - 10e-6) <= WINDOW_M
            assert abs(board.true_position("stage") - (board.index.powerup_m + 10e-6)) <= WINDOW_M
            axis.reference("forward", timeout=5)
            axis.move_to("-30um").wait(timeout=2)
            landed.append((board.index.powerup_m, board.true_position("stage")))
    (p6, x6), (p8, x8) = landed
    assert p6 == pytest.approx(-98.9e-6, abs=0.1e-6) and p8 == pytest.approx(-40.3e-6, abs=0.1e-6)
    assert abs(x6 + 30e-6) <= LANDING_TOL_M and abs(x8 + 30e-6) <= LANDING_TOL_M


def test_soft_limits_apply_in_the_frame_in_force() -> None:
    """Limits +-50 um. Before referencing they are relative to the power-up position (stage
    +200 um); after it, to the mark (stage 0), where the stage then sits at +240 um."""
    params = {"limits.soft_min": -50e-6, "limits.soft_max": 50e-6}
    with SimulatedAxis(seed=1, params=params, board_config=_fixed(200e-6)) as sim:
        axis, board = sim.axis, sim.stack.board
        with pytest.raises(CommandRefused) as refused:
            axis.move_to("60um")
        assert refused.value.code is ErrorCode.SOFT_LIMIT
        axis.move_to("40um").wait(timeout=2)
        assert abs(board.true_position("powerup") - 40e-6) <= WINDOW_M
        assert board.true_position("stage") == pytest.approx(240e-6, abs=5e-9)
        axis.reference("backward", timeout=5)  # the search is not stopped by the limits (bounded by its range)
        st = axis.status()
        assert st.referenced and st.position_m == pytest.approx(0.0, abs=1e-6)  # at the mark
        with pytest.raises(CommandRefused) as refused:
            axis.move_to("60um")
        assert refused.value.code is ErrorCode.SOFT_LIMIT
        axis.move_to("-45um").wait(timeout=2)
        assert abs(board.true_position("mark") + 45e-6) <= LANDING_TOL_M


def test_a_search_that_runs_out_of_range_fails_with_its_code_and_keeps_the_zero() -> None:
    with SimulatedAxis(seed=2, board_config=_fixed(-300e-6)) as sim:  # the mark is 300 um ahead
        axis, board, fw = sim.axis, sim.stack.board, sim.stack.firmware
        with pytest.raises(MoveFailed, match="REFERENCE_NOT_FOUND") as failed:
            axis.reference("backward", "100um", timeout=5)
        st = failed.value.status
        assert st.last_error is ErrorCode.REFERENCE_NOT_FOUND and st.flags & StatusFlag.MOVE_FAILED
        assert not st.referenced and not st.moving and fw.reference_offset_m == 0.0
        # it went 100 um back (and the period in progress: one step), and holds there
        assert -100e-6 - 1e-6 < board.true_position("powerup") <= -100e-6
        with pytest.raises(MoveFailed, match="REFERENCE_NOT_FOUND"):
            axis.reference("forward", "200um", timeout=5)  # 300 um short of the mark
        axis.reference("forward", "1mm", timeout=5)
        offset = fw.reference_offset_m
        assert abs(offset - board.index.mark_m) <= ZERO_TOL_M
        axis.move_to("200um").wait(timeout=2)  # (it stopped within a step of the mark, on either side)
        with pytest.raises(MoveFailed, match="REFERENCE_NOT_FOUND"):
            axis.reference("backward", "50um", timeout=5)
        again = axis.status()
        assert again.referenced and fw.reference_offset_m == offset  # the zero found before stays
        axis.move_to("0um").wait(timeout=2)
        assert abs(board.true_position("mark")) <= LANDING_TOL_M


def test_a_stage_that_does_not_step_fails_the_search_with_move_no_steps() -> None:
    """The stall guard (coarse.stall_periods, 40) watches the search as it watches a move."""
    with SimulatedAxis(seed=2, board_config=_fixed(-300e-6, alpha_m_per_v=1e-13)) as sim:
        t0 = sim.time_s()
        with pytest.raises(MoveFailed, match="MOVE_NO_STEPS") as failed:
            sim.axis.reference("forward", timeout=5)
        assert failed.value.status.last_error is ErrorCode.MOVE_NO_STEPS and not failed.value.status.referenced
        # 40 periods at 1 mm/s / 180 nm = 5.6 kHz: about 7 ms (checked every 8 periods), then one period
        assert sim.time_s() - t0 < 0.05
        assert abs(sim.true_position_m) < 1e-6


def test_stop_ends_a_search_and_the_frame_stays() -> None:
    with SimulatedAxis(seed=2, board_config=_fixed(-500e-6)) as sim:
        axis, board = sim.axis, sim.stack.board
        search = axis.reference("forward", wait=False)
        sim.advance(0.1)  # 100 um of the 500
        assert axis.status().moving and axis.status().flags & StatusFlag.COARSE_ACTIVE
        with pytest.raises(CommandRefused) as busy:
            axis.move_to("1um")  # a search runs: its frame would change under the target
        assert busy.value.code is ErrorCode.BUSY
        axis.stop()
        with pytest.raises(MoveFailed, match="stopped"):
            search.wait(2)
        st = axis.status()
        assert not st.referenced and not st.moving and st.state in ("holding", "on-target")
        assert 99e-6 < board.true_position("powerup") < 103e-6
        assert abs(st.position_m - board.true_position("powerup")) < 4 * COUNT_M  # still the power-up frame


def test_a_client_lost_during_its_search_stops_it() -> None:
    """REFERENCE is motion the commanding client owns (PROTOCOL.md, sessions): lost, it stops."""
    with SimulatedAxis(seed=2, board_config=_fixed(-500e-6)) as sim:
        board, fw = sim.stack.board, sim.stack.firmware
        p = sim.positioner()
        p.reference("forward", wait=False)
        sim.advance(0.05)
        assert fw.status().flags & StatusFlag.MOVING
        p.close()
        sim.advance(0.01)
        where = board.true_position("powerup")
        sim.advance(0.1)
        assert sim.server.orphan_stops == 1 and not fw.status().flags & StatusFlag.MOVING
        assert not fw.referenced and abs(board.true_position("powerup") - where) < 50e-9  # it holds
        assert 45e-6 < where < 65e-6  # stopped 50-60 um out, within a tick and a period of the loss


def test_bad_arguments_are_refused_before_anything_moves() -> None:
    with SimulatedAxis(seed=1, board_config=_fixed(-50e-6)) as sim:
        axis, fw = sim.axis, sim.stack.firmware
        for direction in ("sideways", 2, True, 0.5):
            with pytest.raises(InvalidArgument, match="direction"):
                axis.reference(direction, wait=False)  # type: ignore[arg-type]
        for rng in ("-1mm", 0, "0.3m", "1kg", math.inf):
            with pytest.raises(InvalidArgument):
                axis.reference("forward", rng, wait=False)
        with pytest.raises(InvalidArgument, match="timeout"):
            axis.reference("forward", timeout=-1)
        assert axis.status().mode is Mode.IDLE  # nothing was sent
        # the firmware's own checks (a second client writer): NACK with a stable code, nothing applied
        assert fw.reference(1) is ErrorCode.BAD_MODE  # IDLE
        fw.set_mode(Mode.FINE)
        assert fw.reference(1) is ErrorCode.BAD_MODE  # fine cannot step
        fw.set_mode(Mode.AUTO)
        sim.advance(1e-3)
        for direction, rng in ((2, 0.0), (-2, 0.0), (1, -1e-3), (1, 0.3), (1, math.nan)):
            assert fw.reference(direction, rng) is ErrorCode.OUT_OF_RANGE
        flags, phase = fw.status().flags, fw.phase
        assert not flags & StatusFlag.MOVING and phase.value == "fine"
        fw.estop()
        assert fw.reference(1) is ErrorCode.FAULT_ACTIVE
        assert fw.clear_fault() is ErrorCode.OK
        # through the client: the firmware's NACK is CommandRefused with the code
        axis.set_mode("fine")
        with pytest.raises(CommandRefused) as refused:
            axis.reference("forward", wait=False)
        assert refused.value.code is ErrorCode.BAD_MODE
        # on the wire: a raw direction of 2 is outside the field's range; the receiver NACKs the code
        payload = bytearray(spec("REFERENCE").encode({"direction": 1, "range": 0.0}))
        payload[0] = 2
        with pytest.raises(DecodeError) as bad:
            spec("REFERENCE").decode(bytes(payload))
        assert bad.value.code is ErrorCode.OUT_OF_RANGE
        assert not fw.referenced and not fw.status().flags & StatusFlag.MOVING


def test_a_controller_references_two_can_axes_at_once() -> None:
    """Through ``Controller(...).axes[i]`` and ``Controller.reference`` on a CAN bus: REFERENCE
    (id 35) and BOARD_INDEX (id 38) travel on extended identifiers."""
    from host.controller import Controller
    from host.stack.can_stack import CanStack

    # seeds 118 and 119 power up 57 and 103 um before the mark (short searches: lock-step on a
    # CAN bus of threads runs far slower than real time)
    with CanStack(f"virtual:ref-{os.getpid()}", axes=2, lockstep=True, seed=118) as stack, \
            Controller([stack.positioner(0), stack.positioner(1)]) as xy:
        assert not xy.axes[0].referenced and not xy.axes[1].referenced
        xy.axes[0].reference("forward", timeout=30)  # seed 118: 57 um before the mark
        assert xy.axes[0].referenced and not xy.axes[1].referenced
        searches = xy.reference([1], direction="forward")  # seed 119: 103 um before it
        assert set(searches) == {1}
        xy.wait_all(timeout=30)
        assert xy.axes[1].referenced
        xy.move_to({0: "5um", 1: "-5um"})
        xy.wait_all(timeout=30)
        marks = [stack.board(i).true_position("mark") for i in (0, 1)]
        assert abs(marks[0] - 5e-6) <= LANDING_TOL_M and abs(marks[1] + 5e-6) <= LANDING_TOL_M
        with pytest.raises(InvalidArgument):
            xy.reference([2])


# ---------------------------------------------------------------------- processes (wall clock, once)
@pytest.mark.wallclock
def test_stickslip_reference_on_a_process_stack(tmp_path: Path) -> None:
    """``stickslip reference`` against board and firmware processes on the wall clock: exit
    codes as ``move``, the zero judged on the board's truth stream in the ``mark`` frame."""
    from host.sim.truth import TruthClient
    from host.stack.processes import Stack

    cfg = tmp_path / "stack.toml"
    cfg.write_text("[board]\npowerup_m = -60e-6\npowerup_span_m = 0.0\n")  # the mark 60 um ahead
    with Stack(config=str(cfg)) as stack:
        assert stack.truth_origins == {"powerup": 0.0, "stage": 60e-6, "mark": 60e-6}
        env = stack.client_env()

        def cli(*args: str) -> subprocess.CompletedProcess[str]:
            return subprocess.run([sys.executable, "-m", "host", *args], capture_output=True, text=True,
                                  env=env, timeout=60)

        st = json.loads(cli("status", "--json").stdout)
        assert st["referenced"] is False
        assert "not referenced (positions relative to the power-up position" in cli("status").stdout
        r = cli("reference", "--direction", "backward", "--range", "20um", "--json")
        assert r.returncode == 1 and "REFERENCE_NOT_FOUND" in r.stderr and len(r.stderr.splitlines()) == 1
        assert json.loads(r.stdout)["last_error"] == "REFERENCE_NOT_FOUND"
        r = cli("reference", "--direction", "sideways")
        assert r.returncode == 2
        r = cli("reference", "--direction", "forward", "--json")
        assert r.returncode == 0, r.stderr
        done = json.loads(r.stdout)
        assert done["result"] == "referenced" and done["referenced"] is True
        rows = cli("status").stdout
        assert "reference      referenced (positions relative to the reference mark)" in rows, rows
        with TruthClient(stack.truth_url, origins=stack.truth_origins) as truth, \
                Positioner(stack.host_url, token=stack.token) as axis:
            truth.poll(1.0)
            samples = truth.poll(0.5)
            assert samples
            mark = samples[-1].position_m - truth.origin("mark")
            assert abs(mark - axis.status().position_m) < READING_TOL_M  # the firmware's zero is the mark
            # it stopped past the mark by the search's latency: a tick and the stop's round trips
            # (0.5 um in lock-step at 2 kHz; a few um on a loaded machine), far inside the 18 um the
            # board's drive lease allows a stalled firmware
            assert -1e-6 < mark < 18e-6, mark
