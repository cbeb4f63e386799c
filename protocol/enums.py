"""Stable numeric codes shared by every peer: controller modes, status flags, error codes.

Numbers here are part of the wire contract: never renumber, only append.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

__all__ = [
    "Mode", "StatusFlag", "ErrorCode", "BoardMode", "BoardFault", "FineController", "CoarseLaw",
    "GeneratorState", "SessionRequest", "Access", "SessionReason", "TimingItem", "TimingTask",
]


class Mode(IntEnum):
    """Firmware control mode (SPEC §3.4)."""

    IDLE = 0  #: output held at 0 V, no control
    FINE = 1  #: sub-step PI (or 2-DOF) loop on the DC output
    COARSE = 2  #: stepping with a board-generated sawtooth (U/f or Breguet-Clavel)
    AUTO = 3  #: supervised: coarse far from the target, fine near it
    OPEN_LOOP = 4  #: direct DC volts or sawtooth from the host, for identification
    FAULT = 5  #: latched fault; output ramped to 0 V; cleared only by CLEAR_FAULT


class StatusFlag(IntFlag):
    """Bits of the firmware status word."""

    ON_TARGET = 1 << 0  #: |error| inside the on-target window for the settle time
    MOVING = 1 << 1  #: a move is in progress
    FAULT = 1 << 2  #: the firmware is latched in FAULT
    SATURATED = 1 << 3  #: fine output at its voltage limit
    LIMIT_MIN = 1 << 4  #: stopped at the lower soft travel limit
    LIMIT_MAX = 1 << 5  #: stopped at the upper soft travel limit
    HOST_WATCHDOG = 1 << 6  #: the host link went silent; position is being held
    BOARD_WATCHDOG = 1 << 7  #: the board link went silent (fault)
    ESTOP = 1 << 8  #: emergency stop latched
    SENSOR_INVALID = 1 << 9  #: the interferometer reported an invalid sample
    COARSE_ACTIVE = 1 << 10  #: the sawtooth generator is running
    MOVE_FAILED = 1 << 11  #: the last move ended without its target (last_error says why); cleared by the next move
    BOARD_FAULT = 1 << 12  #: the board reported a latched fault (its watchdog or drive lease): fault, never resumed silently
    SAFETY_UNLOCKED = 1 << 13  #: a safety parameter is outside its safe range (set under the engineering level)
    REFERENCED = 1 << 14  #: positions are relative to the reference mark (REFERENCE found it); else to the power-up position


class ErrorCode(IntEnum):
    """Negative-acknowledgement codes. 0 is success."""

    OK = 0
    UNKNOWN_MESSAGE = 1  #: message id not in the table
    BAD_LENGTH = 2  #: payload length does not match the message
    OUT_OF_RANGE = 3  #: a field or parameter value outside its documented range
    UNKNOWN_PARAM = 4  #: parameter id not in the parameter table
    READ_ONLY = 5  #: parameter cannot be written
    BAD_MODE = 6  #: command not allowed in the current mode
    FAULT_ACTIVE = 7  #: refused until the fault is cleared
    SOFT_LIMIT = 8  #: target outside the soft travel limits
    SCHEMA_MISMATCH = 9  #: peer has another message table (handshake)
    BUSY = 10  #: a conflicting operation is in progress
    NOT_CONNECTED = 11  #: a required link (board) is not up
    INTERNAL = 12  #: unexpected firmware error (a bug; reported, never silent)
    MOVE_HUNTING = 13  #: move failed: more coarse/fine hand-overs than supervisor.max_handovers
    MOVE_NO_STEPS = 14  #: move failed: coarse periods ran but the stage did not step
    BOARD_LOST = 15  #: fault: no valid board sample for watchdog.board_timeout (link lost, closed or garbled)
    BOARD_FAULT = 16  #: fault: the board latched WATCHDOG or LEASE (it stopped driving on its own)
    BAD_SEQUENCE = 17  #: command SEQ is behind the expected one and not a duplicate of that command
    TOKEN_REQUIRED = 18  #: no session with the stack's token on this connection (a wrong token also closes it)
    CONTROL_HELD = 19  #: another client has control of the axis (SESSION TAKE_OVER takes it explicitly)
    LOCKED = 20  #: a safety parameter outside its safe range needs the engineering level (SESSION ENGINEERING)
    REFERENCE_NOT_FOUND = 21  #: REFERENCE failed: no index within the search range (the previous zero, if any, stays)


class BoardMode(IntEnum):
    """What the board's amplifier is doing."""

    DC = 0  #: holding or ramping a DC level
    SAWTOOTH = 1  #: the board's sawtooth generator is running
    SAFE_RAMP = 2  #: ramping to 0 V within the stick limit (stop or watchdog)


class GeneratorState(IntEnum):
    """What the board's sawtooth generator is doing (BOARD_SAMPLE, BOARD_STATUS)."""

    IDLE = 0  #: not running: DC output (or parked at 0 V)
    PRE_RAMP = 1  #: moving a DC level to 0 V below the stick limit before the first period
    RUNNING = 2  #: a period is in progress and another follows (parameters latch at its end)
    FINISHING = 3  #: the last period after a stop: it completes at 0 V, then IDLE


class BoardFault(IntFlag):
    """Board fault bits."""

    WATCHDOG = 1 << 0  #: no valid command within the link watchdog timeout
    CLAMPED = 1 << 1  #: a command beyond +-150 V was clamped (sticky until read)
    SENSOR = 1 << 2  #: interferometer dropout or glitch injected
    LEASE = 1 << 3  #: no drive refresh within the lease: the board ended the drive and ramped to 0 V


class FineController(IntEnum):
    """Selectable fine-mode controller."""

    PI = 0  #: the chapter's PI with rate limiter
    TWO_DOF = 1  #: model-based feedforward + PI on the residual


class CoarseLaw(IntEnum):
    """Selectable coarse-mode stepping law."""

    UF = 0  #: amplitude and frequency both proportional to the error (U/f)
    BC = 1  #: Breguet-Clavel: frequency proportional, amplitude constant


class SessionRequest(IntEnum):
    """What a host asks for with SESSION (PROTOCOL.md "Sessions and access")."""

    OBSERVE = 0  #: present the token: read status, parameters and telemetry; STOP and ESTOP
    CONTROL = 1  #: take control if no other live client has it (else NACK CONTROL_HELD)
    TAKE_OVER = 2  #: take control from another client, who is told (SESSION_STATE TAKEN_OVER)
    RELEASE = 3  #: give control back (become an observer); a running move goes on (detached)
    ENGINEERING = 4  #: the controller unlocks the safety parameters' full ranges (logged)
    LOCK = 5  #: the controller leaves the engineering level


class Access(IntEnum):
    """What one host connection may do."""

    NONE = 0  #: no token yet: only IDENTIFY and SESSION are answered
    OBSERVER = 1  #: reads, telemetry, STOP, ESTOP
    CONTROLLER = 2  #: everything; at most one connection at a time


class SessionReason(IntEnum):
    """Why SESSION_STATE was sent."""

    GRANTED = 0  #: the answer to this connection's SESSION
    IMPLICIT = 1  #: control granted by this connection's first command (no other controller)
    TAKEN_OVER = 2  #: another client took control with TAKE_OVER: this one is an observer now
    RELEASED = 3  #: this connection released control


class TimingItem(IntEnum):
    """What one TIMING row carries (GET_TIMING pages; PROTOCOL.md "Timing")."""

    TICKS = 0  #: executive slots executed
    MISSED = 1  #: slots skipped because the firmware got the CPU back too late (never run late)
    OVERRUNS = 2  #: executed slots whose work ended after the next slot's start
    TASKS = 3  #: number of tasks (pages 2 .. 1 + TASKS carry one task each)
    LATENESS_P50_NS = 4  #: tick lateness, median (ns; histogram bin resolution)
    LATENESS_P99_NS = 5  #: tick lateness, 99th percentile (ns)
    LATENESS_MAX_NS = 6  #: tick lateness, exact maximum (ns)
    STALE_TICKS = 7  #: control ticks that found no fresh board sample (wall clock, streamed samples)
    TASK_CALLS = 8  #: calls of the task
    TASK_OVERRUNS = 9  #: calls of the task that took longer than its budget
    TASK_MEAN_NS = 10  #: the task's mean execution time (ns of real time)
    TASK_MAX_NS = 11  #: the task's longest execution (ns)


class TimingTask(IntEnum):
    """Which executive task a TIMING row is about (the firmware's task names)."""

    CONTROL = 0  #: the control tick: board sample in, loops, supervisor
    BOARD_OUT = 1  #: sends the drive the control tick computed (wall clock, streamed samples)
    HOST = 2  #: host messages in, status and telemetry out (budgeted per tick)
    ACCEPT = 3  #: new host connections
    HOUSEKEEPING = 4  #: garbage collection out of the tick, the missed-tick watch
    HOST_IN = 5  #: the tick's first host messages, read before control (a setpoint acts in that tick)
    OTHER = 254  #: a task without a name of its own here
    EXECUTIVE = 255  #: the row is about the executive as a whole, not one task
