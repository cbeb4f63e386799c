"""The reference mark and the power-up position: an index channel on the sample.

This is the board's part of referencing (homing), written as the SPEC would have it.

§2.6 Reference mark and power-up position
------------------------------------------

*Frames.* The stage has its own coordinate, the **stage frame** (m): the reference mark
sits at ``BoardConfig.reference_mark_m`` in it (default 0). The interferometer is relative:
it counts from wherever the stage was at power-up, the **power-up position**
``x_powerup`` = ``powerup_m`` + a uniform draw in +-``powerup_span_m`` / 2 (default
+-0.5 mm), one draw per board seed from its own generator (``SeedSequence([seed, 0x1DE8])``),
so no other seeded stream (noise, friction) changes and two seeds give two power-up
positions. A span of 0 gives exactly ``powerup_m``. So

    counts = round((x_stage - x_powerup + noise) / 1.24 nm),    x_stage - x_powerup = w + x_sub,

which is exactly what the board computed before the mark existed: the plant's state
starts at rest (w = 0, x_sub = 0) at power-up. The friction map is drawn along w, i.e.
relative to the power-up position; with the power-up position itself drawn from the seed,
that is a seeded map of the stage like any other.

Named frames of the ground truth (:data:`TRUTH_FRAMES`, :func:`frame_origins`), each the
true body position minus the frame's origin, all in m:

* ``powerup`` -- relative to the power-up position: the frame of the raw interferometer
  and of a firmware that has not referenced (the default of every judge);
* ``stage`` -- the stage frame;
* ``mark`` -- relative to the reference mark: the frame of a firmware that has referenced
  (its zero is the mark).

*Index channel.* Like the index output of an encoder or interferometer, the board latches
the interferometer count at which the body crossed the mark, in either direction, and counts
the crossings. The crossing is decided on the true position alone (the board never knows
what the controller is doing, SPEC §2.2), at each reading (every ADVANCE: every tick), from
the side of the mark the body is on: a back-and-forth between two readings is no crossing
(the body is on the side it was), as a sampled index input would see it. The latched count
is the count of the mark itself, ``round((x_mark - x_powerup + n) / 1.24 nm)`` with n one
draw of the interferometer's noise (RMS ``noise_rms_m``) from the index channel's own
generator: the zero does not depend on the step size or on when the crossing was seen.

On the wire (PROTOCOL.md): ``BOARD_SAMPLE.index`` is the low bit of the crossing counter
(it toggles at each crossing: one bit on the per-tick sample), and ``BOARD_INDEX``, the
third reply to ``GET_BOARD_STATUS``, carries the 32-bit crossing counter and the latched
count. A firmware that sees the bit toggle asks for ``BOARD_INDEX`` and zeroes on
``latched``.
"""

from __future__ import annotations

import numpy as np

from virtual_board.config import BoardConfig

__all__ = ["IndexChannel", "powerup_position", "frame_origins", "TRUTH_FRAMES"]

#: the named frames of the ground truth (see the module docstring)
TRUTH_FRAMES = ("powerup", "stage", "mark")

_SEED_TAG = 0x1DE8  # the index channel's generator: SeedSequence([seed, _SEED_TAG])


def _rng(seed: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), _SEED_TAG])))


def _draw_powerup(config: BoardConfig, rng: np.random.Generator) -> float:
    return config.powerup_m + config.powerup_span_m * (float(rng.random()) - 0.5)


def powerup_position(config: BoardConfig, seed: int) -> float:
    """The power-up position in the stage frame (m): ``powerup_m`` plus a uniform draw in
    +-``powerup_span_m`` / 2 for board seed ``seed`` (the first draw of the index generator)."""
    return _draw_powerup(config, _rng(seed))


def frame_origins(powerup_m: float, mark_m: float) -> dict[str, float]:
    """Origin of every frame of :data:`TRUTH_FRAMES` in the power-up frame (m), for a
    power-up position ``powerup_m`` and a mark at ``mark_m`` (both stage frame, m): a true
    position in frame F is the power-up-frame position minus ``origins[F]``."""
    return {"powerup": 0.0, "stage": -powerup_m, "mark": mark_m - powerup_m}


class IndexChannel:
    """The mark's index channel of one board (see the module docstring).

    ``mark_m``: the mark in the power-up frame (m), what the board compares the true
    position with; ``beyond``: the body is at or past it (x >= mark_m); ``crossings``: the
    crossings since power-up; ``latched``: the count latched at the last one (0 before)."""

    __slots__ = ("powerup_m", "reference_m", "mark_m", "beyond", "crossings", "latched", "_rng", "_noise_m",
                 "_count_m")

    def __init__(self, config: BoardConfig, seed: int) -> None:
        self._rng = _rng(seed)
        self.powerup_m = _draw_powerup(config, self._rng)  # the first draw, as powerup_position
        self.reference_m = config.reference_mark_m
        self.mark_m = config.reference_mark_m - self.powerup_m
        self.beyond = self.mark_m <= 0.0  # at power-up the body is at 0 in its own frame
        self.crossings = 0
        self.latched = 0
        self._noise_m = config.noise_rms_m
        self._count_m = config.count_m

    def cross(self, x_m: float) -> None:
        """The body, now at ``x_m`` (m, power-up frame), is on the other side of the mark
        than at the last reading: count it and latch the mark's count."""
        self.beyond = x_m >= self.mark_m
        self.crossings += 1
        noise = self._noise_m * float(self._rng.standard_normal()) if self._noise_m > 0.0 else 0.0
        self.latched = round((self.mark_m + noise) / self._count_m)

    def origins(self) -> dict[str, float]:
        """:func:`frame_origins` of this board."""
        return frame_origins(self.powerup_m, self.reference_m)
