"""Snapshots the firmware hands out: :class:`FirmwareStatus` (status word, counters) and
:class:`Telemetry` (one tick's signals). Immutable; positions in m, voltages in V."""

from __future__ import annotations

from dataclasses import dataclass

from protocol.enums import ErrorCode, Mode, StatusFlag

__all__ = ["Counters", "FirmwareStatus", "Telemetry"]


@dataclass(frozen=True, slots=True)
class Counters:
    """Running counts since construction."""

    ticks: int = 0  #: control ticks run
    overruns: int = 0  #: executive deadline misses (0 when ticked directly)
    missed_ticks: int = 0  #: executive slots skipped
    slip_events: int = 0  #: board's slip count at the last valid sample
    fine_slip_events: int = 0  #: slips the board reported while the fine loop drove it
    moves_completed: int = 0  #: moves that ended on target (coarse mode: arrived)
    faults: int = 0  #: entries into FAULT
    handovers_to_fine: int = 0  #: auto: coarse -> fine hand-overs
    handovers_to_coarse: int = 0  #: auto: fine -> coarse hand-backs (fine saturated)
    arrival_resteps: int = 0  #: auto: coarse arrived out of the fine reach and stepped again
    coarse_periods: int = 0  #: sawtooth periods the board reported run while coarse stepped
    moves_failed: int = 0  #: moves ended with MOVE_HUNTING or MOVE_NO_STEPS
    lease_trips: int = 0  #: the board ended a sawtooth whose lease the firmware was too late to renew
    board_timeouts: int = 0  #: exchanges that raised TimeoutError
    invalid_samples: int = 0  #: samples with valid = False
    nacks: int = 0  #: commands refused


@dataclass(frozen=True, slots=True)
class FirmwareStatus:
    """The status word and counters at the last tick."""

    t_s: float
    position_m: float  #: last valid interferometer reading
    target_m: float  #: nan when there is no target
    mode: Mode
    flags: StatusFlag
    last_error: ErrorCode  #: code of the last refused command (OK if none)
    phase: str  #: supervisor phase (off, fine_wait, fine, coarse, coarse_stopping, open_dc, open_sawtooth)
    fault_reason: str  #: "" unless in FAULT ("estop", "board_watchdog", "board_fault")
    counters: Counters


@dataclass(frozen=True, slots=True)
class Telemetry:
    """One tick's signals (the lead's recorder samples this every tick)."""

    t_s: float
    position_m: float
    target_m: float
    reference_m: float  #: fine reference (2-DOF trajectory or target); nan outside fine
    rest_position_m: float  #: position minus the estimated sub-step deflection
    voltage_v: float  #: DC command (fine / open-loop DC) or sawtooth amplitude
    board_voltage_v: float  #: the board's reported output
    frequency_hz: float  #: sawtooth frequency commanded (0 outside coarse)
    p_v: float
    i_v: float
    ff_v: float
    mode: Mode
    phase: str
    flags: StatusFlag
