"""Linear models of the fine loop for frequency-domain analysis: the plant, continuous and
sampled, and the firmware's PI in the z-domain.

Units: position m, voltage V, time s, angular frequency rad/s, Kp in V/m, Ki in 1/s.

Plant. ``A, B, C`` always come from :func:`virtual_board.plant.state_space` (the board's
model, chapter (1.5)-(1.9)); nothing here re-derives it. The continuous response
``G(jw) = C (jwI - A)^{-1} B`` is evaluated in modal form (``A = V diag(lambda) V^{-1}``,
the decomposition :class:`virtual_board.plant.SubStepPlant` integrates with), vectorised
over frequency; that is only a fast and well-conditioned way to evaluate the same matrices.

Sampled plant (what the firmware runs). At tick ``k`` (``t_k = k T``) the firmware reads
``y_k = x_sub(t_k)``, computes ``u_k`` and sends ``DriveDC(u_k, ramp_s=T)``; the board's
amplifier ramps linearly from ``u_{k-1}`` (reached at ``t_k``) to ``u_k`` (reached at
``t_{k+1}``). On ``[t_k, t_{k+1}]`` the input is ``u(t_k + s) = u_{k-1} + (u_k - u_{k-1}) s/T``,
so exactly::

    x_{k+1} = Phi x_k + Gamma_prev u_{k-1} + Gamma_now u_k,    y_k = C x_k
    Phi        = e^{A T}
    Gamma_1    = int_0^T e^{A (T - s)} B ds
    Gamma_now  = (1/T) int_0^T e^{A (T - s)} B s ds
    Gamma_prev = Gamma_1 - Gamma_now

all read off one matrix exponential (:func:`scipy.linalg.expm`) of the augmented
ramp-input system ``[[A, B, 0], [0, 0, 1], [0, 0, 0]] T``. With the held input ``u_{k-1}``
as a fifth state, ``P(z) = C (zI - Phi)^{-1} (Gamma_now + Gamma_prev z^{-1})``: a
first-order (triangle) hold delayed by one tick (about ``w T`` of phase lag and a
``sinc^2`` roll-off).

PI. The firmware's law (``firmware_py/fine.py``, :class:`firmware_py.fine.PIController`):
direct proportional path and a trapezoidal (Tustin) integrator,
``I_k = I_{k-1} + Kp Ki T (e_k + e_{k-1})/2``, ``u_k = Kp e_k + I_k``, i.e.
``C(z) = Kp (1 + Ki T (z + 1) / (2 (z - 1)))``. :func:`discrete_pi` gives it as polynomial
coefficients; ``method="backward"`` (``I_k = I_{k-1} + Kp Ki T e_k``) and ``"forward"``
(``... e_{k-1}``) are offered for study only: the firmware does not run them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
from scipy.linalg import expm

from firmware_py.fine import FineConfig
from virtual_board.plant import state_space

__all__ = [
    "PiMethod",
    "check_gains",
    "check_tick",
    "plant_eigenvalues",
    "plant_response",
    "loop_response",
    "continuous_closed_loop_poles",
    "DiscretePlant",
    "discretise_plant",
    "discrete_pi",
    "delay_comp_model",
    "discrete_loop_response",
    "discrete_closed_loop_poles",
]

PiMethod = Literal["backward", "tustin", "forward"]
#: integrator weight theta on e_k (1 - theta on e_{k-1}); tustin is the firmware's
_THETA: dict[str, float] = {"backward": 1.0, "tustin": 0.5, "forward": 0.0}


def _theta(method: str) -> float:
    try:
        return _THETA[method]
    except KeyError:
        raise ValueError(f"unknown PI discretisation {method!r} (backward, tustin, forward)") from None


def check_gains(kp: float, ki: float) -> None:
    """Refuse gains that are not positive and finite (ValueError)."""
    if not (math.isfinite(kp) and kp > 0.0):
        raise ValueError(f"Kp must be a positive finite gain in V/m, got {kp!r}")
    if not (math.isfinite(ki) and ki > 0.0):
        raise ValueError(f"Ki must be a positive finite rate in 1/s, got {ki!r}")


def check_tick(tick_hz: float) -> None:
    """Refuse a tick rate outside [1 Hz, 1 GHz] (ValueError)."""
    if not (math.isfinite(tick_hz) and 1.0 <= tick_hz <= 1e9):
        raise ValueError(f"tick rate must be within [1 Hz, 1 GHz], got {tick_hz!r}")


# --------------------------------------------------------------------------- continuous


@dataclass(frozen=True)
class _Modal:
    lam: np.ndarray  # eigenvalues of A (rad/s), complex (4,)
    v: np.ndarray  # eigenvectors, complex (4, 4)
    w: np.ndarray  # V^{-1}
    b: np.ndarray  # V^{-1} B, complex (4,)
    cv: np.ndarray  # C V, complex (4,)


@lru_cache(maxsize=1)
def _modal() -> _Modal:
    """Modal form of the board's (A, B, C): for vectorised frequency responses only."""
    a, b, c, d = state_space()
    if float(d[0, 0]) != 0.0:
        raise ValueError("the sub-step plant is expected to be strictly proper")
    lam, v = np.linalg.eig(a)
    w = np.linalg.inv(v)
    return _Modal(lam=lam, v=v, w=w, b=w @ b[:, 0], cv=(c @ v)[0])


def plant_eigenvalues() -> np.ndarray:
    """Eigenvalues of the board's A (rad/s), complex, in numpy's order."""
    return _modal().lam.copy()


def plant_response(w_rad_s: np.ndarray | float) -> np.ndarray:
    """G(jw) = C (jwI - A)^{-1} B (m/V) of the board's state space at ``w_rad_s`` (rad/s)."""
    m = _modal()
    s = 1j * np.atleast_1d(np.asarray(w_rad_s, dtype=float))
    return np.sum((m.cv * m.b)[None, :] / (s[:, None] - m.lam[None, :]), axis=1)


def loop_response(kp: float, ki: float, w_rad_s: np.ndarray | float) -> np.ndarray:
    """Continuous loop gain L(jw) = Kp (1 + Ki/(jw)) G(jw) (dimensionless)."""
    w = np.atleast_1d(np.asarray(w_rad_s, dtype=float))
    return kp * (1.0 + ki / (1j * w)) * plant_response(w)


def continuous_closed_loop_poles(kp: float, ki: float) -> np.ndarray:
    """Eigenvalues (rad/s) of Kp (1 + Ki/s) around the plant (state: plant + integral of e)."""
    check_gains(kp, ki)
    a, b, c, _ = state_space()
    acl = np.block([[a - kp * b @ c, kp * ki * b], [-c, np.zeros((1, 1))]])
    return np.asarray(np.linalg.eigvals(acl))


# --------------------------------------------------------------------------- sampled plant


@dataclass(frozen=True)
class DiscretePlant:
    """The plant sampled at ``tick_hz`` with the ramp-over-the-next-tick reconstruction.

    ``x_{k+1} = phi x_k + gamma_prev u_{k-1} + gamma_now u_k``, ``y_k = c x_k`` (x in the
    plant's physical coordinates, m and m/s; u in V; y in m). ``poles``: e^{lambda T}.
    The ``m_*`` fields are the same matrices in the modal coordinates of A, used for
    vectorised frequency responses."""

    tick_hz: float
    phi: np.ndarray
    gamma_prev: np.ndarray
    gamma_now: np.ndarray
    c: np.ndarray
    poles: np.ndarray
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


@lru_cache(maxsize=64)
def discretise_plant(tick_hz: float) -> DiscretePlant:
    """Exact discretisation of the board's plant at ``tick_hz`` (Hz) under the one-tick ramp:
    ``expm`` of the augmented ramp-input system (module docstring)."""
    check_tick(tick_hz)
    a, b, c, _ = state_space()
    t = 1.0 / tick_hz
    aug = np.zeros((6, 6))
    aug[:4, :4] = a
    aug[:4, 4] = b[:, 0]
    aug[4, 5] = 1.0
    e = expm(aug * t)
    phi, gamma_1, gamma_now = e[:4, :4], e[:4, 4], e[:4, 5] / t
    gamma_prev = gamma_1 - gamma_now
    m = _modal()
    return DiscretePlant(
        tick_hz=float(tick_hz),
        phi=phi,
        gamma_prev=gamma_prev,
        gamma_now=gamma_now,
        c=c[0].astype(float),
        poles=np.exp(m.lam * t),
        m_gamma_prev=m.w @ gamma_prev,
        m_gamma_now=m.w @ gamma_now,
        m_cv=m.cv,
    )


# --------------------------------------------------------------------------- sampled PI and loop


def discrete_pi(kp: float, ki: float, tick_hz: float, method: PiMethod = "tustin") -> tuple[np.ndarray, np.ndarray]:
    """(num, den) of the sampled PI ``C(z) = Kp (1 + Ki T (theta z + 1 - theta)/(z - 1))``,
    descending powers of z (equally: of z^-1, for :func:`scipy.signal.lfilter`).

    ``method="tustin"`` (theta = 1/2) is the firmware's :class:`firmware_py.fine.PIController`
    exactly (tested on step sequences): ``u_k = Kp e_k + I_k``,
    ``I_k = I_{k-1} + Kp Ki T (e_k + e_{k-1})/2``, with ``e_{-1} = 0``. The integrator
    bound and the anti-windup of the firmware are nonlinear and not in C(z)."""
    check_gains(kp, ki)
    check_tick(tick_hz)
    theta = _theta(method)
    kit = ki / tick_hz
    num = np.array([kp * (1.0 + theta * kit), kp * ((1.0 - theta) * kit - 1.0)])
    return num, np.array([1.0, -1.0])


def check_delay(delay_ticks: int) -> None:
    """``delay_ticks``: whole ticks of loop delay beyond the one-tick ramp, 0..8."""
    if isinstance(delay_ticks, bool) or int(delay_ticks) != delay_ticks or not 0 <= delay_ticks <= 8:
        raise ValueError(f"delay_ticks {delay_ticks!r} must be an integer in [0, 8]")


def delay_comp_model(tick_hz: float, delay_comp: bool = True) -> tuple[float, float, float]:
    """The firmware's delay compensation (:mod:`firmware_py.fine`, "Loop delay") sampled at
    ``tick_hz``: (a, b0, b1) of z_k = a z_{k-1} + b0 d_{k-1} + b1 d_k, the first-order model
    (``fine.model_gain`` g, ``fine.model_pole`` p at their defaults) driven by d ramped
    linearly over the tick; all zero without it. M(z) = (b1 + b0 z^-1) / (1 - a z^-1),
    M(1) = g."""
    if not delay_comp:
        return 0.0, 0.0, 0.0
    cfg = FineConfig()
    g, p = cfg.model_gain_m_per_v, cfg.model_pole_rad_s
    pt = p / float(tick_hz)
    a = math.exp(-pt)
    b1 = g * (1.0 - (1.0 - a) / pt)
    return a, g * (1.0 - a) - b1, b1


def discrete_loop_response(
    kp: float, ki: float, tick_hz: float, w_rad_s: np.ndarray, method: PiMethod = "tustin", delay_ticks: int = 0,
    delay_comp: bool = True,
) -> np.ndarray:
    """Sampled loop gain L(e^{jwT}) = C(z) [z^-D P(z) + M(z) z^-1 (1 - z^-D)] at ``w_rad_s``
    (rad/s, 0 < w <= pi T^-1); ``delay_ticks`` D: the wall-clock loop's extra delay (a sample
    that is older than the tick, a drive that reaches the board later), in whole ticks;
    ``delay_comp``: the firmware's ``fine.delay_comp`` (:mod:`firmware_py.fine`, "Loop
    delay"), which feeds the PI y_k + z_k, z the model M (:func:`delay_comp_model`) driven by
    d_k = u_{k-1} - u_{k-1-D}; M = 0 without it, and for D = 0 the two are the same loop."""
    check_delay(delay_ticks)
    dp = discretise_plant(float(tick_hz))
    num, den = discrete_pi(kp, ki, tick_hz, method)
    z = np.exp(1j * np.asarray(w_rad_s, dtype=float) * dp.period_s)
    d = int(delay_ticks)
    a, b0, b1 = delay_comp_model(tick_hz, delay_comp)
    model = (b1 + b0 / z) / (1.0 - a / z)
    seen = dp.response(w_rad_s) * z ** (-d) + model * (1.0 - z ** (-d)) / z
    return np.polyval(num, z) / np.polyval(den, z) * seen


def discrete_closed_loop_poles(kp: float, ki: float, tick_hz: float, method: PiMethod = "tustin",
                               delay_ticks: int = 0, delay_comp: bool = True) -> np.ndarray:
    """Poles (z-plane) of the sampled loop: the 5-state plant, the PI's state, and
    ``delay_ticks`` D shift states of the command (the plant runs u_{k-D}); with
    ``delay_comp`` (and D >= 1) two more, the compensation's model state and its last input:
    the PI sees y_k + z_k (:func:`discrete_loop_response`)."""
    check_delay(delay_ticks)
    dp = discretise_plant(float(tick_hz))
    num, _ = discrete_pi(kp, ki, tick_hz, method)
    # C(z) = d + r/(z - 1): s_{k+1} = s_k + e_k, u_k = r s_k + d e_k, e_k = -y_k
    d, r = float(num[0]), float(num[0] + num[1])
    f, g, h = dp.augmented()
    n_d = int(delay_ticks)
    comp = bool(delay_comp) and n_d > 0
    n = 6 + n_d + (2 if comp else 0)
    y_row = np.zeros(n)  # what the PI sees, as a row over the state
    y_row[:5] = h
    acl = np.zeros((n, n))
    if comp:
        # + z_k = a w_k + b0 p_k + b1 d_k, with d_k = u_{k-1} - u_{k-1-D} (q1 holds u_{k-1},
        # the plant's held input u_{k-1-D}), w_k = z_{k-1} and p_k = d_{k-1} two more states
        a, b0, b1 = delay_comp_model(tick_hz)
        iw, ip = 6 + n_d, 7 + n_d
        d_row = np.zeros(n)
        d_row[6] += 1.0
        d_row[4] -= 1.0
        z_row = b1 * d_row
        z_row[iw] += a
        z_row[ip] += b0
        y_row += z_row
        acl[iw, :] = z_row  # w_{k+1} = z_k
        acl[ip, :] = d_row  # p_{k+1} = d_k
    acl[:5, :5] = f
    acl[5, :] = -y_row  # s_{k+1} = s_k - y_k
    acl[5, 5] += 1.0
    u_row = -d * y_row  # u_k as a row over the state: r s_k - d y_k
    u_row[5] += r
    if n_d == 0:
        acl[:5, :] += np.outer(g, u_row)
    else:
        acl[:5, 5 + n_d] += g  # the plant is driven by the oldest stored command u_{k-D}
        acl[6, :] = u_row  # q1_{k+1} = u_k
        for i in range(1, n_d):
            acl[6 + i, 5 + i] = 1.0  # q_{i+1, k+1} = q_{i, k}
    return np.asarray(np.linalg.eigvals(acl))
