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
evaluated mode by mode. Multiplied out, the same update is

    z_i(h) = e^{l_i h} z_i(0) + (b_i/l_i) ((e^{l_i h} - 1)(u0 + r/l_i) - r h),

which needs no division per segment (1/l_i and b_i/l_i are constants), so that is what
runs for |l_i h| >= 1e-3; below, both forms lose digits to cancellation (~1e-16/|a|
relative), and the phi1/phi2 series (error ~|a|^4/120) is used instead. It needs no cache
of per-duration matrices (segment lengths vary continuously with the sawtooth frequency).
The eigenvector matrix has condition ~1.3e6, i.e. ~1e-10 relative error; the tests check
the update against ``scipy.linalg.expm`` and ``solve_ivp``.

Conjugate symmetry. ``A`` is real, so its eigenvalues are two real ones (-5,132 and
-194,086 rad/s) and one complex pair l, conj(l) (-2,715 +- 1,274,199j rad/s). For a real
state and a real input the modal coordinates of the pair stay conjugate, and so do their
input and output coefficients; x_sub = cv_r1 z_r1 + cv_r2 z_r2 + 2 Re(cv_c z_c). The plant
therefore carries the two real modes as floats (``math.exp``) and only the upper mode of
the pair (one ``cmath.exp``): per segment two real and one complex exponential instead of
four complex ones. This is the per-tick hot path of lock-step simulation, and
:meth:`virtual_board.board.VirtualBoard.advance_to` runs the same arithmetic inline (the
tests hold the two bit-identical).
"""

from __future__ import annotations

import cmath
import math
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


def state_space(
    gain_scale: float = 1.0, pole_scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of (1.5)/(1.8) with the x_sub output only: A 4x4, B 4x1, C 1x4, D 1x1.

    ``pole_scale`` k and ``gain_scale`` g give the mismatched stage of
    :class:`SubStepPlant`: A -> k A, B -> g k B, i.e. G(s) -> g G(s/k) (the defaults, 1,
    return the chapter's matrices bit for bit)."""
    a = pole_scale * np.array(
        [[0.0, 1.0, 0.0, 0.0], [A21, A22, A23, 0.0], [0.0, 0.0, 0.0, 1.0], [A41, A42, A43, 0.0]]
    )
    b = (gain_scale * pole_scale) * np.array([[0.0], [B2], [0.0], [B4]])
    c = np.array([[1.0, 0.0, 1.0, 0.0]])
    d = np.array([[0.0]])
    return a, b, c, d


def friction_output() -> tuple[np.ndarray, float]:
    """(C_T, D_T) of the friction output T = C_T x + D_T U (1.8), in N."""
    return np.array([C11, C12, C13, 0.0]), D1


def tf_110(s: complex | np.ndarray) -> complex | np.ndarray:
    """The chapter's transfer function (1.10) x_sub/U in m/V, evaluated at ``s`` (rad/s)."""
    return 1.5e-3 * (s**2 + 1.01e15) / ((s + 1.94e5) * (s + 5133.0) * (s**2 + 5735.0 * s + 1.63e12))


#: |l h| below which phi1, phi2 come from their series (the closed forms cancel there): the
#: error of the 4-term series is ~|a|^4/120 < 1e-14, that of the closed form ~1e-16/|a|.
SERIES_ABS_A = 1e-3


def _phi12(a: complex) -> tuple[complex, complex]:
    """phi1(a) = (e^a-1)/a and phi2(a) = (e^a-1-a)/a^2, with a series near 0 (no cancellation).

    The reference for the tests; :meth:`SubStepPlant.advance` computes the same inline."""
    if abs(a) < SERIES_ABS_A:
        a2 = a * a
        return 1.0 + a / 2.0 + a2 / 6.0 + a2 * a / 24.0, 0.5 + a / 6.0 + a2 / 24.0 + a2 * a / 120.0
    ea = cmath.exp(a)
    return (ea - 1.0) / a, (ea - 1.0 - a) / (a * a)


_Modes = tuple[float, float, complex, float, float, complex, float, float, complex, float, float, complex, float]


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

    The state is kept in modal coordinates, two real modes ``_z0``, ``_z1`` (float) and the
    upper mode ``_z2`` (complex) of the conjugate pair; :meth:`x_sub` and :meth:`state`
    map back. Starts at rest (all zeros, which is the equilibrium for U = 0).

    ``_modes`` = (l0, l1, l2, 1/l0, 1/l1, 1/l2, b0/l0, b1/l1, b2/l2, b0, b1, b2, h2): the
    carried modes' eigenvalues (rad/s), their inverses, input coefficients over eigenvalue
    and input coefficients, and the segment length (s) below which the complex mode
    takes the series. The board's fused loop reads these and ``_z0.._z2`` directly (one
    attribute load per call instead of a method call per piece).

    A stage that differs from the model (``BoardConfig.plant_gain_scale`` g and
    ``plant_pole_scale`` k, dimensionless): x_sub/U = g G(s/k), the chapter's model with
    its static gain times g and every pole (and zero) times k, i.e. time constants over k
    with the same damping ratios. The stage is A -> k A, B -> g k B (:func:`state_space`):
    the eigenvectors are those of A, so the scaling is applied to the modal data exactly
    (eigenvalues times k, modal input coefficients times g k) rather than by a second
    eigendecomposition; with g = k = 1 every number is the chapter's, bit for bit.
    """

    def __init__(self, gain_scale: float = 1.0, pole_scale: float = 1.0) -> None:
        if not (math.isfinite(gain_scale) and gain_scale > 0.0 and math.isfinite(pole_scale) and pole_scale > 0.0):
            raise ValueError(f"plant scales must be finite and > 0, got gain {gain_scale!r}, poles {pole_scale!r}")
        a, b, c, _ = state_space()
        lam, v = np.linalg.eig(a)
        w = np.linalg.inv(v)
        lam = pole_scale * lam  # eig(k A) = k eig(A), same eigenvectors (x 1.0 is exact)
        self._lam: tuple[complex, ...] = tuple(complex(x) for x in lam)
        real = [i for i, x in enumerate(lam) if x.imag == 0.0]
        upper = [i for i, x in enumerate(lam) if x.imag > 0.0]
        if len(real) != 2 or len(upper) != 1:
            raise ArithmeticError(f"expected two real eigenvalues and one complex pair, got {lam}")
        # real eigenvalue -> real eigenvector (LAPACK); inv(V) leaves ~1e-24-relative
        # imaginary dust on their rows, which cannot reach x_sub (their C V entries are real)
        self._idx: tuple[int, int, int] = (real[0], real[1], upper[0])
        r0, r1, p = self._idx
        bm = (gain_scale * pole_scale) * (w @ b[:, 0])  # W (g k B)
        cv = (c @ v)[0]
        l0, l1, l2 = float(lam[r0].real), float(lam[r1].real), complex(lam[p])
        b0, b1, b2 = float(bm[r0].real), float(bm[r1].real), complex(bm[p])
        if not (l0 < 0.0 and l1 < 0.0):
            raise ArithmeticError("the real modes must be stable (the series test assumes l < 0)")
        self._modes: _Modes = (
            l0, l1, l2, 1.0 / l0, 1.0 / l1, 1.0 / l2, b0 / l0, b1 / l1, b2 / l2, b0, b1, b2,
            SERIES_ABS_A / abs(l2))
        self._cv: tuple[float, float, complex] = (float(cv[r0].real), float(cv[r1].real), complex(cv[p]))
        # rows of V for each physical state, restricted to the carried modes
        self._v_rows: list[tuple[float, float, complex]] = [
            (float(row[r0].real), float(row[r1].real), complex(row[p])) for row in v]
        self._w = w
        self._z0 = 0.0
        self._z1 = 0.0
        self._z2 = 0j
        a, b, c, _ = state_space(gain_scale, pole_scale)
        a_inv = np.linalg.inv(a)
        self.dc_gain_m_per_v: float = float(-(c @ a_inv @ b)[0, 0])
        """Static gain x_sub/U (m/V), 0.947e-9 for the chapter's numbers (times gain_scale)."""

    @property
    def eigenvalues(self) -> tuple[complex, ...]:
        """Eigenvalues of A (rad/s), all four."""
        return self._lam

    def reset(self, state: PlantState | None = None) -> None:
        """Set the physical state (default: at rest)."""
        if state is None:
            self._z0, self._z1, self._z2 = 0.0, 0.0, 0j
            return
        x = np.array([state.delta, state.delta_dot, state.x_asp, state.x_asp_dot])
        z = self._w @ x
        r0, r1, p = self._idx
        self._z0, self._z1, self._z2 = float(z[r0].real), float(z[r1].real), complex(z[p])

    def advance(self, h: float, u0: float, rate: float = 0.0) -> None:
        """Integrate exactly over ``h`` seconds with u(t) = u0 + rate t (V, V/s).

        Per carried mode (see the module doc for the closed form and the series branch).
        Any change here must be mirrored in :meth:`virtual_board.board.VirtualBoard.advance_to`,
        which inlines it; ``tests/test_board_fastpath.py`` holds the two bit-identical."""
        if h <= 0.0:
            return
        l0, l1, l2, il0, il1, il2, g0, g1, g2, b0, b1, b2, h2 = self._modes
        rh = rate * h
        a = l0 * h
        e = math.exp(a)
        if a > -SERIES_ABS_A:  # l0 < 0, so this is |a| < SERIES_ABS_A
            c1, c2, a2 = u0 * h, rh * h, a * a
            self._z0 = e * self._z0 + b0 * (c1 * (1.0 + a / 2.0 + a2 / 6.0 + a2 * a / 24.0)
                                            + c2 * (0.5 + a / 6.0 + a2 / 24.0 + a2 * a / 120.0))
        else:
            self._z0 = e * self._z0 + g0 * ((e - 1.0) * (u0 + rate * il0) - rh)
        a = l1 * h
        e = math.exp(a)
        if a > -SERIES_ABS_A:
            c1, c2, a2 = u0 * h, rh * h, a * a
            self._z1 = e * self._z1 + b1 * (c1 * (1.0 + a / 2.0 + a2 / 6.0 + a2 * a / 24.0)
                                            + c2 * (0.5 + a / 6.0 + a2 / 24.0 + a2 * a / 120.0))
        else:
            self._z1 = e * self._z1 + g1 * ((e - 1.0) * (u0 + rate * il1) - rh)
        ac = l2 * h
        ec = cmath.exp(ac)
        if h < h2:  # |l2 h| < SERIES_ABS_A
            c1, c2, ac2 = u0 * h, rh * h, ac * ac
            self._z2 = ec * self._z2 + b2 * (c1 * (1.0 + ac / 2.0 + ac2 / 6.0 + ac2 * ac / 24.0)
                                             + c2 * (0.5 + ac / 6.0 + ac2 / 24.0 + ac2 * ac / 120.0))
        else:
            self._z2 = ec * self._z2 + g2 * ((ec - 1.0) * (u0 + rate * il2) - rh)

    def x_sub(self) -> float:
        """Fine position x_sub (m)."""
        cv0, cv1, cv2 = self._cv
        return cv0 * self._z0 + cv1 * self._z1 + 2.0 * (cv2 * self._z2).real

    def state(self) -> PlantState:
        """Physical state (m, m/s)."""
        z0, z1, z2 = self._z0, self._z1, self._z2
        vals = [v0 * z0 + v1 * z1 + 2.0 * (v2 * z2).real for v0, v1, v2 in self._v_rows]
        return PlantState(*vals)

    def friction(self, u: float) -> float:
        """Friction T (N) at input ``u`` (1.8)."""
        s = self.state()
        return C11 * s.delta + C12 * s.delta_dot + C13 * s.x_asp + D1 * u

