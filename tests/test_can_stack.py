"""The stack over CAN (issue 5 item 5): host, firmware and board as nodes on one python-can
``virtual`` channel, one and two axes, checked frame by frame with a raw observer bus
and cantools.

Lock-step (the firmware's virtual clock drives each board): the moves' outcome does not
depend on how this 2-core machine schedules the stack's threads, only their wall time.
"""

from __future__ import annotations

import itertools
import os
import time
from collections import Counter
from enum import Enum
from typing import Any

import can
import cantools
import pytest

from host.client import CommandRefused, Positioner
from host.stack.can_stack import (
    AxisNodes,
    CanStack,
    DrainingCanLink,
    can_url,
    command_lines,
    default_nodes,
    run_up_can,
)
from protocol.can import can_dlc, decode_can, split_can_id
from protocol.dbc import DBC_PATH
from protocol.enums import ErrorCode, Mode
from protocol.messages import BY_ID, BY_NAME, Direction, Reliability

_db = cantools.database.load_file(str(DBC_PATH), strict=True)
assert isinstance(_db, cantools.database.can.Database)
DB = _db
_channels = itertools.count()
NM = 1e-9


def _channel() -> str:
    return f"virtual:stickslip-canstack-{os.getpid()}-{next(_channels)}"


def _drain(bus: can.BusABC) -> list[can.Message]:
    """Everything the observer has received so far (no filters: recv(0) is exact)."""
    frames = []
    while (m := bus.recv(0)) is not None:
        frames.append(m)
    return frames


def _held_error(stack: CanStack, axis: int, target_m: float, seconds: float = 0.05) -> float:
    """Median |true position - target| (m) over ``seconds`` of a hold on the wall clock: the
    hold's position, not one instant of its noise-driven jitter (one reading right after
    ON_TARGET was 5.26 nm off once in a CI run; here single readings were 0.6-2.7 nm and
    the holds' medians 0.4-1.1 nm, three idle runs)."""
    errors: list[float] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end or len(errors) < 5:
        errors.append(abs(_true_position(stack, axis) - target_m))
        time.sleep(0.002)
    return sorted(errors)[len(errors) // 2]


def _true_position(stack: CanStack, axis: int) -> float:
    """The board's body position (slider + sub-step), as a logic analyser sees it."""
    b = stack.board(axis)
    return b.contact.w + b.plant.x_sub()


def _plain(values: dict[str, Any]) -> dict[str, Any]:
    """Enum and bool fields as the plain integers cantools returns."""
    out = dict(values)
    for k, v in values.items():
        if isinstance(v, Enum):
            out[k] = int(v.value)
        elif isinstance(v, bool):
            out[k] = int(v)
    return out


# ---------------------------------------------------------------------- (a) one axis
def test_host_firmware_board_as_three_nodes_on_one_channel() -> None:
    ch = _channel()
    with CanStack(ch, axes=1, lockstep=True, seed=3) as stack:
        fw_node, board_node = stack.nodes[0].firmware, stack.nodes[0].board
        assert (fw_node, board_node) == (1, 33)
        assert stack.host_url(0) == f"can:{ch}?node=1"
        p = stack.positioner(0)
        # handshake over CAN: the firmware answered on its own node with its identity
        assert p.identity.role.name == "FIRMWARE" and p.identity.node_id == fw_node
        assert stack.firmware(0).status().mode == Mode.IDLE

        st = p.move_to("100nm").wait(20)
        assert abs(st.position_m - 100 * NM) <= 5 * NM, st
        assert st.on_target and st.mode == Mode.AUTO
        assert abs(_true_position(stack, 0) - 100 * NM) <= 10 * NM

        p.last_move_started = None
        status = p.status
        calls: list[int] = []
        p.status = lambda *a, **k: calls.append(1) or status(*a, **k)  # type: ignore[method-assign]
        move = p.move_to("1mm")  # sent alone: MOVE_STARTED (its seq the ACK's) answered it over CAN too
        p.status = status  # type: ignore[method-assign]
        assert calls == []  # no status read: the fast path, not the fallback
        assert p.last_move_started is not None and p.last_move_started[1:] == pytest.approx((1, 1e-3), abs=0.1 * NM)
        st = move.wait(60)
        assert st.on_target and abs(st.position_m - 1e-3) <= 5 * NM, st
        assert st.slip_events > 5000  # it got there by stepping (~0.18 um per step)
        assert abs(_true_position(stack, 0) - 1e-3) <= 10 * NM

        st = p.status()
        assert st.state == "on-target" and st.moves_done == 2 and st.faults == 0
        assert st.target_m == pytest.approx(1e-3, abs=0.1 * NM)

        # parameter round trip (SET_PARAM command + GET_PARAM request, float32 on the wire)
        assert p.get_param("ontarget.window") == pytest.approx(2.48e-9, rel=1e-6)
        assert p.set_param("ontarget.window", "4nm") == pytest.approx(4e-9, rel=1e-6)
        assert p.get_param("ontarget.window") == pytest.approx(4e-9, rel=1e-6)
        assert stack.firmware(0).params["ontarget.window"] == pytest.approx(4e-9, rel=1e-6)
        assert p.get_param("info.tick_hz") == 20_000.0

        # a refused command: the NACK frame carries MOVE_ABS's id and SOFT_LIMIT on node 1
        with can.Bus(interface="virtual", channel=ch.split(":", 1)[1]) as observer:
            with pytest.raises(CommandRefused) as refused:
                p.move_to("150mm")
            frames = _drain(observer)
        assert refused.value.code is ErrorCode.SOFT_LIMIT
        nacks = [decode_can(f.arbitration_id, bytes(f.data)) for f in frames
                 if f.arbitration_id == (fw_node << 5 | BY_NAME["NACK"].id)]
        assert len(nacks) == 1
        assert nacks[0]["ref_id"] == BY_NAME["MOVE_ABS"].id
        assert nacks[0]["error"] == ErrorCode.SOFT_LIMIT
        moves = [f for f in frames if f.arbitration_id == (fw_node << 5 | BY_NAME["MOVE_ABS"].id)]
        assert len(moves) == 1 and nacks[0]["ref_seq"] == moves[0].data[-1]  # the command's seq byte
        assert p.status().target_m == pytest.approx(1e-3, abs=0.1 * NM)  # nothing was applied
        assert stack.errors() == []
        links = stack.links(0)
    assert all(link.closed for link in links)
    assert p._link.closed  # the stack closed the positioner it made
    assert abs(stack.board(0).amplifier.v) < 0.5  # stopping ramped the output to 0 V


# ---------------------------------------------------------------------- (b) two axes
def test_two_axes_on_one_bus_move_independently() -> None:
    ch = _channel()
    with CanStack(ch, axes=2, lockstep=True, seed=5) as stack, \
            can.Bus(interface="virtual", channel=ch.split(":", 1)[1]) as observer:
        assert stack.nodes == (AxisNodes(1, 33), AxisNodes(2, 34))
        a, b = stack.positioner(0), stack.positioner(1)
        assert (a.identity.node_id, b.identity.node_id) == (1, 2)

        # only A commanded: B (never commanded, IDLE at 0 V) does not move at all
        b0 = _true_position(stack, 1)
        st_b0 = b.status()
        st = a.move_to("200nm").wait(20)
        assert abs(st.position_m - 200 * NM) <= 5 * NM
        st_b = b.status()
        assert st_b.mode == Mode.IDLE and st_b.moves_done == 0 and st_b.slip_events == 0
        assert abs(st_b.position_m - st_b0.position_m) <= 5 * NM  # interferometer noise only
        assert abs(_true_position(stack, 1) - b0) <= 0.1 * NM

        # both at once, to their own targets
        ma, mb = a.move_to("-200nm"), b.move_to("-30um")
        sa, sb = ma.wait(30), mb.wait(30)
        assert abs(sa.position_m + 200 * NM) <= 5 * NM and sa.on_target
        assert abs(sb.position_m + 30e-6) <= 5 * NM and sb.on_target
        assert abs(_true_position(stack, 0) + 200 * NM) <= 10 * NM
        assert abs(_true_position(stack, 1) + 30e-6) <= 10 * NM

        # only B commanded: A holds -200 nm within noise while B steps 20 um
        a_true = _true_position(stack, 0)
        a_done = a.status().moves_done
        mb = b.move_to("-10um")
        a_seen = []
        while (st := mb.poll()) is None:
            a_seen.append(a.status().position_m)
        assert abs(st.position_m + 10e-6) <= 5 * NM
        assert len(a_seen) >= 3
        assert max(abs(x + 200 * NM) for x in a_seen) <= 5 * NM, a_seen
        assert abs(_true_position(stack, 0) - a_true) <= 5 * NM
        st_a = a.status()
        assert st_a.moves_done == a_done and st_a.target_m == pytest.approx(-200 * NM, abs=0.1 * NM)
        assert stack.firmware(0).status().counters.moves_completed == 2
        assert stack.firmware(1).status().counters.moves_completed == 2

        assert stack.firmware(0).status().counters.nacks == 0
        assert stack.firmware(1).status().counters.nacks == 0
        assert stack.errors() == []
        ticks = [stack.stats(i).ticks_run for i in (0, 1)]
        per_node = Counter(f.arbitration_id >> (8 if f.is_extended_id else 5) for f in _drain(observer))
        pairs = {n: [link for link in (*stack.links(0), *stack.links(1), a._link, b._link) if link.node == n]
                 for n in (1, 2, 33, 34)}
    # both axes' traffic was on the one bus (the observer saw all four nodes busy) ...
    assert set(per_node) == {1, 2, 33, 34} and min(per_node.values()) > 20, per_node
    # every lock-step tick of each axis was an ADVANCE and its BOARD_SAMPLE on its board's
    # node (how many ticks a free-running axis got is the threads' scheduling: 930 frames on
    # one board node under two CPU burners, against a fixed "> 1000")
    assert per_node[33] >= 2 * ticks[0] - 4 and per_node[34] >= 2 * ticks[1] - 4, (per_node, ticks)
    assert min(ticks) > 100, ticks
    # ... yet every link was handed frames of its own node only, and each end received what
    # the other end on its node sent (a few frames may still be in flight at shutdown)
    for node, ends in pairs.items():
        assert len(ends) == 2, node
        for me, other in (ends, ends[::-1]):
            assert isinstance(me, DrainingCanLink)
            assert set(me.rx_nodes) == {node}, (me.name, me.rx_nodes)
            assert me.foreign_frames == 0  # acceptance-filtered: never even queued here
            assert me.stats.rx_invalid == 0
            received = me.stats.rx_messages
            assert other.stats.tx_messages - 5 <= received <= other.stats.tx_messages, (me.name, node)


# ---------------------------------------------------------------------- (c) the wire
def test_observer_sees_our_ids_and_cantools_decodes_like_our_codec() -> None:
    ch = _channel()
    with CanStack(ch, axes=2, lockstep=True, seed=7) as stack:
        a, b = stack.positioner(0), stack.positioner(1)
        a.set_param("telemetry.rate_hz", 1000)  # TELEMETRY + TELEMETRY_AUX on node 1
        with can.Bus(interface="virtual", channel=ch.split(":", 1)[1]) as observer:
            st = a.move_to("300nm").wait(20)
            b.status()
            tel = list(a.telemetry(1000, duration_s=0.3))
            frames = _drain(observer)
        assert abs(st.position_m - 300 * NM) <= 5 * NM
        # joined TELEMETRY + TELEMETRY_AUX pairs, from the start of the move (queued) to rest
        assert len(tel) >= 3 and [s.time_us for s in tel] == sorted(s.time_us for s in tel)
        assert abs(tel[-1].position_m - 300 * NM) <= 10 * NM and tel[-1].target_m == pytest.approx(300 * NM)
        assert tel[-1].mode == Mode.AUTO

    nodes = {n for pair in stack.nodes for n in (pair.firmware, pair.board)}
    # (the whole traffic is counted below in the firmware's time, not in the wall's: a loaded
    # machine runs fewer lock-step ticks while the client waits)
    seen: dict[str, int] = {}
    for f in frames:
        assert not f.is_fd and not f.is_remote_frame and not f.is_error_frame
        ext = bool(f.is_extended_id)
        assert f.arbitration_id <= (0x3FFF if ext else 0x7FF) and f.dlc <= 8 and f.dlc == len(f.data)
        node, msg_id = split_can_id(f.arbitration_id, ext)
        # messages 0..31 in standard frames, 32.. (the session messages) in extended ones
        assert f.arbitration_id == node << (8 if ext else 5) | msg_id and node in nodes and ext == (msg_id >= 32)
        spec = BY_ID[msg_id]
        assert f.dlc == can_dlc(msg_id)
        # host<->firmware messages on firmware nodes, firmware<->board ones on board nodes
        on_board_node = node in (33, 34)
        board_side = bool(spec.direction & (Direction.FW_TO_BOARD | Direction.BOARD_TO_FW))
        host_side = bool(spec.direction & (Direction.HOST_TO_FW | Direction.FW_TO_HOST))
        assert board_side if on_board_node else host_side, (spec.name, node)
        ours = decode_can(f.arbitration_id, bytes(f.data), ext)
        theirs = DB.get_message_by_frame_id(msg_id, force_extended_id=ext).decode(
            bytes(f.data), decode_choices=False, scaling=True)
        expected = _plain(dict(ours.values))
        if spec.reliability is Reliability.COMMAND:
            expected["seq"] = ours.seq
        assert theirs == expected, (spec.name, f)
        seen[spec.name] = seen.get(spec.name, 0) + 1
    for name in ("BOARD_SAMPLE", "ADVANCE", "DRIVE_DC", "TELEMETRY", "TELEMETRY_AUX", "STATUS",
                 "STATUS_TARGET", "STATUS_COUNTERS", "MOVE_ABS", "ACK", "SET_PARAM", "SESSION_STATE"):
        assert seen.get(name, 0) >= 1, (name, seen)
    # one BOARD_SAMPLE per tick of axis 0 alone (20 kHz lock-step) over the firmware time the
    # telemetry spans, and the move's own >= 5 ms on-target dwell (100 ticks): counts in the
    # firmware's time, not the wall's (a loaded machine runs fewer ticks per wall second)
    span_ticks = (tel[-1].time_us - tel[0].time_us) * 20e3 / 1e6
    assert seen["BOARD_SAMPLE"] >= max(100, span_ticks) and seen["TELEMETRY"] >= 3, (seen, span_ticks)
    # each of those ticks also sent its ADVANCE (one per sample, on the same board node)
    assert seen["ADVANCE"] >= seen["BOARD_SAMPLE"] - 2 and len(frames) >= 2 * max(100, span_ticks), (seen, len(frames))


# ---------------------------------------------------------------------- helpers
def test_node_scheme_urls_and_command_lines() -> None:
    assert default_nodes(2) == (AxisNodes(1, 33), AxisNodes(2, 34))
    assert can_url("socketcan:vcan0", 2) == "can:socketcan:vcan0?node=2"
    lines = command_lines("socketcan:vcan0", 2, tick_hz=1000)
    assert lines[0] == ["stickslip", "board", "--listen", "can:socketcan:vcan0?node=33", "--node-id", "33",
                        "--seed", "0"]
    assert lines[1] == ["stickslip", "firmware", "--board", "can:socketcan:vcan0?node=33", "--listen",
                        "can:socketcan:vcan0?node=1", "--node-id", "1", "--tick-hz", "1000"]
    assert lines[3][lines[3].index("--listen") + 1] == "can:socketcan:vcan0?node=2"
    assert all("--lockstep" in line for line in command_lines("socketcan:vcan0", 1, lockstep=True))
    with pytest.raises(ValueError, match="used twice"):
        command_lines("socketcan:vcan0", [AxisNodes(1, 1)])
    with pytest.raises(ValueError, match="outside"):
        CanStack("virtual:x", nodes=[AxisNodes(1, 64)])
    with pytest.raises(ValueError, match="udp_multicast"):
        CanStack("udp_multicast:239.74.163.2", axes=1)
    with pytest.raises(ValueError):
        can_url("virtual", 1)
    # a failure while starting closes whatever was opened (the leak check would say otherwise)
    with pytest.raises(KeyError):
        CanStack(_channel(), axes=2, lockstep=True, params={"no.such.param": 1.0})
    stack = CanStack(_channel(), lockstep=True)
    stack.stop()
    stack.stop()  # idempotent
    with pytest.raises(RuntimeError, match="stopped"):
        stack.positioner(0)


def test_up_can_runs_until_stopped_and_a_second_process_view_connects() -> None:
    ch = _channel()
    lines: list[str] = []
    seen: dict[str, Any] = {}

    def stop() -> bool:
        # runs in the up loop: talk to axis 0 as a host would, then stop
        if "status" not in seen and any(line.startswith("CAN_READY axis=0") for line in lines):
            url = lines[[i for i, x in enumerate(lines) if x.startswith("CAN_READY axis=0")][0]].split()[2][5:]
            with Positioner(url, node_id=1) as p:
                seen["status"] = p.status()
        return "status" in seen

    ready: list[dict[str, Any]] = []
    assert run_up_can(ch, axes=1, lockstep=True, stop=stop, out=lines.append, on_ready=ready.append,
                      poll_s=0.01) == 0
    assert f"CAN_READY axis=0 host=can:{ch}?node=1 firmware_node=1 board_node=33" in lines
    assert ready[0]["host"] == f"can:{ch}?node=1" and ready[0]["lockstep"] is True
    assert seen["status"].mode == Mode.IDLE


@pytest.mark.wallclock
def test_wall_clock_two_axes_at_the_default_tick() -> None:
    """The stack on the wall clock (500 Hz, gains designed for it): both axes reach
    their targets although this shared machine makes the threads miss some ticks.

    Judged on the boards' true positions: the firmware's reported position and its
    ON_TARGET flag are its own noisy reading (the flag implies the reading is within
    2.48 nm). Each executive's schedule follows the wall clock: a slot never runs before
    its time, and missed slots are counted, so the slots elapsed cover the run; they are
    read from the final statistics the runtime returns when it stops."""
    t_start = time.perf_counter()
    with CanStack(_channel(), axes=2, lockstep=False) as stack:
        t_ready = time.perf_counter()
        assert stack.tick_hz == 500.0
        a, b = stack.positioner(0), stack.positioner(1)
        assert a.get_param("fine.kp") == pytest.approx(stack.firmware(0).params["fine.kp"], rel=1e-6)
        ma, mb = a.move_to("100nm"), b.move_to("-20um")
        assert ma.wait(10).on_target
        assert _held_error(stack, 0, 100 * NM) <= 5 * NM
        assert mb.wait(10).on_target
        assert _held_error(stack, 1, -20e-6) <= 5 * NM
        for axis in (0, 1):
            assert stack.firmware(axis).status().counters.faults == 0
        time.sleep(0.5)  # the executives run on, holding
        t_stop = time.perf_counter()
        stack.stop()
        t_end = time.perf_counter()
        for axis in (0, 1):
            stats = stack.stats(axis)
            # missed ticks are counted, not bounded: they depend on the machine's other load
            # (9 % at load 2.5, over 50 % with three test runs at once); the moves end anyway.
            # Measured here: 0.09-0.14 s to the second arrival (true errors 0.1-1.9 nm),
            # then 300-340 slots elapsed at the stop, 0-9 of them missed.
            assert 0 < stats.ticks_run <= stats.slots, stats
            assert stats.slots <= stack.tick_hz * (t_end - t_start) + 1, stats  # never ahead of time
            # never behind it but for the stall of the firmware thread's last slot (0.2 s allowed)
            assert stats.slots >= stack.tick_hz * (t_stop - t_ready - 0.2), stats
        assert stack.errors() == []
