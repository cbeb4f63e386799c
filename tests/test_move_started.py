"""MOVE_STARTED: an accepted MOVE_ABS or MOVE_REL is answered with the move's target and the
moves done before it, right before its ACK, so the client starts a move without a status
read (PROTOCOL.md). Judged on the board's true position where a move is judged."""

from __future__ import annotations

import pytest

from host.sim.axis import SimulatedAxis
from protocol.enums import ErrorCode
from protocol.messages import Message, make

WINDOW_M = 2.48e-9


def _record(axis) -> list[Message]:  # type: ignore[no-untyped-def]
    """Every message the client's peer takes in from now on, in order."""
    got: list[Message] = []
    dispatch = axis._peer._dispatch

    def rec(msg: Message) -> Message | None:
        got.append(msg)
        return dispatch(msg)

    axis._peer._dispatch = rec
    return got


def test_an_accepted_move_is_answered_by_move_started_then_ack_and_a_refused_one_by_a_nack_alone() -> None:
    with SimulatedAxis(seed=7) as sim:
        axis = sim.axis
        axis.move_to("300nm").wait(timeout=2)
        done = axis.status().moves_done
        got = _record(axis)
        seq = axis._peer.command_nowait("MOVE_ABS", position=-200e-9)
        axis._peer.pump()
        assert [m.name for m in got] == ["MOVE_STARTED", "ACK"]
        started, ack = got
        assert started["ref_seq"] == seq == ack["ref_seq"]
        assert started["moves_done"] == done and started["target"] == pytest.approx(-200e-9, abs=0.1e-9)
        sim.advance(0.01)
        assert abs(sim.true_position_m + 200e-9) <= WINDOW_M
        assert axis.status().moves_done == done + 1
        del got[:]
        axis._peer.command_nowait("MOVE_REL", distance=50e-9)  # from the present target
        axis._peer.pump()
        assert [m.name for m in got] == ["MOVE_STARTED", "ACK"]
        assert got[0]["target"] == pytest.approx(-150e-9, abs=0.1e-9) and got[0]["moves_done"] == done + 1
        del got[:]
        axis._peer.command_nowait("MOVE_ABS", position=0.19)  # beyond the soft limits: refused
        axis._peer.pump()
        assert [m.name for m in got] == ["NACK"] and ErrorCode(got[0]["error"]) is not ErrorCode.OK


def test_a_retransmitted_move_is_acked_again_without_move_started_and_the_client_takes_the_status() -> None:
    """A duplicate (its first ACK lost) is ACKed from the receiver's memory: no second
    MOVE_STARTED, and the move runs once. The client then reads the status after the move
    for its baseline, and ``wait`` ends on the target, not before."""
    with SimulatedAxis(seed=8) as sim:
        axis = sim.axis
        axis.move_to("100nm").wait(timeout=2)
        got = _record(axis)
        msg = make("MOVE_REL", distance=30e-9)
        first = axis._peer.sender.submit(msg, axis._peer.clock())
        axis._peer.link.send(first)
        axis._peer.link.send(first)  # the same seq again: a retransmission
        axis._peer.pump()
        assert [m.name for m in got] == ["MOVE_STARTED", "ACK", "ACK"]
        sim.advance(0.01)
        assert abs(sim.true_position_m - 130e-9) <= WINDOW_M  # moved once, by 30 nm
        # the client's fallback: no MOVE_STARTED for its command (the firmware sends none)
        sim.server._move_started = lambda s, seq: None  # type: ignore[method-assign]
        move = axis.move_to("-40nm")
        assert move.target_m == pytest.approx(-40e-9)
        final = move.wait(timeout=2)
        assert abs(sim.true_position_m + 40e-9) <= WINDOW_M and final.on_target


def test_the_expected_time_of_a_move_sent_alone_counts_from_the_farthest_point_known() -> None:
    """Without a status read in its path, a move's distance (its expected time, the wait's
    default timeout) is taken from the farthest of the last position read and the last
    targets known: a client that started a 1 um move and never read the status again
    still expects the whole way back."""
    with SimulatedAxis(seed=9) as sim:
        axis = sim.axis
        axis.move_to("0nm").wait(timeout=2)
        axis.move_to("1um")  # not waited for: the last status read shows 0 nm
        sim.advance(0.05)
        back = axis.move_to("-1um")
        assert back.distance_m == pytest.approx(-2e-6, abs=1e-9)
        back.wait(timeout=2)
        assert abs(sim.true_position_m + 1e-6) <= WINDOW_M
