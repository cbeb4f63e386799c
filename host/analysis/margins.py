"""Stability margins of the fine PI loop, continuous and sampled.

Continuous: ``L(jw) = Kp (1 + Ki/jw) G(jw)`` (:func:`host.analysis.loop_models.loop_response`).
Sampled: ``L(e^{jwT}) = C(z) P(z)`` on the unit circle, ``0 < w <= pi/T``, with the
firmware's Tustin PI and the one-tick-ramp plant
(:func:`host.analysis.loop_models.discrete_loop_response`).

Method. A dense frequency sweep (log grid plus a fine linear grid across the lightly
damped 203 kHz resonance, folded below Nyquist when sampled) finds the sign changes of
``log|L|`` (gain crossovers) and of ``Im L`` with ``Re L < 0`` where the unwrapped phase
passes ``-180 - n 360`` deg (phase crossovers); each is refined with Brent's method. A
phase crossover exactly at Nyquist (``z = -1``) is included. Stability comes separately,
from the closed-loop poles. All margins are for the linear loop: the rate limiter, the
clamp and the anti-windup enter only the step simulations (:mod:`host.analysis.step_sim`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.optimize import brentq

from host.analysis.loop_models import (
    PiMethod,
    check_gains,
    continuous_closed_loop_poles,
    discrete_closed_loop_poles,
    discrete_loop_response,
    discretise_plant,
    loop_response,
    plant_eigenvalues,
)

__all__ = ["Margins", "continuous_margins", "discrete_margins"]


@dataclass(frozen=True, slots=True)
class Margins:
    """Stability margins of one loop.

    ``phase_margin_deg``: the smallest phase margin over all gain crossovers (180 deg plus the
    continuously unwrapped loop phase there; inf without a crossover). ``gain_margin_db``:
    at the phase crossover nearest to instability (smallest |GM|, as python-control
    picks it), ``-20 log10 |L|``; positive means the gain may rise by that much (inf without
    a phase crossover). ``crossover_rad_s`` / ``phase_crossover_rad_s``: where those are
    (rad/s; NaN if absent). ``stable``: from the closed-loop poles (continuous: eigenvalues
    in the open left half-plane; discrete: inside the unit circle). ``tick_hz``: None for the
    continuous loop. ``n_gain_crossovers``: how many times |L| crosses 1.
    """

    phase_margin_deg: float
    gain_margin_db: float
    crossover_rad_s: float
    phase_crossover_rad_s: float
    stable: bool
    tick_hz: float | None = None
    n_gain_crossovers: int = 1

    @property
    def crossover_hz(self) -> float:
        """Gain-crossover frequency (Hz)."""
        return self.crossover_rad_s / (2.0 * math.pi)

    @property
    def phase_crossover_hz(self) -> float:
        """Phase-crossover frequency (Hz)."""
        return self.phase_crossover_rad_s / (2.0 * math.pi)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready dict (inf/NaN become None), with the Hz forms added."""
        out: dict[str, Any] = {}
        for key, value in asdict(self).items():
            out[key] = _finite(value) if isinstance(value, float) else value
        out["crossover_hz"] = _finite(self.crossover_hz)
        out["phase_crossover_hz"] = _finite(self.phase_crossover_hz)
        return out


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _wrap_deg(x: float) -> float:
    """Wrap an angle to (-180, 180] degrees."""
    return 180.0 - ((180.0 - x) % 360.0)


def _margins_on_grid(
    f: Callable[[np.ndarray], np.ndarray], w: np.ndarray, *, nyquist_rad_s: float | None
) -> tuple[float, float, float, float, int]:
    """Margins of the loop ``f(w) -> L`` sampled on the sorted grid ``w`` (rad/s).

    Returns (pm_deg, gm_db, w_gain_crossover, w_phase_crossover, n_gain_crossovers)."""
    lw = f(w)
    mag = np.log(np.abs(lw))
    phase = np.degrees(np.unwrap(np.angle(lw)))

    def at(x: float) -> complex:
        return complex(f(np.array([x]))[0])

    def phase_at(wx: float, i: int) -> float:
        """Unwrapped phase at ``wx`` between grid points i and i+1."""
        ang = math.degrees(np.angle(at(wx)))
        return float(phase[i] + _wrap_deg(ang - phase[i]))

    pms: list[tuple[float, float]] = []
    for i in np.nonzero(np.sign(mag[:-1]) != np.sign(mag[1:]))[0]:
        if mag[i] == 0.0:
            wc = float(w[i])
        else:
            wc = brentq(lambda x: math.log(abs(at(x))), w[i], w[i + 1], xtol=1e-12, rtol=1e-12)
        pms.append((180.0 + phase_at(wc, int(i)), wc))

    def im(x: float) -> float:
        return at(x).imag

    gms: list[tuple[float, float]] = []
    band = np.floor((phase + 180.0) / 360.0)  # phase crosses -180 - 360 n where band changes
    for i in np.nonzero(band[:-1] != band[1:])[0]:
        # the crossing of -180 mod 360 (not of 0 mod 360): Im L changes sign with Re L < 0
        if np.sign(im(w[i])) == np.sign(im(w[i + 1])):
            continue
        wp = brentq(im, w[i], w[i + 1], xtol=1e-12, rtol=1e-12)
        lp = at(wp)
        if lp.real < 0.0:
            gms.append((-20.0 * math.log10(abs(lp)), wp))
    if nyquist_rad_s is not None:
        ln = at(nyquist_rad_s)
        if ln.real < 0.0:
            gms.append((-20.0 * math.log10(abs(ln)), nyquist_rad_s))

    if pms:
        pm, wc = min(pms)
    else:  # no crossover: infinite margin if |L| < 1 throughout, undefined if |L| > 1
        pm, wc = (math.inf if mag[-1] < 0.0 else math.nan), math.nan
    gm, wp = min(gms, key=lambda g: abs(g[0])) if gms else (math.inf, math.nan)
    return pm, gm, wc, wp, len(pms)


def _resonance_grid(lam: np.ndarray, w_max: float, fold_t: float | None) -> list[np.ndarray]:
    """Fine linear grids across each lightly damped mode (folded to [0, pi/T] if sampled)."""
    out: list[np.ndarray] = []
    for x in lam:
        sigma, wd = abs(x.real), abs(x.imag)
        if wd == 0.0 or sigma > 0.2 * wd:
            continue
        if fold_t is not None:
            if sigma * fold_t > 0.5:
                continue
            wd = abs(((wd * fold_t + math.pi) % (2.0 * math.pi)) - math.pi) / fold_t
        lo, hi = max(wd - 60.0 * sigma, 1e-3), min(wd + 60.0 * sigma, w_max)
        if lo < hi:
            out.append(np.linspace(lo, hi, 2401))
    return out


def continuous_margins(kp: float, ki: float) -> Margins:
    """Margins of Kp (1 + Ki/s) G(s) in continuous time (no delay)."""
    check_gains(kp, ki)
    lam = plant_eigenvalues()
    w_lo = min(ki, 1.0) * 1e-3
    w_hi = 1e3 * float(np.max(np.abs(lam)))
    grids = [np.logspace(math.log10(w_lo), math.log10(w_hi), 8000), *_resonance_grid(lam, w_hi, None)]
    w = np.unique(np.concatenate(grids))
    pm, gm, wc, wp, n = _margins_on_grid(lambda x: loop_response(kp, ki, x), w, nyquist_rad_s=None)
    stable = bool(np.all(continuous_closed_loop_poles(kp, ki).real < 0.0))
    return Margins(pm, gm, wc, wp, stable, None, n)


def discrete_margins(kp: float, ki: float, tick_hz: float, method: PiMethod = "tustin",
                     delay_ticks: int = 0, delay_comp: bool = True) -> Margins:
    """Margins of the sampled loop at ``tick_hz`` (Hz) with the ramp reconstruction's delay.

    Computed on the unit circle from the exact discretised plant
    (:func:`host.analysis.loop_models.discretise_plant`) and the discrete PI (``method``;
    ``tustin`` is the firmware's); ``stable`` from the closed-loop poles. ``delay_ticks``:
    whole ticks of extra loop delay (the wall-clock firmware on streamed samples);
    ``delay_comp``: the firmware's delay compensation (``fine.delay_comp``, on by default)."""
    check_gains(kp, ki)
    dp = discretise_plant(float(tick_hz))
    wn = math.pi * dp.tick_hz
    w_lo = min(ki, 1.0) * 1e-3
    grids = [np.logspace(math.log10(w_lo), math.log10(wn), 6000), *_resonance_grid(plant_eigenvalues(), wn, dp.period_s)]
    w = np.unique(np.concatenate(grids))
    w = w[(w > 0.0) & (w <= wn)]
    pm, gm, wc, wp, n = _margins_on_grid(
        lambda x: discrete_loop_response(kp, ki, tick_hz, x, method, delay_ticks, delay_comp), w, nyquist_rad_s=wn
    )
    poles = discrete_closed_loop_poles(kp, ki, tick_hz, method, delay_ticks, delay_comp)
    stable = bool(np.max(np.abs(poles)) < 1.0)
    return Margins(pm, gm, wc, wp, stable, float(tick_hz), n)
