"""Piezo amplifier with a DAC, a slew limit, a +-150 V clamp and a sawtooth generator.

The output is piecewise linear in time. :meth:`Amplifier.step` hands out the next linear
piece (duration, start voltage, slope) and advances the amplifier by it, so the board can
integrate the plant exactly over each piece and judge each piece's slope for slip.

Drive modes (SPEC §2.3):

* DC: a target voltage and a ramp time. The output moves linearly from where it is to
  the (clamped, DAC-quantised) target over the ramp time, or at the slew limit if that is
  slower or the ramp time is 0. A DC command takes effect at once, from the present
  output, also while a sawtooth runs (the firmware stops the sawtooth first when it
  wants a bumpless hand-over).
* Sawtooth: signed amplitude U, frequency f and rise fraction R. Each period rises from
  0 V to U in R/f and falls back to 0 V in (1-R)/f; the slew limit bounds both edges
  (an edge never takes less than |U|/slew, and the period stretches if it must). A
  period starts and ends at 0 V. New parameters, and a stop, take effect at the next
  period boundary, so leaving sawtooth mode always ends at 0 V (bumpless). Started from
  a DC level other than 0 V, the board first ramps to 0 V below the stick limit.
  f = 0 or U = 0 parks the generator at 0 V.
* Sawtooth lease (``lease_end`` E on a sawtooth command): no period starts once the
  completed-period count has reached E; the generator then parks at 0 V at the period
  boundary (no edge is cut, nothing slips) and waits for the next command
  (:attr:`Amplifier.lease_pauses` counts the parks). E is an absolute count, so the
  sender anchors it to the count it last saw, and a command that arrives late (the
  periods run in the meantime) cannot extend it. E is read modulo 128 within +-64 of the
  present count (the wire's 7 bits); at or behind it, the period in progress finishes and
  none follows. Every sawtooth command restates its lease; None: no lease of its own (the
  board's ``drive_lease_periods`` still bounds it, see ``board.py``). A function
  generator's burst count: the board runs what it was fed, nothing more.
* Safe ramp: a ramp to 0 V at the board's safe slope (watchdog, stop), then DC hold.

The clamp is absolute: every requested level beyond +-v_limit is clamped and counted,
and no piece ever leaves [-v_limit, +v_limit].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from protocol.enums import BoardMode, GeneratorState
from protocol.messages import spec
from virtual_board.config import BoardConfig

__all__ = ["Amplifier", "SawtoothParams", "GENERATOR_MAX_HZ", "GENERATOR_MIN_HZ", "LEASE_WINDOW"]

#: Highest sawtooth frequency the generator accepts (Hz): the generator's hardware limit,
#: which is also the range of the protocol's DRIVE_SAWTOOTH frequency field. It is wider
#: than anything the firmware commands (its coarse.f_max, 20 kHz, where stepping has long
#: saturated), so that the board can be characterised beyond the firmware's range.
GENERATOR_MAX_HZ = 50_000.0
#: Lowest non-zero frequency (Hz): the DRIVE_SAWTOOTH frequency field's resolution (1 mHz, a
#: period of 1000 s), read from the table. Below it a period does not fit a float (1/f
#: overflows and the edges become NaN).
GENERATOR_MIN_HZ = next(f.scale for f in spec("DRIVE_SAWTOOTH").fields if f.name == "frequency")

# members bound once: the hot path compares modes by identity (``mode`` only ever holds
# one of these), which skips the enum class attribute lookup on every piece
_DC = BoardMode.DC
_SAWTOOTH = BoardMode.SAWTOOTH
_SAFE_RAMP = BoardMode.SAFE_RAMP
#: a lease end is read modulo 2 x this within +-this of the present count (DRIVE_SAWTOOTH's
#: 7-bit lease_end); so a sender may lease at most this many periods ahead, less one
LEASE_WINDOW = 64
_LEASE_HALF = LEASE_WINDOW
_NO_PARK = 1 << 62  # a period count no lease reaches
_IDLE = int(GeneratorState.IDLE)
_PRE_RAMP = int(GeneratorState.PRE_RAMP)
_RUNNING = int(GeneratorState.RUNNING)
_FINISHING = int(GeneratorState.FINISHING)


@dataclass(frozen=True, slots=True)
class SawtoothParams:
    """A validated sawtooth: amplitude (V, signed, clamped), frequency (Hz), rise fraction;
    ``parked`` (frequency or amplitude 0: the generator holds 0 V) is computed once, as the
    amplifier asks for it on every piece."""

    amplitude_v: float
    frequency_hz: float
    rise_fraction: float
    parked: bool = field(init=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "parked", self.frequency_hz == 0.0 or self.amplitude_v == 0.0)


class Amplifier:
    """See the module docstring. All times in s, voltages in V, slopes in V/s."""

    def __init__(self, config: BoardConfig) -> None:
        self._cfg = config
        self._lsb = config.dac_lsb_v
        self.v: float = 0.0
        """Present output voltage (V)."""
        self.mode: BoardMode = BoardMode.DC
        self.clamp_count: int = 0
        """Number of commands whose level was clamped to +-v_limit."""
        self.max_abs_v: float = 0.0
        """Largest |output| ever produced (V)."""
        self.periods_completed: int = 0
        """Sawtooth periods run to their end (back at 0 V)."""
        self.max_abs_rate: float = 0.0
        """Steepest |dU/dt| of any piece produced since the last :meth:`take_max_rate` (V/s)."""
        # DC ramp
        self._target = 0.0
        self._rate = 0.0
        # sawtooth
        self._saw: SawtoothParams | None = None
        self._pending: SawtoothParams | None = None
        self._stop_requested = False
        self._tau = 0.0  # time into the present period
        self._rise = 0.0
        self._fall = 0.0
        # safe ramp: sawtooth to start when the ramp reaches 0 V
        self._after_ramp: SawtoothParams | None = None
        # the sawtooth lease: periods_completed at which the generator parks (_NO_PARK: none)
        self._park_at = _NO_PARK
        self.lease_pauses: int = 0
        """Times the generator parked at 0 V because a sawtooth command's lease had run out."""

    # ----------------------------------------------------------------- commands
    def _level(self, volts: float) -> float:
        if not math.isfinite(volts):
            raise ValueError(f"voltage {volts!r} is not finite")
        lim = self._cfg.v_limit_v
        if abs(volts) > lim:
            self.clamp_count += 1
            volts = math.copysign(lim, volts)
        q = round(volts / self._lsb) * self._lsb
        return max(-lim, min(lim, q))

    def command_dc(self, volts: float, ramp_s: float = 0.0) -> None:
        """Go to ``volts`` over ``ramp_s`` s (0 or too short: at the slew limit)."""
        if not (math.isfinite(ramp_s) and ramp_s >= 0.0):
            raise ValueError(f"ramp time {ramp_s!r} must be >= 0")
        target = self._level(volts)
        self._park_at = _NO_PARK
        self._saw = self._pending = self._after_ramp = None
        self._stop_requested = False
        self._ramp_to(target, abs(target - self.v) / ramp_s if ramp_s > 0.0 else math.inf)
        self.mode = _DC

    def command_sawtooth(self, amplitude_v: float, frequency_hz: float, rise_fraction: float | None,
                         lease_end: int | float | None = None) -> None:
        """Run the sawtooth generator (parameters apply at the next period boundary) until the
        completed-period count reaches ``lease_end`` (an int, read modulo 128 within +-64 of
        the present count; None = no lease of its own; a whole float is taken as its int,
        anything else is refused with ValueError: hence ``int | float``, which the compiled
        build checks no further)."""
        # (an int, the per-tick case, is checked by its type alone: this runs every coarse tick)
        if lease_end is not None and type(lease_end) is not int and not (
                isinstance(lease_end, (int, float)) and math.isfinite(lease_end) and lease_end == int(lease_end)):
            raise ValueError(f"sawtooth lease end {lease_end!r} is not a whole period count")
        if rise_fraction is None:
            rise_fraction = self._cfg.default_rise_fraction
        if not (math.isfinite(rise_fraction) and 0.0 <= rise_fraction <= 1.0):
            raise ValueError(f"rise fraction {rise_fraction!r} outside [0, 1]")
        if not (math.isfinite(frequency_hz) and (frequency_hz == 0.0 or GENERATOR_MIN_HZ <= frequency_hz
                                                   <= GENERATOR_MAX_HZ)):
            raise ValueError(f"sawtooth frequency {frequency_hz!r} Hz is not 0 or in [{GENERATOR_MIN_HZ:g}, "
                             f"{GENERATOR_MAX_HZ:g}]")
        amplitude = self._level(amplitude_v)
        frequency, rise = float(frequency_hz), float(rise_fraction)
        self._stop_requested = False
        if lease_end is not None:
            done = self.periods_completed
            ahead = (int(lease_end) - done + _LEASE_HALF) % (2 * _LEASE_HALF) - _LEASE_HALF
            saw = self._saw
            running = self.mode is _SAWTOOTH and saw is not None and not saw.parked
            # at or behind the count: the period in progress (if any) finishes, none follows
            self._park_at = done + (ahead if ahead > 0 else (1 if running else 0))
        else:
            self._park_at = _NO_PARK
        if self.mode is _SAWTOOTH:
            saw = self._saw
            if saw is None or saw.parked:
                self._start_period(SawtoothParams(amplitude, frequency, rise))
                return
            # The firmware refreshes its sawtooth lease every tick with the same
            # parameters. Queuing an equal copy of what the next period would run anyway
            # changes nothing (the period would restart with the same rise and fall), so
            # skip building it: this is on the per-tick path of every coarse move.
            nxt = self._pending if self._pending is not None else saw
            if nxt.amplitude_v != amplitude or nxt.frequency_hz != frequency or nxt.rise_fraction != rise:
                self._pending = SawtoothParams(amplitude, frequency, rise)
            return
        params = SawtoothParams(amplitude, frequency, rise)
        if self.v == 0.0:
            self._start_period(params)
        else:
            self._after_ramp = params
            self._ramp_to(0.0, self._cfg.safe_ramp_v_per_s)
            self.mode = _SAFE_RAMP

    def command_stop(self, ramp_rate_v_per_s: float | None = None) -> None:
        """Stop: a sawtooth ends its period at 0 V; a DC level ramps to 0 V at the given
        slope (default: the board's safe slope; never faster than the slew limit)."""
        rate = self._cfg.safe_ramp_v_per_s if ramp_rate_v_per_s is None else ramp_rate_v_per_s
        if not (math.isfinite(rate) and rate > 0.0):
            raise ValueError(f"stop ramp rate {rate!r} must be > 0")
        self._pending = self._after_ramp = None
        if self.mode is _SAWTOOTH and self._saw is not None and not self._saw.parked:
            self._stop_requested = True
            return
        self._saw = None
        self._ramp_to(0.0, rate)
        self.mode = _DC

    def safe_ramp(self) -> None:
        """Abandon whatever runs and ramp to 0 V at the safe slope (watchdog)."""
        self._park_at = _NO_PARK
        self._saw = self._pending = self._after_ramp = None
        self._stop_requested = False
        self._ramp_to(0.0, self._cfg.safe_ramp_v_per_s)
        self.mode = _SAFE_RAMP

    @property
    def sawtooth_active(self) -> bool:
        """True while the generator runs or is about to start (False once ended at 0 V)."""
        if self.mode is _SAWTOOTH:
            return self._saw is not None and not self._saw.parked
        return self._after_ramp is not None

    @property
    def lease_periods_left(self) -> int | None:
        """Periods the generator may still complete (the one in progress included) before
        the last sawtooth command's lease parks it; None without a lease."""
        if self._park_at == _NO_PARK:
            return None
        return max(0, self._park_at - self.periods_completed)

    @property
    def generator(self) -> int:
        """The generator's :class:`~protocol.enums.GeneratorState` value: IDLE (DC, or
        parked at 0 V), PRE_RAMP (a DC level ramping to 0 V before the first period: no
        period runs yet), RUNNING (a period in progress, another follows) or FINISHING (the
        period in progress is the last: a stop was asked). A plain int: read every tick."""
        mode = self.mode
        if mode is _SAWTOOTH:
            saw = self._saw
            if saw is None or saw.parked:
                return _IDLE
            return _FINISHING if self._stop_requested else _RUNNING
        if mode is _SAFE_RAMP and self._after_ramp is not None:
            return _PRE_RAMP
        return _IDLE

    # ----------------------------------------------------------------- waveform
    def _ramp_to(self, target: float, rate: float) -> None:
        rate = min(rate, self._cfg.slew_v_per_s)
        self._target = target
        self._rate = math.copysign(rate, target - self.v) if target != self.v else 0.0

    def _start_period(self, params: SawtoothParams) -> None:
        self.mode = _SAWTOOTH
        if self.periods_completed >= self._park_at and not params.parked:
            # the lease ended before this period could start (a late drive, or the board's
            # own ramp to 0 V took its time): park instead (no period ran: not a pause)
            self._park(counted=False)
            return
        self._saw = params
        self._pending = None
        self._tau = 0.0
        if params.parked:
            self._rise = self._fall = 0.0
            return
        period = 1.0 / params.frequency_hz
        edge_min = abs(params.amplitude_v) / self._cfg.slew_v_per_s
        self._fall = max((1.0 - params.rise_fraction) * period, edge_min)
        self._rise = max(period - self._fall, edge_min)

    def step(self, max_h: float) -> tuple[float, float, float]:
        """Next linear piece, at most ``max_h`` long: (duration s, start V, slope V/s).

        Called once per piece by the board's fused loop, so it works on locals and inlines
        the |output| and |slope| tracking."""
        u0 = self.v
        mode = self.mode
        if mode is _SAWTOOTH:
            saw = self._saw
            if saw is None or saw.parked:  # parked at 0 V
                return max_h, 0.0, 0.0
            amp = saw.amplitude_v
            tau, rise = self._tau, self._rise
            # "left <= max_h", not "max_h < left": a NaN ``left`` (a frequency so low that
            # 1/f overflows) must give a partial piece of max_h, as min(max_h, left) did
            if tau < rise:
                left = rise - tau
                rate = amp / rise
                if left <= max_h:
                    h = left
                    self._tau = rise
                    v = self.v = amp
                else:
                    h = max_h
                    self._tau = tau + h
                    v = self.v = u0 + rate * h
            else:
                fall = self._fall
                left = rise + fall - tau
                rate = -amp / fall
                if left <= max_h:
                    h = left
                    v = self.v = 0.0
                    self._end_period()
                else:
                    h = max_h
                    self._tau = tau + h
                    v = self.v = u0 + rate * h
        else:  # DC or safe ramp
            rate = self._rate
            if rate == 0.0:
                return max_h, u0, 0.0
            left = (self._target - u0) / rate
            if left <= max_h:
                h = left
                v = self.v = self._target
                self._rate = 0.0
                if mode is _SAFE_RAMP:
                    if self._after_ramp is not None:
                        params, self._after_ramp = self._after_ramp, None
                        self._start_period(params)
                    else:
                        self.mode = _DC
            else:
                h = max_h
                v = self.v = u0 + rate * h
        if v > self.max_abs_v or -v > self.max_abs_v:
            self.max_abs_v = abs(v)
        if h > 0.0 and (rate > self.max_abs_rate or -rate > self.max_abs_rate):
            self.max_abs_rate = abs(rate)
        return h, u0, rate

    def _end_period(self) -> None:
        self.periods_completed += 1
        if self._stop_requested:
            self._stop_requested = False
            self._saw = None
            self._target, self._rate = 0.0, 0.0
            self.mode = _DC
        elif self.periods_completed >= self._park_at:
            self._park()
        elif self._pending is not None:
            self._start_period(self._pending)
        else:
            self._tau = 0.0

    def _park(self, counted: bool = True) -> None:
        """The lease has run out: park at 0 V (generator IDLE) until the next command;
        ``counted``: a running sawtooth paused (:attr:`lease_pauses`)."""
        self._park_at = _NO_PARK
        self._saw = self._pending = None
        self._tau = 0.0
        if counted:
            self.lease_pauses += 1

    def take_max_rate(self) -> float:
        """Return and reset :attr:`max_abs_rate` (an instrument for slew measurements)."""
        rate, self.max_abs_rate = self.max_abs_rate, 0.0
        return rate
