"""Sessions and access (issue 10, items 4 and 5), in one process and in lock-step.

One firmware served to several host connections (in-process links, the firmware's
executive driving both the control tick and the host server), as `stickslip up` serves
TCP clients: a token is needed before anything is answered, one client controls and the
others observe, take-over is explicit and the old client is told, a lost controller's
move is stopped, and the safety parameters need the engineering level. Motion is judged
on the board's true position (SPEC §6), never on the firmware's flags.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import pytest

from firmware_py.host_server import MAX_HOST_CLIENTS, FirmwareServer
from host.client import CommandRefused, ConnectionFailed, ControlLost, Positioner
from host.sim.lockstep import LockstepStack, build_lockstep
from protocol.enums import Access, ErrorCode, StatusFlag
from protocol.errors import NackError
from protocol.links.inprocess import InProcessLink
from protocol.messages import Role
from protocol.peer import Peer

TOKEN = 0x1234_5678_9ABC
TICK_HZ = 20_000.0


@dataclass
class Served:
    """A lock-step firmware + board and its host server; :meth:`connect` opens a client."""

    stack: LockstepStack
    server: FirmwareServer
    clients: list[Positioner | Peer] = field(default_factory=list)

    def connect(self, **kwargs: object) -> Positioner:
        host_end, fw_end = self._link()
        p = Positioner(link=host_end, timeout=0.5, **kwargs)  # type: ignore[arg-type]
        self.clients.append(p)
        return p

    def raw(self) -> Peer:
        """A bare host Peer after IDENTIFY only (no SESSION)."""
        host_end, _ = self._link()
        peer = Peer(host_end, role=Role.HOST)
        peer.handshake(timeout=0.5)
        self.clients.append(peer)
        return peer

    def _link(self) -> tuple[InProcessLink, InProcessLink]:
        host_end, fw_end = InProcessLink.pair("host")
        before = len(self.server.sessions)
        self.server.attach(fw_end)
        if len(self.server.sessions) > before:  # attached (not refused): frames reach it at once
            fw_end.set_handler(self.server.sessions[-1].peer.handle)
        return host_end, fw_end

    def run_s(self, seconds: float) -> None:
        self.stack.executive.run(int(round(seconds * TICK_HZ)))

    def truth_m(self) -> float:
        return self.stack.board.sample().position_m


@contextmanager
def served(token: int | None = TOKEN, seed: int = 1) -> Iterator[Served]:
    stack = build_lockstep(seed=seed, tick_hz=TICK_HZ)
    server = FirmwareServer(stack.firmware, token=token)
    stack.executive.add_task("host", server.tick, period_ticks=1, priority=10)
    s = Served(stack, server)
    try:
        yield s
    finally:
        for c in s.clients:
            c.close()
        server.detach()
        stack.close()


def _refused(code: ErrorCode, fn: Callable[[], object]) -> None:
    with pytest.raises(CommandRefused) as exc:
        fn()
    assert exc.value.code is code, exc.value


# ---------------------------------------------------------------------- the token
def test_without_the_token_nothing_is_answered_and_nothing_moves() -> None:
    with served() as s:
        start = s.truth_m()
        raw = s.raw()
        for name, values in (("GET_STATUS", {}), ("GET_PARAM", {"param_id": 1})):
            with pytest.raises(NackError) as exc:
                raw.request(name, timeout=0.1, retries=1, **values)
            assert exc.value.code is ErrorCode.TOKEN_REQUIRED
        for name, values in (("SET_MODE", {"mode": 3}), ("MOVE_ABS", {"position": 1e-6}),
                             ("SET_PARAM", {"param_id": 1, "value": 1.0}), ("OPEN_LOOP_DC", {"volts": 50.0,
                                                                                          "ramp_time": 0.0})):
            with pytest.raises(NackError) as exc:
                raw.command(name, timeout=0.2, **values)
            assert exc.value.code is ErrorCode.TOKEN_REQUIRED, name
        s.run_s(0.01)
        fw = s.stack.firmware
        assert fw.params["fine.kp"] == pytest.approx(383_749_529.0) and s.server.controller is None
        assert abs(s.truth_m() - start) < 5e-9  # noise-free truth: nothing moved

        # a wrong token: refused by name, and the connection is closed at the next tick
        with pytest.raises(ConnectionFailed, match="TOKEN_REQUIRED"):
            s.connect(token=TOKEN ^ 1)
        s.run_s(1e-3)
        assert s.server.bad_tokens == 1 and len(s.server.sessions) == 1  # only the raw one is left

        # the right token: an observer that may read
        p = s.connect(token=TOKEN)
        assert p.access is Access.OBSERVER and p.status().mode.name == "IDLE"


def test_a_firmware_without_a_token_serves_observers_at_once() -> None:
    with served(token=None) as s:
        p = s.connect()
        assert p.access is Access.OBSERVER
        p.set_mode("auto")  # the first command takes free control
        assert p.access is Access.CONTROLLER and s.server.controller is not None


# ---------------------------------------------------------------------- one controller
def test_one_controller_observers_stop_and_an_explicit_take_over() -> None:
    with served() as s:
        a = s.connect(token=TOKEN)
        mv = a.move_to("20um")  # the first command: a takes control
        assert a.access is Access.CONTROLLER
        s.run_s(2e-3)
        b = s.connect(token=TOKEN)
        assert b.access is Access.OBSERVER and b.status().moving  # observers read
        _refused(ErrorCode.CONTROL_HELD, lambda: b.move_to("-20um"))
        _refused(ErrorCode.CONTROL_HELD, lambda: b.set_param("fine.kp", 1e8))
        _refused(ErrorCode.CONTROL_HELD, b.take_control)
        b.set_param("telemetry.rate_hz", 100)  # the observer's own stream: allowed
        s.run_s(2e-3)
        assert a.status().moving
        b.stop()  # stopping is always allowed
        s.run_s(5e-3)
        at_stop = s.truth_m()
        s.run_s(20e-3)
        assert abs(s.truth_m() - at_stop) < 200e-9  # stopped: at most the period in progress
        assert 0.0 < at_stop < 20e-6

        # take-over: explicit, and the old controller is told
        c = s.connect(token=TOKEN, take_over=True)
        assert c.access is Access.CONTROLLER
        a.status()  # a reads its queued SESSION_STATE
        assert a.access is Access.OBSERVER and "taken over" in a.control_lost
        with pytest.raises(ControlLost):
            mv.poll()
        _refused(ErrorCode.CONTROL_HELD, lambda: a.move_to("0um"))
        goal = s.truth_m() + 1e-6
        c.move_to(goal)
        s.run_s(50e-3)
        assert abs(s.truth_m() - goal) <= 2.48e-9 + 1e-9  # c moves the stage, judged on truth

        # releasing control lets another client take it without take-over
        c.release()
        assert c.access is Access.OBSERVER and s.server.controller is None
        a.take_control()
        assert a.access is Access.CONTROLLER and a.control_lost == ""


def test_more_clients_than_the_limit_are_refused() -> None:
    with served() as s:
        for _ in range(MAX_HOST_CLIENTS):
            s.connect(token=TOKEN)
        with pytest.raises(ConnectionFailed):
            s.connect(token=TOKEN)
        assert s.server.refused_connections == 1 and len(s.server.sessions) == MAX_HOST_CLIENTS


# ---------------------------------------------------------------------- a lost controller
def _mid_move(s: Served) -> tuple[Positioner, float]:
    p = s.connect(token=TOKEN)
    p.move_to("1mm")
    s.run_s(30e-3)  # stepping: ~30 um in
    here = s.truth_m()
    assert 5e-6 < here < 900e-6, here
    return p, here


def test_a_controller_lost_mid_move_stops_its_move() -> None:
    with served() as s:
        p, _ = _mid_move(s)
        p.close()  # the client dies: its link closes (a killed process's socket does the same)
        s.run_s(1e-3)
        lost_at = s.truth_m()
        s.run_s(100e-3)
        assert abs(s.truth_m() - lost_at) < 400e-9, (lost_at, s.truth_m())  # <= 2 steps, not 100 um
        assert s.server.orphan_stops == 1
        st = s.connect(token=TOKEN).status()
        assert not st.moving and not st.fault


def test_a_released_move_goes_on_to_its_target() -> None:
    with served() as s:
        p, _ = _mid_move(s)
        p.release()  # `move --no-wait` detaches like this before it closes
        p.close()
        s.run_s(700e-3)
        assert abs(s.truth_m() - 1e-3) <= 2.48e-9 + 1e-9
        assert s.server.orphan_stops == 0


# ---------------------------------------------------------------------- safety parameters
def test_safety_parameters_need_the_engineering_level() -> None:
    with served() as s:
        a = s.connect(token=TOKEN)
        fw = s.stack.firmware
        # inside the safe range: allowed to any controller
        assert a.set_param("watchdog.board_timeout", 0.1) == pytest.approx(0.1)
        assert a.set_param("safety.stop_ramp_rate", 5e5) == pytest.approx(5e5)
        # outside it: LOCKED, nothing applied
        for name, value in (("fine.rate_limit_enabled", 0), ("watchdog.board_timeout", 1.0),
                            ("safety.stop_ramp_rate", 2e3), ("watchdog.host_timeout", 30.0)):
            before = fw.params[name]
            _refused(ErrorCode.LOCKED, lambda n=name, v=value: a.set_param(n, v))  # type: ignore[misc]
            assert fw.params[name] == before, name
        # out of range stays OUT_OF_RANGE, locked or not
        assert not a.status().flags & StatusFlag.SAFETY_UNLOCKED
        a.unlock()
        assert a.engineering and s.server.engineering_unlocks == 1
        assert a.set_param("fine.rate_limit_enabled", 0) == 0.0
        b = s.connect(token=TOKEN)
        assert b.status().flags & StatusFlag.SAFETY_UNLOCKED  # everybody sees it
        a.lock()
        assert not a.engineering
        _refused(ErrorCode.LOCKED, lambda: a.set_param("watchdog.board_timeout", 1.0))
        assert b.status().flags & StatusFlag.SAFETY_UNLOCKED  # the value stays until set back
        a.set_param("fine.rate_limit_enabled", 1)  # back into the safe range: no unlock needed
        assert not b.status().flags & StatusFlag.SAFETY_UNLOCKED
        # an observer cannot unlock while another client controls
        _refused(ErrorCode.CONTROL_HELD, b.unlock)


def test_a_pipelined_status_and_move_are_answered_in_one_write_on_tcp() -> None:
    """The host task answers everything it takes from one connection in one pass as one
    write on a byte stream: a client that sends MOVE_ABS right behind GET_STATUS (a client
    that reads the state before its move) is woken once, for the three status replies,
    MOVE_STARTED and the ACK together. The firmware is ticked by hand, so both frames are in
    before the pass."""
    import socket
    import threading
    import time

    from test_links import record_writes

    from protocol.framing import Deframer
    from protocol.links import open_link
    from protocol.links.tcp import TcpServer
    from protocol.messages import decode_frame, frame_message, make

    stack = build_lockstep(seed=2, tick_hz=TICK_HZ)
    server = FirmwareServer(stack.firmware, token=TOKEN)
    stack.executive.add_task("host", server.tick, period_ticks=1, priority=10)
    stop = threading.Event()

    def ticking() -> None:
        while not stop.is_set():
            stack.executive.run(1)
            time.sleep(0.0002)

    both = len(frame_message(make("GET_STATUS"))) + len(frame_message(make("MOVE_ABS", position=100e-9)))
    with TcpServer() as tcp:
        host_link = open_link(tcp.url)
        fw_link = tcp.accept(timeout=5)
        server.attach(fw_link)
        p: Positioner | None = None
        try:
            ticker = threading.Thread(target=ticking, name="firmware")
            ticker.start()
            try:
                p = Positioner(link=host_link, token=TOKEN, timeout=2.0)
                p.set_mode("auto")
                p.status()
            finally:
                stop.set()
                ticker.join(timeout=5)
            client_peer = p._peer
            writes = record_writes(fw_link)
            answers: dict[str, object] = {}

            def client() -> None:  # sends GET_STATUS then MOVE_ABS, then waits for both
                sent: list[int] = []
                answers["status"] = client_peer.request("GET_STATUS", timeout=2.0, retries=0, after_send=lambda: sent.append(
                    client_peer.command_nowait("MOVE_ABS", position=100e-9)))
                answers["ack"] = client_peer.wait_answer(sent[0], "MOVE_ABS", timeout=2.0)

            def arrived() -> int:
                try:
                    return len(fw_link.sock.recv(4096, socket.MSG_PEEK))
                except BlockingIOError:
                    return 0

            c = threading.Thread(target=client, name="client")
            c.start()
            deadline = time.monotonic() + 5
            while arrived() < both and time.monotonic() < deadline:
                time.sleep(0.005)  # both frames are in the firmware's socket before its pass
            stack.executive.run(1)  # one tick: control, then the host task's pass
            c.join(timeout=5)
            assert not c.is_alive()
            assert [m.name for m in answers["status"]] == ["STATUS", "STATUS_TARGET", "STATUS_COUNTERS"]  # type: ignore[attr-defined]
            assert answers["ack"].name == "ACK"  # type: ignore[attr-defined]
            names = []
            for w in writes:  # (a heartbeat may share the tick: it is written after the pass)
                got = Deframer(decode_frame).feed(w)
                names.append([m.name for m in got])
            assert ["STATUS", "STATUS_TARGET", "STATUS_COUNTERS", "MOVE_STARTED", "ACK"] in names  # five frames, one write
        finally:
            if p is not None:
                p.close()
            host_link.close()
            server.detach()
            stack.close()
