"""What a lab engineer's vendor API has (issue 12, item 2): a speed limit, several axes as
one controller. Judged on the board's true position; the speed in simulated time."""

from __future__ import annotations

import os

import pytest

from host.client import InvalidArgument
from host.sim.axis import SimulatedAxis

WINDOW_M = 2.48e-9


def test_set_velocity_caps_the_stepping_speed() -> None:
    with SimulatedAxis(seed=5) as sim:
        axis = sim.axis
        full = axis.velocity
        assert full == pytest.approx(10_000 * 1.565e-9 * (150 - 35), rel=1e-6)  # f_max x the full step: 1.8 mm/s
        assert axis.set_velocity("0.5mm/s") == pytest.approx(0.5e-3, rel=1e-6)
        t0 = sim.time_s()
        axis.move_by("200um").wait(5)
        slow = sim.time_s() - t0
        assert abs(sim.true_position_m - 200e-6) <= WINDOW_M
        assert 200e-6 / slow == pytest.approx(0.5e-3, rel=0.15)  # the mean speed: the limit (less settling)
        axis.set_velocity(full)
        t0 = sim.time_s()
        axis.move_by("200um").wait(5)
        fast = sim.time_s() - t0
        assert abs(sim.true_position_m - 400e-6) <= WINDOW_M and fast < slow / 2.5
        for bad in ("5m/s", "-1mm/s", "1mm"):
            with pytest.raises(InvalidArgument):
                axis.set_velocity(bad)


def test_a_controller_moves_two_axes_on_one_can_bus_at_once() -> None:
    from host.controller import Controller
    from host.stack.can_stack import CanStack

    with CanStack(f"virtual:ctl-{os.getpid()}", axes=2, lockstep=True, seed=3) as stack, \
            Controller([stack.positioner(0), stack.positioner(1)]) as xy:
        moves = xy.move_to({0: "20um", 1: "-5um"})
        assert set(moves) == {0, 1}
        final = xy.wait_all(timeout=60)
        assert abs(final[0].position_m - 20e-6) < 5e-9 and abs(final[1].position_m + 5e-6) < 5e-9
        truths = [stack.board(i).contact.w + stack.board(i).plant.x_sub() for i in (0, 1)]
        assert abs(truths[0] - 20e-6) <= WINDOW_M and abs(truths[1] + 5e-6) <= WINDOW_M
        with pytest.raises(InvalidArgument):
            xy.move_to({2: "1um"})
        with pytest.raises(InvalidArgument):
            xy.move_to(["1um", "1 furlong"])  # nothing moves when one target is bad
        assert not any(p.status().moving for p in xy)


@pytest.mark.parametrize(("count", "frequency"), [(1, "1kHz"), (7, "2kHz"), (40, "10kHz")])
def test_step_runs_exactly_count_periods_then_0v(count: int, frequency: str) -> None:
    """attocube's stepu/stepd: N steps, counted on the board (its completed periods and its
    true position), then 0 V with the sawtooth idle."""
    with SimulatedAxis(seed=2) as sim:
        axis, board = sim.axis, sim.stack.board
        periods0, x0 = board.amplifier.periods_completed, sim.true_position_m
        axis.step(count, "-150V", frequency)
        sim.advance(count / float(frequency.replace("kHz", "e3")) + 20e-3)
        assert board.amplifier.periods_completed - periods0 == count
        assert board.amplifier.v == 0.0 and axis.status().frequency_hz == 0.0
        step = 1.565e-9 * (150 - 35)  # alpha (U - U0): 180 nm per full step, backwards here
        assert (x0 - sim.true_position_m) / step == pytest.approx(count, rel=0.12)
        with pytest.raises(InvalidArgument):
            axis.step(0)
        with pytest.raises(InvalidArgument):
            axis.step(5, "200V")


def test_a_move_goes_alone_answered_by_move_started_and_a_stale_mode_costs_one_round_trip() -> None:
    """``move_to``/``move_by`` send the command alone once a status has shown a closed-loop
    mode: the firmware answers MOVE_STARTED (target, moves done before it) then ACK, so no
    status read is in the move's path; from IDLE, or when the firmware has left the mode
    behind the client's back, the status comes first and IDLE is switched to AUTO. Every
    move judged on the board's true position."""
    from protocol.enums import ErrorCode, Mode

    with SimulatedAxis(seed=4) as sim:
        axis = sim.axis
        peer = axis._peer
        events: list[str] = []
        # every frame this client sends goes through send_encoded (send() too, in process)
        send_encoded, dispatch = peer.link.send_encoded, peer._dispatch

        def rec_send_encoded(s, *a):  # type: ignore[no-untyped-def]
            events.append("tx " + s.name)
            return send_encoded(s, *a)

        def rec_dispatch(msg):  # type: ignore[no-untyped-def]
            events.append("rx " + msg.name)
            return dispatch(msg)

        peer.link.send_encoded, peer._dispatch = rec_send_encoded, rec_dispatch

        def moved(start) -> list[str]:  # type: ignore[no-untyped-def]
            """The traffic of one move_* call, up to its ACK."""
            del events[:]
            move = start()
            first = events.index("rx ACK") + 1
            traffic = events[:first]
            move.wait(timeout=2)
            return traffic

        assert axis.status().mode == Mode.IDLE
        del events[:]
        axis.move_to("100nm").wait(timeout=2)  # from IDLE: the status first, then AUTO, then the move
        assert events[:2] == ["tx GET_STATUS", "rx STATUS"]
        move = events.index("tx MOVE_ABS")
        assert events.count("tx MOVE_ABS") == 1 and events.index("tx SET_MODE") < move
        assert events[move:move + 3] == ["tx MOVE_ABS", "rx MOVE_STARTED", "rx ACK"]
        assert abs(sim.true_position_m - 100e-9) <= WINDOW_M
        assert moved(lambda: axis.move_to("-250nm")) == ["tx MOVE_ABS", "rx MOVE_STARTED", "rx ACK"]
        assert abs(sim.true_position_m + 250e-9) <= WINDOW_M
        m = axis.move_by("40nm")  # its target is MOVE_STARTED's: -250 nm + 40 nm
        assert m.target_m == pytest.approx(-210e-9, abs=0.1e-9) and m.distance_m == pytest.approx(40e-9)
        m.wait(timeout=2)
        assert abs(sim.true_position_m + 210e-9) <= WINDOW_M
        assert moved(lambda: axis.move_by("-40nm")) == ["tx MOVE_REL", "rx MOVE_STARTED", "rx ACK"]
        assert abs(sim.true_position_m + 250e-9) <= WINDOW_M
        assert axis.status().last_error == ErrorCode.OK

        sim.stack.firmware.set_mode(Mode.IDLE)  # behind the client's back
        del events[:]
        axis.move_to("300nm").wait(timeout=2)
        assert [e for e in events if e.startswith("tx")][:4] == [  # (then the wait's polls)
            "tx MOVE_ABS", "tx GET_STATUS", "tx SET_MODE", "tx MOVE_ABS"]

        assert events.count("tx MOVE_ABS") == 2 and "rx NACK" in events
        assert abs(sim.true_position_m - 300e-9) <= WINDOW_M
        st = axis.status()
        assert st.mode == Mode.AUTO and st.last_error == ErrorCode.BAD_MODE  # the stale guess, and nothing else


def test_the_firmware_clock_waits_for_a_slow_heartbeat_and_falls_back_only_when_there_is_none() -> None:
    """A lock-step firmware's HEARTBEAT can come seconds of wall time apart on a busy host:
    the firmware clock keeps waiting for it while ``telemetry.heartbeat_hz`` says heartbeats
    are on (it once fell back to wall time after 5 s, so a 0.5 s timeout of firmware time
    ended 0.5 s of wall time into a lock-step move, 148 um short of 300). Heartbeats off: the
    positioner's own clock after 5 s; on but silent: after 60 s."""
    from host.sim.axis import SimulatedAxis

    with SimulatedAxis(seed=1) as sim:
        p = sim.positioner()
        now = [0.0]
        p.clock = lambda: now[0]
        heard: list[float | None] = [None]
        p.firmware_time = lambda: heard[0]  # type: ignore[method-assign]
        clock = p.firmware_clock()
        for t, want in ((1.0, 0.0), (6.0, 0.0), (30.0, 0.0)):
            now[0] = t
            assert clock() == want, t
        heard[0] = 12.5
        assert clock() == 0.0  # the first heartbeat: the firmware's time starts here
        heard[0] = 12.9
        assert clock() == pytest.approx(0.4)
        heard[0] = None
        silent = p.firmware_clock()  # (at 30 s)
        now[0] = 80.0
        assert silent() == 0.0
        now[0] = 91.0
        assert silent() == pytest.approx(61.0)  # on, but nothing in 60 s: the positioner's clock
        p.set_param("telemetry.heartbeat_hz", 0.0)
        off = p.firmware_clock()
        now[0] = 94.0
        assert off() == 0.0
        now[0] = 96.5
        assert off() == pytest.approx(5.5)  # off: the positioner's clock after 5 s
