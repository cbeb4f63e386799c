"""Coarse laws: command numbers, the U/f convergence band and the discrete-step argument."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_firmware_fakes import ALPHA, U0, FakeBoard

from firmware_py.clocks import VirtualClock
from firmware_py.coarse import CoarseConfig, bc_law, coarse_command, law_function, step_prediction, uf_law
from firmware_py.firmware import Firmware
from protocol.enums import CoarseLaw, ErrorCode, Mode, StatusFlag
from protocol.params import param

CFG = CoarseConfig()
E_STAR = U0 / CFG.ku_v_per_m  # 87.5 nm
FINE_ENTER = param("handover.fine_enter").default
LAST_STEP_WINDOW = param("coarse.last_step_window").default


def test_uf_law_numbers() -> None:
    assert uf_law(1e-6, CFG).amplitude_v == 150.0 and uf_law(1e-6, CFG).frequency_hz == 10_000.0
    c = uf_law(200e-9, CFG)
    assert c.amplitude_v == pytest.approx(80.0) and c.frequency_hz == pytest.approx(2_000.0)
    c = uf_law(-200e-9, CFG)
    assert c.amplitude_v == pytest.approx(-80.0) and c.frequency_hz == pytest.approx(2_000.0)
    assert uf_law(-1e-3, CFG).amplitude_v == -150.0 and uf_law(-1e-3, CFG).frequency_hz == 10_000.0
    assert uf_law(5e-9, CFG).frequency_hz == 200.0  # f_min floor
    assert uf_law(0.0, CFG).frequency_hz == 0.0  # parked: no motion at zero error


def test_bc_law_numbers() -> None:
    c = bc_law(200e-9, CFG)
    assert c.amplitude_v == 150.0 and c.frequency_hz == pytest.approx(2_000.0)
    assert bc_law(-5e-3, CFG).amplitude_v == -150.0 and bc_law(-5e-3, CFG).frequency_hz == 10_000.0
    assert coarse_command(200e-9, CoarseConfig(law=CoarseLaw.BC)).amplitude_v == 150.0
    # a step (+10 % friction) is shorter than the hand-over window's width 2F
    assert step_prediction(bc_law(1.0, CFG), ALPHA * 1.1, U0) <= 2 * FINE_ENTER


def test_default_gains_satisfy_the_written_argument() -> None:
    g = ALPHA * CFG.ku_v_per_m
    assert 1.1 * g < 1.0  # a step never overshoots (docs/coarse_control.md)
    assert E_STAR < FINE_ENTER  # the band lies inside the hand-over window
    assert pytest.approx(87.5e-9) == E_STAR
    assert CFG.ku_v_per_m == param("coarse.ku").default and CFG.kf_hz_per_m == param("coarse.kf").default


@settings(max_examples=200, deadline=None)
@given(e0=st.floats(-5e-3, 5e-3), friction=st.floats(-0.1, 0.1))
def test_discrete_step_map_converges_monotonically_into_the_band(e0: float, friction: float) -> None:
    """e_{n+1} = e_n - s(U(e_n)) with s = alpha' (K_U e - U0) (alpha' = alpha (1 + friction)):
    e_{n+1} - e* = (1 - alpha' K_U) (e_n - e*) with 0 < 1 - alpha' K_U < 1, so from
    |e0| > e* the error shrinks monotonically, never changes sign, never enters the band
    (|e| < e*) and comes to rest on its edge e* = U0/K_U, where U = U0 steps no more; the
    first error inside the hand-over window lies in [e*, fine_enter]. From |e0| <= e* the
    amplitude is inside the dead zone: no step at all. (From 5 mm the saturated 150 V
    steps take up to ~31,000 iterations.)"""
    e = e0
    first_in_window: float | None = None
    for _ in range(100_000):
        cmd = uf_law(e, CFG)
        s = step_prediction(cmd, ALPHA * (1.0 + friction), U0)
        if s == 0.0:
            break
        e_next = e - s
        assert e_next * e > 0 or e == 0.0  # no overshoot of the target
        assert abs(e_next) < abs(e)
        e = e_next
        if first_in_window is None and abs(e) <= FINE_ENTER:
            first_in_window = e
    else:
        pytest.fail(f"the step map from e0={e0!r} did not come to rest")
    if abs(e0) > E_STAR:
        assert abs(e) == pytest.approx(E_STAR, rel=1e-12)  # at rest on the band's edge (measured: exactly)
        assert e * e0 > 0
        if abs(e0) > FINE_ENTER:
            assert first_in_window is not None
            assert E_STAR * (1 - 1e-12) <= abs(first_in_window) <= FINE_ENTER
    else:
        assert e == e0  # inside the band: U below the dead zone, no step


def _coarse_move(law: CoarseLaw, target: float, friction: float = 0.0) -> tuple[Firmware, FakeBoard]:
    board = FakeBoard(friction=friction)
    fw = Firmware(board, params={"coarse.law": law})
    clock = VirtualClock(20_000.0)
    fw.run_for(clock, 2)
    assert fw.set_mode(Mode.COARSE) == ErrorCode.OK
    assert fw.move_abs(target) == ErrorCode.OK
    for _ in range(400):
        fw.run_for(clock, 20)
        if not fw.status().flags & StatusFlag.MOVING:
            break
    return fw, board


@pytest.mark.parametrize("target", [20e-6, -7.3e-6])
def test_uf_closed_loop_ends_in_the_band_without_overshoot(target: float) -> None:
    fw, board = _coarse_move(CoarseLaw.UF, target, friction=0.1)
    st_ = fw.status()
    assert st_.counters.moves_completed == 1
    assert st_.phase == "off" and not board.sawtooth_active
    e = target - board.w  # at rest (0 V): position = w
    assert abs(board.v) == 0.0
    assert e * target > 0  # never crossed the target
    # the last period is planned (U = U0 + d / alpha) for the predicted error d: it ends
    # inside the last-step window, give or take the +-10 % friction error of that step,
    # at most 0.1 x alpha (150 V - U0) = 18 nm (docs/coarse_control.md)
    assert abs(e) <= LAST_STEP_WINDOW + 0.1 * ALPHA * (150.0 - U0)


def test_bc_closed_loop_ends_within_the_window() -> None:
    fw, board = _coarse_move(CoarseLaw.BC, 15e-6, friction=0.1)
    assert fw.status().counters.moves_completed == 1
    # first predicted error <= F lies in (F - s, F]; the real step is within +-10 % of s
    assert -(ALPHA * 115.0 - FINE_ENTER) - 20e-9 <= 15e-6 - board.w <= FINE_ENTER + 20e-9


@pytest.mark.parametrize("law", list(CoarseLaw))
def test_law_function_is_coarse_commands_choice(law: CoarseLaw) -> None:
    cfg = CoarseConfig(law=law)
    fn = law_function(law)
    assert fn is (bc_law if law == CoarseLaw.BC else uf_law)
    for e in (-2e-3, -300e-9, -1e-9, 0.0, 5e-9, 120e-9, 1e-6, 4e-3):
        assert fn(e, cfg) == coarse_command(e, cfg)
