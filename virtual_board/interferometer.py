"""Interferometer: position in counts of 1.24 nm with seeded noise and injectable faults.

A reading is round((x + n) / count) with n Gaussian (RMS ``noise_rms_m``). Optional
latency (the reading reports the position of the newest earlier sample at least
``latency_s`` old), dropouts (invalid sample repeating the last counts) and glitches
(a spurious +-``glitch_m`` jump) exercise the firmware's fault handling (SPEC §2.4).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from virtual_board.config import BoardConfig

__all__ = ["Interferometer"]

_BLOCK = 4096


class Interferometer:
    """Seeded sensor model; every random draw comes from its own generator."""

    def __init__(self, config: BoardConfig, seed: int) -> None:
        self._cfg = config
        self._rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), 0x1F2E])))
        self._noise: list[float] = []
        self._history: deque[tuple[float, float]] = deque()
        self._last_counts = 0
        # read once: read() runs every control tick, and most configurations inject no
        # faults, so it can skip their branches with one test
        self._rms = config.noise_rms_m
        self._count = config.count_m
        self._faulty = config.latency_s > 0.0 or config.dropout_probability > 0.0 or config.glitch_probability > 0.0

    def _normal(self) -> float:
        if not self._noise:
            self._noise = self._rng.standard_normal(_BLOCK).tolist()
        return self._noise.pop()

    def read(self, t_s: float, x_m: float) -> tuple[int, bool]:
        """Reading at ``t_s`` (s) of true position ``x_m`` (m): (counts of 1.24 nm, valid)."""
        if not self._faulty:
            if self._rms > 0.0:
                noise = self._noise  # self._normal(), written out: this runs every tick
                if not noise:
                    noise = self._noise = self._rng.standard_normal(_BLOCK).tolist()
                x_m = x_m + self._rms * noise.pop()
            counts = round(x_m / self._count)
            self._last_counts = counts
            return counts, True
        cfg = self._cfg
        if cfg.latency_s > 0.0:
            self._history.append((t_s, x_m))
            while len(self._history) > 1 and self._history[1][0] <= t_s - cfg.latency_s:
                self._history.popleft()
            x_m = self._history[0][1]
        if cfg.dropout_probability > 0.0 and self._rng.random() < cfg.dropout_probability:
            return self._last_counts, False
        x = x_m + (cfg.noise_rms_m * self._normal() if cfg.noise_rms_m > 0.0 else 0.0)
        if cfg.glitch_probability > 0.0 and self._rng.random() < cfg.glitch_probability:
            x += cfg.glitch_m if self._rng.random() < 0.5 else -cfg.glitch_m
        counts = round(x / cfg.count_m)
        self._last_counts = counts
        return counts, True
