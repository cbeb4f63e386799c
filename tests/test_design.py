"""host.analysis.design and ``stickslip design``: margins checked against python-control, the sampled
loop against scipy's first-order hold, the z-domain PI against the firmware's PIController, the
proposals against the closed-loop poles; steps are the firmware's FineLoop on the virtual board.

python-control (``control``, in the ``test`` extra) is the independent reference for the margins
only: the tests that call it take the ``ct`` fixture and skip, each by itself, without it; the rest
(numbers, scipy cross-checks, poles, steps, CLI) need only the package's own dependencies.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
import scipy.signal as sg

from firmware_py.fine import RATE_MARGIN, FineConfig, PIController
from host.analysis import design as d
from host.cli import main
from virtual_board import BoardConfig
from virtual_board.plant import SubStepPlant, state_space

KP, KI = d.CHAPTER_KP, d.CHAPTER_KI


@pytest.fixture
def ct() -> Any:
    """python-control, the independent reference for the margins (skips the test without it)."""
    return pytest.importorskip(
        "control", reason="python-control is the margins' reference: pip install 'stickslip[test]'")


def _ct_loop_continuous(ct: Any, kp: float, ki: float) -> Any:
    a, b, c, dd = state_space()
    return ct.tf([kp, kp * ki], [1.0, 0.0]) * ct.tf(ct.ss(a, b, c, dd))


def _ct_loop_discrete(ct: Any, kp: float, ki: float, tick_hz: float) -> Any:
    """Independent sampled loop: python-control's FOH (triangle hold, scipy's expm) delayed
    by one tick = the ramp over the next tick; Tustin PI as a transfer function."""
    a, b, c, dd = state_space()
    t = 1.0 / tick_hz
    p_foh = ct.sample_system(ct.ss(a, b, c, dd), t, method="foh")
    delay = ct.tf([1.0], [1.0, 0.0], dt=t)
    k = kp * ki * t / 2.0
    pi = ct.tf([kp + k, k - kp], [1.0, -1.0], dt=t)
    return pi * delay * p_foh


def test_continuous_margins_match_python_control(ct: Any) -> None:
    m = d.continuous_margins(KP, KI)
    gm, pm, wpc, wgc = ct.margin(_ct_loop_continuous(ct, KP, KI))
    assert m.phase_margin_deg == pytest.approx(pm, abs=0.05)
    assert m.gain_margin_db == pytest.approx(20 * math.log10(gm), abs=0.05)
    assert m.crossover_rad_s == pytest.approx(wgc, rel=1e-3)
    assert m.phase_crossover_rad_s == pytest.approx(wpc, rel=1e-3)


def test_continuous_margins_of_the_chapter_gains() -> None:
    """The numbers themselves, and that they are not the chapter's 60 deg / 50 dB."""
    m = d.continuous_margins(KP, KI)
    assert m.stable
    assert m.phase_margin_deg == pytest.approx(80.24, abs=0.05)
    assert m.gain_margin_db == pytest.approx(41.83, abs=0.05)
    assert m.crossover_rad_s == pytest.approx(2697.3, rel=1e-3)
    assert m.phase_crossover_rad_s == pytest.approx(1.2565e6, rel=1e-3)


def test_ramp_discretisation_is_delayed_foh() -> None:
    a, b, c, dd = state_space()
    for tick in (1e3, 20e3, 200e3):
        t = 1.0 / tick
        ad, bd, cd, ddd, _ = sg.cont2discrete((a, b, c, dd), t, method="foh")
        w = np.array([10.0, 1e3, 5e3, 3e4, 0.9 * math.pi * tick])
        z = np.exp(1j * w * t)
        foh = np.array([(cd @ np.linalg.solve(zz * np.eye(4) - ad, bd))[0, 0] + ddd[0, 0] for zz in z])
        np.testing.assert_allclose(d.discretise_plant(tick).response(w), foh / z, rtol=1e-9)
    # static gain of the sampled plant is the plant's
    dp = d.discretise_plant(20e3)
    f, g, h = dp.augmented()
    dc = h @ np.linalg.solve(np.eye(5) - f, g)
    assert dc == pytest.approx(SubStepPlant().dc_gain_m_per_v, rel=1e-9)


@pytest.mark.parametrize("tick", [20e3, 2e3])
def test_z_domain_pi_is_the_firmware_pi(tick: float) -> None:
    """C(z) of the analysis (Tustin) run as a filter equals firmware_py.fine.PIController on a
    step sequence and on an arbitrary one (e_{-1} = 0, within the integrator bound)."""
    t = 1.0 / tick
    num, den = d.discrete_pi(KP, KI, tick, "tustin")
    rng = np.random.default_rng(3)
    for e in (np.full(40, 1e-9), 5e-9 * rng.standard_normal(40)):
        pi = PIController(KP, KI)
        pi.reset(0.0, 0.0)
        u_fw = []
        for ek in e:
            pi.commit(ek, pi.increment(ek, t))
            assert abs(pi.integrator_v) < pi.integrator_limit_v  # the linear range
            u_fw.append(KP * ek + pi.integrator_v)
        np.testing.assert_allclose(sg.lfilter(num, den, e), u_fw, rtol=1e-12, atol=1e-12)
    # the same C(z) evaluates the loop: L = C P on the unit circle
    w = np.array([100.0, 3e3, 0.5 * math.pi * tick])
    z = np.exp(1j * w * t)
    c_z = KP * (1.0 + KI * t * (z + 1.0) / (2.0 * (z - 1.0)))
    np.testing.assert_allclose(d.discrete_loop_response(KP, KI, tick, w), c_z * d.discretise_plant(tick).response(w),
                               rtol=1e-12)


@pytest.mark.parametrize("tick", [20e3, 2e3])
def test_discrete_margins_match_python_control(ct: Any, tick: float) -> None:
    m = d.discrete_margins(KP, KI, tick, "tustin")
    gm, pm, wpc, wgc = ct.margin(_ct_loop_discrete(ct, KP, KI, tick))
    assert m.phase_margin_deg == pytest.approx(pm, abs=0.05)
    assert m.gain_margin_db == pytest.approx(20 * math.log10(gm), abs=0.05)
    assert m.crossover_rad_s == pytest.approx(wgc, rel=1e-3)


def test_chapter_gains_at_20khz() -> None:
    m = d.discrete_margins(KP, KI, 20e3, "tustin")
    assert m.stable
    assert m.phase_margin_deg == pytest.approx(72.58, abs=0.05)
    assert m.gain_margin_db == pytest.approx(24.79, abs=0.05)
    assert m.crossover_rad_s == pytest.approx(2690.3, rel=1e-3)
    assert m.phase_crossover_rad_s == pytest.approx(27301, rel=1e-3)


def test_gain_margin_agrees_with_closed_loop_poles() -> None:
    m = d.discrete_margins(KP, KI, 20e3, "tustin")
    k = 10 ** (m.gain_margin_db / 20)
    # scaling the whole loop gain (Kp, Ki fixed ratio) by the GM reaches the stability edge
    assert np.max(np.abs(d.discrete_closed_loop_poles(KP * k * 0.98, KI, 20e3, "tustin"))) < 1.0
    assert np.max(np.abs(d.discrete_closed_loop_poles(KP * k * 1.02, KI, 20e3, "tustin"))) > 1.0


def test_discrete_converges_to_continuous() -> None:
    c = d.continuous_margins(KP, KI)
    m = d.discrete_margins(KP, KI, 200e3, "tustin")
    assert m.phase_margin_deg == pytest.approx(c.phase_margin_deg, abs=1.0)
    assert m.crossover_rad_s == pytest.approx(c.crossover_rad_s, rel=5e-3)
    # the PM error is ~ w_c T: it shrinks with the tick
    errs = [c.phase_margin_deg - d.discrete_margins(KP, KI, f, "tustin").phase_margin_deg for f in (5e3, 20e3, 200e3)]
    assert errs[0] > errs[1] > errs[2] > 0.0
    # the GM sits on the resonance flank, where even 0.1 us of delay moves the -180 deg
    # crossing; it only returns to the continuous value at GHz rates
    g = d.discrete_margins(KP, KI, 1e9, "tustin")
    assert g.gain_margin_db == pytest.approx(c.gain_margin_db, abs=0.3)
    assert g.phase_crossover_rad_s == pytest.approx(c.phase_crossover_rad_s, rel=1e-3)


def test_chapter_gains_slow_ticks() -> None:
    # 1 kHz: unstable with every integrator discretisation (the one-tick ramp delay)
    methods: tuple[d.PiMethod, ...] = ("tustin", "backward", "forward")
    for method in methods:
        m = d.discrete_margins(KP, KI, 1e3, method)
        assert not m.stable
        assert np.max(np.abs(d.discrete_closed_loop_poles(KP, KI, 1e3, method))) > 1.0
    # 2 kHz: Tustin (the firmware's) is stable but with little margin; forward Euler is unstable
    m = d.discrete_margins(KP, KI, 2e3, "tustin")
    assert m.stable and 15.0 < m.phase_margin_deg < 25.0 and 3.0 < m.gain_margin_db < 6.0
    assert not d.discrete_margins(KP, KI, 2e3, "forward").stable


@pytest.fixture(scope="module")
def proposals() -> dict[float, tuple[float, float, d.Margins]]:
    return {f: d.propose_fine_gains(f) for f in (1e3, 2e3)}


@pytest.mark.parametrize(
    ("tick", "kp", "ki", "pm", "gm", "settle"),
    [(1e3, 3.717e8, 1668.0, 69.7, 13.4, 3.625e-3), (2e3, 3.729e8, 2850.0, 69.7, 15.6, 2.0625e-3)],
)
def test_proposed_gains_slow_ticks(
    proposals: dict[float, tuple[float, float, d.Margins]], tick: float, kp: float, ki: float, pm: float, gm: float,
    settle: float,
) -> None:
    p_kp, p_ki, m = proposals[tick]
    assert p_kp == pytest.approx(kp, rel=5e-3)
    assert p_ki == pytest.approx(ki, rel=5e-3)
    assert m.stable and m.n_gain_crossovers == 1
    assert np.max(np.abs(d.discrete_closed_loop_poles(p_kp, p_ki, tick))) < 1.0
    assert m.phase_margin_deg >= 60.0 and m.gain_margin_db >= 10.0
    assert m.phase_margin_deg == pytest.approx(pm, abs=0.1)
    assert m.gain_margin_db == pytest.approx(gm, abs=0.1)
    # the GM checked with the closed-loop poles (python-control's check of the PM below)
    k = 10 ** (m.gain_margin_db / 20)
    assert np.max(np.abs(d.discrete_closed_loop_poles(p_kp * k * 0.98, p_ki, tick))) < 1.0
    assert np.max(np.abs(d.discrete_closed_loop_poles(p_kp * k * 1.02, p_ki, tick))) > 1.0
    # and its 100 nm step (the firmware's loop) settles without overshooting the on-target window
    s = d.simulate_step(p_kp, p_ki, tick, duration_s=0.1)
    assert s.settle_time_s == pytest.approx(settle, abs=1e-9)
    assert s.overshoot_m <= d.ON_TARGET_M


@pytest.mark.parametrize("tick", [1e3, 2e3])
def test_proposed_gains_phase_margin_matches_python_control(
    ct: Any, proposals: dict[float, tuple[float, float, d.Margins]], tick: float
) -> None:
    """Independent phase margin of the proposed loop (python-control ignores a phase
    crossover exactly at Nyquist, where the 1 kHz GM sits: the GM is checked with the
    poles in test_proposed_gains_slow_ticks)."""
    p_kp, p_ki, m = proposals[tick]
    _, pm_ct, _, _ = ct.margin(_ct_loop_discrete(ct, p_kp, p_ki, tick))
    assert pm_ct == pytest.approx(m.phase_margin_deg, abs=0.1)


def test_chapter_step_at_20khz_meets_issue_limits() -> None:
    s = d.simulate_step(KP, KI, 20e3)
    assert s.settle_time_s is not None and s.settle_time_s <= 1.5e-3
    assert s.settle_time_s == pytest.approx(0.84375e-3, abs=1e-9)
    assert s.overshoot_m <= 5e-9
    assert s.max_slew_v_per_s <= d.RATE_LIMIT_V_PER_S * (1 + 1e-9)
    assert s.max_abs_voltage_v <= 150.0
    assert s.slip_events == 0
    assert abs(s.final_error_m) < 1e-12  # the DAC's 4.6 mV steps leave picometres


def test_chapter_step_at_2khz_is_stable_but_unusable() -> None:
    s = d.simulate_step(KP, KI, 2e3, duration_s=0.05)
    assert s.settle_time_s == pytest.approx(8.0e-3, abs=1e-9)
    assert s.overshoot_m == pytest.approx(34.06e-9, abs=0.01e-9)
    assert s.max_abs_voltage_v == 150.0  # the firmware's clamp binds


def test_step_without_rate_limit_is_a_bare_jump_that_slips() -> None:
    s = d.simulate_step(KP, KI, 20e3, rate_v_per_s=None)
    assert s.max_slew_v_per_s == pytest.approx(BoardConfig().slew_v_per_s)  # the amplifier's slew
    assert s.slip_events > 0
    assert d.simulate_step(KP, KI, 20e3).slip_events == 0


def test_feedforward_profile_respects_limits() -> None:
    ff = d.feedforward_profile(100e-9, 20e3)
    u = np.concatenate([[0.0], ff.u_v])
    assert np.max(np.abs(np.diff(u))) <= 0.9 * RATE_MARGIN * d.RATE_LIMIT_V_PER_S / 20e3 * (1 + 1e-9)
    assert ff.max_slope_v_per_s <= 0.9 * RATE_MARGIN * d.RATE_LIMIT_V_PER_S * (1 + 1e-9)
    assert np.max(np.abs(u)) <= d.FF_V_LIMIT_V + 1e-9
    # the firmware's model (fine.model_gain), not the plant's 0.94699 nm/V
    assert ff.u_final_v == pytest.approx(100e-9 / FineConfig().model_gain_m_per_v, rel=1e-12)
    # firmware_py.feedforward: 8 ticks at 20 kHz, then the model is at rest on the target
    assert ff.t_arrive_s == pytest.approx(0.4e-3)
    assert ff.u_peak_v == pytest.approx(141.545, abs=1e-3)
    assert ff.y_ref_m[8] == pytest.approx(100e-9, abs=1e-15)
    assert d.feedforward_profile(100e-9, 20e3, n_ticks=400).y_ref_m[-1] == pytest.approx(100e-9, abs=1e-12)


def test_two_dof_at_20khz() -> None:
    # feedback loop of the 2-DOF controller (the chapter's PI on the residual)
    m = d.discrete_margins(KP, KI, 20e3)
    assert m.phase_margin_deg >= 45.0
    s = d.simulate_step(KP, KI, 20e3, feedforward=True)  # the firmware's 2-DOF FineLoop
    assert s.settle_time_s is not None and s.settle_time_s <= 0.5e-3
    assert s.settle_time_s == pytest.approx(0.36875e-3, abs=1e-9)
    assert s.max_slew_v_per_s <= d.RATE_LIMIT_V_PER_S * (1 + 1e-9)


def test_cli_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["design", "--tick-hz", "2kHz", "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    r = json.loads(out)
    assert set(r) == {"tick_hz", "pi_discretisation", "reconstruction", "plant", "chapter", "proposed",
                      "two_dof", "limits", "loop_delay_ticks", "delay_comp"}
    assert r["tick_hz"] == 2000.0 and r["loop_delay_ticks"] == 0 and r["delay_comp"] is True
    margin_keys = {"phase_margin_deg", "gain_margin_db", "crossover_rad_s", "phase_crossover_rad_s",
                   "crossover_hz", "phase_crossover_hz", "stable", "tick_hz", "n_gain_crossovers"}
    ch = r["chapter"]
    assert ch["claimed"] == {"phase_margin_deg": 60.0, "gain_margin_db": 50.0}
    assert margin_keys <= set(ch["continuous"]) and margin_keys <= set(ch["discrete"])
    assert len(ch["why_different"]) == 3
    assert {"kp_v_per_m", "ki_per_s", "discrete", "continuous", "step_100nm", "rule"} <= set(r["proposed"])
    assert {"settle_time_ms", "overshoot_nm", "final_error_nm", "max_slew_v_per_s", "max_abs_voltage_v"} \
        == set(r["proposed"]["step_100nm"])
    for key in ("chapter_gains", "proposed_gains"):
        e = r["two_dof"][key]
        assert {"kp_v_per_m", "ki_per_s", "feedback_margins", "step_100nm"} == set(e)
    assert r["proposed"]["kp_v_per_m"] == pytest.approx(3.729e8, rel=5e-3)


def test_cli_table_and_errors(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["design", "--tick-hz", "5kHz"]) == 0
    out = capsys.readouterr().out
    assert "claimed" in out and "proposed @ 5000 Hz" in out and "2-DOF" in out
    assert main(["design", "--tick-hz", "3V"]) == 2
    assert main(["design", "--tick-hz", "100Hz"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 2 and "Traceback" not in err


def test_cli_design_without_the_delay_compensation(capsys: pytest.CaptureFixture[str]) -> None:
    """``--no-delay-comp`` designs for the plain PI: the report's margins are the plain
    loop's at that delay, which the compensation improves (a delay hurts the plain loop)."""
    assert main(["design", "--tick-hz", "2kHz", "--delay-ticks", "1", "--no-delay-comp", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["delay_comp"] is False and r["loop_delay_ticks"] == 1
    plain = d.discrete_margins(KP, KI, 2000.0, delay_ticks=1, delay_comp=False)
    comp = d.discrete_margins(KP, KI, 2000.0, delay_ticks=1)
    assert r["chapter"]["discrete"]["phase_margin_deg"] == pytest.approx(plain.phase_margin_deg, abs=1e-9)
    assert comp.phase_margin_deg > plain.phase_margin_deg
    pk, pi = r["proposed"]["kp_v_per_m"], r["proposed"]["ki_per_s"]
    step = d.simulate_step(pk, pi, 2000.0, duration_s=0.05, delay_ticks=1, delay_comp=False)
    assert r["proposed"]["step_100nm"]["overshoot_nm"] == pytest.approx(step.overshoot_m * 1e9, abs=1e-9)


def test_a_step_beyond_the_fine_reach_ends_clamped_and_is_not_settled() -> None:
    """The fine reach from 0 V is the stage's static gain times the 150 V clamp, ~142 nm:
    140 nm settles, 150 nm stops at the reach with the output on the clamp (in the firmware
    such a target is a coarse move)."""
    inside = d.simulate_step(KP, KI, 20e3, step_m=140e-9)
    assert inside.settle_time_s is not None and inside.settle_time_s < 1.5e-3
    beyond = d.simulate_step(KP, KI, 20e3, step_m=150e-9)
    assert beyond.settle_time_s is None and beyond.max_abs_voltage_v == pytest.approx(150.0)
    assert beyond.x_m[-1] == pytest.approx(142.05e-9, abs=0.1e-9)
    assert beyond.slip_events == 0
