"""The firmware's view of the driver board: drive commands out, interferometer samples in.

The firmware never imports the virtual board. In production a ``BoardPort`` speaks the
protocol over a link; in lock-step the host wires one to the in-process board. Time is an
argument: ``exchange(t_s, ...)`` tells the board to advance to ``t_s`` (lock-step); a
wall-clock board advances to its own monotonic clock instead.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from protocol.enums import GeneratorState

__all__ = ["DriveDC", "DriveSawtooth", "DriveStop", "Drive", "BoardSample", "BoardPort", "COUNT_M",
           "GEN_IDLE", "GEN_PRE_RAMP", "GEN_RUNNING", "GEN_FINISHING"]

#: interferometer resolution: one count is 1.24 nm (the chapter's interferometer)
COUNT_M = 1.24e-9


@dataclass(slots=True)  # not frozen: built every tick (frozen costs 5x); treat as immutable
class DriveDC:
    """DC output: go to ``volts`` (clamped by the board to +-150 V) over ``ramp_s``
    seconds (0 = as fast as the amplifier slews, which slips for large steps)."""

    volts: float
    ramp_s: float = 0.0


@dataclass(slots=True)  # not frozen: built every tick (frozen costs 5x); treat as immutable
class DriveSawtooth:
    """Board-generated sawtooth: signed amplitude (V, sign = direction), frequency (Hz,
    0 = hold at 0 V) and rise fraction (0..1, the share of each period spent rising).
    New parameters take effect at the next period boundary (at 0 V). ``lease_end``: the
    board's completed-period count (the running count of :class:`BoardSample.periods`) at
    which no further period starts: the generator parks at 0 V until the next drive (no
    fault); within 63 periods of the count the drive was planned from (the wire carries
    it modulo 128). None: no lease of its own (the board's drive lease applies, with its
    LEASE fault)."""

    amplitude_v: float
    frequency_hz: float
    rise_fraction: float = 1.0
    lease_end: int | None = None


@dataclass(slots=True)  # not frozen: built every tick (frozen costs 5x); treat as immutable
class DriveStop:
    """Stop: a running sawtooth finishes its period at 0 V; a DC level ramps to 0 V at
    ``ramp_rate_v_per_s`` (must be below the stick limit: no slip)."""

    ramp_rate_v_per_s: float = 1.0e6


Drive = DriveDC | DriveSawtooth | DriveStop


#: GeneratorState values as plain ints (the tick compares them)
GEN_IDLE, GEN_PRE_RAMP, GEN_RUNNING, GEN_FINISHING = (int(g) for g in GeneratorState)


@dataclass(slots=True)  # not frozen: built every tick (frozen costs 5x); treat as immutable
class BoardSample:
    """One interferometer sample taken at ``t_s``, as the board reported it.

    ``counts``: position in counts of :data:`COUNT_M`; ``valid``: False on a dropout;
    ``voltage_v``: amplifier output at ``t_s``; ``periods``: sawtooth periods the board has
    completed (run to their end at 0 V), a running count; ``generator``: the generator's
    :class:`~protocol.enums.GeneratorState` value (IDLE, PRE_RAMP, RUNNING, FINISHING);
    ``faults``: :class:`~protocol.enums.BoardFault` bits; ``slip_events``: the board's
    running slip count as last read from its counters (a real board may report 0; the
    firmware only counts it, it never steers by it); ``index``: the low bit of the board's
    reference mark crossing counter (BOARD_SAMPLE.index: it toggles at each crossing).
    """

    t_s: float
    counts: int
    valid: bool
    voltage_v: float
    periods: int
    generator: int
    faults: int = 0
    slip_events: int = 0
    index: int = 0

    @property
    def sawtooth_active(self) -> bool:
        """The generator is not IDLE (pre-ramp, running or finishing its last period)."""
        return self.generator != GEN_IDLE


class BoardPort(ABC):
    """What the firmware needs from a driver board."""

    @abstractmethod
    def exchange(self, t_s: float, drive: Drive | None) -> BoardSample:
        """Apply ``drive`` (if any) from the board's present time (the previous
        exchange), advance the board to ``t_s`` and return the sample taken there.

        A tick therefore reads ``exchange(t_k, drive computed at t_{k-1})``: the drive
        computed from sample k-1 acts over [t_{k-1}, t_k] (a DC ramp over one tick is the
        DAC reconstruction of SPEC §2.3). Raises ``TimeoutError`` if the board does not
        answer (the firmware's board watchdog counts these). A port on a board that streams
        its samples (wall clock) returns the newest it holds; with nothing new since the
        last call, the very same object again, and the firmware holds that tick."""

    @abstractmethod
    def clear_faults(self) -> None:
        """Clear the board's latched faults (WATCHDOG, LEASE) with the next exchange."""

    def resync(self) -> None:  # noqa: B027 - optional hook
        """Read the board's running counters (slips) again on the next exchange: the
        firmware asks at phase changes so that what it counts is attributed to a phase."""

    def index_state(self) -> tuple[int, int] | None:
        """The board's index channel as last read (BOARD_INDEX, refreshed by the exchange after
        :meth:`resync`): (mark crossings since power-up, modulo 2^32; the interferometer count
        latched at the last crossing). None if this board has not reported one."""
        return None

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the link (safe to call twice)."""
