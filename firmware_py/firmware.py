"""The firmware: the tick, the I/O and the command API of one axis, composed over the fine
and coarse loops (SPEC §3.4). A protocol adapter calls the command methods; the executive
calls :meth:`Firmware.tick` once per tick. *What* to do between phases (the state machine,
its guards and reasons) is :mod:`firmware_py.supervisor`; this module does it.

Tick (``tick(t_s)``): exchange the drive computed last tick for the sample at ``t_s``
(``BoardPort.exchange``), read the generator's state and completed-period count from the
sample, run the watchdogs, the present phase's law and the on-target test, and compute the
drive for the next tick. Repeated drives are idempotent on the board (DC commands ramp
from the present output, sawtooth parameters latch at period boundaries, stop is a state).
Everything is a function of the sample stream and the commands: same inputs, same outputs.

Phases (``Phase``, drawn in :mod:`firmware_py.supervisor`):

* ``off``: output to 0 V (``DriveStop``, ``safety.stop_ramp_rate``). IDLE, OPEN_LOOP
  before a command, COARSE when not stepping.
* ``fine_wait``: a sawtooth is still running; ``DriveStop`` ends it at 0 V at the end of
  its period, then ``fine`` starts bumplessly from the board's output (FINE, AUTO).
* ``fine``: the fine loop (:class:`firmware_py.fine.FineLoop`) on the DC output.
* ``coarse``: the coarse law (:mod:`firmware_py.coarse`) on the predicted rest error.
* ``coarse_stopping``: ``DriveStop`` sent, waiting for the generator to be IDLE.
* ``open_dc`` / ``open_sawtooth``: open-loop commands (OPEN_LOOP).
* ``reference``: REFERENCE's search for the mark (COARSE, AUTO; :mod:`firmware_py.referencing`);
  found, positions become relative to the mark (``_ref_offset``, StatusFlag.REFERENCED).
* FAULT: ramp to 0 V at ``safety.stop_ramp_rate`` (a DC ramp from the present output,
  also if a sawtooth was running: a ``DriveStop`` would finish the period with its fast,
  slipping edge), latched until :meth:`Firmware.clear_fault`.

Coarse latency compensation. The board latches sawtooth parameters at the period
boundary, which (rise fraction 1) is the instant of the slip, so the period in progress
was commanded before the last step was seen. The coarse tick therefore works on the
*predicted* error e_pred = e_rest - s_hat, s_hat = alpha (|U_p| - U0) the step of the
period in progress (``coarse.alpha``, ``coarse.u0``: the firmware's own model, never the
stage's). There is a period in progress only while BOARD_SAMPLE.generator is RUNNING or
FINISHING; its parameters U_p are those sent on the tick before the generator started or
the board's period count moved. A PRE_RAMP sample (the board ramping a DC level to 0 V)
books no step. Coarse also starts the generator from 0 V itself when a DC level would take
more than a quarter tick to ramp down (``DriveStop`` below the stick limit first).

Lease. Every coarse DRIVE_SAWTOOTH states the period count at which the board stops
starting periods: lease_end = P + N, with P the completed-period count of the sample the
tick planned from (+1 for a period in progress: it completes whatever is sent) and
N = min(f H, |e_pred| / s_next), at least 1, at most 62 (the wire's 7-bit window), with
H = max(4 ms, 4 ticks) the time to the next update with slack (the drive is restated
every H / 2; the board port refreshes an unchanged drive every 1 ms) and s_next the step the drive's own amplitude makes by
(1.18). The board parks at 0 V there (``virtual_board.board``). Because the end is an
absolute count, the periods that run while a drive is on its way (wall clock: the tick's
compute time and the link) count against it. So a tick that comes late, or a stalled
firmware, pauses stepping at a period boundary instead of running blind: the stage stops
short of the target (within the friction map's variation of N steps), never more than a
step past it, and nothing faults unless the stall outlasts the board's watchdog. Steady
stepping never pauses (a drive is restated once half its lease has run, and N covers two
refresh intervals); open-loop sawtooth drives state no lease (the board's own 100-period
lease bounds them).

Arrival (:func:`firmware_py.coarse.planned_last_step`): within one full step of the target
the last period is U = U0 + d / alpha, so fine starts next to the target at 0 V; the move
is handed over once |e_pred| <= ``coarse.last_step_window`` or no step would reduce it.
The hunting guard (``handover.max_per_move``) and the stall guard
(``coarse.stall_periods``) end a move that cannot finish with MOVE_HUNTING or
MOVE_NO_STEPS in ``last_error`` and the MOVE_FAILED flag, holding where the stage is.

Safety. Soft travel limits refuse targets outside (``SOFT_LIMIT``) and stop stepping or
open-loop sawtooth that crosses a limit outward (``LIMIT_MIN``/``LIMIT_MAX``, cleared by
the next accepted move). Board watchdog: no valid sample (``exchange`` raising
``TimeoutError`` or ``valid`` False) for ``watchdog.board_timeout`` -> FAULT
(``BOARD_WATCHDOG``) and the safe ramp; shorter gaps hold the last output
(``SENSOR_INVALID``). Host watchdog: no command for ``watchdog.host_timeout`` (0 = off)
-> ``HOST_WATCHDOG`` and a stop that holds the position; the next command clears it. Both
count the firmware's running time: a gap between two ticks over 5 ms (or two ticks) is
the firmware's own stall and is not counted as the board's or the host's silence.

Commands validate everything first and return an :class:`~protocol.enums.ErrorCode`;
a refused command changes nothing except ``last_error`` and the nack counter. Accepted
commands act from the next tick.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from typing import ClassVar

from firmware_py.board_port import (
    COUNT_M,
    GEN_FINISHING,
    GEN_IDLE,
    GEN_RUNNING,
    BoardPort,
    BoardSample,
    Drive,
    DriveDC,
    DriveSawtooth,
    DriveStop,
)
from firmware_py.clocks import TickSource
from firmware_py.coarse import (
    CoarseConfig,
    SawtoothCommand,
    full_step_m,
    law_function,
    leased_sawtooth,
    planned_last_step,
)
from firmware_py.executive import Executive, ExecutiveStats, OverrunEvent
from firmware_py.feedforward import SubStepModel
from firmware_py.fine import FineConfig, FineLoop
from firmware_py.monitors import OnTargetDetector, RestPositionEstimator
from firmware_py.param_store import ParamStore
from firmware_py.referencing import ReferenceSearch, plan_legs, search_frequency
from firmware_py.status import Counters, FirmwareStatus, Telemetry
from firmware_py.supervisor import (
    HandoverBudget,
    Phase,
    StallGuard,
    Supervisor,
    after_coarse,
    route_move,
    should_hand_back,
)
from protocol.enums import BoardFault, CoarseLaw, ErrorCode, FineController, Mode, StatusFlag
from protocol.messages import spec
from protocol.params import PARAMS, param

#: the firmware's log (warnings only from the tick: a failed move's evidence)
log = logging.getLogger("firmware_py.firmware")

__all__ = ["Firmware", "Phase", "MAX_SAWTOOTH_HZ", "MAX_RAMP_S"]

#: open-loop sawtooth frequency limit (the coarse.f_max parameter's range)
MAX_SAWTOOTH_HZ = PARAMS[param("coarse.f_max").id].maximum
#: lowest non-zero open-loop sawtooth frequency: the DRIVE_SAWTOOTH field's resolution (Hz)
MIN_SAWTOOTH_HZ = next(f.scale for f in spec("DRIVE_SAWTOOTH").fields if f.name == "frequency")
#: longest open-loop DC ramp accepted, s
MAX_RAMP_S = 10.0

class _Flag:
    """:class:`StatusFlag` bits as plain ints: the status word is an int inside the tick
    (IntFlag arithmetic costs about 1 us per operation) and a StatusFlag at the edges."""

    ON_TARGET: ClassVar[int] = int(StatusFlag.ON_TARGET)
    MOVING: ClassVar[int] = int(StatusFlag.MOVING)
    FAULT: ClassVar[int] = int(StatusFlag.FAULT)
    SATURATED: ClassVar[int] = int(StatusFlag.SATURATED)
    LIMIT_MIN: ClassVar[int] = int(StatusFlag.LIMIT_MIN)
    LIMIT_MAX: ClassVar[int] = int(StatusFlag.LIMIT_MAX)
    HOST_WATCHDOG: ClassVar[int] = int(StatusFlag.HOST_WATCHDOG)
    BOARD_WATCHDOG: ClassVar[int] = int(StatusFlag.BOARD_WATCHDOG)
    ESTOP: ClassVar[int] = int(StatusFlag.ESTOP)
    SENSOR_INVALID: ClassVar[int] = int(StatusFlag.SENSOR_INVALID)
    COARSE_ACTIVE: ClassVar[int] = int(StatusFlag.COARSE_ACTIVE)
    MOVE_FAILED: ClassVar[int] = int(StatusFlag.MOVE_FAILED)
    BOARD_FAULT: ClassVar[int] = int(StatusFlag.BOARD_FAULT)
    REFERENCED: ClassVar[int] = int(StatusFlag.REFERENCED)


_MODE_FLAGS_CLEARED_ON_MOVE = _Flag.LIMIT_MIN | _Flag.LIMIT_MAX
#: board fault bits that mean "the board stopped driving on its own": the firmware faults
_BOARD_LATCHED = int(BoardFault.WATCHDOG | BoardFault.LEASE)
_BOARD_WATCHDOG = int(BoardFault.WATCHDOG)
_STRUCTURAL = {param("fine.controller").id}  # not writable while a move is in progress


#: a clamped fine loop still closes in while |error| drops this far below its best (2 counts, m)
_SAT_PROGRESS_M = 2 * COUNT_M

#: coarse starts from a DC level only if ramping it to 0 V takes less than this share of a tick
_PRE_RAMP_TICKS = 0.25


#: at most this share of the predicted error is travelled between two ticks in coarse mode:
#: a quarter, so that a tick or two late on a loaded machine changes little; the drive's lease
#: (below) is what bounds a longer gap
_TICK_TRAVEL_FRACTION = 0.25

#: a coarse drive's lease covers at least this long (s). It is restated once half of it has
#: run (2 ms), so steady stepping never pauses and costs one new drive per two of the board
#: port's 1 ms refreshes of an unchanged one; far from the target a dead firmware leaves at
#: most f x 4 ms of steps (7.2 um at 10 kHz), near it the remaining error bounds the lease
_LEASE_HORIZON_S = 4e-3
#: ... and at least this many ticks (slow wall-clock ticks: one late tick must not pause)
_LEASE_HORIZON_TICKS = 4


class _Phase:
    """:class:`Phase` members as plain class attributes, compared by identity. On Python
    3.11 reading a member through its Enum class (``Phase.FINE``) costs ~65 ns
    (``EnumType.__getattr__`` disables the fast attribute path), ``_Phase.FINE`` ~10 ns;
    the tick makes a dozen such reads."""

    OFF: ClassVar[Phase] = Phase.OFF
    FINE_WAIT: ClassVar[Phase] = Phase.FINE_WAIT
    FINE: ClassVar[Phase] = Phase.FINE
    COARSE: ClassVar[Phase] = Phase.COARSE
    COARSE_STOPPING: ClassVar[Phase] = Phase.COARSE_STOPPING
    OPEN_DC: ClassVar[Phase] = Phase.OPEN_DC
    OPEN_SAWTOOTH: ClassVar[Phase] = Phase.OPEN_SAWTOOTH
    REFERENCE: ClassVar[Phase] = Phase.REFERENCE


class _Mode:
    """:class:`Mode` members as plain class attributes (as :class:`_Phase`)."""

    IDLE: ClassVar[Mode] = Mode.IDLE
    FINE: ClassVar[Mode] = Mode.FINE
    COARSE: ClassVar[Mode] = Mode.COARSE
    AUTO: ClassVar[Mode] = Mode.AUTO
    OPEN_LOOP: ClassVar[Mode] = Mode.OPEN_LOOP
    FAULT: ClassVar[Mode] = Mode.FAULT


class Firmware:
    """The positioner firmware for one axis.

    ``board``: the driver board port. ``tick_hz``: control rate (lock-step default
    20 kHz; wall clock 1-2 kHz). ``params``: overrides by parameter name or id (unknown
    keys raise ``KeyError``, bad values ``ValueError``). Starts in IDLE at 0 V.
    """

    def __init__(
        self, board: BoardPort, tick_hz: float = 20_000.0, params: Mapping[str | int, float] | None = None
    ) -> None:
        if not (math.isfinite(tick_hz) and 1.0 <= tick_hz <= 1e6):
            raise ValueError(f"tick_hz {tick_hz!r} outside [1, 1e6] Hz")
        self.board = board
        self.tick_hz = float(tick_hz)
        self.tick_s = 1.0 / self.tick_hz
        self.params = ParamStore(self.tick_hz, params)
        self._pv = self.params.by_name  # parameter values by name (read-only here)
        self._fine = FineLoop(self._fine_config(), self.tick_s)
        self._coarse_cfg = self._coarse_config()
        self._estimator = RestPositionEstimator(self._model())
        self._ontarget = OnTargetDetector(
            self._pv["ontarget.window"], self._pv["ontarget.settle_time"], self._pv["ontarget.filter_time"]
        )
        self._executive: Executive | None = None
        # state
        self._mode = _Mode.IDLE
        self._sup = Supervisor()
        self._phase = _Phase.OFF  # the supervisor's phase, mirrored for the tick's identity tests
        self._target: float | None = None
        self._move_pending = False
        self._flags = 0
        self._fault_reason = ""
        self._last_error = ErrorCode.OK
        self._t: float | None = None
        #: a gap between two ticks longer than this is the firmware's own stall (s): 5 ms, as
        #: the streaming board port's, or two ticks at slow rates
        self._own_stall_s = max(5e-3, 2.0 * self.tick_s)
        self._t_first: float | None = None
        self._position: float | None = None
        self._board_v = 0.0
        # when the last fresh sample was taken (lock-step) or taken in (streamed: the tick it
        # arrived by), s: the fine loop's delay compensation times the board's path by it
        self._board_t: float | None = None
        self._generator = GEN_IDLE  # GeneratorState value of the last sample
        self._periods: int | None = None  # periods the board has completed (running count)
        self._last_valid_t = 0.0  # (both set by the first tick)
        self._last_host_t = 0.0
        self._host_activity = True
        self._drive: Drive | None = None
        self._last_saw: SawtoothCommand | None = None
        self._sat_since: float | None = None  # when the fine output clamped without closing in
        self._sat_best = 0.0  # the smallest |error| seen since (m)
        self._open_dc: tuple[float, float] = (0.0, 0.0)
        self._open_dc_t0: float | None = None
        self._open_saw = DriveSawtooth(0.0, 0.0, 1.0)
        #: OPEN_LOOP_STEPS: periods still to run (None: a free-running open-loop sawtooth)
        self._steps_left: int | None = None
        self._steps_started = False  # the counted sawtooth has been seen running
        self._slips_prev: int | None = None
        self._held: BoardSample | None = None  # the last sample the tick used (a stream may repeat it)
        self._saw_sent: SawtoothCommand | None = None  # sawtooth sent on the previous tick
        self._saw_running: SawtoothCommand | None = None  # the period in progress (estimated)
        self._resteps = 0  # re-centring steps of the present move
        self._budget = HandoverBudget(int(self._pv["handover.max_per_move"]))  # the hunting guard
        self._stall = StallGuard(int(self._pv["coarse.stall_periods"]), 0.0)  # limits set by _cache_params
        self._lease_tripped = False  # the board's LEASE bit is up (counted once, clear requested)
        # referencing (firmware_py/referencing.py): positions are counts x 1.24 nm minus this
        # (m): 0 (the power-up frame) until REFERENCE finds the mark, then the mark's count
        self._ref_offset = 0.0
        self._search: ReferenceSearch | None = None  # the REFERENCE phase's search
        self._index_bit = 0  # BOARD_SAMPLE.index of the last sample
        self._c: dict[str, int] = {name: 0 for name in Counters.__dataclass_fields__}
        self._cache_params()

    # ================================================================ parameters
    def _model(self) -> SubStepModel:
        return SubStepModel(self._pv["fine.model_gain"], self._pv["fine.model_pole"])

    def _fine_config(self) -> FineConfig:
        p = self.params
        return FineConfig(
            kp_v_per_m=p["fine.kp"],
            ki_per_s=p["fine.ki"],
            rate_limit_v_per_s=p["fine.rate_limit"],
            rate_limit_enabled=bool(p["fine.rate_limit_enabled"]),
            voltage_limit_v=p["fine.voltage_limit"],
            controller=FineController(int(p["fine.controller"])),
            delay_comp=bool(p["fine.delay_comp"]),
            model_gain_m_per_v=p["fine.model_gain"],
            model_pole_rad_s=p["fine.model_pole"],
            ff_rate_fraction=p["fine.ff_rate_fraction"],
            ff_voltage_limit_v=p["fine.ff_voltage_limit"],
        )

    def _coarse_config(self) -> CoarseConfig:
        p = self.params
        return CoarseConfig(
            law=CoarseLaw(int(p["coarse.law"])),
            ku_v_per_m=p["coarse.ku"],
            kf_hz_per_m=p["coarse.kf"],
            f_min_hz=min(p["coarse.f_min"], p["coarse.f_max"]),
            f_max_hz=p["coarse.f_max"],
            bc_amplitude_v=p["coarse.amplitude"],
            u_max_v=p["fine.voltage_limit"],
            rise_fraction=p["coarse.rise_fraction"],
            u0_v=p["coarse.u0"],
            alpha_m_per_v=p["coarse.alpha"],
        )

    def _apply_params(self) -> None:
        """Hand the parameter values to the loops (after every accepted write)."""
        self._fine.configure(self._fine_config())
        self._coarse_cfg = self._coarse_config()
        self._estimator.model = self._model()
        od = self._ontarget
        od.window_m = self._pv["ontarget.window"]
        od.settle_s = self._pv["ontarget.settle_time"]
        od.filter_s = self._pv["ontarget.filter_time"]
        self._cache_params()

    def _cache_params(self) -> None:
        """Copy the parameters the tick reads into attributes: a lookup by name costs more
        than the arithmetic it feeds. Called on construction and by :meth:`_apply_params`,
        so that every parameter write refreshes them (the store is written only through
        :meth:`set_param`)."""
        pv = self._pv
        self._stop_rate = pv["safety.stop_ramp_rate"]
        self._stop_drive = DriveStop(self._stop_rate)  # the present stop command
        # a DC level above this is ramped to 0 V before stepping starts (_coarse_tick)
        self._pre_ramp_v = _PRE_RAMP_TICKS * self.tick_s * self._stop_rate
        self._board_timeout = pv["watchdog.board_timeout"]
        self._lease_horizon_s = max(_LEASE_HORIZON_S, _LEASE_HORIZON_TICKS * self.tick_s)
        self._host_timeout = pv["watchdog.host_timeout"]
        self._fine_enter = pv["handover.fine_enter"]
        self._last_step_window = pv["coarse.last_step_window"]
        # within the model's longest step the last period is planned (tested inline per tick)
        self._one_step_m = full_step_m(self._coarse_cfg)
        self._budget.limit = int(pv["handover.max_per_move"])
        self._stall.max_periods = int(pv["coarse.stall_periods"])
        # a coarse episode with no period run for as long as that many take at f_min has stalled too
        self._stall.max_idle_s = pv["coarse.stall_periods"] / max(1.0, min(pv["coarse.f_min"], pv["coarse.f_max"]))
        self._soft_min = pv["limits.soft_min"]
        self._soft_max = pv["limits.soft_max"]
        self._coarse_law = law_function(self._coarse_cfg.law)  # coarse_command's choice, made once

    @property
    def phase(self) -> Phase:
        """What the supervisor is doing now (cheap: no snapshot is built)."""
        return self._phase

    @property
    def mode(self) -> Mode:
        """The present control mode."""
        return self._mode

    @property
    def output_at_rest(self) -> bool:
        """The newest board sample shows the output at 0 V (within 10 mV) with no sawtooth
        running or ramping: nothing left for a stop ramp to do."""
        return self._generator == GEN_IDLE and abs(self._board_v) <= 0.01

    @property
    def fine_reach_m(self) -> float:
        """How far from the rest position the fine loop can hold (m)."""
        p = self.params
        return min(p["fine.ff_voltage_limit"], p["fine.voltage_limit"]) * p["fine.model_gain"]

    # ================================================================ commands
    def _nack(self, code: ErrorCode) -> ErrorCode:
        if code != ErrorCode.OK:
            self._last_error = code
            self._c["nacks"] += 1
        return code

    def host_heartbeat(self) -> ErrorCode:
        """Any valid host frame: feeds the host watchdog (commands do this themselves)."""
        self._host_activity = True
        self._flags &= ~_Flag.HOST_WATCHDOG
        return ErrorCode.OK

    def _check_target(self, target_m: float) -> ErrorCode:
        if self._mode is _Mode.FAULT:
            return ErrorCode.FAULT_ACTIVE
        if not math.isfinite(target_m):
            return ErrorCode.OUT_OF_RANGE
        if self._mode not in (_Mode.FINE, _Mode.COARSE, _Mode.AUTO):
            return ErrorCode.BAD_MODE
        if self._phase is _Phase.REFERENCE:
            return ErrorCode.BUSY  # a search runs: STOP it first (its frame would change under the target)
        if not (self._pv["limits.soft_min"] <= target_m <= self._pv["limits.soft_max"]):
            return ErrorCode.SOFT_LIMIT
        if self._mode is _Mode.FINE:
            if self._position is None:
                return ErrorCode.NOT_CONNECTED
            rest = self._estimator.rest_position(self._position)
            if abs(target_m - rest) > self._pv["fine.voltage_limit"] * self._pv["fine.model_gain"]:
                return ErrorCode.OUT_OF_RANGE  # beyond the fine stroke around the present rest position
        return ErrorCode.OK

    def move_abs(self, target_m: float) -> ErrorCode:
        """Move to ``target_m`` (m, interferometer frame). FINE, COARSE or AUTO mode."""
        self.host_heartbeat()
        target_m = float(target_m)
        code = self._check_target(target_m)
        if code != ErrorCode.OK:
            return self._nack(code)
        self._start_move(target_m)
        return ErrorCode.OK

    def move_rel(self, distance_m: float) -> ErrorCode:
        """Move by ``distance_m`` (m) from the present target (or position if none)."""
        self.host_heartbeat()
        distance_m = float(distance_m)
        if self._mode is _Mode.FAULT:
            return self._nack(ErrorCode.FAULT_ACTIVE)
        if not math.isfinite(distance_m):
            return self._nack(ErrorCode.OUT_OF_RANGE)
        base = self._target if self._target is not None else self._position
        if base is None:
            return self._nack(ErrorCode.NOT_CONNECTED)
        target = base + distance_m
        code = self._check_target(target)
        if code != ErrorCode.OK:
            return self._nack(code)
        self._start_move(target)
        return ErrorCode.OK

    def _start_move(self, target_m: float) -> None:
        self._target = target_m
        self._resteps = 0
        self._budget.reset()
        self._move_pending = True
        self._flags = (self._flags | _Flag.MOVING) & ~(_Flag.ON_TARGET | _Flag.MOVE_FAILED | _MODE_FLAGS_CLEARED_ON_MOVE)
        self._ontarget.reset()

    def stop(self) -> ErrorCode:
        """Halt: a sawtooth ends its period at 0 V; the fine loop holds the present position;
        open-loop output ramps to 0 V. Always accepted."""
        self.host_heartbeat()
        self._halt()
        return ErrorCode.OK

    def _halt(self) -> None:
        self._move_pending = False
        self._flags &= ~_Flag.MOVING
        if self._phase is _Phase.FINE:
            if self._position is not None:
                self._target = self._position
                self._fine.set_target(self._position)
                self._ontarget.reset()
        elif self._phase in (_Phase.COARSE, _Phase.COARSE_STOPPING, _Phase.FINE_WAIT):
            self._target = None
            if self._phase is _Phase.COARSE:
                self._go(_Phase.COARSE_STOPPING, "halt")
        elif self._phase in (_Phase.OPEN_DC, _Phase.OPEN_SAWTOOTH):
            self._go(_Phase.OFF, "halt")
        elif self._phase is _Phase.REFERENCE and self._search is not None:
            self._search.abort()  # the period ends at 0 V, then the axis holds (_reference_tick)

    def estop(self) -> ErrorCode:
        """Emergency stop: FAULT + ESTOP, output to 0 V at safety.stop_ramp_rate (no slip),
        moves refused with FAULT_ACTIVE until :meth:`clear_fault`. Always accepted."""
        self.host_heartbeat()
        self._enter_fault("estop", _Flag.ESTOP)
        return ErrorCode.OK

    def clear_fault(self) -> ErrorCode:
        """Leave FAULT for IDLE (no-op if not faulted). NOT_CONNECTED while the board link
        is still down."""
        self.host_heartbeat()
        if self._mode is not _Mode.FAULT:
            return ErrorCode.OK
        if self._board_link_down(self._t):
            return self._nack(ErrorCode.NOT_CONNECTED)
        self._mode = _Mode.IDLE
        self._go(_Phase.OFF, "fault_cleared")
        self._fault_reason = ""
        self._flags &= ~(_Flag.FAULT | _Flag.ESTOP | _Flag.BOARD_WATCHDOG | _Flag.BOARD_FAULT)
        self.board.clear_faults()  # the board's latched bits go with the next exchange
        return ErrorCode.OK

    def set_mode(self, mode: Mode | int) -> ErrorCode:
        """Select IDLE, FINE, COARSE, AUTO or OPEN_LOOP (FAULT only via estop/faults).
        A move in progress is abandoned; FINE and AUTO hold the present position."""
        self.host_heartbeat()
        try:
            m = Mode(int(mode))
        except (ValueError, TypeError):
            return self._nack(ErrorCode.OUT_OF_RANGE)
        if self._mode is _Mode.FAULT:
            return self._nack(ErrorCode.FAULT_ACTIVE)
        if m is _Mode.FAULT:
            return self._nack(ErrorCode.BAD_MODE)
        if m == self._mode:
            return ErrorCode.OK
        self._move_pending = False
        self._flags &= ~(_Flag.MOVING | _Flag.ON_TARGET)
        self._mode = m
        if m in (_Mode.FINE, _Mode.AUTO):
            if self._phase is not _Phase.FINE:
                self._target = None
                self._go(_Phase.FINE_WAIT, "set_mode")
        else:
            self._target = None
            if self._phase in (_Phase.COARSE, _Phase.COARSE_STOPPING):
                self._go(_Phase.COARSE_STOPPING, "set_mode")
            else:
                self._go(_Phase.OFF, "set_mode")
        return ErrorCode.OK

    def open_loop_dc(self, volts: float, ramp_s: float = 0.0) -> ErrorCode:
        """OPEN_LOOP: DC output ``volts`` (|V| <= fine.voltage_limit) reached over ``ramp_s``
        (0 = amplifier slew: jumps beyond ~35 V slip). BUSY while a sawtooth runs."""
        self.host_heartbeat()
        volts, ramp_s = float(volts), float(ramp_s)
        if self._mode is _Mode.FAULT:
            return self._nack(ErrorCode.FAULT_ACTIVE)
        if self._mode is not _Mode.OPEN_LOOP:
            return self._nack(ErrorCode.BAD_MODE)
        if not (math.isfinite(volts) and abs(volts) <= self._pv["fine.voltage_limit"]):
            return self._nack(ErrorCode.OUT_OF_RANGE)
        if not (math.isfinite(ramp_s) and 0.0 <= ramp_s <= MAX_RAMP_S):
            return self._nack(ErrorCode.OUT_OF_RANGE)
        if self._generator != GEN_IDLE or self._phase is _Phase.OPEN_SAWTOOTH:
            return self._nack(ErrorCode.BUSY)
        self._open_dc = (volts, ramp_s)
        self._open_dc_t0 = None
        self._go(_Phase.OPEN_DC, "open_loop")
        return ErrorCode.OK

    def open_loop_sawtooth(self, amplitude_v: float, frequency_hz: float, rise_fraction: float = 1.0) -> ErrorCode:
        """OPEN_LOOP: board sawtooth (signed amplitude V, frequency Hz in [0, 20 kHz], rise
        fraction in the coarse.rise_fraction range). Refused (SOFT_LIMIT) outward of a limit."""
        self.host_heartbeat()
        amplitude_v, frequency_hz, rise_fraction = float(amplitude_v), float(frequency_hz), float(rise_fraction)
        if self._mode is _Mode.FAULT:
            return self._nack(ErrorCode.FAULT_ACTIVE)
        if self._mode is not _Mode.OPEN_LOOP:
            return self._nack(ErrorCode.BAD_MODE)
        rp = PARAMS[param("coarse.rise_fraction").id]
        if not (math.isfinite(amplitude_v) and abs(amplitude_v) <= self._pv["fine.voltage_limit"]):
            return self._nack(ErrorCode.OUT_OF_RANGE)
        if not (math.isfinite(frequency_hz) and (frequency_hz == 0.0 or MIN_SAWTOOTH_HZ <= frequency_hz
                                                   <= MAX_SAWTOOTH_HZ)):
            return self._nack(ErrorCode.OUT_OF_RANGE)
        if not (math.isfinite(rise_fraction) and rp.minimum <= rise_fraction <= rp.maximum):
            return self._nack(ErrorCode.OUT_OF_RANGE)
        if self._position is not None and self._outward_of_limit(self._position, amplitude_v):
            return self._nack(ErrorCode.SOFT_LIMIT)
        self._open_saw = DriveSawtooth(amplitude_v, frequency_hz, rise_fraction)
        self._steps_left = None  # runs until told otherwise (open_loop_steps sets a count)
        self._go(_Phase.OPEN_SAWTOOTH, "open_loop")
        self._flags &= ~_MODE_FLAGS_CLEARED_ON_MOVE
        return ErrorCode.OK

    def open_loop_steps(self, amplitude_v: float, frequency_hz: float, count: int,
                        rise_fraction: float = 1.0) -> ErrorCode:
        """OPEN_LOOP: exactly ``count`` (1..65535) sawtooth periods, then stop at 0 V
        (attocube's stepu/stepd). The last period is ended with a stop sent while it runs,
        so the count is exact while ``frequency_hz`` is at most half the tick rate."""
        count = int(count)
        if not 1 <= count <= 65_535:
            return self._nack(ErrorCode.OUT_OF_RANGE)
        if float(frequency_hz) <= 0.0:
            return self._nack(ErrorCode.OUT_OF_RANGE)
        code = self.open_loop_sawtooth(amplitude_v, frequency_hz, rise_fraction)
        if code is ErrorCode.OK:
            self._steps_left = count
            self._steps_started = False
        return code

    # ================================================================ referencing
    def reference(self, direction: int, range_m: float = 0.0) -> ErrorCode:
        """Find the reference mark and zero the position on it (firmware_py/referencing.py;
        PI's FRF). ``direction``: +1 forward, -1 backward, 0 both ways (forward first);
        ``range_m``: search distance per direction (m, (0, 0.2]; 0 = ``reference.range``).
        Modes COARSE and AUTO. Refused: FAULT_ACTIVE, BAD_MODE, OUT_OF_RANGE, NOT_CONNECTED
        (no sample yet, or a board without an index channel). While it runs MOVING is set
        and moves are refused BUSY; STOP ends it (the zero stays as it was)."""
        self.host_heartbeat()
        if self._mode is _Mode.FAULT:
            return self._nack(ErrorCode.FAULT_ACTIVE)
        if isinstance(direction, bool) or direction not in (-1, 0, 1):
            return self._nack(ErrorCode.OUT_OF_RANGE)
        range_m = float(range_m)
        if not (math.isfinite(range_m) and 0.0 <= range_m <= 0.2):
            return self._nack(ErrorCode.OUT_OF_RANGE)
        if self._mode is not _Mode.COARSE and self._mode is not _Mode.AUTO:
            return self._nack(ErrorCode.BAD_MODE)
        if self._position is None or self.board.index_state() is None:
            return self._nack(ErrorCode.NOT_CONNECTED)
        pv = self._pv
        cfg = self._coarse_cfg
        amplitude = cfg.u_max_v  # full steps (fine.voltage_limit, 150 V): the speed follows the frequency
        step = cfg.alpha_m_per_v * max(0.0, amplitude - cfg.u0_v)
        if step <= 0.0:
            return self._nack(ErrorCode.OUT_OF_RANGE)  # no amplitude above the dead zone: it could not step
        f_max = cfg.f_max_hz
        frequency = search_frequency(pv["reference.speed"], step, min(1.0, f_max), f_max)
        self._search = ReferenceSearch(
            plan_legs(int(direction), range_m or pv["reference.range"]), amplitude_v=amplitude,
            frequency_hz=frequency, rise_fraction=cfg.rise_fraction, step_m=step,
            stall_periods=int(pv["coarse.stall_periods"]), max_idle_s=self._stall.max_idle_s,
            port=self.board, stop=self._stop_drive, lease_horizon_s=self._lease_horizon_s)
        self._target = None
        self._move_pending = False
        self._flags = (self._flags | _Flag.MOVING) & ~(_Flag.ON_TARGET | _Flag.MOVE_FAILED | _Flag.SATURATED
                                                        | _MODE_FLAGS_CLEARED_ON_MOVE)
        self._ontarget.reset()
        self.board.resync()  # slips and the index from here on are the search's
        self._go(_Phase.REFERENCE, "reference")
        return ErrorCode.OK

    @property
    def referenced(self) -> bool:
        """The position is relative to the reference mark (REFERENCE found it)."""
        return bool(self._flags & _Flag.REFERENCED)

    @property
    def reference_offset_m(self) -> float:
        """The mark's position in the power-up frame (m; 0 before referencing): position =
        counts x 1.24 nm - this."""
        return self._ref_offset

    def _reference_tick(self, t_s: float, x: float, rest: float) -> Drive:
        search = self._search
        if search is None:  # (cannot happen: REFERENCE is entered with a search)
            self._go(_Phase.OFF, "hold")
            return self._stop_drive
        drive = search.tick(t_s, x, rest, self._index_bit, self._generator, self._board_v, self._periods or 0)
        if drive is not None:
            return drive
        kind, value = search.outcome or ("stopped", None)
        self._search = None
        reason = "hold"
        if kind == "found":
            assert isinstance(value, int)
            offset = value * COUNT_M
            x += self._ref_offset - offset  # the same sample in the new frame
            self._position = x
            self._ref_offset = offset
            self._flags |= _Flag.REFERENCED
            self._complete_move()
            reason = "referenced"
        elif kind == "failed":
            assert isinstance(value, ErrorCode)
            self._last_error = value
            self._c["moves_failed"] += 1
            self._flags |= _Flag.MOVE_FAILED
        self._flags &= ~_Flag.MOVING
        self._target = None
        if self._mode is _Mode.AUTO:
            self._start_fine(t_s, x, reason)  # holds where the search stopped
            return self._fine_tick(t_s, x)
        self._go(_Phase.OFF, reason)
        return self._stop_drive

    def get_param(self, pid: int) -> tuple[ErrorCode, float]:
        """(OK, value) or (UNKNOWN_PARAM, nan)."""
        self.host_heartbeat()
        code, value = self.params.get(int(pid))
        self._nack(code)
        return code, value

    def set_param(self, pid: int, value: float) -> ErrorCode:
        """Write a parameter: UNKNOWN_PARAM, READ_ONLY, OUT_OF_RANGE (range or a
        cross-parameter rule), BUSY (fine.controller during a move), else OK."""
        self.host_heartbeat()
        pid = int(pid)
        code = self.params.check(pid, value)
        if code == ErrorCode.OK and pid in _STRUCTURAL and self._flags & _Flag.MOVING:
            code = ErrorCode.BUSY
        if code != ErrorCode.OK:
            return self._nack(code)
        self.params.set(pid, value)
        self._apply_params()
        return ErrorCode.OK

    # ================================================================ snapshots
    def status(self) -> FirmwareStatus:
        """The status word and counters (no side effects)."""
        c = dict(self._c)
        if self._executive is not None:
            c["overruns"] = self._executive.overruns
            c["missed_ticks"] = self._executive.missed_ticks
        return FirmwareStatus(
            t_s=math.nan if self._t is None else self._t,
            position_m=math.nan if self._position is None else self._position,
            target_m=math.nan if self._target is None else self._target,
            mode=self._mode,
            flags=StatusFlag(self._flags),
            last_error=self._last_error,
            phase=self._phase.value,
            fault_reason=self._fault_reason,
            counters=Counters(**c),
        )

    @property
    def move_failure(self) -> ErrorCode | None:
        """Why the last move failed (MOVE_HUNTING, MOVE_NO_STEPS), None if it did not
        (cheap: for runners that check every millisecond; :meth:`status` builds a snapshot)."""
        return self._last_error if self._flags & _Flag.MOVE_FAILED else None

    def transitions(self) -> dict[str, int]:
        """Every phase change so far, counted as ``"from->to:reason": n``."""
        return self._sup.transitions()

    @property
    def unexpected_transitions(self) -> int:
        """Phase changes outside :data:`~firmware_py.supervisor.TRANSITIONS` (a bug if not 0)."""
        return self._sup.unexpected

    def telemetry(self) -> Telemetry:
        """This tick's signals (no side effects)."""
        nan = math.nan
        fo = self._fine.last_output() if self._phase is _Phase.FINE else None
        saw = self._last_saw if self._phase is _Phase.COARSE else None
        pos = nan if self._position is None else self._position
        if fo is not None:
            volts = fo.volts
        elif saw is not None:
            volts = saw.amplitude_v
        elif isinstance(self._drive, DriveDC):
            volts = self._drive.volts
        elif isinstance(self._drive, DriveSawtooth):
            volts = self._drive.amplitude_v
        else:
            volts = 0.0
        freq = saw.frequency_hz if saw is not None else (
            self._drive.frequency_hz if isinstance(self._drive, DriveSawtooth) else 0.0)
        return Telemetry(
            t_s=nan if self._t is None else self._t,
            position_m=pos,
            target_m=nan if self._target is None else self._target,
            reference_m=fo.reference_m if fo is not None else nan,
            rest_position_m=self._estimator.rest_position(pos),
            voltage_v=volts,
            board_voltage_v=self._board_v,
            frequency_hz=freq,
            p_v=fo.p_v if fo is not None else 0.0,
            i_v=fo.i_v if fo is not None else 0.0,
            ff_v=fo.ff_v if fo is not None else 0.0,
            mode=self._mode,
            phase=self._phase.value,
            flags=StatusFlag(self._flags),
        )

    # ================================================================ running
    def run_for(self, clock: TickSource, n_ticks: int) -> ExecutiveStats:
        """Run ``n_ticks`` executive slots on ``clock`` (its rate must equal ``tick_hz``);
        the control tick is the executive's only task (period 1, priority 0)."""
        if self._executive is None or self._executive.clock is not clock:
            if abs(clock.period_ns - round(1e9 / self.tick_hz)) > 0:
                raise ValueError(f"clock at {clock.tick_hz:g} Hz, firmware at {self.tick_hz:g} Hz")
            self._executive = Executive(clock, on_overrun=self._on_overrun)
            self._executive.add_task("control", self.tick, period_ticks=1, priority=0)
        return self._executive.run(n_ticks)

    def use_executive(self, executive: Executive) -> None:
        """Report ``executive``'s overrun and missed-tick counts in :meth:`status` (for
        runners that build their own executive with more tasks than the control tick)."""
        self._executive = executive

    @property
    def drive(self) -> Drive | None:
        """The drive the last tick computed: sent with the next exchange, or at once by a
        streaming board port's ``post`` (firmware_py.board_link.StreamBoardPort)."""
        return self._drive

    @property
    def executive(self) -> Executive | None:
        """The executive :meth:`run_for` created (None before)."""
        return self._executive

    def _on_overrun(self, event: OverrunEvent) -> None:
        # counted by the executive; a late tick costs time, not position (the fine limiter
        # grants the real interval, at most two ticks, ramped at <= R; a coarse drive's
        # lease ends where the plan did), so the firmware keeps running -- the counters
        # make every miss visible
        del event

    def tick(self, t_s: float) -> None:
        """One control tick at ``t_s`` (s, non-decreasing)."""
        # The steps are written out here rather than in small helpers: this runs at 20 kHz
        # in lock-step, where each Python call costs 0.05-0.1 us.
        if self._t_first is None:
            self._t_first = t_s
            self._last_valid_t = t_s
            self._last_host_t = t_s
        elif (prev := self._t) is not None and t_s - prev > self._own_stall_s:
            # The firmware itself did not run (a stopped or starved process): time it was
            # away is not the board's or the host's silence. Their watchdogs count running
            # time, so after a stall the board gets a whole board_timeout to be heard (and
            # says why it stopped: its own watchdog, BOARD_FAULT) before it is called lost.
            away = t_s - prev - self.tick_s
            self._last_valid_t += away
            self._last_host_t += away
        self._t = t_s
        c = self._c
        c["ticks"] += 1
        sample: BoardSample | None
        try:
            sample = self.board.exchange(t_s, self._drive)
        except TimeoutError:
            sample = None
            c["board_timeouts"] += 1
        # a streaming port with nothing new returns the sample it gave last time: none of it
        # is taken in twice, and the output holds (the fine loop with its delay compensation
        # excepted: below); the board watchdog still counts the time without a fresh sample
        stale = sample is not None and sample is self._held
        if stale:
            sample = None
        else:
            self._held = sample
        if sample is None:
            valid = False
        else:
            volts = sample.voltage_v
            gen = sample.generator
            active = gen != GEN_IDLE
            gen_prev, periods_prev = self._generator, self._periods
            completed = self._saw_running  # what the periods that completed now were running
            self._generator = gen
            self._periods = periods = sample.periods
            self._board_v = volts
            self._board_t = sample.t_s
            # Which sawtooth period is the board running? Only RUNNING and FINISHING have a
            # period in progress (PRE_RAMP is the board's DC ramp to 0 V: nothing has run).
            # A new one began if the generator has just started or a period completed since
            # the last sample; it runs the parameters sent on the tick before (the board
            # latches them at the boundary). A stop sent then lets no new period begin.
            if gen != GEN_RUNNING and gen != GEN_FINISHING:
                self._saw_running = None
            elif gen_prev != GEN_RUNNING and gen_prev != GEN_FINISHING:
                self._saw_running = self._saw_sent  # the first period
            elif periods != periods_prev and self._saw_sent is not None:
                self._saw_running = self._saw_sent  # the next one, with what was sent last
            if periods_prev is not None and periods != periods_prev:
                # periods that completed although the last sample showed none in progress began
                # after it, with the parameters latched at their start: those sent last. A
                # firmware that ticks less often than a lease lasts (a starved one) sees the
                # board parked at every sample while the leased periods step the stage between
                # them; before, none of them counted and the stall guard failed the moving
                # stage with MOVE_NO_STEPS after coarse.stall_periods / f_min (0.2 s)
                self._on_periods(periods - periods_prev, completed if completed is not None else self._saw_sent)
            self._estimator.update(t_s, volts)
            if active:
                saw = self._saw_sent
                # f * tick > 0.5 is _periodic_x_sub's own guard, tested here so that ticks
                # fast enough to follow the waveform (all of lock-step) skip the call
                if saw is not None and saw.frequency_hz * self.tick_s > 0.5:
                    periodic = self._periodic_x_sub(saw, volts)
                    if periodic is not None:
                        self._estimator.x_sub_m = periodic
                self._flags |= _Flag.COARSE_ACTIVE
            else:
                self._flags &= ~_Flag.COARSE_ACTIVE
            valid = sample.valid
            self._index_bit = sample.index
            if valid:
                self._last_valid_t = t_s
                self._position = sample.counts * COUNT_M - self._ref_offset  # 0 until referenced
                self._flags &= ~_Flag.SENSOR_INVALID
                # slips: the board's running count; those while the fine loop drives
                # the output are the fine loop's (the rate limiter should prevent them)
                slips = sample.slip_events
                slips_prev = self._slips_prev
                if slips_prev is not None and slips > slips_prev and self._phase is _Phase.FINE:
                    c["fine_slip_events"] += slips - slips_prev
                self._slips_prev = slips
                c["slip_events"] = slips
            else:
                c["invalid_samples"] += 1
        if not valid and not stale:
            self._flags |= _Flag.SENSOR_INVALID
        # host watchdog: any command since the last tick restarts it; silence for longer
        # than watchdog.host_timeout (0 = off) stops and holds (once, until a command)
        if self._host_activity:
            self._host_activity = False
            self._last_host_t = t_s
        elif (self._host_timeout > 0.0 and not self._flags & _Flag.HOST_WATCHDOG
              and t_s - self._last_host_t > self._host_timeout):
            self._host_link_lost()
        # board watchdog: no valid sample for watchdog.board_timeout (_board_link_down)
        if self._mode is not _Mode.FAULT and t_s - self._last_valid_t > self._board_timeout:
            self._enter_fault("board_watchdog", _Flag.BOARD_WATCHDOG, ErrorCode.BOARD_LOST)
        # the board stopped driving on its own. Its watchdog (no traffic for 0.3 s: the
        # firmware was gone) latches FAULT, never resumed silently (clear_fault clears the
        # board's bits too). A lease alone (the firmware late by > 100 periods, < 0.3 s) only
        # ended a sawtooth safely at 0 V: counted (lease_trips), the bit cleared, and stepping
        # goes on from where the stage is
        if sample is not None:
            faults = sample.faults  # (a BoardFault: test it as an int, IntFlag & costs ~1 us)
            bits = int(faults) & _BOARD_LATCHED if faults else 0
            if bits and self._mode is not _Mode.FAULT:
                if bits & _BOARD_WATCHDOG:
                    self._enter_fault("board_fault", _Flag.BOARD_FAULT, ErrorCode.BOARD_FAULT)
                elif not self._lease_tripped:
                    self._lease_tripped = True
                    c["lease_trips"] += 1
                    self.board.clear_faults()
            elif not bits and self._lease_tripped:
                self._lease_tripped = False
        if self._mode is _Mode.FAULT:
            self._drive = self._safe_ramp_drive()
            return
        position = self._position
        held = self._held
        if stale and self._phase is _Phase.FINE and position is not None and held is not None and held.valid \
                and self._fine.config.delay_comp and not self._move_pending:  # (a new target: a fresh sample)
            # a fine tick without a fresh sample runs its loop on the held one: the delay
            # compensation predicts what that sample cannot show yet (the commands since its
            # voltage), so the loop keeps its designed rate. Holding instead made the stack's
            # loop skip ticks at random (a sample 0-1 period old, the pty's latency): with the
            # undetuned gains 79 of 250 steps overshot > 20 nm, 2 of 250 with this
            # (BENCHMARKS.md "The setpoint in its tick"). Without the compensation the
            # held sample would read as a longer delay: it holds, as every other phase does
            self._drive = self._supervise(t_s, position)
            self._update_on_target(t_s)
            return
        if not valid or position is None:
            self._flags &= ~_Flag.SATURATED
            if self._drive is None:
                self._drive = self._stop_drive
            return  # hold the last output
        if self._phase is _Phase.COARSE and not self._move_pending:
            # the usual coarse tick: _supervise's COARSE branch, taken from here (a call fewer)
            self._drive = self._coarse_tick(t_s, position, position - self._estimator.x_sub_m, self._stop_drive)
        else:
            self._drive = self._supervise(t_s, position)
        if self._phase is _Phase.COARSE:
            self._saw_sent = self._last_saw
            if self._ontarget.is_reset:  # what _update_on_target does in COARSE then, without the call
                self._flags &= ~_Flag.ON_TARGET
                return
        else:
            self._saw_sent = None
        self._update_on_target(t_s)

    # ================================================================ internals
    def _periodic_x_sub(self, cmd: SawtoothCommand, volts: float) -> float | None:
        """x_sub of the sub-step model in periodic steady state under the running sawtooth,
        at the phase the sampled voltage gives (rising edge: phase = v / U), when the tick
        is too slow to follow the waveform (fewer than two samples per period).

        Sampling a 1-10 kHz sawtooth once per 2 kHz tick aliases: integrating the model
        from the samples (the estimator's normal path) can be off by the whole x_sub swing,
        which flipped the sign of the U/f command near arrival on the wall clock. For the
        first-order model (gain G, pole a) under u = U t / T, the periodic solution is
        x(tau) = G U (tau/T - 1/(a T) + e^{-a tau} / (1 - e^{-a T})). Lock-step ticks
        (20 kHz, f <= 10 kHz) never take this path."""
        u, f = cmd.amplitude_v, cmd.frequency_hz
        if f <= 0.0 or abs(u) < 1.0 or f * self.tick_s <= 0.5:
            return None
        model = self._estimator.model
        a, g = model.pole_rad_s, model.gain_m_per_v
        period = 1.0 / f
        tau = min(1.0, max(0.0, volts / u)) * period
        return g * u * (tau / period - 1.0 / (a * period) + math.exp(-a * tau) / (1.0 - math.exp(-a * period)))

    def _board_link_down(self, t_s: float | None) -> bool:
        """No valid sample for longer than ``watchdog.board_timeout`` (False before the first
        tick). The tick tests the same inline."""
        if t_s is None:
            return False
        return t_s - self._last_valid_t > self._board_timeout

    def _host_link_lost(self) -> None:
        """The host watchdog expired (tested in :meth:`tick`): hold position."""
        self._flags |= _Flag.HOST_WATCHDOG
        if self._flags & _Flag.MOVING or self._phase in (_Phase.COARSE, _Phase.OPEN_SAWTOOTH):
            self._halt()

    def _enter_fault(self, reason: str, flag: int, code: ErrorCode | None = None) -> None:
        """Latch FAULT for ``reason`` (also in status: fault_reason, the flag, and ``code`` in
        last_error when given, so that a host sees the name)."""
        if code is not None:
            self._last_error = code
        self._mode = _Mode.FAULT
        self._go(_Phase.OFF, "fault")
        self._target = None
        self._move_pending = False
        self._fault_reason = reason
        self._flags = (self._flags | _Flag.FAULT | flag) & ~(
            _Flag.MOVING | _Flag.ON_TARGET | _Flag.SATURATED)
        self._c["faults"] += 1
        if self._t is not None:  # act at once: the next exchange carries the ramp
            self._drive = self._safe_ramp_drive()

    def _safe_ramp_drive(self) -> Drive:
        # a DC ramp from the present output to 0 V at stop_ramp_rate: also abandons a
        # running sawtooth without its final fast (slipping) edge
        return DriveDC(0.0, abs(self._board_v) / self._stop_rate)

    def _outward_of_limit(self, position_m: float, direction: float) -> bool:
        return (direction > 0.0 and position_m >= self._soft_max) or (
            direction < 0.0 and position_m <= self._soft_min)

    def _limit_stop(self, position_m: float, direction: float) -> bool:
        """Stop outward motion at a soft limit; returns True if it did."""
        if not self._outward_of_limit(position_m, direction):
            return False
        self._stop_at_limit(direction)
        return True

    def _stop_at_limit(self, direction: float) -> None:
        self._flags |= _Flag.LIMIT_MAX if direction > 0.0 else _Flag.LIMIT_MIN
        self._halt()

    def _supervise(self, t_s: float, x: float) -> Drive:
        stop = self._stop_drive
        rest = x - self._estimator.x_sub_m  # the estimator's rest_position(x)
        if self._move_pending:
            self._move_pending = False
            self._route_move(rest)
        ph = self._phase
        if ph is _Phase.FINE_WAIT:
            if self._generator != GEN_IDLE:
                return stop
            self._start_fine(t_s, x, "generator_idle")
            ph = self._phase
        if ph is _Phase.COARSE:
            return self._coarse_tick(t_s, x, rest, stop)
        if ph is _Phase.COARSE_STOPPING:
            if self._generator != GEN_IDLE:
                return stop
            return self._after_coarse(t_s, x, stop)
        if ph is _Phase.FINE:
            return self._fine_tick(t_s, x)
        if ph is _Phase.OPEN_DC:
            volts, ramp = self._open_dc
            if self._open_dc_t0 is None:
                self._open_dc_t0 = t_s
            return DriveDC(volts, max(0.0, self._open_dc_t0 + ramp - t_s))
        if ph is _Phase.REFERENCE:
            return self._reference_tick(t_s, x, rest)
        if ph is _Phase.OPEN_SAWTOOTH:
            if self._limit_stop(x, self._open_saw.amplitude_v):
                return stop
            left = self._steps_left
            if left is not None:
                if left <= 0:
                    return stop
                if self._generator != GEN_IDLE:
                    self._steps_started = True
                if left == 1 and self._steps_started and self._generator == GEN_RUNNING:
                    self._steps_left = 0  # the last period runs: the stop lets it finish, then 0 V
                    return stop
            return self._open_saw
        return stop

    def _route_move(self, rest: float) -> None:
        """Decide how a newly accepted target is reached (:func:`~firmware_py.supervisor.route_move`)."""
        assert self._target is not None
        if self._mode is _Mode.FINE:
            if self._phase is _Phase.FINE:
                self._fine.set_target(self._target)
            return  # FINE_WAIT: the target is planned when fine starts
        action, reason = route_move(self._mode is _Mode.AUTO, self._phase, self._target - rest, self.fine_reach_m,
                                    self._fine_enter)
        if action == "retarget":
            self._fine.set_target(self._target)
        elif action == "fine_wait":
            self._go(_Phase.FINE_WAIT, reason)
        elif action == "complete":
            self._complete_move()
        elif action == "coarse":
            self._enter_coarse(rest, reason)

    def _go(self, dst: Phase, reason: str) -> None:
        """Every phase change: checked, counted (:class:`~firmware_py.supervisor.Supervisor`)."""
        self._phase = self._sup.go(dst, reason)

    def _enter_coarse(self, rest: float, reason: str) -> None:
        """Phase COARSE: a stepping episode starts (the stall guard counts from here)."""
        self._go(_Phase.COARSE, reason)
        self._stall.start(self._t if self._t is not None else 0.0, rest)
        self.board.resync()  # slips from here on are the coarse loop's

    def _start_fine(self, t_s: float, x: float, reason: str) -> None:
        self.board.resync()  # slips from here on are the fine loop's
        self._fine.configure(self._fine_config())
        self._fine.start(t_s, x, x, self._board_v)
        self._sat_since = None
        self._go(_Phase.FINE, reason)
        if self._target is None:
            self._target = x  # hold where we are
        else:
            self._fine.set_target(self._target)

    def _fine_tick(self, t_s: float, x: float) -> Drive:
        fine = self._fine
        volts = fine.step(t_s, x, self._board_v, self._board_t)  # telemetry builds the FineOutput if asked
        if fine.saturated:
            self._flags |= _Flag.SATURATED
            # the saturation clock runs only while the clamped stage has stopped closing in:
            # on a stage weaker or slower than the model the clamp is often transient, and
            # the target still comes (a hand-back then would be a needless round trip)
            target = self._target
            e = abs(target - x) if target is not None else 0.0
            if self._sat_since is None or e < self._sat_best - _SAT_PROGRESS_M:
                self._sat_since, self._sat_best = t_s, e
        else:
            self._flags &= ~_Flag.SATURATED
            self._sat_since = None
        if self._mode is _Mode.AUTO and self._target is not None and should_hand_back(
            None if self._sat_since is None else t_s - self._sat_since, self._pv["handover.saturation_time"],
            self._target - self._estimator.rest_position(x), self._pv["handover.coarse_enter"], self._fine_enter,
        ):
            self._flags &= ~_Flag.SATURATED
            self._sat_since = None
            if not self._handover("handovers_to_coarse"):
                return DriveDC(volts, fine.ramp_s)  # the move failed: fine holds where it is
            rest = self._estimator.rest_position(x)
            self._enter_coarse(rest, "saturated")
            return self._coarse_tick(t_s, x, rest, self._stop_drive)
        return DriveDC(volts, fine.ramp_s)

    def _coarse_tick(self, t_s: float, x: float, rest: float, stop: Drive) -> Drive:
        target = self._target
        if target is None:
            self._go(_Phase.COARSE_STOPPING, "no_target")
            return stop
        if self._generator == GEN_IDLE and abs(self._board_v) > self._pre_ramp_v:
            # A DC level that takes more than a quarter tick to ramp down (fine saturated at
            # a fast tick): ramp it to 0 V below the stick limit first. Given a sawtooth now,
            # the board would do that ramp itself while reporting the generator active, and
            # the supervisor would book a step for a period that had not run, declare
            # arrival and stop; fine and coarse then handed the axis to each other until the
            # move timed out. From 0 V the first period starts at once.
            self._last_saw = None
            return stop
        cfg = self._coarse_cfg
        alpha, u0 = cfg.alpha_m_per_v, cfg.u0_v
        # the steps by (1.18): coarse.step_prediction, written out (twice per tick)
        committed = 0.0
        running = self._saw_running
        if running is not None:
            amp_running = running.amplitude_v
            over = abs(amp_running) - u0  # max(over, 0.0), written out (as uf_law: no builtin call)
            committed = math.copysign(alpha * (0.0 if over < 0.0 else over), amp_running)
        e_pred = target - rest - committed
        abs_e = abs(e_pred)
        stall = self._stall
        # stall.check(t_s, rest): its guard tested here, so most coarse ticks make no call
        if (stall.due or t_s - stall.t_s > stall.max_idle_s) and stall.check(t_s, rest):
            # what the guard saw, for whoever reads the firmware's log: a real stage that
            # cannot step, or bookkeeping that missed the periods that ran
            log.warning("MOVE_NO_STEPS at %.1f um (target %.1f um): %d periods counted since %.3f s ago "
                        "(%.0f nm of steps expected), the stage moved %.0f nm since; board generator %d",
                        rest * 1e6, target * 1e6, stall.periods, t_s - stall.t_s, stall.expected_m * 1e9,
                        (rest - stall.rest_m) * 1e9, self._generator)
            self._fail_move(ErrorCode.MOVE_NO_STEPS)
            return stop
        cmd = self._coarse_law(e_pred, cfg)
        if self._last_step_window < abs_e <= self._one_step_m:
            cmd = planned_last_step(e_pred, cmd, cfg)
        amp = cmd.amplitude_v
        # outward of a soft limit? (_limit_stop; the test written out)
        if (amp > 0.0 and x >= self._soft_max) or (amp < 0.0 and x <= self._soft_min):
            self._stop_at_limit(amp)
            return stop
        over = abs(amp) - u0
        nxt = math.copysign(alpha * (0.0 if over < 0.0 else over), amp)
        if nxt != 0.0 and cmd.frequency_hz > 0.0:
            # The board runs f / f_tick periods before the next tick can change anything:
            # at a slow tick (wall clock, 1-2 kHz) a 10 kHz sawtooth would run 5-10 steps
            # blind. Cap f so one tick travels at most a quarter of the predicted error.
            f_cap = _TICK_TRAVEL_FRACTION * abs_e / (abs(nxt) * self.tick_s)
            if cmd.frequency_hz > f_cap:
                cmd = SawtoothCommand(amp, f_cap)
        # arrived: inside the last-step window, or a further step would not reduce |e|
        arrived = abs_e <= self._last_step_window or abs(e_pred - nxt) >= abs_e
        if arrived:
            self._go(_Phase.COARSE_STOPPING, "arrived")
            self._last_saw = None
            return stop
        self._last_saw = cmd
        freq, rise = cmd.frequency_hz, cfg.rise_fraction
        # The drive's lease: as many periods as run until the next update with slack, and
        # never more than the predicted error needs, counted from the sample this plan is
        # made from (an absolute period count: the periods that run while the drive travels
        # to the board count against it). A late or stalled tick then pauses the board at
        # 0 V short of the target instead of stepping past it blind (module docstring,
        # "Lease"). nxt != 0 here (else "arrived" above).
        return leased_sawtooth(self._drive, amp, freq, rise, abs_e / abs(nxt), self._lease_horizon_s,
                               self._periods or 0, self._generator)

    def _on_periods(self, n: int, completed: SawtoothCommand | None) -> None:
        """The board completed ``n`` sawtooth periods since the last sample, running
        ``completed`` (None: not commanded by the coarse loop). Feeds the stall guard."""
        ph = self._phase
        if ph is _Phase.OPEN_SAWTOOTH and self._steps_left is not None and self._steps_left > 0:
            self._steps_left = max(0, self._steps_left - n)
            return
        if ph is _Phase.REFERENCE and self._search is not None:
            self._search.on_periods(n)
            return
        if ph is not _Phase.COARSE and ph is not _Phase.COARSE_STOPPING:
            return
        self._c["coarse_periods"] += n
        if completed is not None:
            cfg = self._coarse_cfg
            over = abs(completed.amplitude_v) - cfg.u0_v
            self._stall.ran(n, cfg.alpha_m_per_v * (0.0 if over < 0.0 else over))

    def _handover(self, counter: str) -> bool:
        """Count a coarse <-> fine hand-over; past ``handover.max_per_move`` in one move,
        the move fails (MOVE_HUNTING). True if it may proceed."""
        self._c[counter] += 1
        if not self._budget.spend() and self._flags & _Flag.MOVING:
            self._fail_move(ErrorCode.MOVE_HUNTING)
            return False
        return True

    def _fail_move(self, code: ErrorCode) -> None:
        """End the move without its target, with a named reason (``code``, in last_error
        and the MOVE_FAILED flag): stepping stops at the end of its period and fine holds
        where the stage is. Never a silent loop or a timeout."""
        self._last_error = code
        self._c["moves_failed"] += 1
        self._halt()
        self._flags |= _Flag.MOVE_FAILED

    def _after_coarse(self, t_s: float, x: float, stop: Drive) -> Drive:
        """The sawtooth has ended at 0 V (:func:`~firmware_py.supervisor.after_coarse`)."""
        rest = self._estimator.rest_position(x)
        target = self._target
        nxt, reason = after_coarse(self._mode is _Mode.AUTO, self._mode is _Mode.FINE, target is not None,
                                   0.0 if target is None else target - rest, self.fine_reach_m, self._resteps)
        if nxt is _Phase.COARSE:
            self._resteps += 1
            self._c["arrival_resteps"] += 1
            self._enter_coarse(rest, reason)
            return self._coarse_tick(t_s, x, rest, stop)
        if nxt is _Phase.FINE:
            self._start_fine(t_s, x, reason)
            if reason == "handover":
                self._handover("handovers_to_fine")  # past the bound: fails, fine holds here
            return self._fine_tick(t_s, x)
        self._go(_Phase.OFF, reason)
        if self._mode is _Mode.COARSE and target is not None:
            self._complete_move()
        return stop

    def _complete_move(self) -> None:
        if self._flags & _Flag.MOVING:
            self._flags &= ~_Flag.MOVING
            self._c["moves_completed"] += 1

    def _update_on_target(self, t_s: float) -> None:
        target = self._target
        if target is None or self._position is None:
            self._flags &= ~_Flag.ON_TARGET
            return
        ph = self._phase
        if ph is _Phase.COARSE or ph is _Phase.COARSE_STOPPING or ph is _Phase.FINE_WAIT:
            od = self._ontarget
            if not od.is_reset:  # (every coarse tick: skip the call when already reset)
                od.reset()
            self._flags &= ~_Flag.ON_TARGET
            return
        if self._ontarget.update(t_s, target - self._position):
            self._flags |= _Flag.ON_TARGET
            if self._flags & _Flag.MOVING and ph is _Phase.FINE:
                self._complete_move()
        else:
            self._flags &= ~_Flag.ON_TARGET
