"""The sub-step plant against SPEC §2.1, the chapter's (1.10) and independent integrators."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from host.sim.openloop import freqresp
from virtual_board.plant import SubStepPlant, state_space, tf_110


def test_dc_gain_and_eigenvalues_match_spec() -> None:
    plant = SubStepPlant()
    assert plant.dc_gain_m_per_v == pytest.approx(0.947e-9, rel=5e-3)
    lam = sorted(plant.eigenvalues, key=lambda z: (z.real, z.imag))
    expected = sorted([-194_086, -5_132, complex(-2_715, 1_274_199), complex(-2_715, -1_274_199)],
                      key=lambda z: (complex(z).real, complex(z).imag))
    for got, want in zip(lam, expected, strict=True):
        assert abs(got - want) <= 5e-3 * abs(want)
        assert got.real == pytest.approx(complex(want).real, rel=5e-3)


def test_chapter_tf_110_is_the_rounded_model() -> None:
    # (1.10) has DC gain 0.933 nm/V: 1.5 % below the state-space model (the chapter rounded)
    assert abs(tf_110(0.0)) == pytest.approx(0.933e-9, rel=2e-3)
    assert abs(tf_110(0.0)) / SubStepPlant().dc_gain_m_per_v == pytest.approx(0.985, abs=0.003)


def test_frequency_response_within_3_percent_of_110_below_20khz() -> None:
    data = freqresp()
    assert len(data["points"]) >= 20
    worst = 0.0
    for p in data["points"]:
        assert p["frequency_hz"] <= 20_000
        meas = p["gain_nm_per_v"] * complex(math.cos(math.radians(p["phase_deg"])),
                                            math.sin(math.radians(p["phase_deg"])))
        ref = p["gain_110_nm_per_v"] * complex(math.cos(math.radians(p["phase_110_deg"])),
                                               math.sin(math.radians(p["phase_110_deg"])))
        worst = max(worst, abs(meas - ref) / abs(ref))
        assert p["slip_events"] == 0
        # and the board's harmonic experiment matches its own state-space model closely
        assert p["gain_nm_per_v"] == pytest.approx(p["gain_state_space_nm_per_v"], rel=2e-3)
    assert worst < 0.03
    # the roll-off of the 817 Hz pole: gain at 20 kHz is ~3.5 % of DC
    assert data["points"][-1]["gain_nm_per_v"] == pytest.approx(0.0327, rel=0.02)


def _segments() -> list[tuple[float, float]]:
    """(duration s, slope V/s) pieces of a 2 ms ramps-and-holds waveform, all within stick."""
    return [(2e-4, 5e5), (3e-4, 0.0), (1e-4, -8e5), (4e-4, 0.0), (2.5e-4, 1.2e6),
            (1.5e-4, -1.0e6), (6e-4, 0.0)]


def test_exact_integration_matches_solve_ivp_to_0p01_nm() -> None:
    """Against an independent integrator, segment by segment. The reference is DOP853 at
    rtol 1e-10 (its own error here ~4e-19 m): at this accuracy the step size is set by
    resolving the 203 kHz resonance, not by stiffness, and Radau at the same tolerances
    agrees (3e-21 m) but takes 40x longer (9 s); the bound is the same 0.01 nm."""
    a, b, c, _ = state_space()
    plant = SubStepPlant()
    outs = []
    u = 0.0
    for h, rate in _segments():
        plant.advance(h, u, rate)
        u += rate * h
        outs.append(plant.x_sub())

    x = np.zeros(4)
    ref = []
    t0 = u0 = 0.0
    for h, rate in _segments():
        def rhs(t: float, x: np.ndarray, u0: float = u0, rate: float = rate, t0: float = t0) -> np.ndarray:
            return a @ x + b[:, 0] * (u0 + rate * (t - t0))  # the amplifier's linear piece

        sol = solve_ivp(rhs, (t0, t0 + h), x, method="DOP853", rtol=1e-10, atol=[1e-20, 1e-14, 1e-20, 1e-14])
        assert sol.success
        x = sol.y[:, -1]
        ref.append(float(c[0] @ x))
        t0, u0 = t0 + h, u0 + rate * h
    assert t0 == pytest.approx(2e-3)
    err = max(abs(o - r) for o, r in zip(outs, ref, strict=True))
    assert err < 0.01e-9
    assert max(abs(r) for r in ref) > 50e-9  # the test drives a real motion


def test_modal_update_equals_augmented_matrix_exponential() -> None:
    a, b, c, _ = state_space()
    m = np.zeros((6, 6))
    m[:4, :4] = a
    m[:4, 4] = b[:, 0]
    m[4, 5] = 1.0
    rng = np.random.default_rng(7)
    plant = SubStepPlant()
    x = np.zeros(6)
    for _ in range(50):
        h = float(rng.uniform(1e-7, 2e-4))
        u0 = float(rng.uniform(-150, 150))
        rate = float(rng.uniform(-1e6, 1e6))
        x[4], x[5] = u0, rate
        x = expm(m * h) @ x
        plant.advance(h, u0, rate)
        assert plant.x_sub() == pytest.approx(float(c[0] @ x[:4]), abs=1e-15)
