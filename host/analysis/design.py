"""Design and analysis of the fine (sub-step) loop: PI on the TRING plant, continuous and sampled.

Units throughout: position m, voltage V, time s, angular frequency rad/s (``*_rad_s``),
frequency Hz (``*_hz``), gains Kp in V/m and Ki in 1/s, margins in degrees and dB.

The loop (chapter §1.4, Fig. 1.10): ``K_PI(s) = Kp (1 + Ki/s)`` on the plant
``G(s) = x_sub/U`` of :func:`virtual_board.plant.state_space` (DC gain 0.947 nm/V, poles
-194,086, -5,132, -2,715 +- 1,274,199j rad/s).

Continuous time
    ``L(jw) = K_PI(jw) G(jw)``, with ``G`` evaluated exactly in modal form. Margins come from a
    dense frequency sweep (log grid plus a fine linear grid across the lightly damped
    203 kHz resonance) and root refinement (Brent) of ``|L| = 1`` and ``Im L = 0, Re L < 0``.

Discrete time (what the firmware runs)
    At tick ``k`` (``t_k = k T``) the firmware reads ``y_k = x_sub(t_k)``, computes ``u_k`` and
    the board's DAC ramps linearly from ``u_{k-1}`` (reached at ``t_k``) to ``u_k`` (reached at
    ``t_{k+1}``): a DC command with ramp time ``T`` (``firmware_py.board_port``). On
    ``[t_k, t_{k+1}]`` the input is ``u(t_k + s) = u_{k-1} + (u_k - u_{k-1}) s / T``, so the
    exact discretisation is::

        x_{k+1} = Phi x_k + Gamma_prev u_{k-1} + Gamma_now u_k,    y_k = C x_k
        Phi        = e^{A T}
        Gamma_1    = int_0^T e^{A (T - s)} B ds            (= T phi1(A T) B)
        Gamma_now  = (1/T) int_0^T e^{A (T - s)} B s ds    (= T phi2(A T) B)
        Gamma_prev = Gamma_1 - Gamma_now

    with ``phi1(a) = (e^a - 1)/a`` and ``phi2(a) = (e^a - 1 - a)/a^2``, evaluated mode by mode
    (the same exact formula the virtual board integrates with). Augmenting the state with
    the held input ``u_{k-1}`` gives a 5-state plant whose transfer function is
    ``P(z) = C (zI - Phi)^{-1} (Gamma_now + Gamma_prev z^{-1})``. The ramp is a triangle
    (first-order) hold delayed by one tick: it adds about ``w T`` of phase lag (twice a
    zero-order hold's ``w T / 2``) and a ``sinc^2`` roll-off.

    The PI is ``C(z) = Kp (1 + Ki T (theta z + 1 - theta) / (z - 1))``: ``theta = 1/2`` Tustin
    (``I_k = I_{k-1} + Kp Ki T (e_k + e_{k-1})/2``, the default: it is what
    ``firmware_py/fine.py`` implements), ``1`` backward Euler, ``0`` forward Euler.
    Discrete margins are computed on the unit circle ``z = e^{jwT}``, ``0 < w <= pi/T``, the
    same way as the continuous ones; stability is checked independently from the
    closed-loop poles.

The rate limiter (1e6 V/s) and the +-150 V clamp are nonlinear: all margins here are for
the linear loop. :func:`simulate_step` includes both (and anti-windup) to predict the
100 nm step. The interferometer's 1.24 nm quantisation and its noise are not in the
margins (quantisation is a bounded disturbance of +-0.62 nm at the loop input; noise
passes to the position through the complementary sensitivity).

Gain proposal (:func:`propose_fine_gains`): see its docstring.

Two-degree-of-freedom fine controller (:func:`feedforward_profile`, :func:`simulate_step`
with ``feedforward=True``): a model-based voltage profile that inverts the plant's slow pole
(first-order model ``G0 / (1 + s/a)``, ``a = 5,132 rad/s``) inside the rate limit and the
clamp, and the PI on the residual between the model's predicted position and the
measurement. The feedforward is outside the feedback loop, so the 2-DOF loop's margins
are those of its PI on the plant.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any, Literal

import numpy as np
from scipy.optimize import brentq

from virtual_board.plant import state_space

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
    "Margins",
    "DiscretePlant",
    "StepResult",
    "FeedforwardProfile",
    "plant_dc_gain",
    "plant_response",
    "loop_response",
    "continuous_margins",
    "discretise_plant",
    "discrete_loop_response",
    "discrete_margins",
    "discrete_closed_loop_poles",
    "propose_fine_gains",
    "feedforward_profile",
    "simulate_step",
    "simulate_firmware_step",
    "design_report",
]

#: the chapter's PI (1.11): Kp in V/m, Ki in 1/s
CHAPTER_KP = 383_749_529.0
CHAPTER_KI = 7_940.0
#: what the chapter claims for them (§1.4): phase margin (deg) and gain margin (dB)
CHAPTER_PM_DEG = 60.0
CHAPTER_GM_DB = 50.0
#: the fine-mode rate limiter (V/s) and the amplifier clamp (V)
RATE_LIMIT_V_PER_S = 1.0e6
V_LIMIT_V = 150.0
#: the feedforward profile's own voltage limit (V; the rest is PI headroom, as fine.ff_voltage_limit)
FF_V_LIMIT_V = 145.0
#: interferometer count (m) and the default on-target window (+-2 counts, m)
COUNT_M = 1.24e-9
ON_TARGET_M = 2.0 * COUNT_M
#: the firmware's default lock-step tick (Hz)
DEFAULT_TICK_HZ = 20_000.0

PiMethod = Literal["backward", "tustin", "forward"]
_THETA: dict[str, float] = {"backward": 1.0, "tustin": 0.5, "forward": 0.0}


def _theta(method: str) -> float:
    try:
        return _THETA[method]
    except KeyError:
        raise ValueError(f"unknown PI discretisation {method!r} (backward, tustin, forward)") from None


# --------------------------------------------------------------------------- plant


@dataclass(frozen=True)
class _Modal:
    lam: np.ndarray  # eigenvalues (rad/s), complex (4,)
    b: np.ndarray  # V^{-1} B, complex (4,)
    cv: np.ndarray  # C V, complex (4,)
    v: np.ndarray  # eigenvectors, complex (4, 4)
    dc_gain: float  # m/V


@lru_cache(maxsize=1)
def _modal() -> _Modal:
    a, b, c, d = state_space()
    if float(d[0, 0]) != 0.0:
        raise ValueError("the sub-step plant is expected to be strictly proper")
    lam, v = np.linalg.eig(a)
    w = np.linalg.inv(v)
    dc = float(-(c @ np.linalg.solve(a, b))[0, 0])
    return _Modal(lam=lam, b=w @ b[:, 0], cv=(c @ v)[0], v=v, dc_gain=dc)


def plant_dc_gain() -> float:
    """Static gain x_sub/U of the sub-step plant (m/V), 0.947e-9."""
    return _modal().dc_gain


def _slow_pole_rad_s() -> float:
    """The plant's dominant (slowest) real pole magnitude (rad/s), 5,132."""
    lam = _modal().lam
    real = [-x.real for x in lam if abs(x.imag) < 1e-9 * abs(x)]
    return float(min(real))


def plant_response(w_rad_s: np.ndarray | float) -> np.ndarray:
    """G(jw) = x_sub/U (m/V) at angular frequencies ``w_rad_s`` (rad/s)."""
    m = _modal()
    s = 1j * np.atleast_1d(np.asarray(w_rad_s, dtype=float))
    return np.sum((m.cv * m.b)[None, :] / (s[:, None] - m.lam[None, :]), axis=1)


def _check_gains(kp: float, ki: float) -> None:
    if not (math.isfinite(kp) and kp > 0.0):
        raise ValueError(f"Kp must be a positive finite gain in V/m, got {kp!r}")
    if not (math.isfinite(ki) and ki > 0.0):
        raise ValueError(f"Ki must be a positive finite rate in 1/s, got {ki!r}")


def loop_response(kp: float, ki: float, w_rad_s: np.ndarray | float) -> np.ndarray:
    """Continuous loop gain L(jw) = Kp (1 + Ki/(jw)) G(jw) (dimensionless)."""
    w = np.atleast_1d(np.asarray(w_rad_s, dtype=float))
    return kp * (1.0 + ki / (1j * w)) * plant_response(w)


# --------------------------------------------------------------------------- margins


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
    f: Any, w: np.ndarray, *, nyquist_rad_s: float | None
) -> tuple[float, float, float, float, int]:
    """Margins of the loop ``f(w) -> L`` sampled on the sorted grid ``w`` (rad/s).

    Returns (pm_deg, gm_db, w_gain_crossover, w_phase_crossover, n_gain_crossovers)."""
    lw = f(w)
    mag = np.log(np.abs(lw))
    phase = np.degrees(np.unwrap(np.angle(lw)))

    def phase_at(wx: float, i: int) -> float:
        """Unwrapped phase at ``wx`` between grid points i and i+1."""
        ang = float(np.degrees(np.angle(f(np.array([wx]))[0])))
        return float(phase[i] + _wrap_deg(ang - phase[i]))

    pms: list[tuple[float, float]] = []
    for i in np.nonzero(np.sign(mag[:-1]) != np.sign(mag[1:]))[0]:
        if mag[i] == 0.0:
            wc = float(w[i])
        else:
            wc = brentq(lambda x: float(np.log(np.abs(f(np.array([x]))[0]))), w[i], w[i + 1], xtol=1e-12, rtol=1e-12)
        pms.append((180.0 + phase_at(wc, int(i)), wc))

    gms: list[tuple[float, float]] = []
    band = np.floor((phase + 180.0) / 360.0)  # phase crosses -180 - 360 n where band changes
    for i in np.nonzero(band[:-1] != band[1:])[0]:
        # the crossing of -180 mod 360 (not of 0 mod 360): Im L changes sign with Re L < 0
        def im(x: float) -> float:
            return float(f(np.array([x]))[0].imag)

        if np.sign(im(w[i])) == np.sign(im(w[i + 1])):
            continue
        wp = brentq(im, w[i], w[i + 1], xtol=1e-12, rtol=1e-12)
        lp = f(np.array([wp]))[0]
        if lp.real < 0.0:
            gms.append((-20.0 * math.log10(abs(lp)), wp))
    if nyquist_rad_s is not None:
        ln = f(np.array([nyquist_rad_s]))[0]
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


def continuous_margins(kp: float = CHAPTER_KP, ki: float = CHAPTER_KI) -> Margins:
    """Margins of Kp (1 + Ki/s) G(s) in continuous time (no delay)."""
    _check_gains(kp, ki)
    m = _modal()
    w_lo = min(ki, 1.0) * 1e-3
    w_hi = 1e3 * float(np.max(np.abs(m.lam)))
    grids = [np.logspace(math.log10(w_lo), math.log10(w_hi), 8000), *_resonance_grid(m.lam, w_hi, None)]
    w = np.unique(np.concatenate(grids))
    pm, gm, wc, wp, n = _margins_on_grid(lambda x: loop_response(kp, ki, x), w, nyquist_rad_s=None)
    a, b, c, _ = state_space()
    # closed loop of the PI (state: integral of e) on the plant, r = 0
    acl = np.block([[a - kp * b @ c, kp * ki * b], [-c, np.zeros((1, 1))]])
    stable = bool(np.all(np.linalg.eigvals(acl).real < 0.0))
    return Margins(pm, gm, wc, wp, stable, None, n)


# --------------------------------------------------------------------------- discrete plant


def _phi12(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """phi1(a) = (e^a - 1)/a, phi2(a) = (e^a - 1 - a)/a^2 elementwise (series near 0)."""
    a = np.asarray(a, dtype=complex)
    small = np.abs(a) < 1e-3
    safe = np.where(small, 1.0, a)
    ea = np.exp(safe)
    p1 = np.where(small, 1.0 + a / 2.0 + a * a / 6.0 + a**3 / 24.0, (ea - 1.0) / safe)
    p2 = np.where(small, 0.5 + a / 6.0 + a * a / 24.0 + a**3 / 120.0, (ea - 1.0 - safe) / (safe * safe))
    return p1, p2


@dataclass(frozen=True)
class DiscretePlant:
    """The plant sampled at ``tick_hz`` with the ramp-over-the-next-tick reconstruction.

    ``x_{k+1} = phi x_k + gamma_prev u_{k-1} + gamma_now u_k``, ``y_k = c x_k`` (x in the
    plant's physical coordinates, m and m/s; u in V; y in m). ``poles``: e^{lambda T}."""

    tick_hz: float
    phi: np.ndarray
    gamma_prev: np.ndarray
    gamma_now: np.ndarray
    c: np.ndarray
    poles: np.ndarray
    # modal form (complex), used for fast frequency responses
    m_gamma_prev: np.ndarray
    m_gamma_now: np.ndarray
    m_cv: np.ndarray

    @property
    def period_s(self) -> float:
        """Tick period T (s)."""
        return 1.0 / self.tick_hz

    def augmented(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(F, G, H) of the 5-state plant with state [x_k; u_{k-1}] and input u_k."""
        f = np.zeros((5, 5))
        f[:4, :4] = self.phi
        f[:4, 4] = self.gamma_prev
        g = np.zeros(5)
        g[:4] = self.gamma_now
        g[4] = 1.0
        h = np.zeros(5)
        h[:4] = self.c
        return f, g, h

    def response(self, w_rad_s: np.ndarray) -> np.ndarray:
        """P(e^{jwT}) (m/V) at angular frequencies ``w_rad_s`` (rad/s)."""
        z = np.exp(1j * np.asarray(w_rad_s, dtype=float) * self.period_s)
        num = self.m_cv[None, :] * (self.m_gamma_now[None, :] + self.m_gamma_prev[None, :] / z[:, None])
        return np.sum(num / (z[:, None] - self.poles[None, :]), axis=1)


def _check_tick(tick_hz: float) -> None:
    if not (math.isfinite(tick_hz) and 1.0 <= tick_hz <= 1e9):
        raise ValueError(f"tick rate must be within [1 Hz, 1 GHz], got {tick_hz!r}")


@lru_cache(maxsize=64)
def discretise_plant(tick_hz: float) -> DiscretePlant:
    """Exact discretisation of the plant at ``tick_hz`` (Hz) with the ramp reconstruction."""
    _check_tick(tick_hz)
    m = _modal()
    t = 1.0 / tick_hz
    p1, p2 = _phi12(m.lam * t)
    g1 = m.b * t * p1
    g_now = m.b * t * p2
    g_prev = g1 - g_now
    poles = np.exp(m.lam * t)
    v = m.v
    w = np.linalg.inv(v)
    phi = (v @ np.diag(poles) @ w).real
    c = state_space()[2][0]
    return DiscretePlant(
        tick_hz=float(tick_hz),
        phi=phi,
        gamma_prev=(v @ g_prev).real,
        gamma_now=(v @ g_now).real,
        c=c.astype(float),
        poles=poles,
        m_gamma_prev=g_prev,
        m_gamma_now=g_now,
        m_cv=m.cv,
    )


def _pi_z(kp: float, ki: float, t: float, theta: float, z: np.ndarray) -> np.ndarray:
    return kp * (1.0 + ki * t * (theta * z + 1.0 - theta) / (z - 1.0))


def discrete_loop_response(
    kp: float, ki: float, tick_hz: float, w_rad_s: np.ndarray, method: PiMethod = "tustin"
) -> np.ndarray:
    """Sampled loop gain L(e^{jwT}) = C(z) P(z) at ``w_rad_s`` (rad/s, 0 < w <= pi T^-1)."""
    dp = discretise_plant(float(tick_hz))
    w = np.asarray(w_rad_s, dtype=float)
    z = np.exp(1j * w * dp.period_s)
    return _pi_z(kp, ki, dp.period_s, _theta(method), z) * dp.response(w)


def discrete_closed_loop_poles(
    kp: float, ki: float, tick_hz: float, method: PiMethod = "tustin"
) -> np.ndarray:
    """Poles (z-plane) of the sampled loop: 5-state plant + PI state (integral, V/m... 1)."""
    _check_gains(kp, ki)
    dp = discretise_plant(float(tick_hz))
    t = dp.period_s
    theta = _theta(method)
    f, g, h = dp.augmented()
    # PI: s_{k+1} = s_k + Ki T e_k,  u_k = Kp s_k + Kp (1 + theta Ki T) e_k,  e_k = -y_k
    d_c = kp * (1.0 + theta * ki * t)
    acl = np.zeros((6, 6))
    acl[:5, :5] = f - d_c * np.outer(g, h)
    acl[:5, 5] = kp * g
    acl[5, :5] = -ki * t * h
    acl[5, 5] = 1.0
    return np.asarray(np.linalg.eigvals(acl))


def _discrete_grid(dp: DiscretePlant, w_lo: float) -> np.ndarray:
    wn = math.pi * dp.tick_hz
    grids = [np.logspace(math.log10(w_lo), math.log10(wn), 6000), *_resonance_grid(_modal().lam, wn, dp.period_s)]
    w = np.unique(np.concatenate(grids))
    return w[(w > 0.0) & (w <= wn)]


def discrete_margins(
    kp: float = CHAPTER_KP,
    ki: float = CHAPTER_KI,
    tick_hz: float = DEFAULT_TICK_HZ,
    method: PiMethod = "tustin",
) -> Margins:
    """Margins of the sampled loop at ``tick_hz`` (Hz) with the ramp reconstruction's delay.

    Computed on the unit circle from the exact discretised plant (:func:`discretise_plant`)
    and the discrete PI (``method``); ``stable`` from :func:`discrete_closed_loop_poles`."""
    _check_gains(kp, ki)
    dp = discretise_plant(float(tick_hz))
    w = _discrete_grid(dp, min(ki, 1.0) * 1e-3)
    wn = math.pi * dp.tick_hz
    pm, gm, wc, wp, n = _margins_on_grid(
        lambda x: discrete_loop_response(kp, ki, tick_hz, x, method), w, nyquist_rad_s=wn
    )
    poles = discrete_closed_loop_poles(kp, ki, tick_hz, method)
    stable = bool(np.max(np.abs(poles)) < 1.0)
    return Margins(pm, gm, wc, wp, stable, float(tick_hz), n)


# --------------------------------------------------------------------------- gain proposal

#: PI-zero ratios Ki / w_c searched by :func:`propose_fine_gains` (geometric, 1/4 ... 16)
_ZERO_RATIOS = tuple(float(x) for x in np.round(0.25 * 2.0 ** (np.arange(13) / 2.0), 4))

#: detuning ladder below each ratio's largest feasible crossover (factor, steps)
_DETUNE = 0.8
_DETUNE_STEPS = 4

Objective = Literal["settle", "crossover"]


def _margins_at_crossover(
    wc: float, ratio: float, tick_hz: float, method: PiMethod
) -> tuple[float, float, Margins]:
    """Kp, Ki placing the crossover at ``wc`` (rad/s) with the PI zero at ``ratio * wc``."""
    ki = ratio * wc
    unit = discrete_loop_response(1.0, ki, tick_hz, np.array([wc]), method)[0]
    kp = 1.0 / abs(unit)
    return kp, ki, discrete_margins(kp, ki, tick_hz, method)


@dataclass(frozen=True)
class _Candidate:
    ratio: float
    kp: float
    ki: float
    margins: Margins


def _max_crossover(
    ratio: float, tick_hz: float, method: PiMethod, pm_min_deg: float, gm_min_db: float
) -> _Candidate | None:
    """Largest feasible crossover for one zero ratio (log bisection), or None."""

    def feasible(m: Margins) -> bool:
        return (
            m.stable
            and m.n_gain_crossovers == 1
            and m.phase_margin_deg >= pm_min_deg
            and m.gain_margin_db >= gm_min_db
        )

    w_top = min(0.6 * math.pi * tick_hz, 2.0e5)
    lo, hi = math.log(w_top) - math.log(1e4), math.log(w_top)
    kp, ki, m = _margins_at_crossover(math.exp(lo), ratio, tick_hz, method)
    if not feasible(m):
        return None
    k_hi, ki_hi, m_hi = _margins_at_crossover(math.exp(hi), ratio, tick_hz, method)
    if feasible(m_hi):
        return _Candidate(ratio, k_hi, ki_hi, m_hi)
    while hi - lo > 2e-3:
        mid = 0.5 * (lo + hi)
        k_m, ki_m, m_m = _margins_at_crossover(math.exp(mid), ratio, tick_hz, method)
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
       simulated 100 nm step (:func:`simulate_step`: rate limiter 1e6 V/s, +-150 V clamp,
       anti-windup, noise-free) overshoots by no more than the on-target window (2.48 nm)
       and settles first; ``objective="crossover"`` picks the largest ``w_c``.

    A zero below the crossover (``rho < 1``) is the classical PI of the chapter, right for
    fast ticks; at slow ticks the one-tick ramp delay dominates and the search moves to
    ``rho > 1``: a mostly integral controller whose small ``Kp G0`` keeps the gain margin
    near Nyquist. Maximising ``w_c`` alone drives ``rho`` to the edge of the grid (a slow
    integral tail at fast ticks, overshoot at slow ticks), hence the settle objective.
    Valid from ~500 Hz to 50 kHz (the search caps ``w_c`` at 0.6 pi/T and 2e5 rad/s). The
    margins are for the linear loop. Raises ValueError if nothing meets the targets.
    """
    _check_tick(tick_hz)
    if not 0.0 < pm_min_deg < 90.0 or not 0.0 < gm_min_db < 40.0:
        raise ValueError("targets must be 0 < pm_min_deg < 90 and 0 < gm_min_db < 40")
    if objective not in ("settle", "crossover"):
        raise ValueError(f"unknown objective {objective!r} (settle, crossover)")
    cands = [c for r in _ZERO_RATIOS if (c := _max_crossover(r, tick_hz, method, pm_min_deg, gm_min_db))]
    if not cands:
        raise ValueError(f"no PI meets PM >= {pm_min_deg} deg and GM >= {gm_min_db} dB at {tick_hz} Hz")
    if objective == "crossover":
        best = max(cands, key=lambda c: c.margins.crossover_rad_s)
        return best.kp, best.ki, best.margins
    duration = max(0.02, 100.0 / tick_hz)
    scored: list[tuple[tuple[int, float, float], _Candidate]] = []
    for top in cands:
        ladder = [top]
        for j in range(1, _DETUNE_STEPS + 1):
            kp, ki, m = _margins_at_crossover(top.margins.crossover_rad_s * _DETUNE**j, top.ratio, tick_hz, method)
            if m.stable and m.n_gain_crossovers == 1 and m.phase_margin_deg >= pm_min_deg and m.gain_margin_db >= gm_min_db:
                ladder.append(_Candidate(top.ratio, kp, ki, m))
        for c in ladder:
            st = simulate_step(c.kp, c.ki, tick_hz, method=method, duration_s=duration)
            settle = math.inf if st.settle_time_s is None else st.settle_time_s
            scored.append(((0 if st.overshoot_m <= ON_TARGET_M else 1, settle, -c.margins.crossover_rad_s), c))
    best = min(scored, key=lambda sc: sc[0])[1]
    return best.kp, best.ki, best.margins


# --------------------------------------------------------------------------- 2-DOF feedforward


@dataclass(frozen=True)
class FeedforwardProfile:
    """A rate-limited voltage profile for a step, and the model's predicted position.

    ``u_v[k]``: the feedforward sample the firmware sends at tick k (the DAC reaches it at
    ``t_{k+1}``); ``y_ref_m[k]``: the first-order model's position at ``t_k`` under the
    ramp-reconstructed profile (the reference the PI tracks); ``u_peak_v``: the profile's
    extreme; ``t_arrive_s``: when the continuous profile reaches its final voltage."""

    u_v: np.ndarray
    y_ref_m: np.ndarray
    u_final_v: float
    u_peak_v: float
    t_arrive_s: float


def _first_order_after(y0: float, u0: float, r: float, h: float, g0: float, a: float) -> float:
    """First-order model y' = a (g0 u - y), u = u0 + r t, exact after ``h`` s."""
    e = math.exp(-a * h)
    # particular solution for a ramp: y_p = g0 (u0 + r t) - g0 r / a
    yp0 = g0 * (u0 - r / a)
    yph = g0 * (u0 + r * h - r / a)
    return yph + (y0 - yp0) * e


def feedforward_profile(
    step_m: float,
    tick_hz: float = DEFAULT_TICK_HZ,
    *,
    u0_v: float = 0.0,
    rate_v_per_s: float = 0.9 * RATE_LIMIT_V_PER_S,
    v_limit_v: float = FF_V_LIMIT_V,
    n_ticks: int = 0,
) -> FeedforwardProfile:
    """Minimum-time voltage profile moving the slow-pole model by ``step_m`` (m).

    Model: ``G0 / (1 + s/a)`` (``G0`` the plant's DC gain, ``a`` its slow pole, 5,132
    rad/s). Profile (bang-bang in slope): ramp at ``+rate`` to a peak ``U_p`` (capped at
    ``v_limit_v``, holding there if needed), then at ``-rate`` down to ``U_f = u0 + step/G0``,
    with ``U_p`` (or the hold time) chosen by root finding so that the model arrives at
    the target exactly when the voltage reaches ``U_f`` (then nothing is left to settle in
    the model). ``rate`` defaults to 0.9 of the limiter, leaving the PI headroom.
    Sampled for the firmware at the ticks (value reached at the end of each tick)."""
    _check_tick(tick_hz)
    g0 = plant_dc_gain()
    a = _slow_pole_rad_s()
    t = 1.0 / tick_hz
    sgn = 1.0 if step_m >= 0.0 else -1.0
    uf = u0_v + step_m / g0
    if abs(uf) > v_limit_v:
        raise ValueError(f"step {step_m:g} m needs {uf:.1f} V, beyond the +-{v_limit_v} V fine range")
    du = abs(uf - u0_v)
    y_target = g0 * uf
    y_start = g0 * u0_v

    def end_error(peak_extra: float, hold: float) -> tuple[float, float]:
        """(model error at arrival, arrival time) for a rise of du+peak_extra."""
        up = du + peak_extra
        t1 = up / rate_v_per_s
        y = _first_order_after(y_start, u0_v, sgn * rate_v_per_s, t1, g0, a)
        u_peak = u0_v + sgn * up
        y = _first_order_after(y, u_peak, 0.0, hold, g0, a)
        t2 = peak_extra / rate_v_per_s
        y = _first_order_after(y, u_peak, -sgn * rate_v_per_s, t2, g0, a)
        return sgn * (y - y_target), t1 + hold + t2

    extra_max = max(0.0, v_limit_v - sgn * uf) if sgn > 0 else max(0.0, v_limit_v + uf)
    if du == 0.0:
        extra, hold = 0.0, 0.0
    elif end_error(extra_max, 0.0)[0] >= 0.0:
        extra = brentq(lambda x: end_error(x, 0.0)[0], 0.0, extra_max, xtol=1e-9)
        hold = 0.0
    else:
        extra = extra_max
        hold = brentq(lambda h: end_error(extra_max, h)[0], 0.0, 1.0, xtol=1e-12)
    t1 = (du + extra) / rate_v_per_s
    t_arrive = end_error(extra, hold)[1]
    u_peak = u0_v + sgn * (du + extra)

    def u_at(tt: float) -> float:
        if tt <= t1:
            return u0_v + sgn * rate_v_per_s * tt
        if tt <= t1 + hold:
            return u_peak
        if tt <= t_arrive:
            return u_peak - sgn * rate_v_per_s * (tt - t1 - hold)
        return uf

    n = max(int(n_ticks), int(math.ceil(t_arrive / t)) + 2)
    u = np.array([u_at((k + 1) * t) for k in range(n)])
    # model position at the ticks under the ramp reconstruction (u_{-1} = u0)
    y_ref = np.empty(n)
    y, u_prev = y_start, u0_v
    for k in range(n):
        y_ref[k] = y
        y = _first_order_after(y, u_prev, (u[k] - u_prev) / t, t, g0, a)
        u_prev = float(u[k])
    return FeedforwardProfile(u_v=u, y_ref_m=y_ref, u_final_v=uf, u_peak_v=u_peak, t_arrive_s=t_arrive)


# --------------------------------------------------------------------------- step simulation


@dataclass(frozen=True)
class StepResult:
    """A simulated fine step (true position, noise-free unless asked otherwise).

    ``settle_time_s``: from the setpoint change until |x - target| stays within
    ``window_m`` to the end of the run (None if it never does); ``overshoot_m``: largest
    excursion past the target; ``final_error_m`` at the end; ``max_slew_v_per_s`` and
    ``max_abs_voltage_v`` of the applied (ramped) voltage; ``t_s``/``x_m``: the position
    trace (sub-sampled within each tick); ``u_v``: the per-tick command."""

    settle_time_s: float | None
    overshoot_m: float
    final_error_m: float
    max_slew_v_per_s: float
    max_abs_voltage_v: float
    t_s: np.ndarray
    x_m: np.ndarray
    u_v: np.ndarray

    def summary(self) -> dict[str, Any]:
        """JSON-ready scalars (ms, nm, V, V/s)."""
        return {
            "settle_time_ms": None if self.settle_time_s is None else self.settle_time_s * 1e3,
            "overshoot_nm": self.overshoot_m * 1e9,
            "final_error_nm": self.final_error_m * 1e9,
            "max_slew_v_per_s": self.max_slew_v_per_s,
            "max_abs_voltage_v": self.max_abs_voltage_v,
        }


class _ExactPlant:
    """The plant integrated exactly over ramp segments, sub-sampled within each tick."""

    def __init__(self, tick_hz: float, substeps: int) -> None:
        m = _modal()
        self.t = 1.0 / tick_hz
        tau = self.t * np.arange(1, substeps + 1) / substeps
        lt = np.outer(tau, m.lam)
        p1, p2 = _phi12(lt)
        self._e = np.exp(lt)
        self._f1 = tau[:, None] * p1 * m.b[None, :]
        self._f2 = (tau[:, None] ** 2) * p2 * m.b[None, :]
        self._cv = m.cv
        self.z = np.zeros(4, dtype=complex)

    def y(self) -> float:
        """x_sub now (m)."""
        return float((self._cv @ self.z).real)

    def tick(self, u_from: float, u_to: float) -> np.ndarray:
        """Ramp the input from ``u_from`` to ``u_to`` over one tick; x_sub at the sub-steps."""
        zs = self._e * self.z[None, :] + u_from * self._f1 + ((u_to - u_from) / self.t) * self._f2
        self.z = zs[-1]
        return np.asarray((zs @ self._cv).real)


def _step_result(xs: np.ndarray, us: np.ndarray, t: float, substeps: int, step_m: float,
                 window_m: float) -> StepResult:
    ts = np.arange(xs.size) * (t / substeps)
    err = xs - step_m
    outside = np.nonzero(np.abs(err) > window_m)[0]
    if outside.size == 0:
        settle: float | None = 0.0
    elif outside[-1] == xs.size - 1:
        settle = None
    else:
        settle = float(ts[outside[-1] + 1])
    sgn = 1.0 if step_m >= 0 else -1.0
    slews = np.abs(np.diff(np.concatenate([[0.0], us]))) / t
    return StepResult(
        settle_time_s=settle,
        overshoot_m=float(max(0.0, np.max(sgn * err))),
        final_error_m=float(err[-1]),
        max_slew_v_per_s=float(np.max(slews)),
        max_abs_voltage_v=float(np.max(np.abs(us))),
        t_s=ts,
        x_m=xs,
        u_v=us,
    )


def _limit(u: float, u_prev: float, v_limit_v: float, du_max: float) -> float:
    """Clamp to +-``v_limit_v`` then rate-limit to ``u_prev +- du_max`` (as firmware_py.fine)."""
    u = min(max(u, -v_limit_v), v_limit_v)
    return min(max(u, u_prev - du_max), u_prev + du_max)


def simulate_step(
    kp: float = CHAPTER_KP,
    ki: float = CHAPTER_KI,
    tick_hz: float = DEFAULT_TICK_HZ,
    *,
    step_m: float = 100e-9,
    feedforward: bool = False,
    method: PiMethod = "tustin",
    rate_v_per_s: float | None = RATE_LIMIT_V_PER_S,
    v_limit_v: float = V_LIMIT_V,
    duration_s: float = 0.02,
    window_m: float = ON_TARGET_M,
    quantise: bool = False,
    substeps: int = 8,
) -> StepResult:
    """Simulate a step of ``step_m`` (m) from rest with the sampled PI (and feedforward).

    The analysis model of the firmware's fine loop (``firmware_py/fine.py``). The plant is
    integrated exactly (modal form) with the ramp reconstruction; the position is also
    evaluated ``substeps`` times within each tick. Each tick: measure ``y_k`` (rounded to
    1.24 nm counts if ``quantise``), ``e_k = r_k - y_k`` with ``r_k`` the target (PI) or the
    feedforward model's position (2-DOF, :func:`feedforward_profile`), the integrator
    increment ``Kp Ki T (theta e_k + (1 - theta) e_{k-1})``, ``u = u_ff + Kp e_k + I_k``, then
    the clamp and the rate limiter (``|u_k - u_{k-1}| <= rate T``); anti-windup by
    conditional integration (the increment is dropped when a limit is active and the
    increment pushes the same way), integrator bounded to the clamp - as the firmware.
    ``rate_v_per_s=None`` disables the limiter. Noise-free."""
    _check_gains(kp, ki)
    plant = _ExactPlant(float(tick_hz), substeps)
    t = plant.t
    theta = _theta(method)
    n = int(math.ceil(duration_s / t))
    if feedforward:
        ff = feedforward_profile(step_m, tick_hz, v_limit_v=min(FF_V_LIMIT_V, v_limit_v), n_ticks=n,
                                 rate_v_per_s=0.9 * (rate_v_per_s or RATE_LIMIT_V_PER_S))
        u_ff, y_ref = ff.u_v[:n], ff.y_ref_m[:n]
    else:
        u_ff, y_ref = np.zeros(n), np.full(n, step_m)
    du_max = math.inf if rate_v_per_s is None else rate_v_per_s * t
    u_prev = integ = 0.0
    e_prev: float | None = None
    xs = [np.zeros(1)]
    us = np.empty(n)
    for k in range(n):
        y = plant.y()
        if quantise:
            y = round(y / COUNT_M) * COUNT_M
        e = float(y_ref[k]) - y
        ep = e if e_prev is None else e_prev
        inc = kp * ki * t * (theta * e + (1.0 - theta) * ep)

        u_free = float(u_ff[k]) + kp * e + integ + inc
        u = _limit(u_free, u_prev, v_limit_v, du_max)
        if u != u_free and inc != 0.0 and (inc > 0.0) == (u_free > u):
            inc = 0.0
            u = _limit(float(u_ff[k]) + kp * e + integ, u_prev, v_limit_v, du_max)
        integ = min(max(integ + inc, -v_limit_v), v_limit_v)
        e_prev = e
        xs.append(plant.tick(u_prev, u))
        us[k] = u
        u_prev = u
    return _step_result(np.concatenate(xs), us, t, substeps, step_m, window_m)


def simulate_firmware_step(
    kp: float,
    ki: float,
    tick_hz: float = DEFAULT_TICK_HZ,
    *,
    two_dof: bool = True,
    step_m: float = 100e-9,
    duration_s: float = 0.02,
    window_m: float = ON_TARGET_M,
    substeps: int = 8,
) -> StepResult | None:
    """Run the firmware's own fine loop (``firmware_py.fine.FineLoop``) on the exact linear
    plant (no slip, no noise, no quantisation) for a step of ``step_m`` (m) from rest.

    Returns None if the firmware module is not importable (it is developed separately)."""
    try:
        from firmware_py.fine import FineConfig, FineLoop
        from protocol.enums import FineController
    except ImportError:
        return None
    _check_gains(kp, ki)
    cfg = FineConfig(kp_v_per_m=kp, ki_per_s=ki,
                     controller=FineController.TWO_DOF if two_dof else FineController.PI)
    plant = _ExactPlant(float(tick_hz), substeps)
    t = plant.t
    loop = FineLoop(cfg, t)
    loop.start(0.0, 0.0, 0.0, 0.0)
    loop.set_target(step_m)
    n = int(math.ceil(duration_s / t))
    v = 0.0
    xs = [np.zeros(1)]
    us = np.empty(n)
    for k in range(n):
        out = loop.update(k * t, plant.y(), v)
        u = float(out.volts)
        xs.append(plant.tick(v, u))
        us[k] = u
        v = u
    return _step_result(np.concatenate(xs), us, t, substeps, step_m, window_m)


# --------------------------------------------------------------------------- report


def _two_dof_entry(kp: float, ki: float, tick_hz: float, method: PiMethod, margins: Margins) -> dict[str, Any]:
    fw = simulate_firmware_step(kp, ki, tick_hz, duration_s=max(0.02, 100.0 / tick_hz))
    return {
        "kp_v_per_m": kp,
        "ki_per_s": ki,
        "feedback_margins": margins.as_dict(),
        "step_100nm": simulate_step(kp, ki, tick_hz, method=method, feedforward=True,
                                    duration_s=max(0.02, 100.0 / tick_hz)).summary(),
        "step_100nm_firmware": None if fw is None else fw.summary(),
    }


def design_report(
    tick_hz: float = DEFAULT_TICK_HZ,
    *,
    method: PiMethod = "tustin",
    kp: float = CHAPTER_KP,
    ki: float = CHAPTER_KI,
) -> dict[str, Any]:
    """Everything ``stickslip design`` prints, as one JSON-ready dict (keys: docs/design.md)."""
    _check_tick(tick_hz)
    dur = max(0.02, 100.0 / tick_hz)
    cont = continuous_margins(kp, ki)
    disc = discrete_margins(kp, ki, tick_hz, method)
    pkp, pki, pm = propose_fine_gains(tick_hz, method=method)
    ff = feedforward_profile(100e-9, tick_hz)
    poles = discrete_closed_loop_poles(kp, ki, tick_hz, method)
    ppoles = discrete_closed_loop_poles(pkp, pki, tick_hz, method)
    return {
        "tick_hz": float(tick_hz),
        "pi_discretisation": method,
        "reconstruction": "linear ramp from u[k-1] to u[k] over [t_k, t_k+1] (one-tick ramp delay)",
        "plant": {
            "dc_gain_nm_per_v": plant_dc_gain() * 1e9,
            "poles_rad_s": [[float(x.real), float(x.imag)] for x in _modal().lam],
        },
        "chapter": {
            "kp_v_per_m": kp,
            "ki_per_s": ki,
            "claimed": {"phase_margin_deg": CHAPTER_PM_DEG, "gain_margin_db": CHAPTER_GM_DB},
            "continuous": cont.as_dict(),
            "discrete": disc.as_dict() | {"max_pole_radius": float(np.max(np.abs(poles)))},
            "step_100nm": simulate_step(kp, ki, tick_hz, method=method, duration_s=dur).summary(),
            "why_different": _why(cont, disc, kp, ki, tick_hz),
        },
        "proposed": {
            "kp_v_per_m": pkp,
            "ki_per_s": pki,
            "rule": "per PI-zero ratio Ki/wc: largest wc with PM >= 60 deg, GM >= 10 dB, one crossover, "
            "stable (sampled loop), plus 4 detuned; pick the fastest-settling 100 nm step with "
            "overshoot <= 2.48 nm (rate limit, clamp)",
            "discrete": pm.as_dict() | {"max_pole_radius": float(np.max(np.abs(ppoles)))},
            "continuous": continuous_margins(pkp, pki).as_dict(),
            "step_100nm": simulate_step(pkp, pki, tick_hz, method=method, duration_s=dur).summary(),
        },
        "two_dof": {
            "feedforward": {
                "model": "G0/(1+s/a): DC gain and slow pole of the plant",
                "slow_pole_rad_s": _slow_pole_rad_s(),
                "rate_v_per_s": 0.9 * RATE_LIMIT_V_PER_S,
                "v_limit_v": FF_V_LIMIT_V,
                "u_final_v": ff.u_final_v,
                "u_peak_v": ff.u_peak_v,
                "arrive_ms": ff.t_arrive_s * 1e3,
            },
            "chapter_gains": _two_dof_entry(kp, ki, tick_hz, method, disc),
            "proposed_gains": _two_dof_entry(pkp, pki, tick_hz, method, pm),
        },
        "limits": {
            "rate_limit_v_per_s": RATE_LIMIT_V_PER_S,
            "v_limit_v": V_LIMIT_V,
            "on_target_window_nm": ON_TARGET_M * 1e9,
            "note": "margins are for the linear loop; the rate limiter and clamp are nonlinear "
            "(in the step simulations only); interferometer quantisation (1.24 nm) and noise "
            "are not in the margins; steps are noise-free predictions on the linear plant",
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
    lam = [x for x in _modal().lam if x.imag > 0][0]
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
