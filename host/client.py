"""The Python client: ``with Positioner(url) as p: p.move_to("100nm").wait(timeout=2)``.

What users of pipython, pylablib and ophyd expect: a context manager that connects and
checks the firmware's identity and schema; ``move_to`` / ``move_by`` that return at once
with a :class:`MoveStatus` whose ``wait(timeout)`` blocks until the move has ended (on
target, refused, stopped, or failed); ``position``, ``status()``, ``stop()``, ``estop()``,
``clear()``, parameters by name with unit suffixes, and live telemetry.

Sessions (PROTOCOL.md "Sessions and access"): on connecting the client presents the
stack's token (``token=``, else ``$STICKSLIP_TOKEN``, else the token of the running
``stickslip up`` it connects to) and observes; its first command takes control of the
axis when nobody else holds it. ``take_over=True`` takes control from another client
(who is told). A client that closes, or dies, while a move it commanded runs stops that
move; :meth:`Positioner.release` first to leave it running. :meth:`unlock` enters the
engineering level that safety parameters outside their safe ranges need.

Errors form a small tree on builtins, chained with ``from``:

* :class:`PositionerError` (base)
  * :class:`ConnectionFailed` (also ``ConnectionError``): no link, no answer, wrong schema
  * :class:`CommandRefused`: the firmware nacked; ``.code`` is the stable ErrorCode
  * :class:`MoveFailed`: a move ended without reaching its target (fault, stop, limit, or
    the firmware's named failure: MOVE_HUNTING, MOVE_NO_STEPS)
  * :class:`MoveTimeout` (also ``TimeoutError``): ``wait`` ran out of time
  * :class:`ControlLost`: another client took control (``take_over``) during a move
  * :class:`InvalidArgument` (also ``ValueError``): a value the client refuses before
    sending anything (unit, range, unknown parameter or mode)

Values are SI floats (m, V, Hz, s) or strings with unit suffixes (``"1.5um"``).
A move in IDLE first switches the firmware to AUTO (coarse far away, fine near the
target), so a fresh stack moves without vendor-specific set-up.

(Longer than the ~400 lines of other modules on purpose: it is the one file a lab user
reads to learn the client, and its status, move and error classes are read together.)
"""

from __future__ import annotations

import contextlib
import math
import time
from collections import deque
from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import Any

from host.config import UNIT_DIMENSIONS
from host.sim.metrics import V_MAX_M_PER_S
from host.units import UnitError, parse_quantity
from protocol.enums import (
    Access,
    ErrorCode,
    Mode,
    SessionReason,
    SessionRequest,
    StatusFlag,
    TimingItem,
    TimingTask,
)
from protocol.errors import LinkError, LinkTimeout, NackError, ProtocolError, SchemaMismatch
from protocol.links import open_link
from protocol.links.base import Link
from protocol.messages import Message, Role
from protocol.params import PARAMS_BY_NAME, Param, validate_value
from protocol.peer import Handler, HandlerResult, Peer
from protocol.telemetry import TelemetryJoiner, TelemetrySample

#: telemetry samples kept between two reads (the newest win)
_SAMPLES_KEPT = 65_536

__all__ = [
    "Positioner", "MoveStatus", "Status", "PositionerError", "ConnectionFailed", "CommandRefused",
    "MoveFailed", "MoveTimeout", "ControlLost", "InvalidArgument", "TelemetrySample", "ReferenceStatus",
    "REFERENCE_DIRECTIONS",
]

#: positions are shown at the wire's resolution, 0.1 nm (a count is 1.24 nm): no float noise
#: such as 0.0010001046000000001
_POSITION_DIGITS = 10

#: the modes a motion command is accepted in (a move is sent alone there: MOVE_STARTED answers it)
_CLOSED_LOOP_MODES = frozenset({Mode.FINE, Mode.COARSE, Mode.AUTO})

#: what a refusal means, for the message of :class:`CommandRefused`
_REFUSAL_HINTS = {
    ErrorCode.TOKEN_REQUIRED: "this stack needs its token: token=, $STICKSLIP_TOKEN or the state file of `up`",
    ErrorCode.CONTROL_HELD: "another client controls the axis; take_over=True (CLI: --take-over) takes it",
    ErrorCode.LOCKED: "a safety parameter outside its safe range needs the engineering level: unlock() "
                      "(CLI: --unlock)",
}


class PositionerError(Exception):
    """Base of every error the client raises."""


class ConnectionFailed(PositionerError, ConnectionError):
    """The firmware cannot be reached, stopped answering, or has another schema."""


class CommandRefused(PositionerError):
    """The firmware refused a command; ``code`` is its :class:`ErrorCode`."""

    def __init__(self, message: str, code: ErrorCode, reason: str = "") -> None:
        super().__init__(message)
        self.code = code
        self.reason = reason  #: for FAULT_ACTIVE: which fault (Status.fault_reason), else ""


class MoveFailed(PositionerError):
    """A move ended without reaching its target; ``status`` is the final status."""

    def __init__(self, message: str, status: Status) -> None:
        super().__init__(message)
        self.status = status


class MoveTimeout(PositionerError, TimeoutError):
    """A move did not end within the time allowed."""


class InvalidArgument(PositionerError, ValueError):
    """A bad value refused by the client before anything was sent (nothing was applied)."""


class ControlLost(PositionerError):
    """Another client took control of the axis (SESSION TAKE_OVER); this one observes now."""


@dataclass(frozen=True)
class Status:
    """A decoded status snapshot (GET_STATUS). Lengths m, voltage V, frequency Hz."""

    position_m: float
    target_m: float
    mode: Mode
    flags: StatusFlag
    last_error: ErrorCode
    voltage_v: float
    frequency_hz: float
    slip_events: int
    faults: int
    tick_overruns: int
    moves_done: int
    #: the executive's live timing, read with ``status(timing=True)`` (None otherwise)
    timing: Timing | None = None

    @property
    def on_target(self) -> bool:
        return bool(self.flags & StatusFlag.ON_TARGET)

    @property
    def moving(self) -> bool:
        return bool(self.flags & StatusFlag.MOVING)

    @property
    def fault(self) -> bool:
        return bool(self.flags & StatusFlag.FAULT)

    @property
    def referenced(self) -> bool:
        """Positions are relative to the reference mark (REFERENCE found it); False: relative to
        wherever the stage was at power-up (moves are allowed, in that frame)."""
        return bool(self.flags & StatusFlag.REFERENCED)

    @property
    def state(self) -> str:
        """One word, like AMC100's combined status: fault, estop, moving, on-target,
        holding, saturated, open-loop or idle."""
        f = self.flags
        if f & StatusFlag.ESTOP:
            return "estop"
        if f & StatusFlag.FAULT:
            return "fault"
        if f & StatusFlag.MOVING:
            return "moving"
        if f & StatusFlag.MOVE_FAILED:
            return "move-failed"
        if self.mode == Mode.OPEN_LOOP:
            return "open-loop"
        if self.mode == Mode.IDLE:
            return "idle"
        if f & StatusFlag.SATURATED:
            return "saturated"
        if f & StatusFlag.ON_TARGET:
            return "on-target"
        return "holding"

    @property
    def fault_reason(self) -> str:
        """Why the firmware is in FAULT, from the flags that latched with it: BOARD_LOST (no
        board sample within watchdog.board_timeout), BOARD_FAULT (the board stopped driving
        on its own: its watchdog or drive lease), ESTOP; "" when not in fault."""
        f = self.flags
        if not f & StatusFlag.FAULT:
            return ""
        if f & StatusFlag.ESTOP:
            return "ESTOP"
        if f & StatusFlag.BOARD_WATCHDOG:
            return "BOARD_LOST"
        if f & StatusFlag.BOARD_FAULT:
            return "BOARD_FAULT"
        return "FAULT"

    @property
    def flag_names(self) -> list[str]:
        return [f.name.lower() for f in StatusFlag if f.name and self.flags & f]

    def as_dict(self) -> dict[str, Any]:
        return {
            "state": self.state, "position_m": self.position_m, "target_m": self.target_m,
            "mode": self.mode.name.lower(), "flags": self.flag_names, "last_error": self.last_error.name,
            "fault_reason": self.fault_reason, "referenced": self.referenced,
            "voltage_v": self.voltage_v, "frequency_hz": self.frequency_hz, "slip_events": self.slip_events,
            "faults": self.faults, "tick_overruns": self.tick_overruns, "moves_done": self.moves_done,
        } | ({"timing": self.timing.as_dict()} if self.timing is not None else {})


@dataclass(frozen=True)
class TaskTiming:
    """One executive task's live figures (GET_TIMING): calls, task overruns (calls longer
    than the task's budget), mean and max execution time in s."""

    name: str
    calls: int
    overruns: int
    mean_s: float
    max_s: float


@dataclass(frozen=True)
class Timing:
    """The firmware executive's live timing (GET_TIMING). Counters are 48-bit, not modulo
    65536; times in s. ``control`` is the tick's own compute time (its task)."""

    ticks: int  #: slots executed
    missed_ticks: int  #: slots skipped (the firmware got the CPU back too late; never run late)
    overruns: int  #: executed slots whose work ended after the next slot's start
    lateness_p50_s: float
    lateness_p99_s: float
    lateness_max_s: float
    stale_ticks: int  #: control ticks that found no fresh board sample (streamed samples)
    tasks: tuple[TaskTiming, ...]

    @property
    def missed_fraction(self) -> float:
        """Missed ticks / schedule slots since start (0..1)."""
        slots = self.ticks + self.missed_ticks
        return self.missed_ticks / slots if slots else 0.0

    def task(self, name: str) -> TaskTiming | None:
        return next((t for t in self.tasks if t.name == name), None)

    def as_dict(self) -> dict[str, Any]:
        return {
            "ticks": self.ticks, "missed_ticks": self.missed_ticks, "missed_fraction": self.missed_fraction,
            "overruns": self.overruns, "lateness_p50_s": self.lateness_p50_s, "lateness_p99_s": self.lateness_p99_s,
            "lateness_max_s": self.lateness_max_s, "stale_ticks": self.stale_ticks,
            "tasks": {t.name: {"calls": t.calls, "overruns": t.overruns, "mean_s": t.mean_s, "max_s": t.max_s}
                      for t in self.tasks},
        }


def _quantity(value: float | str, dimension: str, name: str) -> float:
    try:
        return parse_quantity(value, dimension, name=name)
    except UnitError as exc:
        raise InvalidArgument(str(exc)) from None


def _length(value: float | str, name: str) -> float:
    return _quantity(value, "length", name)


#: why the firmware failed a move, by the ErrorCode it reports in last_error
_MOVE_FAILURES = {
    ErrorCode.MOVE_HUNTING: "more coarse/fine hand-overs than handover.max_per_move",
    ErrorCode.MOVE_NO_STEPS: "coarse periods ran but the stage did not step",
    ErrorCode.REFERENCE_NOT_FOUND: "no reference mark within the search range; the previous zero stays",
    ErrorCode.NOT_CONNECTED: "the board did not report its index channel",
}

#: REFERENCE's direction by name: +1 forward, -1 backward, 0 both ways (forward first)
REFERENCE_DIRECTIONS: dict[str, int] = {"forward": 1, "+": 1, "backward": -1, "-": -1, "both": 0}


class MoveStatus:
    """A move in progress (ophyd's Status idea). ``wait`` returns the final :class:`Status`.

    ``done``, ``on_target``, ``position_m`` and ``error`` are current whenever they are read:
    each read asks the firmware (at most every :data:`POLL_MIN_S`) until the move has ended,
    so ``while not axis.move_to("1mm").done: ...`` ends like PI's ``ONT?`` loop does.
    """

    #: the shortest interval between two status reads on attribute access (s)
    POLL_MIN_S = 2e-3

    def __init__(self, positioner: Positioner, target_m: float, distance_m: float, moves_done: int) -> None:
        self.positioner = positioner
        self.target_m = target_m
        self.distance_m = distance_m
        self._moves_done = moves_done
        self.final: Status | None = None
        #: why the move failed (MoveFailed, ControlLost), once it has ended badly
        self.error: PositionerError | None = None
        self._last_poll = -math.inf

    def _refresh(self) -> None:
        if self.final is not None or self.error is not None:
            return
        pos = self.positioner
        now = pos.clock()
        if now - self._last_poll < self.POLL_MIN_S:
            pos.sleep(0.0)  # let time pass (a simulated axis advances a tick; the wall clock yields)
            return
        self._last_poll = now
        try:
            self.poll()
        except (MoveFailed, ControlLost) as exc:
            self.error = exc

    @property
    def expected_time_s(self) -> float:
        """Nominal move time at the chapter's speed limit plus settling (s)."""
        return abs(self.distance_m) / V_MAX_M_PER_S + 0.05

    def poll(self) -> Status | None:
        """One status read: the final status if the move has ended well, else None.
        Raises :class:`MoveFailed` if it ended badly, :class:`ControlLost` if another
        client took control meanwhile."""
        st = self.positioner.status()
        lost = getattr(self.positioner, "control_lost", "")
        if lost:
            raise ControlLost(f"move to {self.target_m * 1e9:.1f} nm: {lost}")
        if st.fault:
            self.final = st
            raise MoveFailed(f"move to {self.target_m * 1e9:.1f} nm failed: {st.state} "
                             f"({st.fault_reason}, last error {st.last_error.name})", st)
        if st.flags & StatusFlag.MOVE_FAILED and not st.moving:
            # the firmware gave up with a named reason (MOVE_HUNTING, MOVE_NO_STEPS)
            self.final = st
            raise MoveFailed(f"move to {self.target_m * 1e9:.1f} nm failed: {st.last_error.name} "
                             f"({_MOVE_FAILURES.get(st.last_error, 'see last_error')}), holding at "
                             f"{st.position_m * 1e9:.1f} nm", st)
        # done = the firmware says the move completed (MOVING cleared by reaching the
        # target): never a momentary flag alone (odemis #2473)
        if not st.moving and (st.moves_done - self._moves_done) & 0xFFFF >= 1 and st.on_target:
            self.final = st
            return st
        if not st.moving and st.mode in (Mode.IDLE, Mode.OPEN_LOOP):
            self.final = st
            raise MoveFailed(f"move to {self.target_m * 1e9:.1f} nm ended in mode {st.mode.name}", st)
        if not st.moving and abs(st.target_m - self.target_m) > 1e-9 and not st.on_target:
            self.final = st
            raise MoveFailed(f"move to {self.target_m * 1e9:.1f} nm was stopped at "
                             f"{st.position_m * 1e9:.1f} nm", st)
        return None

    @property
    def done(self) -> bool:
        """The move has ended: reached (``final``), or failed (``error``). Reads the status."""
        self._refresh()
        return self.final is not None or self.error is not None

    @property
    def on_target(self) -> bool:
        """The firmware says on target (and the move has ended). Reads the status."""
        self._refresh()
        st = self.final or self.positioner.last_status
        return bool(st is not None and st.on_target and not st.moving)

    @property
    def position_m(self) -> float:
        """The measured position now (m)."""
        return self.positioner.position

    def wait(self, timeout: float | None = None, *, poll_s: float = 0.01, stop_on_timeout: bool = True,
             on_progress: Callable[[Status], None] | None = None, clock: Callable[[], float] | None = None,
             stall_s: float = 10.0) -> Status:
        """Block until the move ends; ``timeout`` defaults to 2 x the nominal time + 2 s.
        On a timeout the axis is stopped (unless ``stop_on_timeout=False``) and
        :class:`MoveTimeout` raised; a failed move raises :class:`MoveFailed`.

        ``clock``: what the timeout is measured in (default the positioner's clock, the
        wall clock); :meth:`Positioner.firmware_clock` measures it in the firmware's time,
        as the CLI does, and then a clock that stops moving for ``stall_s`` s of the
        positioner's clock also ends the wait (a stopped firmware)."""
        if self.error is not None:
            raise self.error
        if self.final is not None:
            return self.final
        limit = timeout if timeout is not None else 2.0 * self.expected_time_s + 2.0
        pos = self.positioner
        now = clock or pos.clock
        deadline = now() + limit
        last_t, last_change = now(), pos.clock()
        while True:
            st = self.poll()
            if st is not None:
                return st
            if on_progress is not None and self.positioner.last_status is not None:
                on_progress(self.positioner.last_status)
            t = now()
            if clock is not None:
                if t != last_t:
                    last_t, last_change = t, pos.clock()
                elif pos.clock() - last_change > stall_s:
                    t = deadline  # the firmware's time stood still: as good as a timeout
            if t >= deadline:
                stopped = ""
                if stop_on_timeout:
                    with contextlib.suppress(PositionerError):
                        self.positioner.stop()
                        stopped = "; the axis was stopped"
                raise MoveTimeout(f"move to {self.target_m * 1e9:.1f} nm not done within {limit:.3g} s{stopped}")
            pos.sleep(poll_s)


class ReferenceStatus(MoveStatus):
    """A reference search in progress (:meth:`Positioner.reference` with ``wait=False``):
    ``wait``, ``done`` and ``error`` as for a move. It ends well when the firmware has found
    the mark (REFERENCED, counted in moves_done): the position is then relative to the mark.
    ``target_m`` is 0, the mark; ``distance_m`` the longest travel the search may make."""

    def __init__(self, positioner: Positioner, search_m: float, speed_m_per_s: float, moves_done: int) -> None:
        super().__init__(positioner, 0.0, search_m, moves_done)
        self.speed_m_per_s = speed_m_per_s

    @property
    def expected_time_s(self) -> float:
        """The longest search at the search speed, plus stopping and settling (s)."""
        return self.distance_m / self.speed_m_per_s + 0.1

    def poll(self) -> Status | None:
        """One status read: the final status once the mark was found, else None. Raises
        :class:`MoveFailed` if the search failed (REFERENCE_NOT_FOUND, MOVE_NO_STEPS), was
        stopped or faulted, :class:`ControlLost` if another client took control."""
        st = self.positioner.status()
        lost = getattr(self.positioner, "control_lost", "")
        if lost:
            raise ControlLost(f"reference search: {lost}")
        if st.fault:
            self.final = st
            raise MoveFailed(f"reference search failed: {st.state} ({st.fault_reason}, last error "
                             f"{st.last_error.name})", st)
        if st.moving:
            return None
        self.final = st
        if st.flags & StatusFlag.MOVE_FAILED:
            raise MoveFailed(f"reference search failed: {st.last_error.name} "
                             f"({_MOVE_FAILURES.get(st.last_error, 'see last_error')}), holding at "
                             f"{st.position_m * 1e9:.1f} nm", st)
        if st.referenced and (st.moves_done - self._moves_done) & 0xFFFF >= 1:
            return st
        raise MoveFailed(f"reference search was stopped at {st.position_m * 1e9:.1f} nm "
                         f"({'still referenced as before' if st.referenced else 'not referenced'})", st)


class Positioner:
    """A connection to one axis' firmware.

    ``url``: any link URL (``socket://127.0.0.1:7700``, a pty path, ``can:virtual:bus0?node=1``)
    or give an open ``link``; with neither, ``$STICKSLIP_PORT`` or the stack that
    ``stickslip up`` advertises. ``node_id``: the axis' CAN node id (must match the
    firmware's). ``timeout``: seconds per command before :class:`ConnectionFailed`.
    ``token``: the stack's token (int or 12 hex digits; default: ``$STICKSLIP_TOKEN``, else
    the advertised stack's when ``url`` is its port). ``take_over``: take control from
    another client at once (it is told and becomes an observer). ``clock`` / ``sleep``:
    the time base of waits and timeouts (s; default the wall clock); a simulated axis
    (:class:`host.sim.axis.SimulatedAxis`) passes its own, so waiting advances simulated time.
    """

    def __init__(self, url: str | None = None, *, link: Link[Any] | None = None, node_id: int = 0,
                 timeout: float = 2.0, token: int | str | None = None, take_over: bool = False,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> None:
        from host.stack.state import default_port, default_token, parse_token

        if url is not None and link is not None:
            raise InvalidArgument("give one of url or link, not both")
        if url is None and link is None:
            url = default_port()
            if url is None:
                raise ConnectionFailed("no stack to talk to: start one with `stickslip up`, set $STICKSLIP_PORT "
                                       "or pass a URL")
        self.url = url or (link.name if link is not None else "")
        self.timeout = timeout
        #: the time base of :meth:`MoveStatus.wait` and friends (s)
        self.clock = clock
        self.sleep = sleep
        self.last_status: Status | None = None
        #: the last MOVE_STARTED: (ref_seq, moves done before it, target m), None before one
        self.last_move_started: tuple[int, int, float] | None = None
        #: this connection's access (SESSION_STATE), and whether it holds the engineering level
        self.access = Access.NONE
        self.engineering = False
        #: why control was lost ("" while it was not): another client took it over
        self.control_lost = ""
        if isinstance(token, str):
            try:
                token = parse_token(token)
            except ValueError as exc:
                raise InvalidArgument(str(exc)) from None
        elif token is None and link is None:
            try:
                token = default_token(url)
            except ValueError as exc:  # a malformed $STICKSLIP_TOKEN
                raise InvalidArgument(str(exc)) from None
        if token is not None and not 0 <= token < 1 << 48:
            raise InvalidArgument("token outside 48 bits")
        try:
            self._link = link if link is not None else open_link(url)  # type: ignore[arg-type]
        except (ValueError, LinkError, OSError) as exc:
            raise ConnectionFailed(f"cannot open {self.url!r}: {exc}") from exc
        self._joiner = TelemetryJoiner()
        self._samples: deque[TelemetrySample] = deque(maxlen=_SAMPLES_KEPT)
        #: the firmware's last HEARTBEAT: (uptime s, Mode value, StatusFlag bits), None before
        self.last_heartbeat: tuple[float, int, int] | None = None
        #: one handler per firmware->host message the Peer does not consume itself (the
        #: status and parameter replies are collected by its requests)
        self.handlers: dict[str, Handler] = {
            "TELEMETRY": self._on_telemetry,
            "TELEMETRY_AUX": self._on_telemetry,
            "HEARTBEAT": self._on_heartbeat,
            "SESSION_STATE": self._on_session,
            "MOVE_STARTED": self._on_move_started,
        }
        self._peer = Peer(self._link, role=Role.HOST, node_id=node_id, handlers=self.handlers)
        try:
            self.identity = self._peer.handshake(timeout=min(0.5, timeout), retries=max(1, int(timeout / 0.5)),
                                                 expected_role=Role.FIRMWARE)
        except SchemaMismatch as exc:
            self.close()
            raise ConnectionFailed(str(exc)) from exc
        except (ProtocolError, OSError) as exc:
            self.close()
            raise ConnectionFailed(f"no firmware answered on {self.url!r}: {exc}") from exc
        self._token = token or 0
        try:
            self._session(SessionRequest.TAKE_OVER if take_over else SessionRequest.OBSERVE)
        except CommandRefused as exc:
            self.close()
            raise ConnectionFailed(f"{self.url}: session refused: {exc}") from exc
        except PositionerError:
            self.close()
            raise

    # ------------------------------------------------------------------ session
    def _session(self, request: SessionRequest) -> None:
        t = self._token
        self._command("SESSION", token_lo=t & 0xFFFFFFFF, token_hi=t >> 32, request=request)

    def _on_session(self, msg: Message) -> HandlerResult:
        v = msg.values
        self.access = Access(v["access"])
        self.engineering = bool(v["engineering"])
        if v["reason"] == SessionReason.TAKEN_OVER:
            self.control_lost = "control of the axis was taken over by another client"
        elif self.access is Access.CONTROLLER:
            self.control_lost = ""
        return None

    def _on_move_started(self, msg: Message) -> HandlerResult:
        v = msg.values
        self.last_move_started = (v["ref_seq"], v["moves_done"], v["target"])
        return None

    def take_control(self, *, take_over: bool = False) -> None:
        """Take control of the axis (``take_over``: even from another client, who is told).
        Raises :class:`CommandRefused` (CONTROL_HELD) when another client has it."""
        self._session(SessionRequest.TAKE_OVER if take_over else SessionRequest.CONTROL)

    def release(self) -> None:
        """Give control back and observe; a running move goes on without this client
        (closing without this stops the move this client commanded)."""
        self._session(SessionRequest.RELEASE)

    def unlock(self) -> None:
        """Enter the engineering level (needs control; logged by the firmware): safety
        parameters may then be written outside their safe ranges."""
        if self.access is not Access.CONTROLLER:
            self.take_control()
        self._session(SessionRequest.ENGINEERING)

    def lock(self) -> None:
        """Leave the engineering level."""
        self._session(SessionRequest.LOCK)

    # ------------------------------------------------------------------ plumbing
    def close(self) -> None:
        """Close the link (safe to call twice)."""
        self._peer.close() if hasattr(self, "_peer") else self._link.close()

    def __enter__(self) -> Positioner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _command(self, name: str, **values: Any) -> Message:
        """Send command ``name`` and return its ACK (a NACK raises :class:`CommandRefused`)."""
        ack: Message = self._answered(name, lambda: self._peer.command(name, timeout=self.timeout, **values))
        return ack

    def _answered(self, name: str, wait: Callable[[], Any]) -> Any:
        """Run ``wait()`` (it waits for command ``name``'s ACK), return what it returns, and
        turn its errors into ours."""
        try:
            return wait()
        except NackError as exc:
            reason = ""
            if exc.code is ErrorCode.FAULT_ACTIVE:  # say which fault (the flags keep it)
                with contextlib.suppress(PositionerError):
                    reason = self.status().fault_reason
            why = f" (fault: {reason}; `clear` after fixing it)" if reason else ""
            if exc.code in _REFUSAL_HINTS:
                why = f" ({_REFUSAL_HINTS[exc.code]})"
            raise CommandRefused(f"{name} refused: {exc.code.name}{why}", exc.code, reason) from exc
        except (LinkTimeout, LinkError, OSError) as exc:
            raise ConnectionFailed(f"{name}: {exc}") from exc

    def _request(self, name: str, after_send: Callable[[], None] | None = None, **values: Any) -> list[Any]:
        try:
            return self._peer.request(name, timeout=min(0.25, self.timeout),
                                      retries=max(1, int(self.timeout / 0.25)), after_send=after_send, **values)
        except NackError as exc:
            why = f" ({_REFUSAL_HINTS[exc.code]})" if exc.code in _REFUSAL_HINTS else ""
            raise CommandRefused(f"{name} refused: {exc.code.name}{why}", exc.code) from exc
        except (LinkTimeout, LinkError, OSError) as exc:
            raise ConnectionFailed(f"{name}: {exc}") from exc

    # ------------------------------------------------------------------ status
    def status(self, *, timing: bool = False) -> Status:
        """Read STATUS, STATUS_TARGET and STATUS_COUNTERS; ``timing=True`` also reads the
        executive's live timing into ``Status.timing`` (:meth:`timing`)."""
        return self._status(timing=timing)

    def _status(self, *, timing: bool = False, after_send: Callable[[], None] | None = None) -> Status:
        s, t, c = self._request("GET_STATUS", after_send)
        st = Status(
            position_m=round(s["position"], _POSITION_DIGITS), target_m=round(t["target"], _POSITION_DIGITS), mode=Mode(s["mode"]), flags=StatusFlag(s["flags"]),
            last_error=ErrorCode(s["last_error"]), voltage_v=t["voltage"], frequency_hz=float(t["frequency"]),
            slip_events=c["slip_events"], faults=c["faults"], tick_overruns=c["tick_overruns"],
            moves_done=c["moves_done"], timing=self.timing() if timing else None,
        )
        self.last_status = st
        return st

    def timing(self) -> Timing:
        """The executive's live timing: GET_TIMING pages 0, 1 and one per task."""
        def page(n: int) -> list[tuple[TimingItem, TimingTask, int]]:
            return [(TimingItem(r["item"]), TimingTask(r["task"]), r["value_hi"] << 32 | r["value_lo"])
                    for r in self._request("GET_TIMING", page=n)]

        counts = {item: v for item, _, v in page(0)}
        lat = {item: v for item, _, v in page(1)}
        tasks = []
        for i in range(counts[TimingItem.TASKS]):
            got = page(2 + i)
            by = {item: v for item, _, v in got}
            tasks.append(TaskTiming(got[0][1].name.lower(), by[TimingItem.TASK_CALLS], by[TimingItem.TASK_OVERRUNS],
                                    by[TimingItem.TASK_MEAN_NS] * 1e-9, by[TimingItem.TASK_MAX_NS] * 1e-9))
        return Timing(counts[TimingItem.TICKS], counts[TimingItem.MISSED], counts[TimingItem.OVERRUNS],
                      lat[TimingItem.LATENESS_P50_NS] * 1e-9, lat[TimingItem.LATENESS_P99_NS] * 1e-9,
                      lat[TimingItem.LATENESS_MAX_NS] * 1e-9, lat[TimingItem.STALE_TICKS], tuple(tasks))

    @property
    def position(self) -> float:
        """Measured position (m)."""
        return self.status().position_m

    # ------------------------------------------------------------------ motion
    def _ensure_closed_loop(self) -> Status:
        st = self.status()
        if st.mode == Mode.IDLE:
            self.set_mode(Mode.AUTO)
            st = self.status()
        return st

    def _start_move(self, name: str, **values: Any) -> tuple[float, int, Status | None]:
        """Send the move command ``name`` (MOVE_ABS, MOVE_REL); return its target (m), the
        moves done before it, and the status read on the way (None when none was).

        The firmware answers an accepted move with MOVE_STARTED (target, moves done before
        it) right before the ACK, so once the last status this client read shows a
        closed-loop mode (FINE, COARSE, AUTO) the command goes alone: no status read in the
        move's path. A status read there cost the 100 nm step 0.3-0.4 ms of settle on the
        2-core process stack (BENCHMARKS.md, "MOVE_STARTED": the client's CPU next to the
        firmware's and the board's). Otherwise (no status read yet, or IDLE or OPEN_LOOP
        last time) the status comes first and IDLE is switched to AUTO. A stale guess costs
        a round trip, nothing else: a firmware found in IDLE has NACKed the command BAD_MODE,
        and it is sent again the slow way. A retransmitted command is ACKed without
        MOVE_STARTED: then the status after it is the baseline (a move it shows done
        already counts as done)."""
        last = self.last_status
        guessed = last is not None and last.mode in _CLOSED_LOOP_MODES
        st = None if guessed else self.status()
        while True:
            if st is not None and st.mode == Mode.IDLE:
                self.set_mode(Mode.AUTO)
            self.last_move_started = None
            try:
                ack = self._command(name, **values)
                break
            except CommandRefused as exc:
                if exc.code is not ErrorCode.BAD_MODE or not guessed:
                    raise
                guessed = False  # the guess was stale: the slow way, once
                st = self.status()
                if st.mode != Mode.IDLE:
                    raise
        started = self.last_move_started
        if started is not None and started[0] == ack["ref_seq"]:
            return started[2], started[1], st
        after = self.status()
        done = after.moves_done
        if not after.moving and after.on_target:
            done = (done - 1) & 0xFFFF  # it ended before this read: counted as done
        return after.target_m, done, st

    def _from(self, target_m: float) -> float:
        """Where a move to ``target_m`` sent now starts, for its expected time (call before
        sending it): of the last position read and the last targets known (the last status's,
        the last MOVE_STARTED's) the farthest from ``target_m``: the stage is at one of them or
        between them. ``target_m`` itself when none is known."""
        last = self.last_status
        known = [last.position_m, last.target_m] if last is not None else []
        if self.last_move_started is not None:
            known.append(self.last_move_started[2])
        points = [p for p in known if math.isfinite(p)]
        return max(points, key=lambda p: abs(target_m - p)) if points else target_m

    def move_to(self, target: float | str) -> MoveStatus:
        """Start an absolute move; returns at once (call ``.wait()``). In IDLE the firmware
        is switched to AUTO first."""
        t = _length(target, "target")
        if not math.isfinite(t) or abs(t) > 0.2:
            raise InvalidArgument(f"target {target!r} outside +-200 mm")
        start = self._from(t)
        _, done, st = self._start_move("MOVE_ABS", position=t)
        return MoveStatus(self, t, t - (st.position_m if st is not None else start), done)

    def move_by(self, distance: float | str) -> MoveStatus:
        """Start a move relative to the present target; returns at once. In IDLE the
        firmware is switched to AUTO first (the move is then from the present position)."""
        d = _length(distance, "distance")
        if not math.isfinite(d) or abs(d) > 0.2:
            raise InvalidArgument(f"distance {distance!r} outside +-200 mm")
        target, done, _ = self._start_move("MOVE_REL", distance=d)
        return MoveStatus(self, target, d, done)

    # ------------------------------------------------------------------ referencing
    def reference(self, direction: int | str = "both", search_range: float | str | None = None, *,
                  wait: bool = True, timeout: float | None = None) -> Status | ReferenceStatus:
        """Find the reference mark and zero the position on it (PI's ``FRF``, SmarAct's
        find-reference; PROTOCOL.md "Referencing"). The interferometer counts from where the
        stage was at power-up; afterwards positions, targets and soft limits are relative to
        the mark, and :attr:`referenced` is True.

        ``direction``: ``"forward"`` (``+1``, ``"+"``), ``"backward"`` (``-1``, ``"-"``) or
        ``"both"`` (``0``: forward first, then back past the start). ``search_range``: the search
        distance per direction (m or ``"2mm"``, at most 0.2 m; default the firmware's
        ``reference.range``). Steps at ``reference.speed``. In IDLE the firmware is switched
        to AUTO first (as for a move). ``wait``: block until found and return the final
        :class:`Status` (``timeout`` s, default twice the longest search + 2 s; on a timeout
        the axis is stopped and :class:`MoveTimeout` raised); else return a
        :class:`ReferenceStatus` at once. Raises :class:`MoveFailed` when the mark is not
        found (``status.last_error`` REFERENCE_NOT_FOUND; the previous zero stays),
        :class:`CommandRefused` (e.g. BUSY, BAD_MODE in FINE or OPEN_LOOP),
        :class:`InvalidArgument` for a bad direction or range (nothing sent)."""
        if isinstance(direction, str):
            if direction.lower() not in REFERENCE_DIRECTIONS:
                raise InvalidArgument(f"direction {direction!r}: expected forward, backward, both, +1, -1 or 0")
            d = REFERENCE_DIRECTIONS[direction.lower()]
        elif isinstance(direction, bool) or not isinstance(direction, int) or direction not in (-1, 0, 1):
            raise InvalidArgument(f"direction {direction!r}: expected forward, backward, both, +1, -1 or 0")
        else:
            d = direction
        r = 0.0
        if search_range is not None:
            r = _length(search_range, "search_range")
            if not (math.isfinite(r) and 0.0 < r <= 0.2):
                raise InvalidArgument(f"search_range {search_range!r}: expected a distance in (0, 200 mm]")
        if timeout is not None and not (isinstance(timeout, int | float) and timeout > 0):
            raise InvalidArgument(f"timeout {timeout!r}: expected seconds > 0")
        st = self._ensure_closed_loop()
        search = r or self.get_param("reference.range")
        speed = self.get_param("reference.speed")
        self._command("REFERENCE", direction=d, range=r)
        rs = ReferenceStatus(self, search * (3.0 if d == 0 else 1.0), speed, st.moves_done)
        return rs.wait(timeout) if wait else rs

    def find_reference(self, direction: int | str = "both", search_range: float | str | None = None, *,
                       wait: bool = True, timeout: float | None = None) -> Status | ReferenceStatus:
        """:meth:`reference` (SmarAct's name)."""
        return self.reference(direction, search_range, wait=wait, timeout=timeout)

    @property
    def referenced(self) -> bool:
        """Positions are relative to the reference mark (reads the status); False before
        :meth:`reference`: relative to the power-up position."""
        return self.status().referenced

    @property
    def is_referenced(self) -> bool:
        """:attr:`referenced` (PI's ``FRF?``)."""
        return self.referenced

    def stop(self) -> None:
        """Stop the move and hold position (a running sawtooth ends its period at 0 V)."""
        self._command("STOP")

    def estop(self) -> None:
        """Emergency stop: output to 0 V below the stick limit; latches until :meth:`clear`."""
        self._command("ESTOP")

    def clear(self) -> None:
        """Clear a latched fault or emergency stop (the firmware goes to IDLE)."""
        self._command("CLEAR_FAULT")

    def set_mode(self, mode: Mode | str) -> None:
        """Set the control mode: idle, fine, coarse, auto or open_loop."""
        if isinstance(mode, str):
            try:
                mode = Mode[mode.upper().replace("-", "_")]
            except KeyError:
                raise InvalidArgument(f"unknown mode {mode!r}") from None
        self._command("SET_MODE", mode=mode)

    def open_loop_dc(self, volts: float | str, ramp: float | str = 0.0) -> None:
        """Open-loop DC output (switches to OPEN_LOOP mode first)."""
        v = _quantity(volts, "voltage", "volts")
        r = _quantity(ramp, "time", "ramp")
        self._command("OPEN_LOOP_DC", volts=v, ramp_time=r)

    def open_loop_sawtooth(self, amplitude: float | str, frequency: float | str, rise_fraction: float = 1.0) -> None:
        """Open-loop sawtooth stepping (OPEN_LOOP mode)."""
        a = _quantity(amplitude, "voltage", "amplitude")
        f = _quantity(frequency, "frequency", "frequency")
        self._command("OPEN_LOOP_SAWTOOTH", amplitude=a, frequency=f, rise_fraction=rise_fraction)

    def step(self, count: int, amplitude: float | str = "150V", frequency: float | str = "1kHz",
             rise_fraction: float = 1.0) -> None:
        """Open-loop stepping by a count (attocube's ``stepu``/``stepd``, SmarAct's step):
        exactly ``count`` (1..65535) sawtooth periods of ``amplitude`` (signed: the sign is
        the direction; V) at ``frequency`` (Hz, at most half the tick rate for an exact
        count), then 0 V. Switches to OPEN_LOOP first; returns at once (``status()`` shows
        ``open-loop`` while it runs, ``frequency_hz`` 0 when done)."""
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 65_535:
            raise InvalidArgument(f"count {count!r}: expected an integer in [1, 65535]")
        a = _quantity(amplitude, "voltage", "amplitude")
        f = _quantity(frequency, "frequency", "frequency")
        if not (abs(a) <= 150.0 and 1.0 <= f <= 20_000.0 and 0.5 <= rise_fraction <= 1.0):
            raise InvalidArgument(f"step: amplitude {a:g} V (|U| <= 150 V), frequency {f:g} Hz ([1, 20000]) or "
                                  f"rise fraction {rise_fraction:g} ([0.5, 1]) out of range")
        if self.status().mode != Mode.OPEN_LOOP:
            self.set_mode(Mode.OPEN_LOOP)
        self._command("OPEN_LOOP_STEPS", amplitude=a, frequency=round(f), count=count, rise_fraction=rise_fraction)

    # ------------------------------------------------------------------ speed
    def _full_step_m(self) -> float:
        """The firmware's model of one full sawtooth step: alpha (150 V - U0) (m)."""
        return self.get_param("coarse.alpha") * (150.0 - self.get_param("coarse.u0"))

    def set_velocity(self, velocity: float | str) -> float:
        """Limit the coarse (stepping) speed: PI's ``VEL``, SmarAct's velocity (m/s, or
        ``"0.5mm/s"``). Mapped onto the U/f law's frequency cap: ``coarse.f_max`` = velocity
        / full step, the full step being alpha (150 V - U0) of the firmware's model (180 nm on
        the chapter's stage), so the stage makes at most that many full steps a second (the
        floor ``coarse.f_min`` is lowered with it when needed). Fine moves are not affected
        (their limit is ``fine.rate_limit``). Returns the speed now in force (m/s)."""
        v = _quantity(velocity, "velocity", "velocity")
        step = self._full_step_m()
        cap = PARAMS_BY_NAME["coarse.f_max"]
        lo, hi = cap.minimum * step, cap.maximum * step
        if not lo <= v <= hi:
            raise InvalidArgument(f"velocity {v * 1e3:g} mm/s outside [{lo * 1e3:.3g}, {hi * 1e3:.3g}] mm/s "
                                  f"(coarse.f_max [{cap.minimum:g}, {cap.maximum:g}] Hz x {step * 1e9:.0f} nm steps)")
        f = v / step
        if f < self.get_param("coarse.f_min"):
            self.set_param("coarse.f_min", f)
        return self.set_param("coarse.f_max", f) * step

    @property
    def velocity(self) -> float:
        """The coarse speed limit now in force (m/s): ``coarse.f_max`` x the full step."""
        return self.get_param("coarse.f_max") * self._full_step_m()

    # ------------------------------------------------------------------ parameters
    @staticmethod
    def param_info(name: str) -> Param:
        p = PARAMS_BY_NAME.get(name)
        if p is None:
            raise InvalidArgument(f"unknown parameter {name!r}")
        return p

    def get_param(self, name: str) -> float:
        """A parameter's value in its unit (see PROTOCOL.md's parameter table)."""
        p = self.param_info(name)
        (reply,) = self._request("GET_PARAM", param_id=p.id)
        return float(reply["value"])

    def set_param(self, name: str, value: float | str) -> float:
        """Write a parameter (unit suffixes and enum names accepted); returns the value
        read back (float32 on the wire)."""
        p = self.param_info(name)
        if isinstance(value, str):
            if p.kind == "enum" and value in p.choices:
                number = float(p.choices.index(value))
            elif p.unit in UNIT_DIMENSIONS:
                number = _quantity(value, UNIT_DIMENSIONS[p.unit], name)
            else:
                try:
                    number = float(value)
                except ValueError:
                    raise InvalidArgument(f"{name}: cannot read {value!r}") from None
        else:
            number = float(value)
        try:
            validate_value(p, number)  # refuse locally with the same rule the firmware applies
        except ValueError as exc:
            raise InvalidArgument(str(exc)) from None
        self._command("SET_PARAM", param_id=p.id, value=number)
        return self.get_param(name)

    # ------------------------------------------------------------------ telemetry
    def _on_telemetry(self, msg: Message) -> HandlerResult:
        sample = self._joiner.feed(msg)
        if sample is not None:
            self._samples.append(sample)
        return None

    def _on_heartbeat(self, msg: Message) -> HandlerResult:
        v = msg.values
        self.last_heartbeat = (v["uptime"], v["mode"], v["flags"])
        return None

    def firmware_time(self) -> float | None:
        """The firmware's own time (s, its HEARTBEAT uptime; 0.1 s resolution at the default
        10 Hz), read from what has arrived: wall time on a wall-clock stack, simulated time
        in lock-step. None before the first HEARTBEAT."""
        with contextlib.suppress(ProtocolError, OSError):
            self._peer.pump()
        hb = self.last_heartbeat
        return None if hb is None else float(hb[0])

    def firmware_clock(self) -> Callable[[], float]:
        """A clock for :meth:`MoveStatus.wait` in the firmware's time (s since this call,
        from :meth:`firmware_time`), so that a timeout means the same on a lock-step stack
        as on the wall clock. It is the positioner's clock only where the firmware sends no
        HEARTBEAT: none within 5 s of that clock, and ``telemetry.heartbeat_hz`` reads 0
        (switched off), or still none after 60 s. (A lock-step firmware's 10 Hz heartbeat
        comes a wall second apart while it steps, and several seconds apart on a machine
        whose CPUs are busy or taken by its hypervisor: falling back to wall time after 5 s
        of silence made a 0.5 s timeout of firmware time a 0.5 s one of wall time.)"""
        wall0 = self.clock()
        first: float | None = None  # the first heartbeat uptime seen
        use_wall = False
        asked = False  # telemetry.heartbeat_hz read (it was not 0)

        def clock() -> float:
            nonlocal first, use_wall, asked
            if not use_wall:
                t = self.firmware_time()
                if t is not None:
                    first = t if first is None else first
                    return (t - first) % 4294967.296  # HEARTBEAT uptime wraps at 2^32 ms
                quiet = self.clock() - wall0
                if quiet > 5.0 and not asked:
                    asked = True
                    use_wall = self.get_param("telemetry.heartbeat_hz") == 0.0
                use_wall = use_wall or quiet > 60.0
                if not use_wall:
                    return 0.0
            return self.clock() - wall0

        return clock

    def _take_samples(self) -> list[TelemetrySample]:
        out = list(self._samples)
        self._samples.clear()
        return out

    def pending_telemetry(self) -> list[TelemetrySample]:
        """Telemetry samples that have arrived so far (never waits); for callers that
        interleave their own commands with a telemetry stream they switched on. At most
        the newest 65,536 are kept between two calls (telemetry: latest wins)."""
        try:
            self._peer.pump()
        except (ProtocolError, OSError) as exc:
            raise ConnectionFailed(f"link to {self.url!r} failed: {exc}") from exc
        return self._take_samples()

    def telemetry(self, rate_hz: float, duration_s: float | None = None) -> Generator[TelemetrySample, None, None]:
        """Stream telemetry at ``rate_hz`` (for ``duration_s``, or until the caller stops
        iterating); the firmware's rate is restored afterwards."""
        previous = self.get_param("telemetry.rate_hz")
        self.set_param("telemetry.rate_hz", rate_hz)
        end = None if duration_s is None else time.monotonic() + duration_s
        try:
            while end is None or time.monotonic() < end:
                wait = 0.05 if end is None else max(0.0, min(0.05, end - time.monotonic()))
                self._peer.serve(wait, stop=lambda: bool(self._samples))
                yield from self._take_samples()
        finally:
            with contextlib.suppress(PositionerError):  # the link is gone: nothing to restore
                self.set_param("telemetry.rate_hz", previous)
