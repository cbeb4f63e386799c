"""A simple fake driver board for the firmware's unit tests (not the virtual board).

Plant: first-order x_sub' = p (g U - x_sub), g = 0.947 nm/V, p = 5,132 rad/s, integrated
exactly over linear voltage pieces. DC commands ramp from the present output over
``ramp_s`` (0: at the 2.5e7 V/s slew). Sawtooth (rise fraction 1): a linear rise over the
period, an instantaneous fall to 0 V that slips the contact by alpha (|U| - U0) (times an
optional friction factor) in the direction of the rise; parameters latch at period
boundaries; starting from a DC level the fake first ramps to 0 V at 1e6 V/s; a stop ends
the sawtooth at the end of its period. Any DC piece steeper than 1.7e6 V/s counts as a
slip event. Interferometer: counts of 1.24 nm with seeded Gaussian noise.
Fault injection: ``timeouts`` (exchange indices that raise TimeoutError) and ``invalid``
(indices whose sample is invalid).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from firmware_py.board_port import (
    COUNT_M,
    GEN_FINISHING,
    GEN_IDLE,
    GEN_PRE_RAMP,
    GEN_RUNNING,
    BoardPort,
    BoardSample,
    Drive,
    DriveDC,
    DriveSawtooth,
    DriveStop,
)

G = 0.947e-9
P = 5_132.0
ALPHA = 1.565e-9
U0 = 35.0
STICK = 1.7e6
SLEW = 2.5e7
VMAX = 150.0


@dataclass
class _Saw:
    amp: float
    freq: float


class FakeBoard(BoardPort):
    """See the module docstring. ``log`` keeps (t, voltage, sawtooth_active, drive) per exchange."""

    def __init__(self, noise_m: float = 0.0, seed: int = 0, friction: float = 0.0) -> None:
        self.t = 0.0
        self.v = 0.0
        self.x_sub = 0.0
        self.w = 0.0
        self.slips = 0
        self.periods = 0  # sawtooth periods completed
        self.faults_cleared = 0  # clear_faults() calls
        self.noise_m = noise_m
        self.friction = friction
        self._rng = random.Random(seed)
        self._dc_target = 0.0
        self._dc_rate = 0.0
        self._edge = False
        self._mode = "dc"  # dc | to_saw | saw
        self._saw: _Saw | None = None
        self._pending: _Saw | None = None
        self._stop = False
        self._tau = 0.0
        self.n = 0
        self.timeouts: set[int] = set()
        self.invalid: set[int] = set()
        self.log: list[tuple[float, float, bool, Drive | None]] = []
        self.pieces: list[tuple[float, float, float, float]] = []  # (t0, h, v0, rate)
        self.max_abs_v = 0.0

    # ------------------------------------------------------------------ commands
    def _apply(self, d: Drive | None) -> None:
        if isinstance(d, DriveDC):
            target = max(-VMAX, min(VMAX, d.volts))
            self._saw = self._pending = None
            self._stop = False
            self._mode = "dc"
            rate = abs(target - self.v) / d.ramp_s if d.ramp_s > 0.0 else SLEW
            self._ramp(target, min(rate, SLEW))
        elif isinstance(d, DriveSawtooth):
            s = _Saw(max(-VMAX, min(VMAX, d.amplitude_v)), d.frequency_hz)
            self._stop = False
            if self._mode == "saw" and self._saw is not None:
                self._pending = s
            elif self.v == 0.0:
                self._start(s)
            else:
                self._pending = s
                self._mode = "to_saw"
                self._ramp(0.0, 1.0e6)
        elif isinstance(d, DriveStop):
            if self._mode == "saw" and self._saw is not None:
                self._stop = True
            else:
                self._mode = "dc"
                self._pending = None
                self._ramp(0.0, min(d.ramp_rate_v_per_s, SLEW))

    def _ramp(self, target: float, rate: float) -> None:
        self._dc_target = target
        self._dc_rate = math.copysign(rate, target - self.v) if target != self.v else 0.0

    def _start(self, s: _Saw) -> None:
        self._pending = None
        if s.freq <= 0.0 or s.amp == 0.0:
            self._mode, self._saw = "dc", None
            return
        self._mode, self._saw, self._tau = "saw", s, 0.0

    # ------------------------------------------------------------------ physics
    def _piece(self, h: float, rate: float) -> None:
        a = math.exp(-P * h)
        self.x_sub = a * self.x_sub + G * (self.v * (1.0 - a) + rate * (h - (1.0 - a) / P))
        self.pieces.append((self.t, h, self.v, rate))
        self.t += h
        self.v += rate * h
        self.max_abs_v = max(self.max_abs_v, abs(self.v))

    def _advance(self, t_end: float) -> None:
        while self.t < t_end - 1e-15:
            left = t_end - self.t
            if self._mode == "saw" and self._saw is not None:
                period = 1.0 / self._saw.freq
                rate = self._saw.amp / period
                h = min(left, period - self._tau)
                self._piece(h, rate)
                self._tau += h
                if self._tau >= period - 1e-15:
                    swing = abs(self.v)
                    factor = 1.0 + self.friction * math.sin(2 * math.pi * self.w / 1e-6)
                    self.w += math.copysign(ALPHA * max(swing - U0, 0.0) * factor, self._saw.amp)
                    self.slips += 1
                    self.periods += 1
                    self.v = 0.0
                    if self._stop:
                        self._stop, self._saw, self._mode = False, None, "dc"
                        self._dc_rate = 0.0
                    elif self._pending is not None:
                        self._start(self._pending)
                    else:
                        self._tau = 0.0
                continue
            if self._dc_rate == 0.0:
                self._piece(left, 0.0)
                self._edge = False
                continue
            to_target = (self._dc_target - self.v) / self._dc_rate
            h = min(left, to_target)
            if abs(self._dc_rate) > STICK and not self._edge:
                self.slips += 1
                self._edge = True
            elif abs(self._dc_rate) <= STICK:
                self._edge = False
            self._piece(h, self._dc_rate)
            if h >= to_target:
                self.v = self._dc_target
                self._dc_rate = 0.0
                if self._mode == "to_saw" and self._pending is not None:
                    self._start(self._pending)

    @property
    def sawtooth_active(self) -> bool:
        return (self._mode == "saw" and self._saw is not None) or self._mode == "to_saw"

    def clear_faults(self) -> None:
        self.faults_cleared += 1

    @property
    def generator(self) -> int:
        """GeneratorState value, as BOARD_SAMPLE reports it."""
        if self._mode == "to_saw":
            return GEN_PRE_RAMP
        if self._mode == "saw" and self._saw is not None:
            return GEN_FINISHING if self._stop else GEN_RUNNING
        return GEN_IDLE

    @property
    def position(self) -> float:
        return self.w + self.x_sub

    def exchange(self, t_s: float, drive: Drive | None) -> BoardSample:
        i = self.n
        self.n += 1
        if i in self.timeouts:
            raise TimeoutError("fake board: no answer")
        self._apply(drive)
        self._advance(t_s)
        self.log.append((t_s, self.v, self.sawtooth_active, drive))
        noise = self._rng.gauss(0.0, self.noise_m) if self.noise_m > 0.0 else 0.0
        counts = round((self.position + noise) / COUNT_M)
        return BoardSample(t_s, counts, i not in self.invalid, self.v, self.periods, self.generator, 0, self.slips)


# ---------------------------------------------------------------------- the fake's own tests
def test_fake_dc_gain_and_pole() -> None:
    b = FakeBoard()
    b.exchange(0.0, None)
    b.exchange(1e-3, DriveDC(100.0, 100e-6))  # 1e6 V/s: sticks
    b.exchange(10e-3, None)
    assert b.slips == 0
    assert math.isclose(b.x_sub, 94.7e-9, rel_tol=1e-6)


def test_fake_sawtooth_steps_alpha_u_minus_u0() -> None:
    b = FakeBoard()
    b.exchange(0.0, None)
    b.exchange(1e-9, DriveSawtooth(150.0, 1000.0))
    b.exchange(10e-3 + 1e-9, None)
    assert b.slips == 10
    assert math.isclose(b.w, 10 * ALPHA * 115.0, rel_tol=1e-9)
