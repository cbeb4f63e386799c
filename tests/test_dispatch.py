"""Handler coverage: every message a role receives has a handler there (protocol.dispatch).

The four receiving roles register their handlers by message name; what each must cover is
derived from the message table. A message added to the table (here: to a fixture copy of
it) without a handler on its receiving side fails these tests instead of being answered
UNKNOWN_MESSAGE at run time. The run-time half sends one of every message a device must
handle and checks that none is refused as unknown.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import pytest

from firmware_py.board_link import LinkBoardPort
from firmware_py.host_server import FirmwareServer
from host.client import Positioner
from host.sim.lockstep import LockstepStack, build_lockstep, connect_board
from host.sim.truth import TruthClient
from protocol.dispatch import RECEIVES, peer_handled, required, uncovered
from protocol.enums import ErrorCode
from protocol.links.inprocess import InProcessLink
from protocol.messages import BY_NAME, MESSAGES, Direction, Field, MessageSpec, Reliability, Role
from protocol.peer import Peer
from protocol.samples import example_message
from virtual_board import VirtualBoard


@dataclass
class Roles:
    """One live endpoint of each receiving role, wired in one process."""

    stack: LockstepStack
    server: FirmwareServer
    axis: Positioner
    truth: TruthClient

    def handlers(self, role: str) -> set[str]:
        if role == "observer":  # simulation only: the judge on the board's observer port
            return set(self.truth.handlers)
        if role == "firmware-from-host":
            return set(self.server.handlers)
        if role == "firmware-from-board":
            assert isinstance(self.stack.port, LinkBoardPort)
            return set(self.stack.port.handlers)
        if role == "board":
            assert self.stack.server is not None
            return set(self.stack.server.handlers)
        assert role == "host"
        return set(self.axis.handlers)


@pytest.fixture
def roles() -> Iterator[Roles]:
    stack = build_lockstep(seed=3)
    server = FirmwareServer(stack.firmware)
    host_end, fw_end = InProcessLink.pair("host")
    server.attach(fw_end)
    assert server.peer is not None
    fw_end.set_handler(server.peer.handle)  # the host's frames reach the firmware at once
    axis = Positioner(link=host_end, timeout=0.5)
    judge_end, board_end = InProcessLink.pair("truth")
    board_peer = Peer(board_end, role=Role.BOARD)
    board_end.set_handler(board_peer.handle)
    truth = TruthClient(link=judge_end)
    try:
        yield Roles(stack, server, axis, truth)
    finally:
        truth.close()
        board_peer.close()
        axis.close()
        server.detach()
        stack.close()


@pytest.mark.parametrize("role", sorted(RECEIVES))
def test_every_role_handles_every_message_it_receives(roles: Roles, role: str) -> None:
    assert uncovered(RECEIVES[role], roles.handlers(role)) == []


def test_required_sets_follow_the_table() -> None:
    """The sets are the table's, not a copy: spot-check them, and the Peer's own share."""
    assert required(Direction.FW_TO_BOARD) == {"DRIVE_DC", "DRIVE_SAWTOOTH", "DRIVE_STOP", "ADVANCE",
                                               "GET_BOARD_STATUS", "CLEAR_BOARD_FAULT"}
    assert required(Direction.BOARD_TO_FW) == {"HEARTBEAT"}
    assert required(Direction.FW_TO_HOST) == {"HEARTBEAT", "TELEMETRY", "TELEMETRY_AUX", "SESSION_STATE", "MOVE_STARTED"}
    assert required(Direction.BOARD_TO_OBSERVER) == {"BOARD_TRUTH", "BOARD_SILENCE"}  # simulation only
    assert "GET_STATUS" in required(Direction.HOST_TO_FW) and "IDENTIFY" not in required(Direction.HOST_TO_FW)
    assert {"BOARD_SAMPLE", "BOARD_STATUS", "BOARD_COUNTERS", "BOARD_INDEX", "STATUS", "STATUS_TARGET", "STATUS_COUNTERS", "PARAM_VALUE", "TIMING",
            "IDENTIFY", "IDENTIFY_REPLY", "ACK", "NACK"} == peer_handled()
    # every message of the table is received by some role (nothing is dead on arrival)
    everything = set().union(*(required(d) for d in RECEIVES.values())) | peer_handled()
    assert everything == {m.name for m in MESSAGES}


@pytest.mark.parametrize(("role", "direction", "reliability"), [
    ("firmware-from-host", Direction.HOST_TO_FW, Reliability.COMMAND),
    ("board", Direction.FW_TO_BOARD, Reliability.STREAM),
    ("host", Direction.FW_TO_HOST, Reliability.TELEMETRY),
    ("firmware-from-board", Direction.BOARD_TO_FW, Reliability.TELEMETRY),
    ("observer", Direction.BOARD_TO_OBSERVER, Reliability.TELEMETRY),
])
def test_a_new_message_without_a_handler_fails_coverage(roles: Roles, role: str, direction: Direction,
                                                        reliability: Reliability) -> None:
    """The acceptance check: one more row in (a fixture copy of) the table, no handler."""
    extra = MessageSpec(30, "NEW_THING", direction, reliability, (Field("x", "u8"),), "fixture only")
    table = (*MESSAGES, extra)
    assert uncovered(direction, roles.handlers(role), table) == ["NEW_THING"]
    assert uncovered(direction, roles.handlers(role) | {"NEW_THING"}, table) == []


def test_a_request_names_its_replies_so_the_peer_collects_them() -> None:
    extra = MessageSpec(30, "GET_THING", Direction.HOST_TO_FW, Reliability.REQUEST, (), "fixture only",
                        replies=("THING",))
    reply = MessageSpec(31, "THING", Direction.FW_TO_HOST, Reliability.REPLY, (), "fixture only")
    table = (*MESSAGES, extra, reply)
    assert "THING" in peer_handled(table)
    assert uncovered(Direction.HOST_TO_FW, set(), table)[:1] == ["CLEAR_FAULT"]
    assert "GET_THING" in uncovered(Direction.HOST_TO_FW, set(), table)


def test_peer_refuses_handlers_for_unknown_messages() -> None:
    a, b = InProcessLink.pair("x")
    try:
        with pytest.raises(ValueError, match="NO_SUCH"):
            Peer(a, role=Role.BOARD, handlers={"NO_SUCH": lambda m: None})
    finally:
        a.close()
        b.close()


def test_the_board_answers_one_of_everything_it_receives() -> None:
    """Run time: every firmware->board command and request is executed, none is unknown."""
    board = VirtualBoard(seed=1)
    peer, server = connect_board(board)
    try:
        peer.handshake(expected_role=Role.BOARD)
        for name in sorted(required(Direction.FW_TO_BOARD)):
            spec = BY_NAME[name]
            msg = example_message(spec, 0)
            if spec.reliability is Reliability.COMMAND:
                assert peer.command(name, **msg.values).name == "ACK", name
            elif spec.reliability is Reliability.REQUEST:
                replies = peer.request(name, **msg.values)
                assert [r.name for r in replies] == list(spec.replies), name
            else:
                peer.send(name, **msg.values)
        assert server.messages == len(required(Direction.FW_TO_BOARD))
        assert not [m for m in peer.inbox if m.name == "NACK" and m["error"] == ErrorCode.UNKNOWN_MESSAGE]
    finally:
        peer.close()
        server.close()


def test_the_host_handlers_take_telemetry_and_heartbeats(roles: Roles) -> None:
    """Run time on the host side: telemetry pairs become samples, heartbeats are kept."""
    server, axis = roles.server, roles.axis
    assert server.peer is not None
    server.peer.send("HEARTBEAT", uptime=1.5, mode=3, flags=2)
    server.peer.send("TELEMETRY", time_us=1000, position=1e-6)
    server.peer.send("TELEMETRY_AUX", time_tag=1000 & 0xFF, target=2e-6, voltage=12.5, mode=3)
    samples = axis.pending_telemetry()
    assert [(s.time_us, s.position_m, s.target_m, s.voltage_v) for s in samples] == [(1000, 1e-6, 2e-6, 12.5)]
    assert axis.last_heartbeat == (1.5, 3, 2)
