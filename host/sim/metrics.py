"""Closed-loop figures of merit, SPEC §6, computed on the board's true body position.

A target's *segment* starts at the setpoint change and lasts until the position has been
inside the on-target window continuously for ``dwell_s`` (then the target is reached), or
until the timeout 2 d / v_max + 50 ms (then it is not). Within a segment:

* settle time: from the setpoint change until |e| enters the window for the last time
  (it stays inside until the segment ends);
* overshoot: the largest excursion past the target in the direction of the move (nm,
  >= 0);
* final error: target - position at the end of the segment (nm);
* move time: setpoint change to settled (= settle time, for a reached target);
* efficiency: (d / v_max) / move time, v_max = alpha x 10 kHz x (150 V - U0) = 1.80 mm/s
  with the chapter's alpha and U0. On a stage that differs from the model the judge uses the
  stage's own alpha and U0 (:func:`v_max_m_per_s`): the speed limit is the stage's, not
  what the firmware believes.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["V_MAX_M_PER_S", "DEFAULT_WINDOW_M", "DEFAULT_DWELL_S", "TargetResult", "SegmentTracker",
           "segment_timeout_s", "v_max_m_per_s"]

#: the chapter's speed limit: alpha x 10 kHz x (150 V - 35 V) (m/s)
V_MAX_M_PER_S = 1.565e-9 * 10_000.0 * (150.0 - 35.0)
#: default on-target window: +-2 interferometer counts (m)
DEFAULT_WINDOW_M = 2 * 1.24e-9
#: default dwell inside the window that ends a segment as reached (s)
DEFAULT_DWELL_S = 5e-3


def v_max_m_per_s(alpha_m_per_v: float, u0_v: float, v_limit_v: float = 150.0) -> float:
    """SPEC §6 speed limit of a stage: alpha x 10 kHz x (150 V - U0) (m/s). A stage that
    can hardly step (U0 near the clamp) is judged against at least a tenth of the
    chapter's limit, so that its segments still end (2 d / v_max stays finite)."""
    return max(alpha_m_per_v * 10_000.0 * (v_limit_v - u0_v), 0.1 * V_MAX_M_PER_S)


def segment_timeout_s(distance_m: float, v_max: float = V_MAX_M_PER_S) -> float:
    """SPEC §6 timeout of a segment: 2 d / v_max + 50 ms (v_max m/s)."""
    return 2.0 * abs(distance_m) / v_max + 0.05


@dataclass(frozen=True)
class TargetResult:
    """One target's figures (lengths nm, times ms)."""

    target_nm: float
    reached: bool
    settle_time_ms: float | None
    overshoot_nm: float
    final_error_nm: float
    move_time_ms: float | None
    efficiency: float | None
    distance_nm: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class SegmentTracker:
    """Streams (t, true position) samples of one segment and decides when it ends."""

    def __init__(self, t0_s: float, start_m: float, target_m: float,
                 window_m: float = DEFAULT_WINDOW_M, dwell_s: float = DEFAULT_DWELL_S,
                 v_max: float = V_MAX_M_PER_S) -> None:
        self.v_max = v_max  #: the stage's speed limit (m/s), for the timeout and the efficiency
        self.t0 = t0_s
        self.start = start_m
        self.target = target_m
        self.window = window_m
        self.dwell = dwell_s
        self.direction = 1.0 if target_m >= start_m else -1.0
        self.timeout = segment_timeout_s(target_m - start_m, v_max)
        self._entered: float | None = None  # time the present stay inside the window began
        self._overshoot = 0.0
        self._last_pos = start_m
        self.done = False
        self.reached = False

    def update(self, t_s: float, position_m: float) -> bool:
        """Feed one sample; returns True once the segment has ended."""
        if self.done:
            return True
        self._last_pos = position_m
        err = self.target - position_m
        past = -err * self.direction
        if past > self._overshoot:
            self._overshoot = past
        if abs(err) <= self.window:
            entered = self._entered
            if entered is None:
                self._entered = entered = t_s
            if t_s - entered >= self.dwell:
                self.done = self.reached = True
                return True
        else:
            self._entered = None
        if t_s - self.t0 >= self.timeout:
            self.done = True
        return self.done

    def result(self) -> TargetResult:
        """The figures of the (ended or running) segment."""
        distance = abs(self.target - self.start)
        settle = (self._entered - self.t0) if (self.reached and self._entered is not None) else None
        eff = None
        if settle is not None and settle > 0.0:
            eff = (distance / self.v_max) / settle
        return TargetResult(
            target_nm=self.target * 1e9,
            reached=self.reached,
            settle_time_ms=None if settle is None else settle * 1e3,
            overshoot_nm=self._overshoot * 1e9,
            final_error_nm=(self.target - self._last_pos) * 1e9,
            move_time_ms=None if settle is None else settle * 1e3,
            efficiency=eff if eff is None or math.isfinite(eff) else None,
            distance_nm=distance * 1e9,
        )
