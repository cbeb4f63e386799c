"""Design and analysis of the fine (sub-step) loop: the public API of ``stickslip design``.

Units throughout: position m, voltage V, time s, angular frequency rad/s (``*_rad_s``),
frequency Hz (``*_hz``), gains Kp in V/m and Ki in 1/s, margins in degrees and dB.

The loop (chapter §1.4, Fig. 1.10): the firmware's PI ``Kp (1 + Ki/s)`` with rate limiter
and clamp (:mod:`firmware_py.fine`) on the board's plant ``G(s) = x_sub/U``
(:func:`virtual_board.plant.state_space`; DC gain 0.947 nm/V, poles -194,086, -5,132,
-2,715 +- 1,274,199j rad/s). The pieces, one module each:

* :mod:`host.analysis.loop_models`: the linear models, taken from the board's A, B, C:
  continuous response, the plant sampled under the firmware's one-tick DAC ramp (exact,
  ``expm`` of the augmented ramp system), the firmware's Tustin PI in the z-domain, the
  closed-loop poles.
* :mod:`host.analysis.margins`: continuous and sampled stability margins.
* :mod:`host.analysis.step_sim`: time-domain steps: the firmware's ``FineLoop`` (PI or
  2-DOF) driving the virtual board (amplifier ramp, exact plant, contact), noise-free.
* :mod:`host.analysis.gain_search`: :func:`propose_fine_gains`.
* this module: the constants, :func:`design_report` (everything the CLI prints) and the
  reasons why the computed margins differ from the chapter's claim.

The rate limiter (1e6 V/s) and the +-150 V clamp are nonlinear: all margins are for the
linear loop; the step simulations contain both (and the anti-windup). The
interferometer's 1.24 nm quantisation and its noise are not in the margins.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.optimize import brentq

from firmware_py.fine import FineConfig
from host.analysis.gain_search import Objective, propose_fine_gains
from host.analysis.loop_models import (
    DiscretePlant,
    PiMethod,
    check_tick,
    discrete_closed_loop_poles,
    discrete_loop_response,
    discrete_pi,
    discretise_plant,
    loop_response,
    plant_response,
)
from host.analysis.margins import Margins, continuous_margins, discrete_margins
from host.analysis.step_sim import (
    COUNT_M,
    ON_TARGET_M,
    FeedforwardProfile,
    StepResult,
    feedforward_profile,
    fine_config,
    simulate_step,
)
from virtual_board.plant import SubStepPlant

__all__ = [
    "CHAPTER_KP",
    "CHAPTER_KI",
    "CHAPTER_PM_DEG",
    "CHAPTER_GM_DB",
    "RATE_LIMIT_V_PER_S",
    "V_LIMIT_V",
    "FF_V_LIMIT_V",
    "COUNT_M",
    "ON_TARGET_M",
    "DEFAULT_TICK_HZ",
    "PiMethod",
    "Objective",
    "Margins",
    "DiscretePlant",
    "StepResult",
    "FeedforwardProfile",
    "plant_response",
    "loop_response",
    "continuous_margins",
    "discretise_plant",
    "discrete_pi",
    "discrete_loop_response",
    "discrete_margins",
    "discrete_closed_loop_poles",
    "propose_fine_gains",
    "feedforward_profile",
    "simulate_step",
    "design_report",
]

#: the chapter's PI (1.11): Kp in V/m, Ki in 1/s (also the firmware's defaults)
CHAPTER_KP = 383_749_529.0
CHAPTER_KI = 7_940.0
#: what the chapter claims for them (§1.4): phase margin (deg) and gain margin (dB)
CHAPTER_PM_DEG = 60.0
CHAPTER_GM_DB = 50.0
_FW = FineConfig()
#: the firmware's fine-mode rate limiter (V/s), output clamp (V) and feedforward limit (V)
RATE_LIMIT_V_PER_S = _FW.rate_limit_v_per_s
V_LIMIT_V = _FW.voltage_limit_v
FF_V_LIMIT_V = _FW.ff_voltage_limit_v
#: the firmware's default lock-step tick (Hz)
DEFAULT_TICK_HZ = 20_000.0


def _board_poles() -> tuple[complex, ...]:
    """Eigenvalues of the board's sub-step plant (rad/s)."""
    return SubStepPlant().eigenvalues


def _slow_pole_rad_s() -> float:
    """The plant's dominant (slowest) real pole magnitude (rad/s), 5,132."""
    return float(min(-x.real for x in _board_poles() if abs(x.imag) < 1e-9 * abs(x)))


def _two_dof_entry(kp: float, ki: float, tick_hz: float, margins: Margins) -> dict[str, Any]:
    step = simulate_step(kp, ki, tick_hz, feedforward=True, duration_s=max(0.02, 100.0 / tick_hz))
    return {"kp_v_per_m": kp, "ki_per_s": ki, "feedback_margins": margins.as_dict(), "step_100nm": step.summary()}


def design_report(
    tick_hz: float = DEFAULT_TICK_HZ,
    *,
    method: PiMethod = "tustin",
    kp: float = CHAPTER_KP,
    ki: float = CHAPTER_KI,
    delay_ticks: int = 0,
    delay_comp: bool = True,
) -> dict[str, Any]:
    """Everything ``stickslip design`` prints, as one JSON-ready dict (keys: docs/design.md).

    Margins use the PI discretisation ``method``; every step is the firmware's own loop
    (Tustin) on the virtual board. ``delay_ticks``: whole ticks of loop delay beyond the
    one-tick ramp (the wall-clock firmware on streamed samples: ``firmware`` uses
    :func:`host.cli.stack.wall_delay_ticks`), in the sampled margins, poles, proposed gains
    and steps; ``delay_comp``: with the firmware's delay compensation (``fine.delay_comp``,
    on by default; it changes the loop only for D >= 1)."""
    check_tick(tick_hz)
    dur = max(0.02, 100.0 / tick_hz)
    cont = continuous_margins(kp, ki)
    d = delay_ticks
    comp = bool(delay_comp)
    disc = discrete_margins(kp, ki, tick_hz, method, d, comp)
    pkp, pki, pm = propose_fine_gains(tick_hz, method=method, delay_ticks=d, delay_comp=comp)
    ff = feedforward_profile(100e-9, tick_hz, config=fine_config(kp, ki, two_dof=True))
    poles = discrete_closed_loop_poles(kp, ki, tick_hz, method, d, comp)
    ppoles = discrete_closed_loop_poles(pkp, pki, tick_hz, method, d, comp)
    return {
        "tick_hz": float(tick_hz),
        "loop_delay_ticks": int(d),
        "delay_comp": comp,
        "pi_discretisation": method,
        "reconstruction": "linear ramp from u[k-1] to u[k] over [t_k, t_k+1] (one-tick ramp delay)",
        "plant": {
            "dc_gain_nm_per_v": SubStepPlant().dc_gain_m_per_v * 1e9,
            "poles_rad_s": [[float(x.real), float(x.imag)] for x in _board_poles()],
        },
        "chapter": {
            "kp_v_per_m": kp,
            "ki_per_s": ki,
            "claimed": {"phase_margin_deg": CHAPTER_PM_DEG, "gain_margin_db": CHAPTER_GM_DB},
            "continuous": cont.as_dict(),
            "discrete": disc.as_dict() | {"max_pole_radius": float(np.max(np.abs(poles)))},
            "step_100nm": simulate_step(kp, ki, tick_hz, duration_s=dur, delay_ticks=d, delay_comp=comp).summary(),
            "why_different": _why(cont, disc, kp, ki, tick_hz),
        },
        "proposed": {
            "kp_v_per_m": pkp,
            "ki_per_s": pki,
            "rule": "per PI-zero ratio Ki/wc: largest wc with PM >= 60 deg, GM >= 10 dB, one crossover, "
            "stable (sampled loop), plus 4 detuned; pick the fastest-settling 100 nm step with "
            "overshoot <= 2.48 nm (the firmware's loop on the virtual board: rate limit, clamp; "
            "with loop delay D >= 1 the worst of D-1..D+2, and its settle also on a stage 30 % "
            "stronger than the model)",
            "discrete": pm.as_dict() | {"max_pole_radius": float(np.max(np.abs(ppoles)))},
            "continuous": continuous_margins(pkp, pki).as_dict(),
            "step_100nm": simulate_step(pkp, pki, tick_hz, duration_s=dur, delay_ticks=d, delay_comp=comp).summary(),
        },
        "two_dof": {
            "feedforward": {
                "model": "firmware_py.feedforward: first-order g/(1+s/p) (fine.model_gain, fine.model_pole), "
                "rise-hold-fall profile from plan_profile",
                "model_gain_nm_per_v": ff.model_gain_m_per_v * 1e9,
                "slow_pole_rad_s": ff.model_pole_rad_s,
                "max_slope_v_per_s": ff.max_slope_v_per_s,
                "v_limit_v": ff.v_limit_v,
                "u_final_v": ff.u_final_v,
                "u_peak_v": ff.u_peak_v,
                "arrive_ms": ff.t_arrive_s * 1e3,
            },
            "chapter_gains": _two_dof_entry(kp, ki, tick_hz, disc),
            "proposed_gains": _two_dof_entry(pkp, pki, tick_hz, pm),
        },
        "limits": {
            "rate_limit_v_per_s": RATE_LIMIT_V_PER_S,
            "v_limit_v": V_LIMIT_V,
            "on_target_window_nm": ON_TARGET_M * 1e9,
            "note": "margins are for the linear loop; the rate limiter and clamp are nonlinear "
            "(in the step simulations only); interferometer quantisation (1.24 nm) and noise "
            "are not in the margins; steps are noise-free runs of the firmware's fine loop "
            "(Tustin PI) on the virtual board",
        },
    }


def _why(cont: Margins, disc: Margins, kp: float, ki: float, tick_hz: float) -> list[str]:
    """Plain-language reasons why the computed margins differ from the chapter's claim."""
    out: list[str] = []
    a = _slow_pole_rad_s()
    # with this Ki the PI zero and the slow pole lag most at w* = sqrt(Ki a)
    ws = math.sqrt(ki * a)
    lag_max = math.degrees(math.atan(ki / ws) + math.atan(ws / a))

    def pm_at(w: float) -> float:
        return 180.0 + math.degrees(float(np.angle(loop_response(1.0, ki, np.array([w]))[0])))

    text = (
        f"continuous PM is {cont.phase_margin_deg:.1f} deg, not {CHAPTER_PM_DEG:.0f}: with Ki = {ki:g}/s the PI "
        f"and the slow pole ({a:.0f} rad/s) lag at most {lag_max:.0f} deg (at {ws:.0f} rad/s), so PM stays "
        f">= {180.0 - lag_max - 3.0:.0f} deg for any crossover below ~1e4 rad/s"
    )
    if pm_at(1e6) < CHAPTER_PM_DEG < pm_at(1e4):
        w60 = brentq(lambda w: pm_at(w) - CHAPTER_PM_DEG, 1e4, 1e6)
        kp60 = 1.0 / abs(loop_response(1.0, ki, np.array([w60]))[0])
        text += f"; 60 deg needs crossover {w60:.3g} rad/s, i.e. Kp = {kp60:.3g} V/m ({kp60 / kp:.0f}x the chapter's)"
    delay = math.radians(cont.phase_margin_deg - CHAPTER_PM_DEG) / cont.crossover_rad_s
    text += (
        f"; or a 240 deg (= -120 deg) cut at the chapter's crossover ({cont.crossover_rad_s:.0f} rad/s) implies "
        f"~{delay * 1e6:.0f} us of loop delay that the model does not contain"
    )
    out.append(text)
    lam = [x for x in _board_poles() if x.imag > 0][0]
    zeta = -lam.real / abs(lam)
    if math.isfinite(cont.phase_crossover_rad_s):
        r = cont.phase_crossover_rad_s / abs(lam)
        amp_db = -20.0 * math.log10(abs(1.0 - r * r + 2j * zeta * r))
        out.append(
            f"continuous GM is {cont.gain_margin_db:.1f} dB, not {CHAPTER_GM_DB:.0f}: the phase crosses -180 deg "
            f"only on the flank of the 203 kHz resonance (zeta {zeta:.4f}, at {r:.3f} x its frequency), where the mode "
            f"lifts |G| by {amp_db:.0f} dB; without it the lag never reaches 180 deg. The number is fragile: the "
            "rounded (1.10) gives 42.4 dB, 0.1 us of delay moves the crossing below the resonance (~53 dB), and "
            "a coarse frequency grid misses the narrow peak"
        )
    t = 1.0 / tick_hz
    alias = abs(((abs(lam.imag) * t + math.pi) % (2.0 * math.pi)) - math.pi) / t
    if disc.stable:
        state = (
            f"discrete PM {disc.phase_margin_deg:.1f} deg, GM {disc.gain_margin_db:.1f} dB "
            f"(phase crossover {disc.phase_crossover_rad_s:.4g} rad/s)"
        )
    else:
        state = f"the sampled loop is UNSTABLE (GM {disc.gain_margin_db:.1f} dB at {disc.phase_crossover_rad_s:.4g} rad/s)"
    out.append(
        f"at {tick_hz:g} Hz the one-tick ramp reconstruction lags wT = "
        f"{math.degrees(cont.crossover_rad_s * t):.1f} deg at the crossover and grows with frequency, so the "
        f"-180 deg crossing moves down to where delay + slow pole eat the phase: {state}. The resonance "
        f"aliases to {alias:.4g} rad/s and the ramp hold's sinc^2 attenuates it; it no longer sets the GM"
    )
    return out
