"""Reliable commands (pure logic, explicit time) and the handshake."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from protocol.enums import ErrorCode
from protocol.errors import LinkTimeout, ProtocolError, SchemaMismatch
from protocol.handshake import Identity, check_peer, identity_message
from protocol.links import InProcessLink
from protocol.messages import SCHEMA_HASH, Message, Role, make
from protocol.peer import Peer
from protocol.reliable import ReliableReceiver, ReliableSender, RetransmitPolicy


def _refuse(cmd: Message) -> Callable[[ErrorCode], Message]:
    def nack(code: ErrorCode) -> Message:
        return Message("NACK", {"ref_seq": cmd.seq, "ref_id": cmd.spec.id, "error": code, "field_index": 255}, cmd.seq)
    return nack


def _ack(cmd: Message) -> Message:
    return Message("ACK", {"ref_seq": cmd.seq, "ref_id": cmd.id}, cmd.seq)


def test_lost_ack_leads_to_one_retransmit_and_exactly_one_execution() -> None:
    pol = RetransmitPolicy(rto_initial=0.05, rto_min=0.025)
    tx, rx = ReliableSender(pol), ReliableReceiver()
    executed: list[Message] = []

    def execute(m: Message) -> Message:
        executed.append(m)
        return _ack(m)

    cmd = tx.submit(make("MOVE_REL", distance=1e-6), now=0.0)
    first_answer = rx.handle(cmd, execute, _refuse(cmd))  # executed; this ACK is lost on the way back
    assert first_answer is not None and len(executed) == 1
    assert tx.poll(0.049) == []  # not yet due
    again = tx.poll(0.050)  # RTO expired: resend
    assert [m.seq for m in again] == [cmd.seq]
    answer = rx.handle(again[0], execute, _refuse(again[0]))  # duplicate: replay, do not execute
    assert answer == first_answer
    assert len(executed) == 1 and rx.duplicates == 1
    assert tx.on_answer(answer["ref_seq"], 0.051) is not None
    assert tx.in_flight == 0 and tx.stats.retransmissions == 1
    assert tx.on_answer(answer["ref_seq"], 0.052) is None  # a late duplicate ACK is harmless


def test_go_back_n_keeps_order_after_a_lost_command() -> None:
    tx, rx = ReliableSender(RetransmitPolicy(window=4)), ReliableReceiver()
    order: list[float] = []

    def execute(m: Message) -> Message:
        order.append(m["position"])
        return _ack(m)

    first = tx.submit(make("MOVE_ABS", position=-1e-9), 0.0)  # synchronises the receiver
    tx.on_answer(rx.handle(first, execute, _refuse(first))["ref_seq"], 0.001)  # type: ignore[index]
    sent = [tx.submit(make("MOVE_ABS", position=i * 1e-9), 0.0) for i in range(4)]
    assert not tx.can_submit()
    with pytest.raises(ProtocolError, match="in flight"):
        tx.submit(make("STOP"), 0.0)
    # the first of them is lost; the others arrive after a gap and are dropped
    assert [rx.handle(m, execute, _refuse(m)) for m in sent[1:]] == [None, None, None]
    assert rx.dropped == 3
    for m in tx.poll(1.0):  # go back: everything unacknowledged, in order
        answer = rx.handle(m, execute, _refuse(m))
        assert answer is not None
        tx.on_answer(answer["ref_seq"], 1.001)
    assert order == [-1e-9] + [i * 1e-9 for i in range(4)]
    assert tx.in_flight == 0


def test_out_of_order_and_duplicates_once_synchronised() -> None:
    rx = ReliableReceiver(history=32)
    count = 0

    def execute(m: Message) -> Message:
        nonlocal count
        count += 1
        return _ack(m)

    msgs = [make("STOP", seq=s % 256) for s in range(250, 262)]  # wraps through 255 -> 0
    for m in msgs:
        assert rx.handle(m, execute, _refuse(m)) is not None
    assert count == 12 and rx.expected == 262 % 256
    assert rx.handle(msgs[3], execute, _refuse(msgs[3])) == _ack(msgs[3])  # old: replayed
    assert rx.handle(make("STOP", seq=100), execute, _refuse(make("STOP", seq=100))) is None  # a gap: dropped
    assert count == 12 and rx.dropped == 1


def test_backoff_rtt_estimate_and_giving_up() -> None:
    pol = RetransmitPolicy(rto_initial=0.05, rto_min=0.025, rto_max=1.0, max_retries=3)
    tx = ReliableSender(pol)
    # a clean round trip of 10 ms brings the RTO down to its floor
    m = tx.submit(make("STOP"), 0.0)
    tx.on_answer(m.seq, 0.010)
    assert tx.stats.srtt == pytest.approx(0.010)
    assert tx.rto == pytest.approx(0.030)  # srtt + 4 * rttvar = 0.01 + 4 * 0.005
    m = tx.submit(make("STOP"), 1.0)
    times = []
    now = 1.0
    with pytest.raises(LinkTimeout, match=r"STOP \(seq 1\) not acknowledged after 3 retransmissions"):
        while True:
            deadline = tx.next_deadline()
            assert deadline is not None
            now = deadline
            if tx.poll(now):
                times.append(round(now - 1.0, 6))
    assert times == [0.03, 0.09, 0.21]  # the 30 ms RTO, then doubled after each timeout


def test_policy_is_validated() -> None:
    with pytest.raises(ValueError):
        RetransmitPolicy(rto_min=0.1, rto_initial=0.05)
    with pytest.raises(ValueError):
        RetransmitPolicy(window=200)


# --- handshake ---------------------------------------------------------------------------------
def test_check_peer_refuses_another_schema_hash_with_a_message() -> None:
    me = Identity(Role.HOST)
    other = Identity(Role.FIRMWARE, schema_hash=SCHEMA_HASH ^ 1)
    with pytest.raises(SchemaMismatch, match="SCHEMA_MISMATCH.*schema hash.*another message table") as exc:
        check_peer(me, other)
    assert exc.value.code is ErrorCode.SCHEMA_MISMATCH
    with pytest.raises(SchemaMismatch, match="protocol v2"):
        check_peer(me, Identity(Role.FIRMWARE, protocol_version=2))
    with pytest.raises(SchemaMismatch, match="expected a board"):
        check_peer(me, Identity(Role.FIRMWARE), expected_role=Role.BOARD)
    assert check_peer(me, Identity(Role.FIRMWARE, 3)).node_id == 3
    msg = identity_message(Identity(Role.BOARD, 7), reply=True)
    assert Identity.from_message(msg) == Identity(Role.BOARD, 7)


def _sync_pair(device: Peer, host_link: InProcessLink, dev_link: InProcessLink) -> None:
    """Lock-step wiring: frames sent to the device are handled in the sender's thread."""
    dev_link.set_handler(device.handle)


def test_handshake_refuses_a_peer_built_from_another_table() -> None:
    a, b = InProcessLink.pair()
    with a, b:
        host = Peer(a, role=Role.HOST)
        device = Peer(b, role=Role.FIRMWARE, handler=lambda m: None, schema_hash=SCHEMA_HASH ^ 0xFF)
        _sync_pair(device, a, b)
        with pytest.raises(SchemaMismatch, match="schema hash") as exc:
            host.handshake(timeout=0.2)
        assert "another message table" in str(exc.value)
        # and the device refuses commands from the mismatched host
        with pytest.raises(Exception, match="SCHEMA_MISMATCH"):
            host.command("STOP", timeout=0.5)


def test_handshake_and_commands_in_lock_step() -> None:
    a, b = InProcessLink.pair()
    executed: list[str] = []

    def handler(m: Message) -> object:
        executed.append(m.name)
        if m.name == "GET_PARAM":
            return make("PARAM_VALUE", param_id=m["param_id"], value=2.5)
        return None

    with a, b:
        host = Peer(a, role=Role.HOST)
        device = Peer(b, role=Role.FIRMWARE, node_id=0, handler=handler)
        _sync_pair(device, a, b)
        assert host.handshake().role is Role.FIRMWARE
        assert device.peer_identity == Identity(Role.HOST)
        assert host.command("MOVE_ABS", position=1e-6).name == "ACK"
        (value,) = host.request("GET_PARAM", param_id=1)
        assert value["value"] == 2.5
        assert executed == ["MOVE_ABS", "GET_PARAM"]


def test_telemetry_halves_are_joined_and_losses_counted() -> None:
    from protocol.enums import Mode
    from protocol.telemetry import TelemetryJoiner

    j = TelemetryJoiner()
    head = make("TELEMETRY", time_us=1000, position=5e-9)
    aux = make("TELEMETRY_AUX", time_tag=1000 % 256, target=6e-9, voltage=1.5, mode=Mode.FINE)
    assert j.feed(head) is None
    sample = j.feed(aux)
    assert sample is not None and sample.time_us == 1000 and sample.target_m == 6e-9 and sample.mode is Mode.FINE
    j.feed(make("TELEMETRY", time_us=2000, position=0.0))  # its AUX is lost
    j.feed(head)
    assert j.feed(make("TELEMETRY_AUX", time_tag=7, target=0.0, voltage=0.0, mode=Mode.IDLE)) is None  # wrong tag
    assert j.samples == 1 and j.unpaired == 3


# ------------------------------------------------------------------ the contract of §4, exactly
def _device() -> tuple[Peer, InProcessLink, list[str]]:
    host_link, dev_link = InProcessLink.pair("contract")
    ran: list[str] = []

    def run(m: Message) -> None:
        ran.append(f"{m.name}:{m.seq}")

    device = Peer(dev_link, role=Role.FIRMWARE, handlers={"MOVE_REL": run, "STOP": run, "MOVE_ABS": run})
    dev_link.set_handler(device.handle)
    return device, host_link, ran


def _answers(link: InProcessLink) -> list[tuple[str, int, int]]:
    out = []
    while (m := link.recv(0)) is not None:
        out.append((m.name, m["ref_seq"], int(m.values.get("error", 0))))
    return out


def test_a_frame_refused_before_execution_consumes_its_seq() -> None:
    """A MOVE_ABS whose field is out of range is NACKed with the field's index *and* its SEQ
    is used: the commander's next command (SEQ + 1) runs (it once waited for SEQ again)."""
    device, host, ran = _device()
    with device, host:
        host.send(make("STOP", seq=10))
        too_far = (2_100_000_000).to_bytes(4, "little", signed=True)  # 0.21 m: outside +-0.2 m
        host._send_internal((11, make("MOVE_ABS", position=0.0).spec.id, too_far))
        device.poll(0.1)
        host.send(make("STOP", seq=12))
        assert _answers(host) == [("ACK", 10, 0), ("NACK", 11, int(ErrorCode.OUT_OF_RANGE)), ("ACK", 12, 0)]
        assert ran == ["STOP:10", "STOP:12"]
        host._send_internal((11, make("MOVE_ABS", position=0.0).spec.id, too_far))  # its duplicate
        device.poll(0.1)
        assert _answers(host) == [("NACK", 11, int(ErrorCode.OUT_OF_RANGE))]


def test_duplicates_are_matched_on_seq_and_message_id() -> None:
    """A STOP that reuses an executed MOVE_REL's SEQ once got the MOVE_REL's ACK and was not
    executed; now it is NACKed BAD_SEQUENCE. A true duplicate still gets the stored ACK."""
    device, host, ran = _device()
    with device, host:
        host.send(make("MOVE_REL", distance=1e-6, seq=20))
        host.send(make("STOP", seq=21))
        host.send(make("MOVE_REL", distance=1e-6, seq=20))  # a retransmission: answered, not run again
        host.send(make("STOP", seq=20))  # another command on an old SEQ
        assert _answers(host) == [("ACK", 20, 0), ("ACK", 21, 0), ("ACK", 20, 0),
                                  ("NACK", 20, int(ErrorCode.BAD_SEQUENCE))]
        assert ran == ["MOVE_REL:20", "STOP:21"]
        host.send(make("STOP", seq=22))  # the session goes on
        assert _answers(host) == [("ACK", 22, 0)] and ran[-1] == "STOP:22"
