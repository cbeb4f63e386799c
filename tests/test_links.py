"""One link test suite, run over every transport (STYLE item 11): a real pty pair, a
loopback TCP socket, python-can ``virtual`` and the in-process pair."""

from __future__ import annotations

import os
import socket
import termios
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest

from protocol.enums import ErrorCode
from protocol.errors import EncodeError, LinkClosed, LinkError, NackError, SchemaMismatch
from protocol.framing import encode_frame
from protocol.links import InProcessLink, Link, open_link, parse_can_url
from protocol.links.pty import PtyPair, open_pty
from protocol.links.stream import SerialLink, StreamLink
from protocol.links.tcp import TcpServer
from protocol.messages import MESSAGES, SCHEMA_HASH, Message, Role, decode, frame_message, make, spec
from protocol.peer import Peer
from protocol.reliable import RetransmitPolicy
from protocol.samples import example_message

TRANSPORTS = ["pty", "tcp", "can", "inprocess"]
_can_counter = iter(range(10**6))


@contextmanager
def link_pair(kind: str) -> Iterator[tuple[Link[Any], Link[Any]]]:
    """(commander end, device end) of a fresh link of ``kind``; everything closed after."""
    closers: list[Any] = []
    try:
        if kind == "pty":
            pair = PtyPair()
            closers.append(pair)
            a = open_link(pair.names[0])
            closers.append(a)
            b = open_link(pair.names[1])
            closers.append(b)
        elif kind == "tcp":
            server = TcpServer()
            closers.append(server)
            a = open_link(server.url)
            closers.append(a)
            b = server.accept(timeout=5)
            closers.append(b)
        elif kind == "can":
            channel = f"stickslip-test-{os.getpid()}-{next(_can_counter)}"
            a = open_link(f"can:virtual:{channel}?node=5")
            closers.append(a)
            b = open_link(f"can:virtual:{channel}?node=5")
            closers.append(b)
        elif kind == "inprocess":
            a, b = InProcessLink.pair()
            closers += [a, b]
        else:  # pragma: no cover
            raise ValueError(kind)
        yield a, b
    finally:
        for c in reversed(closers):
            c.close()


@pytest.fixture(params=TRANSPORTS)
def links(request: pytest.FixtureRequest) -> Iterator[tuple[Link[Any], Link[Any]]]:
    with link_pair(request.param) as pair:
        yield pair


@contextmanager
def serving(peer: Peer) -> Iterator[Peer]:
    """Run a device peer in a thread for the duration of the block."""
    stop = threading.Event()
    errors: list[BaseException] = []

    def run() -> None:
        try:
            peer.serve(60.0, stop=stop.is_set)
        except LinkClosed:
            pass
        except BaseException as exc:  # surfaced in the test thread
            errors.append(exc)

    t = threading.Thread(target=run, name="device-peer")
    t.start()
    try:
        yield peer
    finally:
        stop.set()
        t.join(timeout=5)
        assert not t.is_alive()
    if errors:
        raise errors[0]


def record_writes(link: Link[Any]) -> list[bytes]:
    """Every write ``link`` (a byte stream) makes from now on, as the bytes written."""
    assert isinstance(link, StreamLink)
    writes: list[bytes] = []
    write = link._write

    def recorded(data: bytes) -> None:
        writes.append(bytes(data))
        write(data)

    link._write = recorded  # type: ignore[method-assign]
    return writes


def _recv(link: Link[Any], timeout: float = 2.0) -> Message:
    m = link.recv(timeout)
    assert m is not None, f"{link}: nothing received within {timeout} s"
    return m


def _same(sent: Message, got: Message, link: Link[Any]) -> None:
    assert got.name == sent.name
    assert got.values == sent.values
    if link.carries_seq or sent.spec.reliability.value == "command":
        assert got.seq == sent.seq


# --- the shared suite ----------------------------------------------------------------------
def test_every_message_crosses_in_both_directions(links: tuple[Link[Any], Link[Any]]) -> None:
    a, b = links
    for which in range(3):
        for s in MESSAGES:
            msg = example_message(s, which, seq=(s.id + which * 50) % 256, node=5)
            a.send(msg)
            _same(msg, _recv(b), b)
            b.send(msg)
            _same(msg, _recv(a), a)
    assert a.stats.tx_messages == b.stats.rx_messages == 3 * len(MESSAGES)


def test_bursts_arrive_complete_and_in_order(links: tuple[Link[Any], Link[Any]]) -> None:
    a, b = links
    sent = [make("MOVE_ABS", position=i * 1e-9, seq=i % 256) for i in range(500)]
    for m in sent:
        a.send(m)
    got = [_recv(b) for _ in sent]
    assert [g.seq for g in got] == [m.seq for m in sent]
    assert [g["position"] for g in got] == pytest.approx([m["position"] for m in sent], abs=1e-12)


def test_recv_timeout_returns_none_promptly(links: tuple[Link[Any], Link[Any]]) -> None:
    a, b = links
    assert b.recv(0) is None
    t0 = time.monotonic()
    assert b.recv(0.05) is None
    elapsed = time.monotonic() - t0
    assert 0.04 <= elapsed < 1.0


def test_bad_values_are_refused_before_anything_is_sent(links: tuple[Link[Any], Link[Any]]) -> None:
    a, b = links
    with pytest.raises(EncodeError, match="MOVE_ABS.position"):
        a.send(Message("MOVE_ABS", {"position": 1.0}))
    assert a.stats.tx_messages == 0
    assert b.recv(0.05) is None


def test_close_is_idempotent_and_final(links: tuple[Link[Any], Link[Any]]) -> None:
    a, b = links
    with a:
        pass
    assert a.closed
    a.close()
    with pytest.raises(LinkClosed):
        a.send(make("STOP"))
    with pytest.raises(LinkClosed):
        a.recv(0)


def test_commands_requests_and_handshake(links: tuple[Link[Any], Link[Any]]) -> None:
    a, b = links
    params = {1: 383_749_529.0}

    def handler(m: Message) -> object:
        if m.name == "SET_PARAM":
            if m["param_id"] not in params:
                return ErrorCode.UNKNOWN_PARAM
            params[m["param_id"]] = m["value"]
            return None
        if m.name == "GET_PARAM":
            if m["param_id"] not in params:
                raise NackError("no such parameter", ErrorCode.UNKNOWN_PARAM, 0)
            return make("PARAM_VALUE", param_id=m["param_id"], value=params[m["param_id"]])
        if m.name == "GET_STATUS":
            return [
                make("STATUS", position=1e-6, mode=1, flags=1, last_error=0),
                make("STATUS_TARGET", target=1e-6, voltage=1.0, frequency=0),
                make("STATUS_COUNTERS", slip_events=0, faults=0, tick_overruns=0, moves_done=1),
            ]
        return None

    host = Peer(a, role=Role.HOST, node_id=5)
    device = Peer(b, role=Role.FIRMWARE, node_id=5, handler=handler)
    with serving(device):
        assert host.handshake(expected_role=Role.FIRMWARE).node_id == 5
        assert host.command("SET_PARAM", param_id=1, value=1e8).name == "ACK"
        (reply,) = host.request("GET_PARAM", param_id=1)
        assert reply["value"] == 1e8
        with pytest.raises(NackError, match="UNKNOWN_PARAM") as exc:
            host.command("SET_PARAM", param_id=99, value=0.0)
        assert exc.value.code is ErrorCode.UNKNOWN_PARAM
        with pytest.raises(NackError, match="UNKNOWN_PARAM"):
            host.request("GET_PARAM", param_id=99)
        names = [m.name for m in host.request("GET_STATUS")]
        assert names == ["STATUS", "STATUS_TARGET", "STATUS_COUNTERS"]
    assert device.receiver.executed == 2


def test_lost_ack_is_retransmitted_and_executed_once(links: tuple[Link[Any], Link[Any]]) -> None:
    a, b = links
    executed: list[Message] = []
    host = Peer(a, role=Role.HOST, node_id=5, policy=RetransmitPolicy(rto_initial=0.03, rto_min=0.02))
    device = Peer(b, role=Role.FIRMWARE, node_id=5, handler=lambda m: executed.append(m))
    real_send = b.send
    dropped: list[Message] = []

    def lossy_send(msg: Message) -> None:
        if msg.name == "ACK" and not dropped:
            dropped.append(msg)  # the first ACK never arrives
            return
        real_send(msg)

    b.send = lossy_send  # type: ignore[method-assign]
    with serving(device):
        host.handshake()
        ack = host.command("MOVE_REL", distance=5e-9, timeout=2.0)
        assert ack.name == "ACK"
        host.command("STOP")
    assert len(dropped) == 1
    assert [m.name for m in executed] == ["MOVE_REL", "STOP"]  # exactly one execution each
    assert host.sender.stats.retransmissions >= 1
    assert device.receiver.duplicates >= 1


def test_schema_mismatch_is_refused_over_the_link(links: tuple[Link[Any], Link[Any]]) -> None:
    a, b = links
    host = Peer(a, role=Role.HOST, node_id=5)
    device = Peer(b, role=Role.FIRMWARE, node_id=5, handler=lambda m: None, schema_hash=SCHEMA_HASH ^ 0x5A5A)
    with serving(device), pytest.raises(SchemaMismatch, match=r"schema hash 0x[0-9a-f]{8}, ours is"):
        host.handshake()


# --- transport specifics ------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["pty", "tcp"])
def test_stream_links_resynchronise_after_garbage(kind: str) -> None:
    with link_pair(kind) as (a, b):
        assert isinstance(a, StreamLink)
        good = make("MOVE_ABS", position=2e-9, seq=7)
        a.write_raw(b"\x7e\x08garbage\x03\x0d\x0a\x7e\x7e")
        a.send(good)
        got = _recv(b)
        assert got == Message("MOVE_ABS", {"position": 2e-9}, 7)
        assert b.deframer.stats.skipped_bytes > 0  # type: ignore[attr-defined]


@pytest.mark.parametrize("kind", ["pty", "tcp"])
def test_device_nacks_intact_but_undecodable_frames(kind: str) -> None:
    with link_pair(kind) as (a, b):
        device = Peer(b, role=Role.FIRMWARE, handler=lambda m: None)
        assert isinstance(a, StreamLink)
        with serving(device):
            a.write_raw(encode_frame(3, 200, b""))  # unknown message id (all 5-bit ids are in use)
            a.write_raw(encode_frame(4, 13, b"\x00"))  # MOVE_ABS with 1 byte
            nacks = [_recv(a), _recv(a)]
        assert [(n["ref_seq"], n["ref_id"], n["error"]) for n in nacks] == [
            (3, 200, ErrorCode.UNKNOWN_MESSAGE),
            (4, 13, ErrorCode.BAD_LENGTH),
        ]


def test_pty_is_raw_so_control_bytes_survive() -> None:
    with PtyPair() as pair:
        for name in pair.names:
            fd = os.open(name, os.O_RDWR | os.O_NOCTTY)
            try:
                lflag = termios.tcgetattr(fd)[3]
                assert not lflag & (termios.ECHO | termios.ICANON | termios.ISIG)
            finally:
                os.close(fd)
        with open_link(pair.names[0]) as a, open_link(pair.names[1]) as b:
            # 0x03 (^C), 0x0d, 0x0a, 0x11/0x13 (XON/XOFF) in the payload
            msg = Message("SET_PARAM", {"param_id": 0x0D03, "value": 1.2611686178923354e-13}, 0x0A)
            a.send(msg)
            got = _recv(b)
            assert got.values["param_id"] == 0x0D03 and got.seq == 0x0A


def test_open_pty_gives_raw_ends_and_a_name() -> None:
    p = open_pty()
    try:
        assert p.name.startswith("/dev/")
        assert not termios.tcgetattr(p.slave_fd)[3] & termios.ICANON
    finally:
        p.close()
        p.close()


def test_tcp_sets_nodelay_on_both_ends() -> None:
    with TcpServer() as server:
        assert server.sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
        assert server.url.startswith("socket://127.0.0.1:")
        with open_link(server.url) as client, server.accept() as conn:
            assert isinstance(client, SerialLink)
            assert client.port._socket.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
            assert conn.sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)  # type: ignore[attr-defined]
            client.close()
            with pytest.raises(LinkClosed):
                conn.recv(1.0)


def test_closing_a_socket_url_ends_the_connection_without_pyserial_s_wait(monkeypatch: pytest.MonkeyPatch) -> None:
    """pyserial's socket:// close() sleeps 0.3 s after closing (0.3 s at the end of every CLI
    command); ours closes the same way (shutdown, close: the server sees the end at once)
    without it. The handler's sleeps are recorded, not timed."""
    import types

    import serial.urlhandler.protocol_socket as handler

    slept: list[float] = []
    monkeypatch.setattr(handler, "time", types.SimpleNamespace(sleep=slept.append))
    with TcpServer() as server:
        client = open_link(server.url)
        conn = server.accept()
        assert isinstance(client, SerialLink)
        port = client.port
        client.close()
        assert not port.is_open and port._socket is None and slept == []
        with pytest.raises(LinkClosed):  # the server's end sees EOF, as after pyserial's close
            conn.recv(1.0)
        conn.close()
        client.close()  # idempotent
        # and pyserial's own close() does sleep: what the test would catch coming back
        other = open_link(server.url)
        server.accept().close()
        assert isinstance(other, SerialLink)
        other.port.close()
        assert slept == [0.3]
        other.close()


def test_loop_and_spy_urls() -> None:
    with open_link("loop://") as loop:
        msg = make("ESTOP", seq=3)
        loop.send(msg)
        assert _recv(loop) == msg
    with PtyPair() as pair, open_link(f"spy://{pair.names[0]}") as spy, open_link(pair.names[1]) as other:
        spy.send(msg)  # spy:// wraps a device port and hexdumps the traffic to stderr
        assert _recv(other) == msg
        other.send(msg)
        assert _recv(spy) == msg


def test_in_process_synchronous_delivery() -> None:
    a, b = InProcessLink.pair()
    with a, b:
        got: list[Message] = []

        def board(m: Message) -> None:  # answers in the sender's thread, before send() returns
            got.append(m)
            b.send(make("BOARD_SAMPLE", counts=1, voltage=0.0, periods=0, valid=True,
                        generator=0, faults=0, index=False, seq=m.seq))

        b.set_handler(board)
        a.send(make("ADVANCE", time_ns=50_000, seq=1))
        assert [m.name for m in got] == ["ADVANCE"]
        reply = a.recv(0)
        assert reply is not None and reply.name == "BOARD_SAMPLE" and reply.seq == 1
        b.set_handler(None)
        a.send(make("STOP"))
        assert _recv(b).name == "STOP"
        b.close()
        with pytest.raises(LinkClosed):
            a.send(make("STOP"))
        with pytest.raises(LinkClosed):
            a.recv(0.1)


def test_send_encoded_is_send_of_the_message(links: tuple[Link[Any], Link[Any]]) -> None:
    # the per-tick entry (a message by its parts, payload encoded or None) on every transport:
    # what arrives is what send() of the same Message delivers
    a, b = links
    s = spec("DRIVE_DC")
    values = {"volts": 12.5, "ramp_time": 1e-4}
    a.send_encoded(s, values, 7, 5, s.pack(12.5, 1e-4))
    a.send_encoded(s, values, 8, 5, None)
    first, second = _recv(b), _recv(b)
    assert (first.name, second.name) == ("DRIVE_DC", "DRIVE_DC")
    assert first.values == second.values == decode(s.id, s.encode(values)).values
    if a.carries_seq:
        assert (first.seq, second.seq) == (7, 8)
    with pytest.raises(EncodeError):
        a.send_encoded(s, {"volts": 1e6, "ramp_time": 0.0}, 9, 5, None)  # nothing sent
    assert b.recv(0.05) is None


def test_in_process_send_encoded_delivers_synchronously_without_a_message_on_the_sending_side() -> None:
    a, b = InProcessLink.pair()
    with a, b:
        got: list[Message] = []
        b.set_handler(lambda m: got.append(m) or None)
        s = spec("ADVANCE")
        a.send_encoded(s, {"time_ns": 50_000}, 257, 0, s.pack(50_000))
        assert got == [Message("ADVANCE", {"time_ns": 50_000}, 1, 0)]  # seq on the wire: 8 bits
        assert got[0].payload == s.pack(50_000)
        assert (a.stats.tx_messages, b.stats.rx_messages) == (1, 1)
        a.send_encoded(s, {"time_ns": 0}, 2, 0, b"\x01")  # a payload of the wrong length
        assert len(got) == 1 and b.stats.rx_invalid == 1
        b.close()
        with pytest.raises(LinkClosed):
            a.send_encoded(s, {"time_ns": 0}, 3, 0, None)


def test_every_request_answer_on_a_synchronous_in_process_pair() -> None:
    # Peer._dispatch answers requests itself (the lock-step path): each form of a handler's
    # result, and the refusals, as on a queued link
    a, b = InProcessLink.pair("req")
    with a, b:
        result: dict[str, Any] = {}

        def on_get_param(m: Message) -> Any:
            r = result["r"]
            if isinstance(r, BaseException):
                raise r
            return r

        host = Peer(a, role=Role.HOST, node_id=3)
        device = Peer(b, role=Role.FIRMWARE, node_id=3, handlers={"GET_PARAM": on_get_param})
        b.set_handler(device.handle)
        a.set_handler(host.handle)
        assert host.handshake(expected_role=Role.FIRMWARE).node_id == 3
        value = make("PARAM_VALUE", param_id=1, value=2.5, seq=200, node=9)  # seq and node replaced
        result["r"] = value
        (reply,) = host.request("GET_PARAM", param_id=1)
        assert (reply.values, reply.seq, reply.node) == (value.values, host._request_seq, 0)
        result["r"] = [make("PARAM_VALUE", param_id=1, value=3.0)]
        assert [m["value"] for m in host.request("GET_PARAM", param_id=1)] == [3.0]
        result["r"] = Message("PARAM_VALUE", {"param_id": 1, "value": 4.0})  # no payload: encoded on the way
        assert [m["value"] for m in host.request("GET_PARAM", param_id=1)] == [4.0]
        for r, code in ((ErrorCode.UNKNOWN_PARAM, ErrorCode.UNKNOWN_PARAM), (ErrorCode.OK, ErrorCode.INTERNAL),
                        (NackError("no", ErrorCode.OUT_OF_RANGE, 0), ErrorCode.OUT_OF_RANGE)):
            result["r"] = r
            with pytest.raises(NackError) as exc:
                host.request("GET_PARAM", param_id=1, timeout=0.05, retries=0)
            assert exc.value.code is code
        result["r"] = RuntimeError("a bug")  # NACKed INTERNAL (synchronous: the requester raises first)
        with pytest.raises(NackError) as exc:
            host.request("GET_PARAM", param_id=1, timeout=0.05, retries=0)
        assert exc.value.code is ErrorCode.INTERNAL
        with pytest.raises(NackError) as exc:
            host.request("GET_BOARD_STATUS", timeout=0.05, retries=0)
        assert exc.value.code is ErrorCode.UNKNOWN_MESSAGE


def test_can_link_uses_standard_ids_and_filters_other_nodes() -> None:
    import can

    channel = f"stickslip-test-{os.getpid()}-filters"
    with open_link(f"can:virtual:{channel}?node=2") as a, open_link(f"can:virtual:{channel}?node=2") as b, \
            can.Bus(interface="virtual", channel=channel) as raw:
        a.send(make("MOVE_ABS", position=1e-9, seq=4))
        frame = raw.recv(1.0)
        assert frame is not None and not frame.is_extended_id and frame.arbitration_id == 2 << 5 | 13
        assert bytes(frame.data) == bytes([10, 0, 0, 0, 4])
        raw.send(can.Message(arbitration_id=3 << 5 | 15, data=b"\x00", is_extended_id=False))  # node 3
        raw.send(can.Message(arbitration_id=2 << 5 | 15, data=b"\x00", is_extended_id=True))  # extended
        raw.send(can.Message(arbitration_id=2 << 5 | 15, data=b"\x09", is_extended_id=False))
        assert _recv(b).name == "MOVE_ABS"  # from a
        got = _recv(b)
        assert got.name == "STOP" and got.seq == 9 and got.node == 2
        assert b.recv(0.05) is None  # node 3's and the extended frame never arrive


def test_a_late_reply_of_an_earlier_attempt_never_takes_a_place_in_the_answer_on_can() -> None:
    """CAN carries no sequence number on replies: the late STATUS_TARGET of a GET_STATUS that
    timed out, arriving just before the retry's answer, once made a "complete" answer of
    STATUS_TARGET, STATUS, STATUS_TARGET (a KeyError in the client; seen with two CAN axes
    referencing under load). A reply is now kept only in its place in the table's order."""
    import can

    from protocol.can import encode_can, is_extended

    channel = f"stickslip-test-{os.getpid()}-late-replies"
    names = spec("GET_STATUS").replies
    assert names == ("STATUS", "STATUS_TARGET", "STATUS_COUNTERS")

    def frame(name: str) -> can.Message:
        arb, data = encode_can(example_message(spec(name)), node=2)
        return can.Message(arbitration_id=arb, data=data, is_extended_id=is_extended(spec(name).id))

    with open_link(f"can:virtual:{channel}?node=2") as link, can.Bus(interface="virtual", channel=channel) as raw:
        host = Peer(link, role=Role.HOST)
        answered = threading.Event()

        def device() -> None:
            seen = 0
            while seen < 2:  # the request, then its retry
                got = raw.recv(2.0)
                if got is None:
                    return
                seen += 1
            for name in ("STATUS_TARGET", *names):  # the first attempt's late reply, then the answer
                raw.send(frame(name))
            answered.set()

        thread = threading.Thread(target=device, name="late-replies")
        thread.start()
        try:
            replies = host.request("GET_STATUS", timeout=0.2, retries=2)
        finally:
            thread.join()
        assert answered.is_set()
        assert [m.name for m in replies] == list(names)
        assert host.stale_replies == 1
        # and the first reply name starts an answer over: STATUS, STATUS (a retry's), ...
        host._request = (1, spec("GET_STATUS").id, names)
        host._replies = []
        for name in ("STATUS", "STATUS", "STATUS_TARGET"):
            assert host._dispatch(example_message(spec(name))) is None
        assert [m.name for m in host._replies] == ["STATUS", "STATUS_TARGET"] and host.stale_replies == 1
        host._request = None


def test_open_link_refuses_bad_urls_and_options() -> None:
    assert parse_can_url("can:virtual:bus0?node=3") == ("virtual", "bus0", {"node": 3})
    with pytest.raises(ValueError, match="unknown option 'bitrat'"):
        open_link("can:virtual:x?bitrat=5")
    with pytest.raises(ValueError, match="can:INTERFACE:CHANNEL"):
        open_link("can:virtual")
    with pytest.raises(ValueError, match="InProcessLink.pair"):
        open_link("inproc://x")
    with pytest.raises(LinkError, match="cannot open"):
        open_link("/dev/does-not-exist-stickslip")
    with pytest.raises(LinkError, match="cannot open"):
        open_link("can:no_such_interface_xyz:0")


@pytest.mark.parametrize("kind", ["pty", "tcp"])
def test_a_request_s_replies_leave_in_one_write_and_a_command_pipelines_behind_it(kind: str) -> None:
    """On a byte stream the device writes a request's replies at once (``Link.batch``): a
    pty or socket write can hand the CPU to the woken reader, once per write. And a
    command sent right behind a request (``after_send``) is answered after it, so the
    replies are the state before the command; ``wait_answer`` then collects its ACK."""
    state = {"moves": 3}

    def handler(m: Message) -> object:
        if m.name == "GET_STATUS":
            return [
                make("STATUS", position=1e-6, mode=4, flags=1, last_error=0),
                make("STATUS_TARGET", target=1e-6, voltage=1.0, frequency=0),
                make("STATUS_COUNTERS", slip_events=0, faults=0, tick_overruns=0, moves_done=state["moves"]),
            ]
        if m.name == "MOVE_ABS":
            state["moves"] += 1
        return None

    with link_pair(kind) as (a, b):
        writes = record_writes(b)
        host = Peer(a, role=Role.HOST, node_id=5)
        device = Peer(b, role=Role.FIRMWARE, node_id=5, handler=handler)
        with serving(device):
            host.handshake(expected_role=Role.FIRMWARE)
            del writes[:]
            replies = host.request("GET_STATUS")
            assert [m.name for m in replies] == ["STATUS", "STATUS_TARGET", "STATUS_COUNTERS"]
            assert len(writes) == 1
            assert writes[0] == b"".join(frame_message(r) for r in replies)  # the three frames, once
            sent: list[int] = []
            replies = host.request("GET_STATUS", after_send=lambda: sent.append(host.command_nowait("MOVE_ABS", position=2e-6)))
            assert replies[2]["moves_done"] == 3  # the state before the pipelined command
            assert host.wait_answer(sent[0], "MOVE_ABS").name == "ACK"
            assert host.request("GET_STATUS")[2]["moves_done"] == 4


def test_batch_writes_once_at_the_end_and_also_after_an_error() -> None:
    with link_pair("tcp") as (a, b):
        writes = record_writes(b)
        msgs = [make("STATUS", position=k * 1e-6, mode=1, flags=1, last_error=0) for k in range(3)]
        with b.batch():
            b.send(msgs[0])
            with b.batch():  # nested: the outer block writes
                b.send(msgs[1])
            assert writes == []
        assert writes == [frame_message(msgs[0]) + frame_message(msgs[1])]
        with pytest.raises(RuntimeError), b.batch():
            b.send(msgs[2])
            raise RuntimeError("a handler failed after its first reply")
        assert len(writes) == 2  # what was sent before the error still went out
        got = [_recv(a) for _ in range(3)]
        assert [m["position"] for m in got] == pytest.approx([0.0, 1e-6, 2e-6])
        assert b.stats.tx_messages == 3
