"""The virtual driver board: amplifier + sub-step plant + contact + interferometer.

Time is an input (SPEC §2.5): :meth:`VirtualBoard.advance_to` integrates the plant
exactly, one linear voltage piece at a time, up to the instant it is given and returns
the interferometer sample there; nothing here sleeps or reads a clock. Given the same
seed and the same command/time sequence the results are bit-identical.

Link watchdog: once armed by the first command, if no command arrives (drive commands
and :meth:`note_command`, which a protocol server calls for every valid frame) for
``watchdog_timeout_s`` of board time, the output ramps to 0 V at the safe slope (no slip;
a stick-slip stage holds by friction at 0 V) and the WATCHDOG fault latches until
:meth:`clear_faults`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from protocol.enums import BoardFault, BoardMode
from virtual_board.amplifier import Amplifier
from virtual_board.config import BoardConfig
from virtual_board.contact import Contact
from virtual_board.interferometer import Interferometer
from virtual_board.plant import SubStepPlant

__all__ = ["VirtualBoard", "BoardSample", "BoardStatus"]


@dataclass(frozen=True, slots=True)
class BoardSample:
    """What the board reports at ``t_s``, plus the emulator's ground truth.

    Reported (on the wire): ``counts`` (1.24 nm), ``valid``, ``voltage_v``,
    ``slip_events``, ``sawtooth_active``, ``faults`` (BoardFault bits).
    Ground truth (for metrics only, SPEC §6): ``position_m`` = w + x_sub, ``x_sub_m``, ``w_m``.
    """

    t_s: float
    counts: int
    valid: bool
    voltage_v: float
    slip_events: int
    sawtooth_active: bool
    faults: int
    position_m: float
    x_sub_m: float
    w_m: float


@dataclass(frozen=True, slots=True)
class BoardStatus:
    """Board state summary."""

    t_s: float
    mode: BoardMode
    voltage_v: float
    faults: int
    slip_events: int
    clamp_count: int
    max_abs_voltage_v: float
    sawtooth_active: bool


class VirtualBoard:
    """The emulated driver board. ``seed`` fixes the friction map and all sensor noise."""

    def __init__(self, config: BoardConfig | None = None, seed: int = 0) -> None:
        self.config = config or BoardConfig()
        self.seed = int(seed)
        self.amplifier = Amplifier(self.config)
        self.plant = SubStepPlant()
        self.contact = Contact(self.config, self.seed)
        self.sensor = Interferometer(self.config, self.seed)
        self._t = 0.0
        self._faults = BoardFault(0)
        self._last_command_t: float | None = None

    # ----------------------------------------------------------------- time
    @property
    def t_s(self) -> float:
        """Board time (s)."""
        return self._t

    def advance_to(self, t_s: float) -> BoardSample:
        """Integrate exactly to ``t_s`` (must not go backwards) and sample there."""
        if not math.isfinite(t_s) or t_s < self._t:
            raise ValueError(f"cannot advance board from t={self._t!r} s to {t_s!r} s")
        amp, plant, contact = self.amplifier, self.plant, self.contact
        timeout = self.config.watchdog_timeout_s
        while self._t < t_s:
            limit = t_s
            if timeout > 0.0 and self._last_command_t is not None and not self._faults & BoardFault.WATCHDOG:
                deadline = self._last_command_t + timeout
                if deadline <= self._t:
                    self._faults |= BoardFault.WATCHDOG
                    amp.safe_ramp()
                elif deadline < limit:
                    limit = deadline
            h, u0, rate = amp.step(limit - self._t)
            plant.advance(h, u0, rate)
            contact.on_piece(h, rate)
            self._t = limit if h >= limit - self._t else self._t + h
        return self.sample()

    def sample(self) -> BoardSample:
        """Interferometer sample at the present board time (draws sensor noise)."""
        x_sub = self.plant.x_sub()
        w = self.contact.w
        position = w + x_sub
        counts, valid = self.sensor.read(self._t, position)
        return BoardSample(
            t_s=self._t,
            counts=counts,
            valid=valid,
            voltage_v=self.amplifier.v,
            slip_events=self.contact.slip_events,
            sawtooth_active=self.amplifier.sawtooth_active,
            faults=int(self._faults),
            position_m=position,
            x_sub_m=x_sub,
            w_m=w,
        )

    # ----------------------------------------------------------------- commands
    def note_command(self) -> None:
        """Feed the link watchdog (a valid frame arrived)."""
        self._last_command_t = self._t

    def drive_dc(self, volts: float, ramp_s: float = 0.0) -> None:
        """DC output: go to ``volts`` (clamped to +-150 V, counted) over ``ramp_s`` s."""
        self.note_command()
        before = self.amplifier.clamp_count
        self.amplifier.command_dc(volts, ramp_s)
        self._note_clamp(before)

    def drive_sawtooth(self, amplitude_v: float, frequency_hz: float, rise_fraction: float | None = None) -> None:
        """Run the sawtooth generator (signed amplitude V, frequency Hz, rise fraction 0..1)."""
        self.note_command()
        before = self.amplifier.clamp_count
        self.amplifier.command_sawtooth(amplitude_v, frequency_hz, rise_fraction)
        self._note_clamp(before)

    def drive_stop(self, ramp_rate_v_per_s: float | None = None) -> None:
        """Stop: sawtooth ends its period at 0 V; DC ramps to 0 V at the given slope."""
        self.note_command()
        self.amplifier.command_stop(ramp_rate_v_per_s)

    def clear_faults(self) -> None:
        """Clear latched faults (the output stays where the safe ramp left it)."""
        self.note_command()
        self._faults = BoardFault(0)

    def clear_clamped(self) -> None:
        """Clear the sticky CLAMPED bit (the protocol clears it when status is read)."""
        self._faults &= ~BoardFault.CLAMPED

    def _note_clamp(self, before: int) -> None:
        if self.amplifier.clamp_count != before:
            self._faults |= BoardFault.CLAMPED

    def status(self) -> BoardStatus:
        """Present board state."""
        amp = self.amplifier
        return BoardStatus(
            t_s=self._t,
            mode=amp.mode,
            voltage_v=amp.v,
            faults=int(self._faults),
            slip_events=self.contact.slip_events,
            clamp_count=amp.clamp_count,
            max_abs_voltage_v=amp.max_abs_v,
            sawtooth_active=amp.sawtooth_active,
        )
