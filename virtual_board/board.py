"""The virtual driver board: amplifier + sub-step plant + contact + interferometer.

Time is an input (SPEC §2.5): :meth:`VirtualBoard.advance_to` integrates the plant
exactly, one linear voltage piece at a time, up to the instant it is given; nothing here
sleeps or reads a clock. Advancing does not sample: :meth:`VirtualBoard.read` (the
per-tick protocol path, a plain tuple) or :meth:`VirtualBoard.sample` (a
:class:`BoardSnapshot` with the ground truth, for tools and tests) takes the
interferometer reading at the present time, one noise draw each. Given the same seed and
the same command/time/read sequence the results are bit-identical.

Link watchdog: once armed by the first command, if no command arrives (drive commands
and :meth:`note_command`, which a protocol server calls for every valid frame) for
``watchdog_timeout_s`` of board time, the output ramps to 0 V at the safe slope (no slip;
a stick-slip stage holds by friction at 0 V) and the WATCHDOG fault latches until
:meth:`clear_faults`. Drive lease, two layers (SPEC §2.5):

* the drive's own: a DRIVE_SAWTOOTH states the period count at which it ends
  (``lease_end``, an absolute count the firmware anchors to the sample it planned from, so
  the periods that ran while the drive travelled count against it; it plans from the time
  to its next update and from the remaining error). There the generator parks at 0 V at
  the period boundary and waits for the next drive, which resumes stepping: a late or
  stalled firmware loses speed, not position, and nothing faults (a stall longer than the
  link watchdog does, below);
* the board's: whatever a drive states (no lease, or more than the board allows), it is
  good for ``drive_lease_periods`` (100) periods; if no drive follows, the board ends the
  sawtooth the same way as the watchdog (also mid-period: the safe ramp is slow, it never
  slips) and latches LEASE, so a dead or stalled firmware leaves at most 100 steps (18 um)
  of blind travel.

Both count periods, not time, because the travel is; both are functions of the commands
the board was fed, never of the controller's mode (SPEC §2.2).

Speed. Lock-step simulation advances the board once per 20 kHz control tick, one to three
voltage pieces per tick, so :meth:`VirtualBoard.advance_to` is the hot path of every
study. It runs amplifier, plant and contact in one loop: the amplifier hands out each
piece (:meth:`Amplifier.step`), the plant's modal update of
:meth:`SubStepPlant.advance` is inlined on local variables (state loaded once per call,
stored back at the end), and so is the stick branch of :meth:`Contact.on_piece`; a fast
edge still goes through ``on_piece``. The classes remain the model; the fused loop is
held bit-identical to them by ``tests/test_board_fastpath.py``.

Reference mark (virtual_board/index.py): every reading also tests which side of the mark
the true position is on (one comparison); a change is a crossing, counted, with the mark's
count latched (BOARD_SAMPLE.index, BOARD_INDEX). Its draws come from its own generator, so
no seeded reading changes with the mark.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

from protocol.enums import BoardFault, BoardMode, GeneratorState
from virtual_board.amplifier import Amplifier
from virtual_board.config import BoardConfig
from virtual_board.contact import Contact
from virtual_board.errors import DriveRefused
from virtual_board.index import TRUTH_FRAMES, IndexChannel
from virtual_board.interferometer import Interferometer
from virtual_board.plant import SERIES_ABS_A, SubStepPlant

__all__ = ["VirtualBoard", "BoardSnapshot", "BoardStatus", "BoardReading", "DriveRefused"]

#: What :meth:`VirtualBoard.read` returns, the fields of BOARD_SAMPLE: (counts of 1.24 nm,
#: valid, voltage V, sawtooth periods completed, GeneratorState value, BoardFault bits as
#: int). A plain tuple, built per tick.
BoardReading = tuple[int, bool, float, int, int, int]

_WATCHDOG = int(BoardFault.WATCHDOG)
_LEASE = int(BoardFault.LEASE)


_NEVER = 1 << 62  # a period count no lease reaches
_GEN_IDLE = int(GeneratorState.IDLE)
_CLAMPED = int(BoardFault.CLAMPED)
_INF = math.inf


@dataclass(frozen=True, slots=True)
class BoardSnapshot:
    """What the board reports at ``t_s``, plus the emulator's ground truth.

    Reported (on the wire): ``counts`` (1.24 nm), ``valid``, ``voltage_v`` (V),
    ``periods`` (sawtooth periods completed), ``generator`` (GeneratorState value),
    ``faults`` (BoardFault bits); the emulator's counters ``slip_events`` (BOARD_COUNTERS)
    and ``sawtooth_active`` (generator not IDLE).
    Ground truth (for metrics, tools and tests only, SPEC §6): ``position_m`` = w + x_sub
    (relative to the power-up position; :meth:`VirtualBoard.true_position` gives the stage and
    mark frames, virtual_board/index.py),
    ``x_sub_m``, ``w_m`` (m); ``t_s`` is board time (s).

    Not to be confused with :class:`firmware_py.board_port.BoardSample`, what the firmware
    sees: only the reported fields, as they came over the link (period count unwrapped
    from the wire's 8 bits), and never the ground truth, which a real board cannot know. The
    per-tick protocol path uses :meth:`VirtualBoard.read` instead of building either.
    """

    t_s: float
    counts: int
    valid: bool
    voltage_v: float
    slip_events: int
    sawtooth_active: bool
    faults: int
    periods: int
    generator: int
    position_m: float
    x_sub_m: float
    w_m: float


@dataclass(frozen=True, slots=True)
class BoardStatus:
    """Board state summary: time s, mode, output V, fault bits, counters, largest |output| V."""

    t_s: float
    mode: BoardMode
    voltage_v: float
    faults: int
    slip_events: int
    clamp_count: int
    max_abs_voltage_v: float
    sawtooth_active: bool
    periods: int = 0  #: sawtooth periods completed since power-up
    generator: int = 0  #: GeneratorState value


class VirtualBoard:
    """The emulated driver board. ``seed`` fixes the friction map and all sensor noise."""

    def __init__(self, config: BoardConfig | None = None, seed: int = 0) -> None:
        self.config = config or BoardConfig()
        self.seed = int(seed)
        self.amplifier = Amplifier(self.config)
        # the stage's own plant (its mismatch from the chapter's model, SPEC §3.3)
        self.plant = SubStepPlant(self.config.plant_gain_scale, self.config.plant_pole_scale)
        self.contact = Contact(self.config, self.seed)
        self.sensor = Interferometer(self.config, self.seed)
        #: the reference mark's index channel and the power-up position (virtual_board/index.py)
        self.index = IndexChannel(self.config, self.seed)
        self._t = 0.0
        self._faults = 0  # BoardFault bits as a plain int (IntFlag arithmetic is slow)
        self._last_command_t: float | None = None
        self._lease_end = _NEVER  # periods_completed at which the present drive's lease ends

    # ----------------------------------------------------------------- time
    @property
    def t_s(self) -> float:
        """Board time (s)."""
        return self._t

    def advance_to(self, t_s: float) -> None:
        """Integrate exactly to ``t_s`` (s; must be finite and not go backwards). Does not sample."""
        t = self._t
        if not t <= t_s < _INF:  # also refuses NaN
            raise ValueError(f"cannot advance board from t={t!r} s to {t_s!r} s")
        if t_s == t:
            return
        amp = self.amplifier
        step = amp.step
        plant = self.plant
        contact = self.contact
        stick = self.config.stick_limit_v_per_s
        relax = self.config.contact_relax_s
        exp, cexp, series = math.exp, cmath.exp, SERIES_ABS_A
        l0, l1, l2, il0, il1, il2, g0, g1, g2, b0, b1, b2, h2 = plant._modes
        z0, z1, z2 = plant._z0, plant._z1, plant._z2
        # the watchdog deadline is fixed for the whole call (no command arrives inside it)
        deadline = _INF
        timeout = self.config.watchdog_timeout_s
        if timeout > 0.0 and self._last_command_t is not None and not self._faults & _WATCHDOG:
            deadline = self._last_command_t + timeout
        lease_end = self._lease_end  # the period count at which the drive lease ends
        while t < t_s:
            limit = t_s
            if deadline <= t:
                self._faults |= _WATCHDOG
                amp.safe_ramp()
                deadline = _INF
            elif deadline < limit:
                limit = deadline
            if amp.periods_completed >= lease_end:  # (one compare per piece)
                self._lease_end = lease_end = _NEVER
                if amp.generator != _GEN_IDLE:
                    self._faults |= _LEASE
                    amp.safe_ramp()
            h, u0, rate = step(limit - t)
            if h > 0.0:
                # SubStepPlant.advance, inlined (same expressions, same order: bit-identical)
                rh = rate * h
                a = l0 * h
                e = exp(a)
                if a > -series:
                    c1, c2, a2 = u0 * h, rh * h, a * a
                    z0 = e * z0 + b0 * (c1 * (1.0 + a / 2.0 + a2 / 6.0 + a2 * a / 24.0)
                                        + c2 * (0.5 + a / 6.0 + a2 / 24.0 + a2 * a / 120.0))
                else:
                    z0 = e * z0 + g0 * ((e - 1.0) * (u0 + rate * il0) - rh)
                a = l1 * h
                e = exp(a)
                if a > -series:
                    c1, c2, a2 = u0 * h, rh * h, a * a
                    z1 = e * z1 + b1 * (c1 * (1.0 + a / 2.0 + a2 / 6.0 + a2 * a / 24.0)
                                        + c2 * (0.5 + a / 6.0 + a2 / 24.0 + a2 * a / 120.0))
                else:
                    z1 = e * z1 + g1 * ((e - 1.0) * (u0 + rate * il1) - rh)
                ac = l2 * h
                ec = cexp(ac)
                if h < h2:
                    c1, c2, ac2 = u0 * h, rh * h, ac * ac
                    z2 = ec * z2 + b2 * (c1 * (1.0 + ac / 2.0 + ac2 / 6.0 + ac2 * ac / 24.0)
                                         + c2 * (0.5 + ac / 6.0 + ac2 / 24.0 + ac2 * ac / 120.0))
                else:
                    z2 = ec * z2 + g2 * ((ec - 1.0) * (u0 + rate * il2) - rh)
                # Contact.on_piece: its stick branch inlined. No edge open: nothing to do;
                # an open edge and a slow piece longer than the relaxation time: the edge
                # has ended (Contact._hold's first test, the usual rise after a fall). A
                # fast piece, or a short slow one inside an edge, goes through on_piece.
                if not -stick <= rate <= stick:
                    contact.on_piece(h, rate)
                elif contact._edge_sign:
                    if h > relax:
                        contact._edge_sign = 0
                    else:
                        contact.on_piece(h, rate)
            t = limit if h >= limit - t else t + h
        plant._z0, plant._z1, plant._z2 = z0, z1, z2
        self._t = t

    def read(self) -> BoardReading:
        """The interferometer reading at the present board time and what the wire reports
        with it (:data:`BoardReading`: counts, valid, voltage_v, periods, generator,
        faults); one noise draw. The cheap per-tick form of :meth:`sample` (no ground truth)."""
        x = self.contact.w + self.plant.x_sub()
        index = self.index
        if (x >= index.mark_m) is not index.beyond:  # crossed the reference mark since the last reading
            index.cross(x)
        counts, valid = self.sensor.read(self._t, x)
        amp = self.amplifier
        return counts, valid, amp.v, amp.periods_completed, amp.generator, self._faults

    def advance_read(self, t_s: float) -> BoardReading:
        """A lock-step ADVANCE in one call: :meth:`note_command` (a valid frame arrived, at the
        present time), :meth:`advance_to` ``t_s`` and :meth:`read` there (one noise draw).
        The same operations in the same order as those three calls, fewer calls per tick."""
        self._last_command_t = self._t  # note_command
        self.advance_to(t_s)
        t = self._t
        plant = self.plant
        cv0, cv1, cv2 = plant._cv  # plant.x_sub(), inlined (the same expression)
        x_sub = cv0 * plant._z0 + cv1 * plant._z1 + 2.0 * (cv2 * plant._z2).real
        x = self.contact.w + x_sub
        index = self.index
        if (x >= index.mark_m) is not index.beyond:  # crossed the reference mark (read()'s test)
            index.cross(x)
        counts, valid = self.sensor.read(t, x)
        amp = self.amplifier
        return counts, valid, amp.v, amp.periods_completed, amp.generator, self._faults

    def sample(self) -> BoardSnapshot:
        """Snapshot at the present board time: the reading (one noise draw, the same one
        :meth:`read` would take) and the ground truth."""
        x_sub = self.plant.x_sub()
        w = self.contact.w
        position = w + x_sub
        index = self.index
        if (position >= index.mark_m) is not index.beyond:  # read()'s index test
            index.cross(position)
        counts, valid = self.sensor.read(self._t, position)
        return BoardSnapshot(
            t_s=self._t,
            counts=counts,
            valid=valid,
            voltage_v=self.amplifier.v,
            slip_events=self.contact.slip_events,
            sawtooth_active=self.amplifier.sawtooth_active,
            faults=self._faults,
            periods=self.amplifier.periods_completed,
            generator=self.amplifier.generator,
            position_m=position,
            x_sub_m=x_sub,
            w_m=w,
        )

    # ----------------------------------------------------------------- frames and index
    def true_position(self, frame: str = "powerup") -> float:
        """The true body position (m) in a named frame (virtual_board/index.py): ``powerup``
        (relative to the power-up position: the raw interferometer's frame, w + x_sub),
        ``stage`` or ``mark`` (relative to the reference mark: a referenced firmware's).
        Ground truth for judges and tests; takes no noise draw."""
        origins = self.index.origins()
        if frame not in origins:
            raise ValueError(f"unknown truth frame {frame!r} (one of {', '.join(TRUTH_FRAMES)})")
        return self.contact.w + self.plant.x_sub() - origins[frame]

    def frame_origins(self) -> dict[str, float]:
        """Origin of each named frame in the power-up frame (m): position in F = position in
        ``powerup`` - origins[F]."""
        return self.index.origins()

    def index_state(self) -> tuple[int, int]:
        """The index channel as BOARD_INDEX reports it: (mark crossings since power-up,
        count latched at the last crossing, counts of 1.24 nm)."""
        return self.index.crossings, self.index.latched

    # ----------------------------------------------------------------- commands
    def note_command(self) -> None:
        """Feed the link watchdog (a valid frame arrived)."""
        self._last_command_t = self._t

    def drive_dc(self, volts: float, ramp_s: float = 0.0) -> None:
        """DC output: go to ``volts`` (clamped to +-150 V, counted) over ``ramp_s`` s.
        Raises :class:`DriveRefused` while WATCHDOG is latched."""
        self._last_command_t = self._t  # note_command, inlined: once per fine-mode tick
        if self._faults & _WATCHDOG:
            raise DriveRefused("DRIVE_DC: the board watchdog is latched (CLEAR_BOARD_FAULT first)")
        amp = self.amplifier
        n = self.config.drive_lease_periods  # _renew_lease, inlined
        self._lease_end = amp.periods_completed + n if n > 0 else _NEVER
        before = amp.clamp_count
        amp.command_dc(volts, ramp_s)
        if amp.clamp_count != before:
            self._faults |= _CLAMPED

    def drive_sawtooth(self, amplitude_v: float, frequency_hz: float, rise_fraction: float | None = None,
                       lease_end: int | float | None = None) -> None:
        """Run the sawtooth generator (signed amplitude V, frequency Hz, rise fraction 0..1);
        no period starts once the completed-period count has reached ``lease_end`` (read
        modulo 128 within +-64 of the present count): the generator parks at 0 V until the
        next command (no fault). None = no lease of its own (the board's
        ``drive_lease_periods`` bounds it, with the LEASE fault). Raises
        :class:`DriveRefused` while WATCHDOG is latched."""
        self._last_command_t = self._t  # note_command, inlined: once per coarse-mode tick
        if self._faults & _WATCHDOG:
            raise DriveRefused("DRIVE_SAWTOOTH: the board watchdog is latched (CLEAR_BOARD_FAULT first)")
        amp = self.amplifier
        n = self.config.drive_lease_periods  # _renew_lease, inlined
        self._lease_end = amp.periods_completed + n if n > 0 else _NEVER
        before = amp.clamp_count
        amp.command_sawtooth(amplitude_v, frequency_hz, rise_fraction, lease_end)
        if amp.clamp_count != before:
            self._faults |= _CLAMPED

    def drive_stop(self, ramp_rate_v_per_s: float | None = None) -> None:
        """Stop: sawtooth ends its period at 0 V; DC ramps to 0 V at the given slope (V/s)."""
        self.note_command()
        self._renew_lease()
        self.amplifier.command_stop(ramp_rate_v_per_s)

    def _renew_lease(self) -> None:
        n = self.config.drive_lease_periods
        self._lease_end = self.amplifier.periods_completed + n if n > 0 else _NEVER

    def clear_faults(self) -> None:
        """Clear latched faults (the output stays where the safe ramp left it)."""
        self.note_command()
        self._faults = 0

    def clear_clamped(self) -> None:
        """Clear the sticky CLAMPED bit (the protocol clears it when status is read)."""
        self._faults &= ~_CLAMPED

    def status(self) -> BoardStatus:
        """Present board state."""
        amp = self.amplifier
        return BoardStatus(
            t_s=self._t,
            mode=amp.mode,
            voltage_v=amp.v,
            faults=self._faults,
            slip_events=self.contact.slip_events,
            clamp_count=amp.clamp_count,
            max_abs_voltage_v=amp.max_abs_v,
            sawtooth_active=amp.sawtooth_active,
            periods=amp.periods_completed,
            generator=amp.generator,
        )
