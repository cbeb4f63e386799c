"""The TRING-module's sub-step (stick regime) model, chapter equations (1.5)-(1.9).

State ``[delta, delta_dot, x_asp, x_asp_dot]`` (m, m/s), input U (V), outputs the friction
T (N) and the fine position x_sub = delta + x_asp (m). The numbers are the chapter's,
unrounded (SPEC §2.1). From them: DC gain x_sub/U = 0.947 nm/V, eigenvalues
-194,086, -5,132 and -2,715 +- 1,274,199j rad/s. The chapter's transfer function (1.10)
rounds these to 0.933 nm/V and poles -1.94e5, -5133, s^2 + 5735 s + 1.63e12; we integrate
the state-space model, and (1.10) is kept only as the reference the tests compare with.

Exact integration. The plant is stiff (a 203 kHz resonance with zeta ~ 0.002), so it is
never stepped with a small explicit integrator. The input the amplifier produces is
piecewise linear, u(t) = u0 + r t on a segment of length h, and for such a segment the
state update is exact: x(h) = e^{Ah} x0 + int_0^h e^{A(h-s)} B (u0 + r s) ds. ``A`` has
four distinct eigenvalues, so e^{Ah} = V e^{Lambda h} V^{-1}: in modal coordinates
z = V^{-1} x each mode obeys z_i' = l_i z_i + b_i u and

    z_i(h) = e^{l_i h} z_i(0) + b_i (u0 phi1(l_i h) h + r phi2(l_i h) h^2),
    phi1(a) = (e^a - 1)/a,   phi2(a) = (e^a - 1 - a)/a^2,

which is the matrix exponential of the augmented system [[A, B, 0], [0, 0, 1], [0, 0, 0]]
evaluated mode by mode. It costs four complex exponentials per segment for any h, so it
needs no cache of per-duration matrices (segment lengths vary continuously with the
sawtooth frequency). The eigenvector matrix has condition ~1.3e6, i.e. ~1e-10 relative
error; the tests check the update against ``scipy.linalg.expm`` and ``solve_ivp``.
"""

from __future__ import annotations

import cmath
from dataclasses import dataclass

import numpy as np

__all__ = [
    "A21", "A22", "A23", "A41", "A42", "A43", "B2", "B4", "C11", "C12", "C13", "D1",
    "state_space", "friction_output", "tf_110", "SubStepPlant", "PlantState",
]

# (1.6), (1.7), (1.9): SI units (m, s, V, N)
A21 = -1_023_243_521.0
A22 = -204_649.0
A23 = 44_183_761_041.0
A41 = 1_021_647_707.0
A42 = 204_330.0
A43 = -1_624_646_063_889.0
B2 = 0.969
B4 = -0.9674
C11 = -1_596.0
C12 = -0.32
C13 = -1_580_462_303.0
D1 = -1.5e-6


def state_space() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of (1.5)/(1.8) with the x_sub output only: A 4x4, B 4x1, C 1x4, D 1x1."""
    a = np.array(
        [[0.0, 1.0, 0.0, 0.0], [A21, A22, A23, 0.0], [0.0, 0.0, 0.0, 1.0], [A41, A42, A43, 0.0]]
    )
    b = np.array([[0.0], [B2], [0.0], [B4]])
    c = np.array([[1.0, 0.0, 1.0, 0.0]])
    d = np.array([[0.0]])
    return a, b, c, d


def friction_output() -> tuple[np.ndarray, float]:
    """(C_T, D_T) of the friction output T = C_T x + D_T U (1.8), in N."""
    return np.array([C11, C12, C13, 0.0]), D1


def tf_110(s: complex | np.ndarray) -> complex | np.ndarray:
    """The chapter's transfer function (1.10) x_sub/U in m/V, evaluated at ``s`` (rad/s)."""
    return 1.5e-3 * (s**2 + 1.01e15) / ((s + 1.94e5) * (s + 5133.0) * (s**2 + 5735.0 * s + 1.63e12))


def _phi12(a: complex) -> tuple[complex, complex]:
    """phi1(a) = (e^a-1)/a and phi2(a) = (e^a-1-a)/a^2, with a series near 0 (no cancellation)."""
    if abs(a) < 1e-3:
        a2 = a * a
        return 1.0 + a / 2.0 + a2 / 6.0 + a2 * a / 24.0, 0.5 + a / 6.0 + a2 / 24.0 + a2 * a / 120.0
    ea = cmath.exp(a)
    return (ea - 1.0) / a, (ea - 1.0 - a) / (a * a)


@dataclass(frozen=True, slots=True)
class PlantState:
    """Physical state snapshot: delta (m), delta_dot (m/s), x_asp (m), x_asp_dot (m/s)."""

    delta: float
    delta_dot: float
    x_asp: float
    x_asp_dot: float

    @property
    def x_sub(self) -> float:
        """Fine position x_sub = delta + x_asp (m)."""
        return self.delta + self.x_asp


class SubStepPlant:
    """The sub-step model with exact piecewise-linear-input integration (see module doc).

    The state is kept in modal coordinates; :meth:`x_sub` and :meth:`state` map back.
    Starts at rest (all zeros, which is the equilibrium for U = 0).
    """

    def __init__(self) -> None:
        a, b, c, _ = state_space()
        lam, v = np.linalg.eig(a)
        w = np.linalg.inv(v)
        self._lam: list[complex] = [complex(x) for x in lam]
        self._b: list[complex] = [complex(x) for x in (w @ b[:, 0])]
        # rows of V for each physical state, and the x_sub output row C V
        self._v_rows: list[list[complex]] = [[complex(x) for x in row] for row in v]
        self._cv: list[complex] = [complex(x) for x in (c @ v)[0]]
        self._w = w
        self._z: list[complex] = [0j, 0j, 0j, 0j]
        a_inv = np.linalg.inv(a)
        self.dc_gain_m_per_v: float = float(-(c @ a_inv @ b)[0, 0])
        """Static gain x_sub/U (m/V), 0.947e-9 for the chapter's numbers."""

    @property
    def eigenvalues(self) -> tuple[complex, ...]:
        """Eigenvalues of A (rad/s)."""
        return tuple(self._lam)

    def reset(self, state: PlantState | None = None) -> None:
        """Set the physical state (default: at rest)."""
        if state is None:
            self._z = [0j, 0j, 0j, 0j]
            return
        x = np.array([state.delta, state.delta_dot, state.x_asp, state.x_asp_dot])
        self._z = [complex(v) for v in self._w @ x]

    def advance(self, h: float, u0: float, rate: float = 0.0) -> None:
        """Integrate exactly over ``h`` seconds with u(t) = u0 + rate t (V, V/s)."""
        if h <= 0.0:
            return
        z = self._z
        for i in range(4):
            lam = self._lam[i]
            a = lam * h
            p1, p2 = _phi12(a)
            z[i] = cmath.exp(a) * z[i] + self._b[i] * (u0 * p1 * h + rate * p2 * h * h)

    def x_sub(self) -> float:
        """Fine position x_sub (m)."""
        cv, z = self._cv, self._z
        return (cv[0] * z[0] + cv[1] * z[1] + cv[2] * z[2] + cv[3] * z[3]).real

    def state(self) -> PlantState:
        """Physical state (m, m/s)."""
        vals = [sum(row[j] * self._z[j] for j in range(4)).real for row in self._v_rows]
        return PlantState(*vals)

    def friction(self, u: float) -> float:
        """Friction T (N) at input ``u`` (1.8)."""
        s = self.state()
        return C11 * s.delta + C12 * s.delta_dot + C13 * s.x_asp + D1 * u
