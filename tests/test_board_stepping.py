"""Stick, slip and stepping (SPEC §2.2), the amplifier (§2.3), sensor (§2.4) and time (§2.5)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from host.sim.openloop import make_board, run_ramp, run_sawtooth, run_vstep, speedmap, step_law_m
from protocol.enums import BoardFault, BoardMode
from virtual_board import BoardConfig, BoardSnapshot, VirtualBoard
from virtual_board.amplifier import GENERATOR_MIN_HZ
from virtual_board.contact import FrictionMap

AMPLITUDES = (50.0, 75.0, 100.0, 150.0)
FREQUENCIES = (100.0, 500.0, 1_000.0, 2_000.0, 5_000.0)


def _at(board: VirtualBoard, t_s: float) -> BoardSnapshot:
    """Advance to ``t_s`` and take the snapshot there (one noise draw)."""
    board.advance_to(t_s)
    return board.sample()


@pytest.mark.parametrize("sign", (1.0, -1.0))
@pytest.mark.parametrize("amplitude", AMPLITUDES)
def test_sawtooth_step_follows_118_within_5_percent(amplitude: float, sign: float) -> None:
    for f in FREQUENCIES:
        r = run_sawtooth(sign * amplitude, f, 200 / f, seed=3)
        expected = sign * 1.565e-9 * (amplitude - 35.0) * 1e9
        assert r.periods == 200
        assert r.step_nm == pytest.approx(expected, rel=0.05), (amplitude, f)
        assert r.slip_events == 200  # one slip per period: the fast fall
        assert r.max_abs_voltage_v == pytest.approx(amplitude, abs=0.01)


def test_chapter_step_sizes_at_150_and_75_volts() -> None:
    assert step_law_m(150.0) == pytest.approx(180e-9, rel=0.001)
    assert step_law_m(75.0) == pytest.approx(62.6e-9, rel=0.001)
    assert step_law_m(30.0) == 0.0


def test_no_net_motion_inside_dead_zone() -> None:
    for f in (100.0, 1_000.0, 5_000.0):
        r = run_sawtooth(30.0, f, 100 / f, seed=1, noise_m=0.0)
        assert r.slip_nm == 0.0
        assert abs(r.displacement_nm) < 1e-3


def test_speed_saturates_above_10_khz() -> None:
    data = speedmap(amplitudes_v=(150.0,), amplitude_freqs_hz=(1_000.0,),
                    frequencies_hz=(5e3, 10e3, 11e3, 12e3, 13e3, 15e3, 17e3, 20e3),
                    frequency_amplitudes_v=(150.0,), periods=200, seed=0)
    v = {p["frequency_hz"]: p["speed_mm_s"] for p in data["vs_frequency"]}
    pred = {p["frequency_hz"]: p["predicted_mm_s"] for p in data["vs_frequency"]}
    # (1.18) holds up to 10 kHz: 1.80 mm/s at 150 V
    assert v[10e3] == pytest.approx(1.80, rel=0.05)
    assert v[5e3] == pytest.approx(pred[5e3], rel=0.05)
    # above it the speed no longer follows (1.18): it saturates and then falls
    assert max(v[f] for f in (11e3, 12e3, 13e3, 15e3, 17e3, 20e3)) < 1.25 * v[10e3]
    assert v[15e3] < 0.9 * pred[15e3]
    assert v[17e3] < 0.5 * pred[17e3]
    assert v[20e3] < 0.1 * v[10e3]


def test_slow_ramp_never_slips_and_jump_slips() -> None:
    r = run_ramp(100.0, 1e6)
    assert r.slip_events == 0 and r.slip_nm == 0.0
    assert r.displacement_nm == pytest.approx(94.7, rel=0.005)  # G(0) x 100 V
    jump = run_vstep(38.0)
    assert jump.slip_events == 1
    # a 38 V edge slips the contact back by alpha (38 - 35) (x friction map)
    assert jump.slip_nm == pytest.approx(-1.565 * 3.0, rel=0.11)


def test_a_ramp_just_above_the_stick_limit_slips_but_just_below_does_not() -> None:
    cfg = BoardConfig()
    assert run_ramp(150.0, 0.99 * cfg.stick_limit_v_per_s).slip_events == 0
    assert run_ramp(150.0, 1.2 * cfg.stick_limit_v_per_s).slip_events == 1


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-150, 150), st.floats(1e-6, 5e-4)), min_size=1, max_size=30))
def test_any_waveform_within_the_stick_limit_never_slips(pieces: list[tuple[float, float]]) -> None:
    board = make_board(seed=2, noise_m=0.0)
    limit = 0.999 * board.config.stick_limit_v_per_s  # margin for the DAC's 4.6 mV rounding
    t = 0.0
    for volts, dt in pieces:
        ramp = max(dt, abs(volts - board.amplifier.v) / limit)
        board.drive_dc(volts, ramp)
        t += ramp
        s = _at(board, t)
        assert s.slip_events == 0 and s.w_m == 0.0


def test_inverted_sawtooth_steps_backwards_and_slow_triangle_does_not_step() -> None:
    # fast rise (5 % of the period at 2 kHz: 6e6 V/s), slow fall: steps backwards
    inv = run_sawtooth(150.0, 2_000.0, 0.1, rise_fraction=0.05, seed=4)
    assert inv.step_nm == pytest.approx(-180.0, rel=0.05)
    # both edges slow (symmetric triangle at 1 kHz: 3e5 V/s): only sub-step back and forth
    tri = run_sawtooth(150.0, 1_000.0, 0.05, rise_fraction=0.5, seed=4)
    assert tri.slip_events == 0 and abs(tri.displacement_nm) < 1e-3


def _sine(amp: float, f: float, **overrides: float) -> tuple[VirtualBoard, list[tuple[int, float, float]]]:
    """20 periods of a sine, 64 DC ramps a period (each ramped over its sample interval).
    Returns the board and the fast edges as the step law sees them: runs of consecutive
    samples steeper than the stick limit with one sign, each as (sign of dU, swing V from
    the board's output, slip of the contact m over the run)."""
    board = make_board(seed=5, noise_m=0.0, **overrides)
    stick = board.config.stick_limit_v_per_s
    n = 64
    edges: list[list[float]] = []
    sign_prev, v_prev = 0, 0.0
    for k in range(1, 20 * n + 1):
        t = k / (f * n)
        w_before = board.contact.w
        board.drive_dc(amp * math.sin(2 * math.pi * f * t), 1 / (f * n))
        board.advance_to(t)
        v = board.amplifier.v
        slope = (v - v_prev) * f * n
        sign = (1 if slope > 0.0 else -1) if abs(slope) > stick else 0
        if sign and sign == sign_prev:
            edges[-1][1] += abs(v - v_prev)
            edges[-1][2] += board.contact.w - w_before
        elif sign:
            edges.append([sign, abs(v - v_prev), board.contact.w - w_before])
        sign_prev, v_prev = sign, v
    return board, [(int(e[0]), e[1], e[2]) for e in edges]


def test_sine_within_stick_limit_does_not_drift_but_fast_sine_slips_by_the_step_law() -> None:
    """75 V at 2 kHz (peak slope 9.4e5 V/s) sticks. 150 V at 5 kHz (peak slope 4.7e6 V/s,
    beyond the gross-slip slope, beta = 1) has one fast edge around every zero crossing,
    where the slope exceeds the stick limit: 20 falling and 19 rising edges of 277.16 V
    (of the 64-sample chords) and a half rising edge of 138.58 V at the start and at the
    end, 41 in all. Each slips the contact against its swing by the step law,
    -sgn(dU) alpha (swing - U0) (1 + eps), |eps| <= the friction variation (10 %):
    measured 0.98-1.10 of the law. Without the friction map the net slip is exactly the
    sum, which for whole periods is alpha U0 = 54.775 nm (the full edges cancel, the two
    half edges lose U0 each)."""
    still, edges = _sine(75.0, 2_000.0)
    assert still.contact.w == 0.0 and still.contact.slip_events == 0 and edges == []

    board, edges = _sine(150.0, 5_000.0)
    cfg = board.config
    assert board.contact.slip_events == len(edges) == 41  # one slip event per physical edge
    assert [e[0] for e in edges] == [1] + [-1, 1] * 20
    for i, (sign, swing, slip) in enumerate(edges):
        assert swing == pytest.approx(138.58 if i in (0, 40) else 277.16, abs=0.01)
        law = -sign * cfg.alpha_m_per_v * (swing - cfg.u0_v)
        assert slip / law == pytest.approx(1.0, abs=cfg.friction_variation), (i, slip, law)
    assert board.contact.w == pytest.approx(sum(e[2] for e in edges), abs=1e-15)

    flat, flat_edges = _sine(150.0, 5_000.0, friction_variation=0.0)
    assert len(flat_edges) == 41
    for sign, swing, slip in flat_edges:
        assert slip == pytest.approx(-sign * cfg.alpha_m_per_v * (swing - cfg.u0_v), rel=1e-9)
    assert flat.contact.w == pytest.approx(cfg.alpha_m_per_v * cfg.u0_v, rel=1e-6)  # 54.775 nm


@settings(max_examples=80, deadline=None)
@given(st.lists(st.one_of(
    st.tuples(st.just("dc"), st.floats(-1e4, 1e4), st.floats(0, 1e-3)),
    st.tuples(st.just("saw"), st.floats(-1e4, 1e4), st.one_of(st.floats(0, 50e3), st.floats(0, 1e-3)),
              st.floats(0, 1)),
    st.tuples(st.just("stop"),),
    st.tuples(st.just("wait"), st.floats(1e-7, 2e-3)),
), max_size=25))
def test_amplifier_never_exceeds_150_volts(ops: list[tuple]) -> None:  # type: ignore[type-arg]
    board = make_board(seed=0, noise_m=0.0)
    asked_beyond = 0
    for op in ops:
        if op[0] == "dc":
            board.drive_dc(op[1], op[2])
            asked_beyond += abs(op[1]) > 150
        elif op[0] == "saw":
            if 0.0 < op[2] < GENERATOR_MIN_HZ:  # no period fits: refused, nothing applied
                with pytest.raises(ValueError, match="sawtooth frequency"):
                    board.drive_sawtooth(op[1], op[2], op[3])
                continue
            board.drive_sawtooth(op[1], op[2], op[3])
            asked_beyond += abs(op[1]) > 150
        elif op[0] == "stop":
            board.drive_stop()
        else:
            s = _at(board, board.t_s + op[1])
            assert abs(s.voltage_v) <= 150.0
    s = _at(board, board.t_s + 1e-3)
    assert abs(s.voltage_v) <= 150.0
    status = board.status()
    assert status.max_abs_voltage_v <= 150.0
    assert status.clamp_count == asked_beyond
    assert bool(status.faults & BoardFault.CLAMPED) == (asked_beyond > 0)


def test_sawtooth_from_a_dc_level_ramps_to_zero_first_without_slipping() -> None:
    board = make_board(seed=0, noise_m=0.0)
    board.drive_dc(100.0, 1e-4)
    board.advance_to(1e-3)
    board.drive_sawtooth(150.0, 1_000.0)
    s = _at(board, 1.05e-3)
    assert board.status().mode == BoardMode.SAFE_RAMP and s.sawtooth_active and s.slip_events == 0
    s = _at(board, 1.1e-3 + 1e-6)  # 100 V at 1e6 V/s takes 100 us
    assert board.status().mode == BoardMode.SAWTOOTH and s.slip_events == 0
    board.advance_to(1.1e-3 + 10e-3)
    assert board.contact.slip_events == 10


def test_stop_ends_the_sawtooth_at_zero_volts_at_the_period_end() -> None:
    board = make_board(seed=0, noise_m=0.0)
    board.drive_sawtooth(120.0, 1_000.0)
    board.advance_to(0.5e-3)
    board.drive_stop()
    s = _at(board, 0.9e-3)
    assert s.sawtooth_active and s.voltage_v > 100.0  # still rising: no cut mid-period
    s = _at(board, 1.01e-3)
    assert not s.sawtooth_active and s.voltage_v == 0.0 and board.status().mode == BoardMode.DC
    assert board.amplifier.periods_completed == 1


def test_watchdog_ramps_to_zero_without_slip_and_latches() -> None:
    board = VirtualBoard(BoardConfig(noise_rms_m=0.0, watchdog_timeout_s=0.01, drive_lease_periods=0), seed=1)
    board.drive_dc(120.0, 2e-4)
    s = _at(board, 0.009)
    assert s.voltage_v == pytest.approx(120.0, abs=0.01) and s.faults == 0
    s = _at(board, 0.0101)
    assert s.faults & BoardFault.WATCHDOG and s.voltage_v < 120.0
    s = _at(board, 0.0102 + 120.0 / board.config.safe_ramp_v_per_s)
    assert s.voltage_v == 0.0 and s.slip_events == 0
    board.clear_faults()
    assert board.status().faults == 0


def test_friction_map_zero_mean_bounded_and_seeded() -> None:
    fm = FrictionMap(seed=11, variation=0.1, cell_m=200e-9)
    values = [fm(k * 137e-9) for k in range(100_000)]
    assert max(abs(v) for v in values) <= 0.1
    assert abs(sum(values) / len(values)) < 0.003
    assert max(values) > 0.09 and min(values) < -0.09
    other = FrictionMap(seed=12, variation=0.1, cell_m=200e-9)
    assert [fm(k * 1e-6) for k in range(20)] != [other(k * 1e-6) for k in range(20)]


def _trace(seed: int) -> list[tuple[int, float, float]]:
    board = make_board(seed=seed)
    board.drive_sawtooth(120.0, 3_000.0)
    out = []
    for k in range(1, 400):
        s = _at(board, k * 5e-5)
        out.append((s.counts, s.position_m, s.voltage_v))
    return out


def test_same_seed_is_bit_identical_and_other_seeds_differ() -> None:
    assert _trace(5) == _trace(5)
    a, b = _trace(5), _trace(6)
    assert [x[0] for x in a] != [x[0] for x in b]  # noise and friction map differ
    assert a[-1][1] != b[-1][1]  # the friction map changes the true position


def test_interferometer_noise_and_quantisation() -> None:
    board = make_board(seed=9, noise_m=1e-9)
    counts = [_at(board, k * 1e-5).counts for k in range(1, 20_001)]
    mean = sum(counts) / len(counts)
    rms = math.sqrt(sum((c - mean) ** 2 for c in counts) / len(counts)) * 1.24e-9
    # 1 nm Gaussian plus the 1.24 nm quantisation (1.24/sqrt(12) = 0.36 nm)
    assert rms == pytest.approx(math.hypot(1e-9, 1.24e-9 / math.sqrt(12)), rel=0.05)
    quiet = make_board(seed=9, noise_m=0.0)
    quiet.drive_dc(100.0, 1e-3)
    s = _at(quiet, 0.02)
    assert s.counts == round(s.position_m / 1.24e-9)


def test_dropouts_and_glitches_are_injected_at_the_configured_rate() -> None:
    board = make_board(seed=1, noise_m=0.0, dropout_probability=0.1, glitch_probability=0.05)
    samples = [_at(board, k * 1e-5) for k in range(1, 5_001)]
    invalid = sum(not s.valid for s in samples)
    glitched = sum(s.valid and abs(s.counts) > 50 for s in samples)
    assert 400 < invalid < 600
    assert 150 < glitched < 310


def test_time_must_not_go_backwards() -> None:
    board = make_board()
    board.advance_to(1e-3)
    with pytest.raises(ValueError, match="cannot advance"):
        board.advance_to(0.5e-3)
    with pytest.raises(ValueError):
        board.advance_to(float("nan"))


def test_bad_config_is_refused_with_the_key_named() -> None:
    with pytest.raises(ValueError, match="stick_limit_v_per_s"):
        BoardConfig(stick_limit_v_per_s=-1.0)
    with pytest.raises(ValueError, match="unknown board config key 'stik_limit'"):
        BoardConfig.from_mapping({"stik_limit": 1.0})
