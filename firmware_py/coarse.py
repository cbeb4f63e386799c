"""Coarse (stepping) laws: U/f and Breguet-Clavel (SPEC §3.3). Gains, the convergence
band and the stability argument are written out in ``docs/coarse_control.md``.

Both map the position error e (m, target - rest position) to the board-generated
sawtooth's signed amplitude (V; the sign is the direction of the slow edge, i.e. of the
motion) and frequency (Hz):

* U/f:  U = sat(K_U e, +-U_max),  f = sat(K_f |e|, f_min, f_max)
* Breguet-Clavel:  U = sgn(e) A,  f = sat(K_f |e|, f_min, f_max)

With the step law (1.18) each period moves the contact alpha (|U| - U0) (alpha =
1.565 nm/V, U0 = 35 V). Defaults: K_U = 4e8 V/m (alpha K_U = 0.63 < 1: a step never
overshoots; band U0/K_U = 87.5 nm, inside the 120 nm hand-over window), K_f = 1e10 Hz/m
(f_max = 10 kHz from |e| >= 1 um), A = 150 V.
``f_min`` floors the frequency while stepping so a parameter update (latched by the board
at the next period boundary) never waits longer than 1/f_min.

The laws are pure functions of the error: they hold no state and read no clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from firmware_py.board_port import GEN_FINISHING, GEN_IDLE, GEN_RUNNING, DriveSawtooth
from protocol.enums import CoarseLaw

__all__ = ["SawtoothCommand", "CoarseConfig", "uf_law", "bc_law", "coarse_command", "law_function", "step_prediction",
           "planned_last_step", "full_step_m", "leased_sawtooth", "MAX_LEASE"]

#: the longest lease a drive states (periods): the board reads DRIVE_SAWTOOTH's 7-bit
#: lease_end within +-64 of its count, less one for the period in progress
MAX_LEASE = 62


@dataclass(slots=True)  # not frozen: built every coarse tick (frozen costs 5x); treat as immutable
class SawtoothCommand:
    """Signed amplitude (V) and frequency (Hz) for the board's sawtooth generator."""

    amplitude_v: float
    frequency_hz: float


@dataclass(frozen=True, slots=True)
class CoarseConfig:
    """Coarse-loop settings, from the parameter table (units as there)."""

    law: CoarseLaw = CoarseLaw.UF
    ku_v_per_m: float = 4.0e8
    kf_hz_per_m: float = 1.0e10
    f_min_hz: float = 200.0
    f_max_hz: float = 10_000.0
    bc_amplitude_v: float = 150.0
    u_max_v: float = 150.0
    rise_fraction: float = 1.0
    u0_v: float = 35.0
    alpha_m_per_v: float = 1.565e-9


# the frequency law f = sat(K_f |e|, f_min, f_max) is written out in both laws (one call
# fewer per coarse tick)


def uf_law(error_m: float, cfg: CoarseConfig) -> SawtoothCommand:
    """U/f: amplitude and frequency both proportional to the error, saturated."""
    # max(lo, min(hi, x)) written out (the same result for every x, NaN included: min and
    # max keep their first argument unless the second compares smaller / larger); the
    # builtins parse keyword arguments on every call, and this runs every coarse tick
    hi = cfg.u_max_v
    u = cfg.ku_v_per_m * error_m
    u = u if u < hi else hi
    u = u if u > -hi else -hi
    if u == 0.0:
        return SawtoothCommand(u, 0.0)
    f = cfg.kf_hz_per_m * abs(error_m)
    f_min = cfg.f_min_hz
    f = f if f > f_min else f_min
    f_max = cfg.f_max_hz
    return SawtoothCommand(u, f if f < f_max else f_max)


def bc_law(error_m: float, cfg: CoarseConfig) -> SawtoothCommand:
    """Breguet-Clavel: frequency proportional to the error, amplitude constant."""
    if error_m == 0.0:
        return SawtoothCommand(0.0, 0.0)
    amp = min(cfg.bc_amplitude_v, cfg.u_max_v)
    return SawtoothCommand(math.copysign(amp, error_m),
                           min(cfg.f_max_hz, max(cfg.f_min_hz, cfg.kf_hz_per_m * abs(error_m))))


def coarse_command(error_m: float, cfg: CoarseConfig) -> SawtoothCommand:
    """The selected law's command for ``error_m``."""
    return law_function(cfg.law)(error_m, cfg)


def law_function(law: CoarseLaw) -> Callable[[float, CoarseConfig], SawtoothCommand]:
    """The law function of ``law`` (:func:`uf_law` or :func:`bc_law`), for callers that
    resolve it once rather than on every command."""
    return bc_law if law == CoarseLaw.BC else uf_law


def step_prediction(command: SawtoothCommand, alpha_m_per_v: float, u0_v: float) -> float:
    """Nominal signed step of one period of ``command`` by (1.18), m (0 inside the dead zone)."""
    return math.copysign(alpha_m_per_v * max(abs(command.amplitude_v) - u0_v, 0.0), command.amplitude_v)


def planned_last_step(error_m: float, command: SawtoothCommand, cfg: CoarseConfig) -> SawtoothCommand:
    """The last step, planned by (1.18): within one full step of the target (|e| <=
    alpha (U_max - U0)), one period of U = sgn(e) (U0 + |e| / alpha) steps the remaining
    distance, so that fine starts next to the target at 0 V, mid-stroke, with reach on both
    sides (the U/f law alone ends 87-120 nm short: at the end of fine's stroke). Farther
    away, or for a zero error, ``command`` (the law's) is returned as it is; the frequency
    is the law's either way."""
    e = abs(error_m)
    if e == 0.0 or e > full_step_m(cfg):
        return command
    return SawtoothCommand(math.copysign(cfg.u0_v + e / cfg.alpha_m_per_v, error_m), command.frequency_hz)


def full_step_m(cfg: CoarseConfig) -> float:
    """The longest step of the model, alpha (U_max - U0) (m; 180 nm by default): within it
    :func:`planned_last_step` plans the last period."""
    return cfg.alpha_m_per_v * max(0.0, cfg.u_max_v - cfg.u0_v)


def leased_sawtooth(prev: object, amplitude_v: float, frequency_hz: float, rise_fraction: float,
                    periods_needed: float, horizon_s: float, periods: int, generator: int) -> DriveSawtooth:
    """A sawtooth drive with a lease of its own (PROTOCOL.md "Drive lease, per drive"): as
    many periods as run in ``horizon_s`` (s) at ``frequency_hz``, never more than
    ``periods_needed`` (the distance still to go over the step: the board cannot run a
    stalled firmware's drive past it), at least 1 and at most :data:`MAX_LEASE`. The end is
    absolute, counted from ``periods`` (the completed-period count of the sample the plan is
    made from; +1 while ``generator`` is RUNNING or FINISHING: the period in progress
    completes whatever is sent now), so the periods that run while the drive travels to the
    board count against it, and a drive planned from a stale sample cannot extend stepping.

    Returns ``prev`` itself when it is such a drive with the same parameters whose end still
    lies within this plan with at least half of it left, and the generator is not parked
    (IDLE) at a lease's end: drives are never modified once built, and the board port
    refreshes an unchanged object every 1 ms, so far from the target most ticks build
    nothing; a new object is sent at once."""
    n = periods_needed
    horizon = frequency_hz * horizon_s
    if horizon < n:
        n = horizon
    n_lease = 1 if n < 1.0 else (MAX_LEASE if n >= MAX_LEASE else int(n))
    base = periods + 1 if generator in (GEN_RUNNING, GEN_FINISHING) else periods
    if (type(prev) is DriveSawtooth and prev.amplitude_v == amplitude_v and prev.frequency_hz == frequency_hz
            and prev.rise_fraction == rise_fraction and generator != GEN_IDLE and prev.lease_end is not None
            and base + (n_lease + 1) // 2 <= prev.lease_end <= base + n_lease):
        return prev
    return DriveSawtooth(amplitude_v, frequency_hz, rise_fraction, base + n_lease)
