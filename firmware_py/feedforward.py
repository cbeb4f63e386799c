"""Model-based feedforward for the 2-DOF fine controller (SPEC §3.2, issue 4 notes).

The model is the plant's dominant pole only: x_sub' = p (g U - x_sub), g = 0.947 nm/V,
p = 5,132 rad/s (817 Hz, tau = 195 us) by default (``fine.model_gain``,
``fine.model_pole``). The other poles (-194,086 rad/s and the 203 kHz pair) are 40x and
250x faster; they add ~5 us of lag the feedback loop absorbs.

Exactness. The board reconstructs each DC command as a linear ramp over the tick
(``ramp_s`` = tick period), so the voltage between tick instants is piecewise linear and
the model below integrates it exactly (no discretisation error for that waveform).

Profile (the inversion). For a setpoint change the planner chooses tick-grid voltage
samples u_1..u_N of the shape *rise - hold - fall*: linear from the present u_0 to a level
U_h over n1 ticks, hold U_h for nh ticks, linear to the static voltage U_ss = target / g
over n3 ticks. With y = x_sub - g U, y' = -p y - g U', so the model reaches the target at
rest at t_N = N T (x_sub = g U_ss with U = U_ss held afterwards) iff

    e^{-p t_N} y_0 = (g / p) * sum_i s_i (e^{-p (t_N - b_i)} - e^{-p (t_N - a_i)})

over the ramp segments [a_i, b_i] with slopes s_i. That is linear in U_h, so for each
(n1, nh, n3) U_h has a closed form; the planner takes the smallest N for which some split
respects |U'| <= ``fine.ff_rate_fraction`` x ``fine.rate_limit`` and
|U| <= ``fine.ff_voltage_limit`` (the remainder is headroom for the PI), preferring the
smallest overshoot |U_h - U_ss|. A 100 nm step from rest at 20 kHz: N = 8 ticks (400 us),
rise to 135 V in 3 ticks, hold, fall to 105.6 V: x_sub reaches 100 nm at 400 us at rest.
If U_ss itself is outside the voltage limit (target beyond the fine reach) the profile is
a rate-limited ramp to the limit; the unreachable remainder is left to the feedback
(which then saturates: the supervisor's cue to hand back to coarse mode).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["SubStepModel", "plan_profile"]


@dataclass(frozen=True, slots=True)
class SubStepModel:
    """First-order sub-step model: gain ``gain_m_per_v`` (m/V) and pole ``-pole_rad_s``."""

    gain_m_per_v: float
    pole_rad_s: float

    def __post_init__(self) -> None:
        if not (self.gain_m_per_v > 0.0 and self.pole_rad_s > 0.0):
            raise ValueError("model gain and pole must be > 0")

    def ramp(self, m: float, u_start: float, slope: float, dt_s: float) -> float:
        """x_sub after ``dt_s`` s of a voltage ``u_start + slope * t`` from state ``m`` (m)."""
        if dt_s <= 0.0:
            return m
        p, g = self.pole_rad_s, self.gain_m_per_v
        a = math.exp(-p * dt_s)
        return a * m + g * (u_start * (1.0 - a) + slope * (dt_s - (1.0 - a) / p))

    def advance(self, m: float, u_start: float, u_end: float, ramp_s: float, dt_s: float) -> tuple[float, float]:
        """Advance over ``dt_s`` while the voltage ramps linearly from ``u_start`` to ``u_end``
        over ``ramp_s`` (0 = a jump) and then holds. Returns (x_sub m, voltage at dt_s V)."""
        if dt_s <= 0.0:
            return m, u_start
        if ramp_s <= 0.0:
            return self.ramp(m, u_end, 0.0, dt_s), u_end
        slope = (u_end - u_start) / ramp_s
        if dt_s <= ramp_s:
            return self.ramp(m, u_start, slope, dt_s), u_start + slope * dt_s
        m = self.ramp(m, u_start, slope, ramp_s)
        return self.ramp(m, u_end, 0.0, dt_s - ramp_s), u_end


def _fallback(u0: float, u_final: float, step_v: float) -> tuple[float, ...]:
    n = max(1, math.ceil(abs(u_final - u0) / step_v - 1e-9)) if step_v > 0.0 else 1
    return tuple(u0 + (u_final - u0) * (j / n) for j in range(1, n + 1))


def plan_profile(
    model: SubStepModel,
    u0_v: float,
    m0_m: float,
    target_m: float,
    tick_s: float,
    rate_v_per_s: float,
    v_max: float,
    max_ticks: int = 100,
) -> tuple[tuple[float, ...], bool]:
    """Plan the feedforward voltage samples for a move of the model from (``m0_m``, ``u0_v``)
    to rest at ``target_m`` (both x_sub, m, in the model's frame).

    Returns ``(samples, exact)``: ``samples[j]`` is the voltage to reach at the end of tick
    j+1 (each ramped over one tick); ``exact`` is False for the fallback ramp (target beyond
    ``v_max`` or not reachable within ``max_ticks``). Every sample satisfies |u| <= v_max and
    |u_{j+1} - u_j| <= ``rate_v_per_s`` x ``tick_s`` (to 1e-9 relative).
    """
    if not (tick_s > 0.0 and rate_v_per_s > 0.0 and v_max >= 0.0 and max_ticks >= 1):
        raise ValueError("plan_profile: tick, rate and max_ticks must be > 0, v_max >= 0")
    g, p = model.gain_m_per_v, model.pole_rad_s
    u_ss = target_m / g
    step_v = rate_v_per_s * tick_s
    tol = 1e-9 * max(1.0, step_v)
    if abs(u_ss) > v_max:
        return _fallback(u0_v, math.copysign(v_max, u_ss), step_v), False
    y0 = m0_m - g * u0_v
    if abs(y0) < 1e-15 and abs(u_ss - u0_v) < 1e-9:
        return (), True
    # Plain floats, not numpy: this runs in the firmware's tick at every 2-DOF setpoint, where
    # numpy's first import stalled the loop ~0.2 s and its per-array overhead cost 165-300 us
    # a plan at 2-5 kHz (BENCHMARKS.md, "One round trip per move, ..., the planner without
    # numpy"). The search is the same: the smallest N, then the (n1, nh) of least
    # |U_h - U_ss|, the first such in n1-major order on a tie.
    v_lim = v_max + tol
    fall_b: list[float] = [0.0]  # b(n3) = (1 - e^{-p n3 T}) / (n3 T), by n3
    best: tuple[float, int, int, int] | None = None
    for n in range(2, max_ticks + 1):
        t_n = n * tick_s
        e_n = math.exp(-p * t_n)
        c = p * y0 * e_n / g
        while len(fall_b) < n:
            t3 = len(fall_b) * tick_s
            fall_b.append((1.0 - math.exp(-p * t3)) / t3)
        best_cost = math.inf
        for k1 in range(1, n):
            t1 = k1 * tick_s
            a = (math.exp(-p * (t_n - t1)) - e_n) / t1
            rise_room = rate_v_per_s * t1 + tol
            base = c + u0_v * a
            for k3 in range(n - k1, 0, -1):  # hold kh = n - k1 - k3 from 0 up
                b = fall_b[k3]
                den = a - b
                if den == 0.0:
                    continue
                u_h = (base - u_ss * b) / den
                cost = abs(u_h - u_ss)
                if (cost < best_cost and abs(u_h - u0_v) <= rise_room
                        and cost <= rate_v_per_s * (k3 * tick_s) + tol and abs(u_h) <= v_lim):
                    best_cost = cost
                    best = (u_h, k1, n - k1 - k3, k3)
        if best is not None:
            break
    if best is None:
        return _fallback(u0_v, u_ss, step_v), False
    u_h, k1, kh, k3 = best
    u_h = max(-v_max, min(v_max, u_h))
    rise = [u0_v + (u_h - u0_v) * (j / k1) for j in range(1, k1 + 1)]
    hold = [u_h] * kh
    fall = [u_h + (u_ss - u_h) * (j / k3) for j in range(1, k3 + 1)]
    return tuple(rise + hold + fall), True
