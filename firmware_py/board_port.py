"""The firmware's view of the driver board: drive commands out, interferometer samples in.

The firmware never imports the virtual board. In production a ``BoardPort`` speaks the
protocol over a link; in lock-step the host wires one to the in-process board. Time is an
argument: ``exchange(t_s, ...)`` tells the board to advance to ``t_s`` (lock-step); a
wall-clock board advances to its own monotonic clock instead.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

__all__ = ["DriveDC", "DriveSawtooth", "DriveStop", "Drive", "BoardSample", "BoardPort", "COUNT_M"]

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
    New parameters take effect at the next period boundary (at 0 V)."""

    amplitude_v: float
    frequency_hz: float
    rise_fraction: float = 1.0


@dataclass(slots=True)  # not frozen: built every tick (frozen costs 5x); treat as immutable
class DriveStop:
    """Stop: a running sawtooth finishes its period at 0 V; a DC level ramps to 0 V at
    ``ramp_rate_v_per_s`` (must be below the stick limit: no slip)."""

    ramp_rate_v_per_s: float = 1.0e6


Drive = DriveDC | DriveSawtooth | DriveStop


@dataclass(slots=True)  # not frozen: built every tick (frozen costs 5x); treat as immutable
class BoardSample:
    """One interferometer sample taken at ``t_s``.

    ``counts``: position in counts of :data:`COUNT_M`; ``valid``: False on a dropout;
    ``voltage_v``: amplifier output at ``t_s``; ``slip_events``: board's running count;
    ``sawtooth_active``: the generator is running (False once it has ended at 0 V);
    ``faults``: :class:`protocol.enums.BoardFault` bits.
    """

    t_s: float
    counts: int
    valid: bool
    voltage_v: float
    slip_events: int
    sawtooth_active: bool
    faults: int = 0


class BoardPort(ABC):
    """What the firmware needs from a driver board."""

    @abstractmethod
    def exchange(self, t_s: float, drive: Drive | None) -> BoardSample:
        """Apply ``drive`` (if any) from the board's present time (the previous
        exchange), advance the board to ``t_s`` and return the sample taken there.

        A tick therefore reads ``exchange(t_k, drive computed at t_{k-1})``: the drive
        computed from sample k-1 acts over [t_{k-1}, t_k] (a DC ramp over one tick is the
        DAC reconstruction of SPEC §2.3). Raises ``TimeoutError`` if the board does not
        answer (the firmware's board watchdog counts these)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the link (safe to call twice)."""
