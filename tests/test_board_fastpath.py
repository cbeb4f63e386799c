"""The board's per-tick fast path: the conjugate-symmetric plant update, the fused
amplifier/plant/contact loop of ``VirtualBoard.advance_to``, and ``read()`` / ``sample()``."""

from __future__ import annotations

import cmath
import random
from typing import Any

import numpy as np
import pytest

from protocol.enums import BoardFault
from virtual_board import BoardConfig, VirtualBoard
from virtual_board.interferometer import Interferometer
from virtual_board.plant import PlantState, SubStepPlant, _phi12, state_space


class _FourModePlant:
    """The straightforward modal integrator: all four modes complex, phi1/phi2 per mode."""

    def __init__(self) -> None:
        a, b, _, _ = state_space()
        lam, v = np.linalg.eig(a)
        self.lam = [complex(x) for x in lam]
        self.b = [complex(x) for x in np.linalg.inv(v) @ b[:, 0]]
        self.v = v.astype(complex)
        self.z = [0j, 0j, 0j, 0j]

    def advance(self, h: float, u0: float, rate: float) -> None:
        for i in range(4):
            p1, p2 = _phi12(self.lam[i] * h)
            self.z[i] = cmath.exp(self.lam[i] * h) * self.z[i] + self.b[i] * (u0 * p1 * h + rate * p2 * h * h)

    def state(self) -> np.ndarray:
        return np.array([sum(self.v[i, j] * self.z[j] for j in range(4)).real for i in range(4)])


def test_conjugate_update_matches_four_complex_modes_to_1e_12() -> None:
    # pieces as the amplifier makes them: sub-ns slivers (series branch of every mode),
    # slew-limited edges, sawtooth rises and whole 20 kHz ticks, slopes up to the slew
    rng = np.random.default_rng(2024)
    # scale floors (m, m/s, m, m/s): below them a difference is modal round-off of a state
    # that has barely left rest (1e-21 m after a 0.3 ns piece), not an integration error
    floor = np.array([1e-12, 1e-6, 1e-12, 1e-6])
    for _ in range(3):
        ref, plant = _FourModePlant(), SubStepPlant()
        scale = floor.copy()
        worst_state, worst_x = 0.0, 0.0
        for _ in range(4000):
            r = rng.random()
            h = float(10 ** rng.uniform(-11, -8)) if r < 0.25 else float(10 ** rng.uniform(-8, -4))
            u0 = float(rng.uniform(-150.0, 150.0))
            rate = float(rng.uniform(-2.5e7, 2.5e7))
            ref.advance(h, u0, rate)
            plant.advance(h, u0, rate)
            x_ref = ref.state()
            s = plant.state()
            x_new = np.array([s.delta, s.delta_dot, s.x_asp, s.x_asp_dot])
            scale = np.maximum(scale, np.abs(x_ref))
            worst_state = max(worst_state, float(np.max(np.abs(x_new - x_ref) / scale)))
            x_sub_scale = max(scale[0] + scale[2], 1e-12)
            worst_x = max(worst_x, abs(plant.x_sub() - (x_ref[0] + x_ref[2])) / x_sub_scale)
        assert worst_state < 1e-12
        assert worst_x < 1e-12
        assert scale[0] > 1e-7  # the pieces drove a real motion (~um), not just round-off


def test_reset_round_trips_the_physical_state() -> None:
    plant = SubStepPlant()
    rng = np.random.default_rng(5)
    for _ in range(100):
        x = rng.uniform(-1.0, 1.0, 4) * np.array([1e-7, 0.1, 1e-8, 0.1])  # m, m/s, m, m/s
        plant.reset(PlantState(*x))
        s = plant.state()
        assert np.allclose([s.delta, s.delta_dot, s.x_asp, s.x_asp_dot], x, rtol=1e-10, atol=0.0)
        assert plant.x_sub() == pytest.approx(x[0] + x[2], rel=1e-10)
    plant.reset()
    assert plant.x_sub() == 0.0


def test_eigenvalues_are_two_real_and_one_conjugate_pair() -> None:
    plant = SubStepPlant()
    lam = plant.eigenvalues
    assert len(lam) == 4
    assert sum(1 for x in lam if x.imag == 0.0) == 2
    upper = [x for x in lam if x.imag > 0.0]
    assert len(upper) == 1 and upper[0].conjugate() in lam


def _reference_advance(board: VirtualBoard, t_s: float) -> None:
    """The board's loop before fusion: amplifier, plant and contact by their methods."""
    amp, plant, contact = board.amplifier, board.plant, board.contact
    timeout = board.config.watchdog_timeout_s
    while board._t < t_s:
        limit = t_s
        if timeout > 0.0 and board._last_command_t is not None and not board._faults & BoardFault.WATCHDOG:
            deadline = board._last_command_t + timeout
            if deadline <= board._t:
                board._faults |= BoardFault.WATCHDOG
                amp.safe_ramp()
            elif deadline < limit:
                limit = deadline
        h, u0, rate = amp.step(limit - board._t)
        plant.advance(h, u0, rate)
        contact.on_piece(h, rate)
        board._t = limit if h >= limit - board._t else board._t + h


def _fingerprint(board: VirtualBoard) -> tuple[object, ...]:
    amp, plant, contact = board.amplifier, board.plant, board.contact
    return (board.t_s, plant._z0, plant._z1, plant._z2, contact.w, contact.slip_events, amp.v, amp.mode,
            amp.periods_completed, amp.clamp_count, amp.max_abs_v, amp.max_abs_rate, amp.sawtooth_active,
            board.status().faults)


def _refused(drive: Any, *args: Any) -> bool:
    """Call a drive; whether the board refused it (its watchdog latched: DriveRefused)."""
    from virtual_board.board import DriveRefused

    try:
        drive(*args)
    except DriveRefused:
        return True
    return False


@pytest.mark.parametrize("seed", range(6))
def test_fused_loop_is_bit_identical_to_the_model_classes(seed: int) -> None:
    # random command sequences on and off the 20 kHz grid: DC ramps (slow and at the
    # slew: slips), sawtooths up to 30 kHz (slipping rises above ~10 kHz), stops, long
    # waits that trip the watchdog, and sub-ns steps
    rng = random.Random(seed)
    cfg = BoardConfig(watchdog_timeout_s=2e-3, drive_lease_periods=0, noise_rms_m=0.0)
    fused, ref = VirtualBoard(cfg, seed=seed), VirtualBoard(cfg, seed=seed)
    t = 0.0
    watchdog_fired = False
    for _ in range(400):
        op = rng.random()
        if op < 0.2:
            volts, ramp = rng.uniform(-160.0, 160.0), rng.choice([0.0, 5e-5, rng.uniform(0.0, 1e-3)])
            assert _refused(fused.drive_dc, volts, ramp) == _refused(ref.drive_dc, volts, ramp)
        elif op < 0.3:
            args = (rng.uniform(-160.0, 160.0), rng.choice([1e3, 5e3, 1e4, rng.uniform(0.0, 3e4)]),
                    rng.choice([None, rng.random()]))
            assert _refused(fused.drive_sawtooth, *args) == _refused(ref.drive_sawtooth, *args)
        elif op < 0.33:
            for b in (fused, ref):
                b.drive_stop()
        elif op < 0.35:
            for b in (fused, ref):
                b.clear_faults()
        r = rng.random()
        t += 5e-5 if r < 0.6 else (rng.uniform(1e-12, 1e-8) if r < 0.8 else rng.uniform(0.0, 3e-3))
        fused.advance_to(t)
        _reference_advance(ref, t)
        assert _fingerprint(fused) == _fingerprint(ref)
        watchdog_fired |= bool(fused.status().faults & BoardFault.WATCHDOG)
    # the sequence exercised the slip branch and the watchdog too
    assert fused.contact.slip_events > 0 and watchdog_fired


def test_advance_to_integrates_only_and_read_draws_noise_once() -> None:
    board = VirtualBoard(BoardConfig(noise_rms_m=1e-9), seed=3)
    board.drive_dc(80.0, 1e-4)
    for k in range(1, 40):  # many advances, no reading: no noise drawn
        assert board.advance_to(k * 5e-5) is None  # type: ignore[func-returns-value]
    counts, valid, volts, slips, active, faults = board.read()
    # the first reading uses the first draw of a fresh sensor with the same seed
    fresh = Interferometer(board.config, 3)
    position = board.contact.w + board.plant.x_sub()
    assert (counts, valid) == fresh.read(board.t_s, position)
    assert (volts, slips, active, faults) == (80.0, 0, False, 0)
    # and the next one (read or sample) the second draw
    s = board.sample()
    assert (s.counts, s.valid) == fresh.read(board.t_s, position)
    assert s.position_m == position


def test_read_is_sample_as_a_plain_tuple() -> None:
    def run(take: str) -> list[tuple[object, ...]]:
        board = VirtualBoard(BoardConfig(watchdog_timeout_s=1e-3, drive_lease_periods=0, dropout_probability=0.05,
                                         glitch_probability=0.05, latency_s=2e-4), seed=8)
        board.drive_dc(200.0, 0.0)  # clamped: CLAMPED bit
        board.drive_sawtooth(120.0, 4_000.0)
        out = []
        for k in range(1, 120):  # the watchdog fires after 1 ms: WATCHDOG bit
            board.advance_to(k * 5e-5)
            if take == "read":
                out.append(board.read())
            else:
                s = board.sample()
                out.append((s.counts, s.valid, s.voltage_v, s.periods, s.generator, s.faults))
        return out

    got, want = run("read"), run("sample")
    assert got == want
    for counts, valid, volts, periods, generator, faults in got:
        assert type(counts) is int and type(periods) is int and type(faults) is int and type(generator) is int
        assert type(valid) is bool and type(volts) is float
    assert {g for *_, g, _ in got} == {0, 2}  # running, then idle after the watchdog's safe ramp
    assert [p for _, _, _, p, _, _ in got][-1] > 0
    assert got[-1][5] == BoardFault.WATCHDOG | BoardFault.CLAMPED
    assert any(not r[1] for r in got) and any(r[4] for r in got)


def test_advance_read_is_note_command_advance_to_and_read() -> None:
    # the lock-step ADVANCE in one call: the same readings, watchdog and lease as the three calls
    def run(one_call: bool) -> list[tuple[object, ...]]:
        board = VirtualBoard(BoardConfig(watchdog_timeout_s=2e-3, drive_lease_periods=3, dropout_probability=0.05,
                                         latency_s=1e-4), seed=5)
        board.drive_sawtooth(120.0, 8_000.0)
        out: list[tuple[object, ...]] = []
        for k in range(1, 200):
            t = k * 5e-5
            if k == 60:
                board.drive_dc(40.0, 1e-4)
            if k < 120 or k % 50 == 0:  # then mostly silent: the watchdog fires in both runs
                if one_call:
                    out.append(board.advance_read(t))
                else:
                    board.note_command()
                    board.advance_to(t)
                    out.append(board.read())
            else:
                board.advance_to(t)
                out.append(board.read())
        with pytest.raises(ValueError):
            board.advance_read(t - 1e-6) if one_call else board.advance_to(t - 1e-6)
        out.append((board.contact.w, board.plant.x_sub(), board.contact.slip_events, board.status()))
        return out

    got, want = run(True), run(False)
    assert got == want
    assert any(r[5] for r in got[:-1])  # a fault bit came up (lease or watchdog)


def test_a_sawtooth_so_slow_that_no_period_fits_is_refused_and_nothing_applied() -> None:
    # f = 5e-324 Hz: 1/f overflows and the edge times would be NaN (found by the 150 V
    # hypothesis test, with rise fractions 0 and 1). Below the wire's 1 mHz the generator
    # refuses the command; the board goes on as before
    board = VirtualBoard(BoardConfig(noise_rms_m=0.0, watchdog_timeout_s=0.0), seed=0)
    board.drive_dc(20.0, 1e-4)
    for rise in (0.0, 1.0):
        with pytest.raises(ValueError, match="sawtooth frequency 5e-324 Hz is not 0 or in"):
            board.drive_sawtooth(1.0, 5e-324, rise)
    board.advance_to(0.001953125)
    s = board.sample()
    assert s.t_s == 0.001953125 and s.voltage_v == 20.0 and s.slip_events == 0 and s.generator == 0
