"""Phase lock of the wall-clock tick to the board's sample clock (streamed samples).

Why. A streaming board samples on its own fixed clock, at the firmware's tick rate but at a
phase of its own (set when the firmware identified itself: random). Where in the tick a
sample is taken matters to the fine loop. The loop is designed for a sample taken when last
tick's command has just been reached (:mod:`firmware_py.fine`, "Loop delay"): on the stack
that is a sample taken at the tick, or just after it, before this tick's drive has reached
the board (control's ~60 us plus the pty's ~50 us). A sample taken later, in the middle of a
drive's ramp, shows a mixture the delay compensation can only partly undo. Emulated
(``benchmarks/stream_conditions.py`` judged on a 50 us grid, 2 kHz, PI): a 100 nm step
settles in 2.50-2.57 ms with the sample 0-75 us after the tick, 3.0-3.15 ms with it 200-430
us after, 3.3 ms when it arrives just after the next tick (BENCHMARKS.md "The tick locked to
the sample clock"). On the stack the phase changed from run to run, and with it the settle
(2.9-3.7 ms per run at 2 kHz).

How. A microcontroller would start its control interrupt from the converter's data-ready;
here the tick source times each sample's arrival on the board link (:meth:`WallClock.watch
<firmware_py.clocks.WallClock.watch>`: its sleep waits on the link too) and this lock moves
the executive's schedule (:meth:`Executive.shift <firmware_py.executive.Executive.shift>`)
so that the arrival comes ``target_ns`` after the tick's start (default
:data:`TARGET_NS`): after the tick's own work, so that it is timed precisely, and soon
enough that the sample was taken before the tick's drive reached the board. The rate is
the board's and the firmware's both (the same monotonic clock): only the phase is locked,
once after start-up (a whole period takes ``period / max_step`` ticks, 0.125 s at 2 kHz)
and then held against scheduling noise. Each tick moves the schedule by ``gain`` times the
phase error, at most ``max_step_ns`` (1 % of the period by default: no tick interval
changes by more, so the loops' real-time dt stays honest). A sample that arrived while the
tick was still working gives only a bound (it came no later than the tick's end); that bound
moves the schedule only when it is below the target. A tick in which no sample arrived
(a lost one, a board that does not stream) moves nothing.
"""

from __future__ import annotations

__all__ = ["SampleLock", "TARGET_NS", "MAX_TARGET_FRACTION"]

#: where in the tick the sample should arrive (ns after the tick's start): after the tick's
#: work (host_in + control + board_out, 60-100 us idle), before the board took the sample
#: of the next tick; the sample is then taken ~60-90 us after the tick (the pty's latency)
TARGET_NS = 120_000
#: the lock runs only where the target is at most this share of the period: at 2 kHz and
#: slower. At 5 kHz (a 200 us period) most arrivals came in the tick's last 30 us spin or
#: after it, where no wait times them (1,033 of 1,692 ticks timed none), and at 10 kHz the
#: tick's work alone takes most of the period
MAX_TARGET_FRACTION = 0.25


class SampleLock:
    """The phase detector and loop filter (module docstring); pure arithmetic, no clock.

    ``period_ns``: the tick period; ``target_ns``: the wanted arrival, ns after the tick's
    start, in (0, :data:`MAX_TARGET_FRACTION` x period]; ``gain`` in (0, 1]; ``max_step_ns``:
    the largest move per tick (default 1 % of the period, at least 1 ns).
    """

    def __init__(self, period_ns: int, target_ns: int = TARGET_NS, *, gain: float = 0.1,
                 max_step_ns: int | None = None) -> None:
        if period_ns < 1:
            raise ValueError(f"period_ns {period_ns!r} must be >= 1")
        if not 0 < target_ns <= MAX_TARGET_FRACTION * period_ns:
            raise ValueError(f"target_ns {target_ns!r} outside (0, {MAX_TARGET_FRACTION:g} x {period_ns} ns]")
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"gain {gain!r} outside (0, 1]")
        step = max(1, period_ns // 100) if max_step_ns is None else max_step_ns
        if step < 1:
            raise ValueError(f"max_step_ns {max_step_ns!r} must be >= 1")
        self.period_ns = int(period_ns)
        self.target_ns = int(target_ns)
        self.gain = float(gain)
        self.max_step_ns = int(step)
        #: arrivals timed (after the tick's work), bounds (during it), ticks without either
        self.timed = 0
        self.bounded = 0
        self.missing = 0
        #: the schedule's total move (ns, + later), and its sum of |moves|
        self.shifted_ns = 0
        self.moved_ns = 0
        #: the last timed arrival (ns after its tick's start; -1 before the first)
        self.last_phase_ns = -1


    @staticmethod
    def enabled_for(period_ns: int, target_ns: int = TARGET_NS) -> bool:
        """Whether the lock runs at this tick period (module docstring)."""
        return 0 < target_ns <= MAX_TARGET_FRACTION * period_ns

    def update(self, phase_ns: int | None, bound: bool = False) -> int:
        """One tick's observation: the sample arrived ``phase_ns`` after the last tick's
        start (``bound``: no later than that, it came during the tick's work; None: none
        came). Returns the move of the schedule (ns; + later, - earlier)."""
        if phase_ns is None:
            self.missing += 1
            return 0
        if bound:
            self.bounded += 1
            if phase_ns >= self.target_ns:
                return 0  # no later than a point past the target: could be either side
        else:
            self.timed += 1
            self.last_phase_ns = phase_ns
        # arrival later than wanted: the tick comes too early for it, so it moves later
        move = round(self.gain * (phase_ns - self.target_ns))
        lim = self.max_step_ns
        move = lim if move > lim else (-lim if move < -lim else move)
        self.shifted_ns += move
        self.moved_ns += abs(move)
        return move
