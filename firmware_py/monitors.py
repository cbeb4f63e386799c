"""Small stateful monitors the supervisor uses; each takes time as an argument.

* :class:`OnTargetDetector` -- the on-target definition (window + settle time, SPEC §6).
* :class:`RestPositionEstimator` -- where the contact would rest at 0 V: the measured
  position minus the sub-step deflection x_sub estimated from the board's reported
  output voltage through the first-order sub-step model. The coarse loop and the
  hand-over act on this, because during a sawtooth rise the body is displaced by x_sub
  (up to 0.947 nm/V x 150 V = 142 nm) that the next fast edge gives back.
"""

from __future__ import annotations

import math

from firmware_py.feedforward import SubStepModel

__all__ = ["OnTargetDetector", "RestPositionEstimator"]


class OnTargetDetector:
    """|e| filtered by a first-order low-pass (time constant ``filter_s``, 0 = none) must
    stay within ``window_m`` for ``settle_s`` to be on target. Once on target, the flag
    holds until the filtered |e| leaves ``LEAVE_FACTOR`` x the window: the default window
    is 2 counts, and sensor noise (1 nm RMS) plus the 1.24 nm quantum would otherwise
    flicker the flag while the axis holds (a host polling status would read "holding"
    every few samples)."""

    #: hysteresis: an on-target axis is off target only beyond this multiple of the window
    LEAVE_FACTOR = 2.0

    def __init__(self, window_m: float, settle_s: float, filter_s: float) -> None:
        self.window_m = window_m
        self.settle_s = settle_s
        self.filter_s = filter_s
        self.reset()

    def reset(self) -> None:
        """Forget history (a new setpoint)."""
        self._e: float | None = None
        self._t_prev: float | None = None
        self._inside_since: float | None = None
        self.on_target = False
        #: no sample since the last reset (the supervisor resets every coarse tick: it
        #: skips the call when there is nothing to forget)
        self.is_reset = True

    def update(self, t_s: float, error_m: float) -> bool:
        """Feed one error sample at ``t_s``; returns the on-target state."""
        self.is_reset = False
        if self._e is None or self._t_prev is None or self.filter_s <= 0.0:
            self._e = error_m
        else:
            a = math.exp(-max(t_s - self._t_prev, 0.0) / self.filter_s)
            self._e = a * self._e + (1.0 - a) * error_m
        self._t_prev = t_s
        if self.on_target and abs(self._e) <= self.LEAVE_FACTOR * self.window_m:
            return True
        if abs(self._e) <= self.window_m:
            if self._inside_since is None:
                self._inside_since = t_s
            self.on_target = t_s - self._inside_since >= self.settle_s - 1e-12
        else:
            self._inside_since = None
            self.on_target = False
        return self.on_target

    @property
    def filtered_error_m(self) -> float:
        return 0.0 if self._e is None else self._e


class RestPositionEstimator:
    """x_rest = x - x_sub_hat; x_sub_hat follows the model driven by the reported voltage,
    taken as linear between samples (exact for the fine loop's ramps; a sawtooth's fast
    edge is smeared over one tick, which only matters for a tick after each edge)."""

    def __init__(self, model: SubStepModel) -> None:
        self.model = model
        self.x_sub_m = 0.0
        self._v: float | None = None
        self._t: float | None = None

    def update(self, t_s: float, voltage_v: float) -> float:
        """Feed the board voltage at ``t_s``; returns x_sub_hat (m)."""
        v_prev, t_prev = self._v, self._t
        if v_prev is None or t_prev is None:
            self.x_sub_m = self.model.gain_m_per_v * voltage_v  # assume at rest
        else:
            dt = t_s - t_prev
            if dt > 0.0:
                # model.advance(x_sub, v_prev, voltage_v, dt, dt) -- one ramp over dt --
                # inlined: the same expressions as SubStepModel.advance and .ramp
                model = self.model
                p, g = model.pole_rad_s, model.gain_m_per_v
                slope = (voltage_v - v_prev) / dt
                a = math.exp(-p * dt)
                self.x_sub_m = a * self.x_sub_m + g * (v_prev * (1.0 - a) + slope * (dt - (1.0 - a) / p))
        self._v, self._t = voltage_v, t_s
        return self.x_sub_m

    def rest_position(self, position_m: float) -> float:
        return position_m - self.x_sub_m
