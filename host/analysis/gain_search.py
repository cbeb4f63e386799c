"""Gain proposal for the fine PI at a tick rate: :func:`propose_fine_gains`.

The search is on the sampled loop's margins (:mod:`host.analysis.margins`: one-tick ramp
delay, PI discretisation, aliased resonance); the candidates are then ranked by the
100 nm step the firmware's own loop makes on the virtual board
(:func:`host.analysis.step_sim.simulate_step`: rate limiter, clamp, anti-windup).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from host.analysis.loop_models import PiMethod, check_tick, discrete_loop_response
from host.analysis.margins import Margins, discrete_margins
from host.analysis.step_sim import ON_TARGET_M, simulate_step

__all__ = ["Objective", "propose_fine_gains"]

#: PI-zero ratios Ki / w_c searched by :func:`propose_fine_gains` (geometric, 1/4 ... 16)
_ZERO_RATIOS = tuple(float(x) for x in np.round(0.25 * 2.0 ** (np.arange(13) / 2.0), 4))

#: detuning ladder below each ratio's largest feasible crossover (factor, steps)
_DETUNE = 0.8
_DETUNE_STEPS = 4

#: ticks of delay beyond ``delay_ticks`` (when >= 1: streamed samples) that the step is also
#: scored at: on a shared machine the streamed loop runs 2-4 ticks later than on an idle one
#: (BENCHMARKS.md "Loop delay compensation": 100 nm steps on the process stack overshoot as
#: the model does at D = 3-4 at 2 kHz)
_LOADED_TICKS = 2

#: the stage gain, relative to the model, that a streamed loop's step is also scored on, at
#: the nominal delay D (a mismatched stage and a loaded machine are scored apart, not
#: compounded: until 2026-12-24 this was also scored at D + _LOADED_TICKS, which detuned the
#: 2 kHz gains to 4.964e8 / 1864 and cost ~1 ms of settle; the large overshoots on the stack
#: that looked like a stage 30 % stronger came from ticks that held on a repeated sample,
#: which the firmware now runs on its prediction (BENCHMARKS.md "The setpoint in its tick,
#: fine ticks on a held sample")
_STAGE_GAIN_OFF = 1.3

Objective = Literal["settle", "crossover"]


def _margins_at_crossover(
    wc: float, ratio: float, tick_hz: float, method: PiMethod, delay_ticks: int = 0, delay_comp: bool = True
) -> tuple[float, float, Margins]:
    """Kp, Ki placing the crossover at ``wc`` (rad/s) with the PI zero at ``ratio * wc``."""
    ki = ratio * wc
    unit = discrete_loop_response(1.0, ki, tick_hz, np.array([wc]), method, delay_ticks, delay_comp)[0]
    kp = 1.0 / abs(unit)
    return kp, ki, discrete_margins(kp, ki, tick_hz, method, delay_ticks, delay_comp)


def _feasible(m: Margins, pm_min_deg: float, gm_min_db: float) -> bool:
    """The proposal's targets: stable, one gain crossover, both margins met."""
    return m.stable and m.n_gain_crossovers == 1 and m.phase_margin_deg >= pm_min_deg and m.gain_margin_db >= gm_min_db


@dataclass(frozen=True)
class _Candidate:
    ratio: float
    kp: float
    ki: float
    margins: Margins


def _max_crossover(
    ratio: float, tick_hz: float, method: PiMethod, pm_min_deg: float, gm_min_db: float, delay_ticks: int = 0,
    delay_comp: bool = True,
) -> _Candidate | None:
    """Largest feasible crossover for one zero ratio (log bisection), or None."""

    def feasible(m: Margins) -> bool:
        return _feasible(m, pm_min_deg, gm_min_db)

    w_top = min(0.6 * math.pi * tick_hz, 2.0e5)
    lo, hi = math.log(w_top) - math.log(1e4), math.log(w_top)
    kp, ki, m = _margins_at_crossover(math.exp(lo), ratio, tick_hz, method, delay_ticks, delay_comp)
    if not feasible(m):
        return None
    k_hi, ki_hi, m_hi = _margins_at_crossover(math.exp(hi), ratio, tick_hz, method, delay_ticks, delay_comp)
    if feasible(m_hi):
        return _Candidate(ratio, k_hi, ki_hi, m_hi)
    while hi - lo > 2e-3:
        mid = 0.5 * (lo + hi)
        k_m, ki_m, m_m = _margins_at_crossover(math.exp(mid), ratio, tick_hz, method, delay_ticks, delay_comp)
        if feasible(m_m):
            lo, kp, ki, m = mid, k_m, ki_m, m_m
        else:
            hi = mid
    return _Candidate(ratio, kp, ki, m)


def propose_fine_gains(
    tick_hz: float,
    *,
    pm_min_deg: float = 60.0,
    gm_min_db: float = 10.0,
    method: PiMethod = "tustin",
    objective: Objective = "settle",
    delay_ticks: int = 0,
    delay_comp: bool = True,
) -> tuple[float, float, Margins]:
    """Propose (Kp in V/m, Ki in 1/s, sampled-loop margins) for the fine PI at ``tick_hz`` (Hz).

    Rule, in two levels:

    1. For each PI-zero ratio ``rho = Ki / w_c`` on a geometric grid from 1/4 to 16 (13
       values, factor sqrt 2), ``Kp`` is fixed by ``|L(e^{j w_c T})| = 1`` and the largest
       gain-crossover ``w_c`` of the *sampled* loop (ramp delay, PI discretisation, aliased
       resonance) is found by log bisection (to 0.2 %) subject to phase margin >=
       ``pm_min_deg``, gain margin >= ``gm_min_db``, exactly one gain crossover and all
       closed-loop poles inside the unit circle.
    2. Each of those and four detuned ones (``w_c`` times 0.8, 0.64, 0.51, 0.41; the margins
       re-checked) is a candidate; ``objective="settle"`` (default) picks the one whose
       100 nm step overshoots by no more than the on-target window (2.48 nm) and settles
       first; ``objective="crossover"`` picks the largest ``w_c``. The step is the
       firmware's ``FineLoop`` on the virtual board (:func:`simulate_step`: rate limiter,
       +-150 V clamp, anti-windup, noise-free), i.e. always the firmware's Tustin PI,
       whatever ``method`` the margins were computed with. For a streamed loop
       (``delay_ticks`` D >= 1) "overshoots" and "settles" are the worst of the step at
       D - 1 ... D + 2 on the nominal stage, and "settles" also the one at D on a stage 30 %
       stronger than the model (docs/design.md §8).

    A zero below the crossover (``rho < 1``) is the classical PI of the chapter, right for
    fast ticks; at slow ticks the one-tick ramp delay dominates and the search moves to
    ``rho > 1``: a mostly integral controller whose small ``Kp G0`` keeps the gain margin
    near Nyquist. Maximising ``w_c`` alone drives ``rho`` to the edge of the grid (a slow
    integral tail at fast ticks, overshoot at slow ticks), hence the settle objective.
    ``delay_ticks``: whole ticks of loop delay beyond the one-tick ramp (the wall-clock
    firmware on streamed samples), in the margins and the poles, and in the steps as in 2.
    ``delay_comp``: the firmware's delay compensation (``fine.delay_comp``, on by default as
    there) in the margins, the poles and the steps; it changes nothing for D = 0.
    Valid from ~500 Hz to 50 kHz (the search caps ``w_c`` at 0.6 pi/T and 2e5 rad/s). The
    margins are for the linear loop. Raises ValueError if nothing meets the targets.
    """
    check_tick(tick_hz)
    if not 0.0 < pm_min_deg < 90.0 or not 0.0 < gm_min_db < 40.0:
        raise ValueError("targets must be 0 < pm_min_deg < 90 and 0 < gm_min_db < 40")
    if objective not in ("settle", "crossover"):
        raise ValueError(f"unknown objective {objective!r} (settle, crossover)")
    cands = [c for r in _ZERO_RATIOS
             if (c := _max_crossover(r, tick_hz, method, pm_min_deg, gm_min_db, delay_ticks, delay_comp))]
    if not cands:
        raise ValueError(f"no PI meets PM >= {pm_min_deg} deg and GM >= {gm_min_db} dB at {tick_hz} Hz")
    if objective == "crossover":
        best = max(cands, key=lambda c: c.margins.crossover_rad_s)
        return best.kp, best.ki, best.margins
    duration = max(0.02, 100.0 / tick_hz)
    base = [(d, 1.0) for d in range(max(0, delay_ticks - 1), delay_ticks + 1)]
    loaded = ([(d, 1.0) for d in range(delay_ticks + 1, delay_ticks + 1 + _LOADED_TICKS)]
              + [(delay_ticks, _STAGE_GAIN_OFF)]) if delay_ticks else []

    def worst(c: _Candidate, cases: list[tuple[int, float]]) -> tuple[float, float]:
        over, settle = 0.0, 0.0
        for dd, gain in cases:
            st = simulate_step(c.kp, c.ki, tick_hz, duration_s=duration, delay_ticks=dd, delay_comp=delay_comp,
                               plant_gain_scale=gain)
            if gain == 1.0:  # on the mismatched stage only its settle time counts
                over = max(over, st.overshoot_m)
            settle = max(settle, math.inf if st.settle_time_s is None else st.settle_time_s)
        return over, settle

    def score(c: _Candidate, over: float, settle: float) -> tuple[int, float, float]:
        return (0 if over <= ON_TARGET_M else 1, settle, -c.margins.crossover_rad_s)

    # a streamed sample's delay of D whole ticks is an idle machine's upper bound (the wall
    # clock's is fractional) and a loaded one adds late ticks: the step is scored at the worst
    # of D - 1 ... D + _LOADED_TICKS, and at D on a stage whose gain is _STAGE_GAIN_OFF x the
    # model's (the delay compensation predicts with the model: a loop
    # that relies on a perfect prediction overshoots on a real stage), so that the pick
    # settles fast across them all. Those cases only make a score worse, so they are
    # simulated in the order of the score at D - 1 and D, until that alone is no better than
    # the best whole score (the same pick as simulating every candidate in every case, faster)
    partial: list[tuple[tuple[int, float, float], float, float, _Candidate]] = []
    for top in cands:
        ladder = [top]
        for j in range(1, _DETUNE_STEPS + 1):
            kp, ki, m = _margins_at_crossover(top.margins.crossover_rad_s * _DETUNE**j, top.ratio, tick_hz, method,
                                              delay_ticks, delay_comp)
            if _feasible(m, pm_min_deg, gm_min_db):
                ladder.append(_Candidate(top.ratio, kp, ki, m))
        for c in ladder:
            over, settle = worst(c, base)
            partial.append((score(c, over, settle), over, settle, c))
    partial.sort(key=lambda row: row[0])
    best_score, best = partial[0][0], partial[0][3]
    if loaded:
        best_score = (2, math.inf, 0.0)
        for sc, over, settle, c in partial:
            if sc >= best_score:
                break
            o2, s2 = worst(c, loaded)
            full = score(c, max(over, o2), max(settle, s2))
            if full < best_score:
                best_score, best = full, c
    return best.kp, best.ki, best.margins
