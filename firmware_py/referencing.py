"""Referencing (homing): find the reference mark by stepping, zero the position on it.

The interferometer is relative: it counts from wherever the stage was at power-up. The
board has an index channel on the sample (PROTOCOL.md "Referencing"): BOARD_SAMPLE.index
toggles at each crossing of the mark, and BOARD_INDEX (with BOARD_COUNTERS, on every
re-anchor of the board port) carries the crossing counter and the interferometer count
latched at the mark. REFERENCE (PI's ``FRF``, SmarAct's find-reference) runs
:class:`ReferenceSearch` in the firmware's REFERENCE phase:

1. ``prepare`` -- a stop until the generator is idle and a DC level (fine holding) has
   ramped to about 0 V below the stick limit, so that stepping starts from 0 V;
2. ``stepping`` -- one leg after another (``+1``, ``-1``, or ``+1`` then ``-1`` for
   direction 0), each a sawtooth of the full amplitude (``fine.voltage_limit``, 150 V) at
   ``reference.speed`` / full step (capped by ``coarse.f_max``), leased as the coarse
   loop's drives are (:func:`firmware_py.coarse.leased_sawtooth`: the periods of the lease
   horizon, at most the leg's remaining distance, counted from the sample planned from;
   with the board's own 100-period lease instead, a refresh planned from a sample taken
   before the crossing renewed it after the crossing, and a starved firmware stopped up to
   twice that past the mark), until the index bit
   toggles, the leg's distance is travelled (then the sawtooth ends its period, and the
   next leg starts or the search fails with REFERENCE_NOT_FOUND), or the stall guard
   (``coarse.stall_periods`` without progress) fails it with MOVE_NO_STEPS;
3. ``latching`` -- the bit toggled: the sawtooth ends its period at 0 V, the port is asked
   for BOARD_INDEX, and once the generator is idle the search ends *found* with the
   latched count. Every crossing latches the same physical point, the mark, so the zero
   does not depend on the step size or on how far the last period ran past it.

Soft limits do not stop the search (before referencing they are relative to an arbitrary
power-up position; PI's FRF ignores them too): the search range bounds the travel. The
firmware applies the outcome (:meth:`firmware_py.firmware.Firmware.reference`): found, the
position becomes counts x 1.24 nm - latched x 1.24 nm, REFERENCED is set, the move counts
as done and the axis holds where it stopped (fine in AUTO, 0 V in COARSE); failed, the
previous zero (if any) stays and the axis holds with MOVE_FAILED and the reason.

Time is an argument; this module never reads a clock.
"""

from __future__ import annotations

import math

from firmware_py.board_port import GEN_IDLE, BoardPort, Drive, DriveSawtooth, DriveStop
from firmware_py.coarse import leased_sawtooth
from firmware_py.supervisor import StallGuard
from protocol.enums import ErrorCode

__all__ = ["ReferenceSearch", "plan_legs", "search_frequency", "SETTLED_V", "LATCH_TICKS"]

#: the search steps from a DC level no larger than this (V): the first period then starts
#: at once (the board would otherwise pre-ramp the level itself while reporting PRE_RAMP)
SETTLED_V = 0.5
#: ticks the search waits for BOARD_INDEX after the index bit toggled before it gives up
#: (NOT_CONNECTED): the port re-reads the counters at every one of them
LATCH_TICKS = 200


def plan_legs(direction: int, range_m: float) -> tuple[tuple[int, float], ...]:
    """The search's legs as (direction +-1, distance m): +1 or -1 one leg of ``range_m``;
    0 forward ``range_m``, then back ``2 range_m`` (to ``range_m`` behind the start)."""
    if direction not in (-1, 0, 1) or not (math.isfinite(range_m) and range_m > 0.0):
        raise ValueError(f"reference search: direction {direction!r} (-1, 0, 1) or range {range_m!r} m (> 0)")
    if direction == 0:
        return ((1, range_m), (-1, 2.0 * range_m))
    return ((direction, range_m),)


def search_frequency(speed_m_per_s: float, step_m: float, f_min_hz: float, f_max_hz: float) -> float:
    """Sawtooth frequency (Hz) for ``speed_m_per_s`` with steps of ``step_m`` (m, > 0),
    within [``f_min_hz``, ``f_max_hz``]."""
    return min(f_max_hz, max(f_min_hz, speed_m_per_s / step_m))


class ReferenceSearch:
    """One search (see the module docstring). Build it when REFERENCE is accepted, call
    :meth:`tick` every tick of the REFERENCE phase until it returns None, then read
    :attr:`outcome`.

    ``legs``: :func:`plan_legs`; ``amplitude_v`` (V, > 0), ``frequency_hz`` (Hz) and
    ``rise_fraction`` of the search's sawtooth; ``step_m``: the firmware model's step at that
    amplitude (m, for the stall guard); ``stall_periods``, ``max_idle_s``: the stall guard's
    limits (``coarse.stall_periods``); ``port``: the board port (its BOARD_INDEX);
    ``stop``: the firmware's stop drive; ``lease_horizon_s``: each drive's lease covers this
    long (s, > 0; the coarse loop's)."""

    def __init__(self, legs: tuple[tuple[int, float], ...], *, amplitude_v: float, frequency_hz: float,
                 rise_fraction: float, step_m: float, stall_periods: int, max_idle_s: float, port: BoardPort,
                 stop: DriveStop, lease_horizon_s: float) -> None:
        self.legs = legs
        self._amplitude = amplitude_v
        self._frequency = frequency_hz
        self._rise = rise_fraction
        self.step_m = step_m
        self._stall = StallGuard(stall_periods, max_idle_s)
        self._port = port
        self._stop = stop
        self._horizon_s = lease_horizon_s
        self.state = "prepare"
        self.leg = 0
        self._drive: DriveSawtooth | None = None
        self._start_x = 0.0
        self._bit = 0
        self._latch_ticks = 0
        self._failure: ErrorCode | None = None
        #: how it ended: ("found", latched count), ("failed", ErrorCode) or ("stopped", None);
        #: None while it runs
        self.outcome: tuple[str, int | ErrorCode | None] | None = None

    @property
    def running(self) -> bool:
        """Still stepping or stopping (not yet ended)."""
        return self.outcome is None

    def abort(self, code: ErrorCode | None = None) -> None:
        """Stop (a halt, or a failure ``code``): the sawtooth ends its period at 0 V, then
        the search ends ``stopped`` (or ``failed`` with ``code``)."""
        if self.outcome is None and self.state != "aborting":
            self.state = "aborting"
            self._failure = code

    def on_periods(self, n: int) -> None:
        """The board completed ``n`` sawtooth periods (feeds the stall guard while stepping)."""
        if self.state == "stepping":
            self._stall.ran(n, self.step_m)

    def _start_leg(self, t_s: float, x_m: float, index_bit: int, periods: int, generator: int) -> DriveSawtooth:
        self.state = "stepping"
        self._start_x = x_m
        self._bit = index_bit
        self._stall.start(t_s, x_m)
        self._drive = None
        return self._step(self.legs[self.leg][1], periods, generator)

    def _step(self, remaining_m: float, periods: int, generator: int) -> DriveSawtooth:
        """This tick's stepping drive: leased for the horizon, at most the leg's remaining
        distance (m) in steps."""
        direction = self.legs[self.leg][0]
        self._drive = drive = leased_sawtooth(
            self._drive, math.copysign(self._amplitude, direction), self._frequency, self._rise,
            remaining_m / self.step_m, self._horizon_s, periods, generator)
        return drive

    def tick(self, t_s: float, x_m: float, rest_m: float, index_bit: int, generator: int,
             board_v: float, periods: int) -> Drive | None:
        """The drive for this tick, or None once the search has ended (:attr:`outcome`).
        ``x_m``: measured position (m, any fixed frame), ``rest_m``: its rest position (m),
        ``index_bit``: BOARD_SAMPLE.index, ``generator``: its GeneratorState value,
        ``board_v``: the board's output (V), ``periods``: its completed-period count (the
        running count, as :class:`~firmware_py.board_port.BoardSample.periods` accumulated)."""
        state = self.state
        idle = generator == GEN_IDLE
        if (state == "stepping" or state == "turning") and index_bit != self._bit:
            # the mark was crossed: stop, and fetch the latched count
            self.state = "latching"
            self._port.resync()
            self._latch_ticks = 0
            return self._stop
        if state == "stepping":
            direction, distance = self.legs[self.leg]
            travelled = (x_m - self._start_x) * direction
            if travelled >= distance:
                self.state = "turning"  # this leg is done: end the period, then the next leg
                return self._stop
            stall = self._stall
            if (stall.due or t_s - stall.t_s > stall.max_idle_s) and stall.check(t_s, rest_m):
                self.abort(ErrorCode.MOVE_NO_STEPS)
                return self._stop
            return self._step(distance - travelled, periods, generator)
        if state == "prepare":
            if idle and abs(board_v) <= SETTLED_V:
                return self._start_leg(t_s, x_m, index_bit, periods, generator)
            return self._stop
        if state == "turning":
            if not idle:
                return self._stop
            if self.leg + 1 < len(self.legs):
                self.leg += 1
                return self._start_leg(t_s, x_m, index_bit, periods, generator)
            self.outcome = ("failed", ErrorCode.REFERENCE_NOT_FOUND)
            return None
        if state == "latching":
            self._latch_ticks += 1
            latch = self._port.index_state()
            if latch is None or latch[0] == 0:  # no BOARD_INDEX yet (its request failed): ask again
                if self._latch_ticks > LATCH_TICKS:
                    self.outcome = ("failed", ErrorCode.NOT_CONNECTED)
                    return None
                self._port.resync()
                return self._stop
            if not idle:
                return self._stop
            self.outcome = ("found", latch[1])
            return None
        # aborting: let the period end at 0 V
        if not idle:
            return self._stop
        self.outcome = ("stopped", None) if self._failure is None else ("failed", self._failure)
        return None
