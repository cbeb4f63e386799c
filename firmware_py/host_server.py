"""The firmware's host-facing protocol server: host sessions in, status and telemetry out.

Maps every host->firmware message of PROTOCOL.md onto the :class:`Firmware` command API
(each returns the ErrorCode that becomes ACK or NACK; every command feeds the host-link
watchdog) and answers GET_STATUS and GET_PARAM. Telemetry (TELEMETRY + TELEMETRY_AUX) goes
out at ``telemetry.rate_hz`` and HEARTBEAT at ``telemetry.heartbeat_hz`` to every
connection with a session, both unreliable (latest wins).

**Sessions** (PROTOCOL.md "Sessions and access"). The server holds up to
:data:`MAX_HOST_CLIENTS` host connections at once, each a :class:`HostSession` with an
:class:`~protocol.enums.Access` level:

* ``NONE`` -- a connection to a firmware that was given a token (``up`` makes one per
  stack) starts here: only IDENTIFY and SESSION are answered, anything else is NACKed
  ``TOKEN_REQUIRED``; a SESSION with a wrong token is NACKed and the connection closed.
  Without a token (lock-step, a bare ``stickslip firmware``) connections start as observers.
* ``OBSERVER`` -- status, parameters (and writes of ``telemetry.*``, the stream it
  watches), telemetry, and STOP / ESTOP (stopping is always safe, so anybody who may
  watch may stop).
* ``CONTROLLER`` -- everything else (moves, modes, open loop, parameter writes, clear).
  At most one connection holds it. An observer's first such command takes control when
  nobody holds it; while another connection holds it the command is NACKed
  ``CONTROL_HELD``; SESSION TAKE_OVER takes it explicitly and the old controller is told
  (SESSION_STATE TAKEN_OVER) and becomes an observer.

**A lost controller stops its move.** When the connection that commanded the running move
(MOVE_ABS, MOVE_REL, OPEN_LOOP_SAWTOOTH, OPEN_LOOP_STEPS, REFERENCE) closes or breaks without first releasing control
(SESSION RELEASE: ``move --no-wait`` detaches this way), the move is stopped and the axis
holds -- the default host watchdog for client moves; a killed client never leaves the
stage moving. ``watchdog.host_timeout`` adds a silence watchdog on top.

**Safety parameters** (:data:`protocol.params.SAFETY_PARAMS`) are written outside their
safe range only by a controller at the engineering level (SESSION ENGINEERING); otherwise
NACK ``LOCKED``, nothing applied. Each unlock is logged; the status flag SAFETY_UNLOCKED
shows while any safety parameter is outside its safe range.

The server runs as an executive task (:meth:`FirmwareServer.tick`), so it takes time as
an argument and never blocks: it processes what has arrived, within a fixed budget of
messages per tick, and returns.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

from firmware_py.executive import Executive, ExecutiveStats
from firmware_py.firmware import Firmware
from firmware_py.supervisor import Phase
from firmware_py.timing import timing_rows
from protocol.enums import Access, ErrorCode, Mode, SessionReason, SessionRequest, StatusFlag
from protocol.errors import LinkClosed, LinkError, NackError
from protocol.links.base import Link
from protocol.messages import Message, Role, make
from protocol.params import PARAMS, SAFETY_PARAMS, outside_safe_range, validate_value
from protocol.peer import Handler, HandlerResult, Peer

__all__ = ["FirmwareServer", "HostSession", "HOST_MESSAGES_PER_TICK", "HOST_MESSAGES_BEFORE_CONTROL", "MAX_HOST_CLIENTS",
           "TOKEN_BITS"]

#: host messages processed per tick at most, over all connections (each gets an equal
#: share, at least 2); the rest waits for the next tick. At 2 kHz that is 16,000 a
#: second, far above any client's need, and bounded work per tick.
HOST_MESSAGES_PER_TICK = 8
#: of those, read before the control tick at most (each connection up to 2, in turn):
#: :meth:`FirmwareServer.tick_before_control`. Two take a pipelined GET_STATUS + MOVE_ABS (a
#: client that reads the state before its move), so a setpoint acts in the tick it arrived
#: before; read after control it waited a whole tick more (0.5 ms at 2 kHz, BENCHMARKS.md
#: "Real-time firmware"). Few, so flooding clients delay the control tick by four messages'
#: handling at most (~0.1 ms each)
HOST_MESSAGES_BEFORE_CONTROL = 4
#: host connections served at once; one more is closed at once (and logged)
MAX_HOST_CLIENTS = 8
#: a stack token is this many random bits (SESSION token_hi:token_lo)
TOKEN_BITS = 48

log = logging.getLogger("firmware_py.host_server")

_POS_LIMIT = 0.2 - 1e-10  # the wire's position range (m)
_OK = ErrorCode.OK

#: what each host->firmware message needs (SESSION is answered at any level)
_NEEDS: dict[str, Access] = {
    "SESSION": Access.NONE,
    "GET_STATUS": Access.OBSERVER,
    "GET_TIMING": Access.OBSERVER,
    "GET_PARAM": Access.OBSERVER,
    "STOP": Access.OBSERVER,
    "ESTOP": Access.OBSERVER,
    "MOVE_ABS": Access.CONTROLLER,
    "MOVE_REL": Access.CONTROLLER,
    "CLEAR_FAULT": Access.CONTROLLER,
    "SET_MODE": Access.CONTROLLER,
    "OPEN_LOOP_DC": Access.CONTROLLER,
    "OPEN_LOOP_SAWTOOTH": Access.CONTROLLER,
    "OPEN_LOOP_STEPS": Access.CONTROLLER,
    "REFERENCE": Access.CONTROLLER,
    "SET_PARAM": Access.CONTROLLER,
}
#: parameters an observer may write: its own view of the axis (telemetry.*), never motion
_OBSERVER_PARAMS = frozenset(p.id for p in PARAMS.values() if p.name.startswith("telemetry."))
#: commands that start motion the commanding client owns (stopped if it is lost)
_OWNED_MOTION = frozenset({"MOVE_ABS", "MOVE_REL", "OPEN_LOOP_SAWTOOTH", "OPEN_LOOP_STEPS", "REFERENCE"})
#: commands whose ACK is preceded by MOVE_STARTED
_STARTS_A_MOVE = frozenset({"MOVE_ABS", "MOVE_REL"})
_MOVING_PHASES = (Phase.COARSE, Phase.OPEN_SAWTOOTH, Phase.REFERENCE)

SessionHandler = Callable[["HostSession", Message], HandlerResult]


def _pos(x: float, fallback: float = 0.0) -> float:
    if not math.isfinite(x):
        x = fallback if math.isfinite(fallback) else 0.0
    return max(-_POS_LIMIT, min(_POS_LIMIT, x))


def _volts(v: float) -> float:
    return max(-160.0, min(160.0, v)) if math.isfinite(v) else 0.0


class HostSession:
    """One host connection: its peer, what it may do, and whether it is to be closed."""

    def __init__(self, peer: Peer, number: int, access: Access) -> None:
        self.peer = peer
        #: 1, 2, ... in connection order (log lines name it)
        self.number = number
        self.access = access
        #: holds the engineering level (a controller only)
        self.engineering = False
        #: close after this tick's replies are out (a wrong token)
        self.doomed = False
        #: the timing snapshot (executive stats, stale ticks) GET_TIMING page 0 took for this reader
        self.timing: tuple[ExecutiveStats, int] | None = None

    @property
    def name(self) -> str:
        return f"host #{self.number} ({self.peer.link.name})"


class FirmwareServer:
    """Serve ``firmware`` to up to :data:`MAX_HOST_CLIENTS` host connections.

    ``token``: the stack's token (an int below 2**48), or None when no token is required.
    """

    def __init__(self, firmware: Firmware, *, node_id: int = 0, token: int | None = None) -> None:
        if token is not None and not 0 <= token < 1 << TOKEN_BITS:
            raise ValueError(f"token outside [0, 2**{TOKEN_BITS})")
        self.firmware = firmware
        self.node_id = node_id
        self.token = token
        self.sessions: list[HostSession] = []
        self._controller: HostSession | None = None
        self._move_owner: HostSession | None = None
        self._next_telemetry = 0.0
        self._next_heartbeat = 0.0
        self._count = 0
        #: what :meth:`tick` may still read this tick: the budget less what
        #: :meth:`tick_before_control` read, 0 when that left every connection empty
        self._budget_after = HOST_MESSAGES_PER_TICK
        #: connections closed (lost, refused or closed by the client)
        self.disconnects = 0
        #: connections refused because :data:`MAX_HOST_CLIENTS` were served
        self.refused_connections = 0
        #: SESSION frames with a wrong token (each closed its connection)
        self.bad_tokens = 0
        #: moves stopped because the client that commanded them was lost
        self.orphan_stops = 0
        #: engineering-level unlocks granted
        self.engineering_unlocks = 0
        fw = firmware
        #: one handler per host->firmware message (protocol.dispatch checks the coverage);
        #: each takes the session and the message and returns the firmware command's
        #: ErrorCode (ACK or NACK) or the replies; :data:`_NEEDS` guards them
        self.handlers: dict[str, SessionHandler] = {
            "SESSION": self._session,
            "MOVE_ABS": lambda s, m: fw.move_abs(m.values["position"]),
            "MOVE_REL": lambda s, m: fw.move_rel(m.values["distance"]),
            "STOP": lambda s, m: fw.stop(),
            "ESTOP": lambda s, m: fw.estop(),
            "CLEAR_FAULT": lambda s, m: fw.clear_fault(),
            "SET_MODE": lambda s, m: fw.set_mode(Mode(m.values["mode"])),
            "OPEN_LOOP_DC": lambda s, m: fw.open_loop_dc(m.values["volts"], m.values["ramp_time"]),
            "OPEN_LOOP_SAWTOOTH": lambda s, m: fw.open_loop_sawtooth(
                m.values["amplitude"], m.values["frequency"], m.values["rise_fraction"]),
            "OPEN_LOOP_STEPS": lambda s, m: fw.open_loop_steps(
                m.values["amplitude"], m.values["frequency"], m.values["count"], m.values["rise_fraction"]),
            "REFERENCE": lambda s, m: fw.reference(m.values["direction"], m.values["range"]),
            "SET_PARAM": self._set_param,
            "GET_PARAM": self._get_param,
            "GET_STATUS": self._get_status,
            "GET_TIMING": self._get_timing,
        }
        assert set(self.handlers) == set(_NEEDS)

    # ------------------------------------------------------------------ links
    def attach(self, link: Link[Any]) -> None:
        """Serve ``link`` as a new session (closed at once when :data:`MAX_HOST_CLIENTS` are served)."""
        if len(self.sessions) >= MAX_HOST_CLIENTS:
            log.warning("host connection on %s refused: %d clients already served", link.name, MAX_HOST_CLIENTS)
            self.refused_connections += 1
            link.close()
            return
        self._count += 1
        peer = Peer(link, role=Role.FIRMWARE, node_id=self.node_id)
        session = HostSession(peer, self._count, Access.NONE if self.token is not None else Access.OBSERVER)
        peer.register({name: self._guard(session, name, fn) for name, fn in self.handlers.items()})
        self.sessions.append(session)

    def detach(self) -> None:
        """Close every host connection."""
        for s in list(self.sessions):
            self._close(s, "server closing", stop_orphan=False)

    @property
    def peer(self) -> Peer | None:
        """The newest connection's peer (None without one)."""
        return self.sessions[-1].peer if self.sessions else None

    @property
    def connected(self) -> bool:
        return bool(self.sessions)

    @property
    def controller(self) -> HostSession | None:
        """The session holding control, if any."""
        return self._controller

    # ------------------------------------------------------------------ task
    def add_tasks(self, executive: Executive) -> None:
        """Register the server's executive tasks: ``host_in`` (:meth:`tick_before_control`)
        ahead of a control task at priority 0, ``host`` (:meth:`tick`) after it."""
        executive.add_task("host_in", self.tick_before_control, period_ticks=1, priority=-10)
        executive.add_task("host", self.tick, period_ticks=1, priority=10)

    def tick_before_control(self, t_s: float) -> None:
        """Read the first host messages of this tick before the control tick runs (an
        executive task ahead of control): up to 2 a connection, at most
        :data:`HOST_MESSAGES_BEFORE_CONTROL` in all. A setpoint that arrived since the last
        tick acts in this one. :meth:`tick` reads the rest of the tick's budget after control,
        if this left any connection unread or undrained (so an idle link costs one read a
        tick, not two: a read is ~4 us of the tick)."""
        read, more = self._pump(2, HOST_MESSAGES_BEFORE_CONTROL)
        self._budget_after = HOST_MESSAGES_PER_TICK - read if more else 0

    def tick(self, t_s: float) -> None:
        """Process arrived host messages and send due telemetry (an executive task, after
        control): the tick's budget of :data:`HOST_MESSAGES_PER_TICK` less what
        :meth:`tick_before_control` read, each connection an equal share (at least 2);
        nothing to read when that drained every connection."""
        left, self._budget_after = self._budget_after, HOST_MESSAGES_PER_TICK
        if not self.sessions:
            return
        if left:
            self._pump(max(2, HOST_MESSAGES_PER_TICK // len(self.sessions)), left)
        if self.sessions:
            self._stream(t_s)

    def _pump(self, share: int, total: int) -> tuple[int, bool]:
        """Dispatch up to ``share`` messages of each connection in turn, ``total`` in all;
        return how many were read, and whether a connection may hold more (its share or the
        total ran out before its link was empty, or it was not reached)."""
        read = 0
        more = False
        for s in list(self.sessions):
            if read >= total:
                more = True
                break
            try:
                # every answer of this pass in one write on a byte stream (a pipelined
                # GET_STATUS + MOVE_ABS: one wakeup of the client, not two)
                with s.peer.link.batch():
                    for _ in range(min(share, total - read)):  # a budget: a flooder cannot starve control
                        if not s.peer.pump(max_messages=1) or s.doomed:
                            break  # (one at a time: nothing after a wrong token is read)
                        read += 1
                    else:
                        more = True  # the budget ended, not the link's messages
            except (LinkClosed, LinkError) as exc:
                self._close(s, f"link closed: {exc}")
                continue
            if s.doomed:
                self._close(s, "wrong token")
        return read, more

    def _close(self, s: HostSession, why: str, *, stop_orphan: bool = True) -> None:
        log.warning("%s closed: %s", s.name, why)
        if s in self.sessions:
            self.sessions.remove(s)
            self.disconnects += 1
        if s is self._controller:
            self._controller = None
        if s is self._move_owner:
            self._move_owner = None
            if stop_orphan and self._motion_running():
                self.firmware.stop()
                self.orphan_stops += 1
                log.warning("%s was lost during its move: the move is stopped and the axis holds", s.name)
        s.peer.close()

    def _motion_running(self) -> bool:
        fw = self.firmware
        return bool(fw.status().flags & StatusFlag.MOVING) or fw.phase in _MOVING_PHASES

    def _stream(self, t_s: float) -> None:
        fw = self.firmware
        out: list[tuple[str, dict[str, Any]]] = []
        rate = fw.params["telemetry.rate_hz"]
        if rate > 0.0 and t_s >= self._next_telemetry:
            self._next_telemetry = max(self._next_telemetry + 1.0 / rate, t_s) if self._next_telemetry else t_s
            tel = fw.telemetry()
            t_us = int(round(t_s * 1e6)) & 0xFFFFFFFF
            position = _pos(tel.position_m)
            out.append(("TELEMETRY", {"time_us": t_us, "position": position}))
            out.append(("TELEMETRY_AUX", {"time_tag": t_us & 0xFF, "target": _pos(tel.target_m, position),
                                          "voltage": _volts(tel.voltage_v), "mode": tel.mode}))
        hb = fw.params["telemetry.heartbeat_hz"]
        if hb > 0.0 and t_s >= self._next_heartbeat:
            self._next_heartbeat = t_s + 1.0 / hb
            st = fw.status()
            out.append(("HEARTBEAT", {"uptime": min(t_s, 4294967.295), "mode": st.mode,
                                      "flags": self.flags(int(st.flags)) & 0xFFFF}))
        if not out:
            return
        for s in list(self.sessions):
            if s.access is Access.NONE:
                continue
            try:
                for name, values in out:
                    s.peer.send(name, **values)
            except (LinkClosed, LinkError) as exc:
                self._close(s, f"link closed: {exc}")

    # ------------------------------------------------------------------ access
    def _guard(self, s: HostSession, name: str, fn: SessionHandler) -> Handler:
        need = _NEEDS[name]
        owned = name in _OWNED_MOTION
        started = name in _STARTS_A_MOVE
        by_param = name == "SET_PARAM"  # telemetry.* writes need only an observer

        def handler(msg: Message) -> HandlerResult:
            want = Access.OBSERVER if by_param and msg.values["param_id"] in _OBSERVER_PARAMS else need
            code = self._allow(s, want)
            if code is not _OK:
                return code
            result = fn(s, msg)
            if owned and (result is None or result is _OK):
                self._move_owner = s
                if started:
                    self._move_started(s, msg.seq)
            return result

        return handler

    def _move_started(self, s: HostSession, seq: int) -> None:
        """MOVE_STARTED for the accepted move command ``seq``, ahead of its ACK (in the same
        write: the pass is batched): the target and the moves done before it, the client's
        baseline for "this move is done" without a status read."""
        st = self.firmware.status()
        try:
            s.peer.send("MOVE_STARTED", ref_seq=seq, moves_done=st.counters.moves_completed & 0xFFFF,
                        target=_pos(st.target_m, st.position_m))
        except (LinkClosed, LinkError) as exc:  # the ACK's send will fail too: the pass closes the session
            log.warning("%s: MOVE_STARTED not sent: %s", s.name, exc)

    def _allow(self, s: HostSession, need: Access) -> ErrorCode:
        if s.doomed:  # a wrong token: refused until the connection is closed
            return ErrorCode.TOKEN_REQUIRED
        if s.access >= need:
            return _OK
        if s.access is Access.NONE:
            return ErrorCode.TOKEN_REQUIRED
        if self._controller is None:  # the first command of an observer takes free control
            self._grant(s, SessionReason.IMPLICIT)
            return _OK
        return ErrorCode.CONTROL_HELD

    def _grant(self, s: HostSession, reason: SessionReason) -> None:
        old = self._controller
        if old is not None and old is not s:
            old.access = Access.OBSERVER
            old.engineering = False
            log.warning("%s took control from %s", s.name, old.name)
            self._notify(old, SessionReason.TAKEN_OVER)
            if self._move_owner is old:
                self._move_owner = s  # the move goes on, owned by whoever controls now
        self._controller = s
        s.access = Access.CONTROLLER
        self._notify(s, reason)

    def _notify(self, s: HostSession, reason: SessionReason) -> None:
        try:
            s.peer.send("SESSION_STATE", access=s.access, engineering=int(s.engineering), reason=reason,
                        clients=min(255, len(self.sessions)))
        except (LinkClosed, LinkError) as exc:
            s.doomed = True
            log.warning("%s: SESSION_STATE not sent: %s", s.name, exc)

    def _session(self, s: HostSession, msg: Message) -> HandlerResult:
        v = msg.values
        if self.token is not None and (v["token_hi"] << 32 | v["token_lo"]) != self.token:
            self.bad_tokens += 1
            s.doomed = True
            log.warning("%s: SESSION with a wrong token: refused, connection closed", s.name)
            return ErrorCode.TOKEN_REQUIRED
        request = SessionRequest(v["request"])
        if s.access is Access.NONE:
            s.access = Access.OBSERVER
        if request is SessionRequest.OBSERVE:
            if s is self._controller:
                return self._release(s)
            self._notify(s, SessionReason.GRANTED)
        elif request is SessionRequest.CONTROL:
            if self._controller is not None and self._controller is not s:
                return ErrorCode.CONTROL_HELD
            s.engineering = False
            self._grant(s, SessionReason.GRANTED)
        elif request is SessionRequest.TAKE_OVER:
            s.engineering = False
            self._grant(s, SessionReason.GRANTED)
        elif request is SessionRequest.RELEASE:
            return self._release(s)
        elif request is SessionRequest.ENGINEERING:
            if s is not self._controller:
                return ErrorCode.CONTROL_HELD if self._controller is not None else ErrorCode.BAD_MODE
            if not s.engineering:
                s.engineering = True
                self.engineering_unlocks += 1
                log.warning("%s unlocked the engineering level: safety parameters may leave their safe ranges",
                            s.name)
            self._notify(s, SessionReason.GRANTED)
        else:  # LOCK
            if s.engineering:
                log.warning("%s left the engineering level", s.name)
            s.engineering = False
            self._notify(s, SessionReason.GRANTED)
        return _OK

    def _release(self, s: HostSession) -> ErrorCode:
        if s is self._controller:
            self._controller = None
            log.info("%s released control", s.name)
        if s is self._move_owner:
            self._move_owner = None  # detached: the move goes on
        s.access = Access.OBSERVER
        s.engineering = False
        self._notify(s, SessionReason.RELEASED)
        return _OK

    # ------------------------------------------------------------------ handlers
    def _set_param(self, s: HostSession, msg: Message) -> HandlerResult:
        pid, value = msg.values["param_id"], msg.values["value"]
        p = PARAMS.get(pid)
        if p is not None and p.guarded and p.writable and not s.engineering:
            try:
                checked = validate_value(p, value)
            except ValueError:
                checked = None  # the firmware refuses it OUT_OF_RANGE
            if checked is not None and outside_safe_range(p, checked):
                log.warning("%s: %s = %g refused: outside its safe range, needs the engineering level",
                            s.name, p.name, checked)
                return ErrorCode.LOCKED
        return self.firmware.set_param(pid, value)

    def _get_status(self, s: HostSession, msg: Message) -> HandlerResult:
        self.firmware.host_heartbeat()  # every valid host message feeds the host watchdog
        return self.status_messages()

    def _get_timing(self, s: HostSession, msg: Message) -> HandlerResult:
        self.firmware.host_heartbeat()
        ex = self.firmware.executive
        page = msg.values["page"]
        if ex is None:
            raise NackError("GET_TIMING: no executive runs this firmware", ErrorCode.NOT_CONNECTED, 255)
        if page == 0 or s.timing is None:  # a read starts at page 0: one snapshot for all its pages
            s.timing = (ex.stats(), getattr(self.firmware.board, "stale_ticks", 0))
        try:
            rows = timing_rows(s.timing[0], page, s.timing[1])
        except ValueError as exc:
            raise NackError(f"GET_TIMING: {exc}", ErrorCode.OUT_OF_RANGE, 0) from exc
        return [make("TIMING", item=item, task=task, value_lo=v & 0xFFFFFFFF, value_hi=v >> 32)
                for item, task, v in rows]

    def _get_param(self, s: HostSession, msg: Message) -> HandlerResult:
        pid = msg.values["param_id"]
        code, value = self.firmware.get_param(pid)
        if code is not ErrorCode.OK:
            raise NackError(f"GET_PARAM {pid}: {code.name}", code, 0)
        return make("PARAM_VALUE", param_id=pid, value=value)

    def flags(self, flags: int) -> int:
        """The firmware's status flags plus the server's (SAFETY_UNLOCKED)."""
        values = self.firmware.params
        for pid in SAFETY_PARAMS:
            p = PARAMS[pid]
            if outside_safe_range(p, values[p.name]):
                return flags | StatusFlag.SAFETY_UNLOCKED
        return flags

    def status_messages(self) -> list[Message]:
        """STATUS, STATUS_TARGET, STATUS_COUNTERS for the present state."""
        fw = self.firmware
        st = fw.status()
        tel = fw.telemetry()
        position = _pos(st.position_m)
        c = st.counters
        return [
            make("STATUS", position=position, mode=st.mode, flags=self.flags(int(st.flags)),
                 last_error=st.last_error),
            make("STATUS_TARGET", target=_pos(st.target_m, position), voltage=_volts(tel.voltage_v),
                 frequency=min(65535, max(0, int(round(tel.frequency_hz))))),
            make("STATUS_COUNTERS", slip_events=c.slip_events & 0xFFFF, faults=c.faults & 0xFFFF,
                 tick_overruns=(c.overruns + c.missed_ticks) & 0xFFFF, moves_done=c.moves_completed & 0xFFFF),
        ]
