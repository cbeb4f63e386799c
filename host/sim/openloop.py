"""Open-loop characterisation of the virtual board (no firmware): the data behind
``stickslip sim sawtooth|ramp|vstep|speedmap|freqresp`` and the chapter's Figs. 1.9 and 1.14.

Every run starts a fresh seeded board with its link watchdog disabled (nobody feeds it
in an open-loop study), drives it, and reports the emulator's ground truth at rest: after
the drive ends, the board is left at 0 V (or at the final DC level) for ``settle_s`` so
the sub-step transient has died out before the displacement is read.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from virtual_board import BoardConfig, BoardSnapshot, VirtualBoard
from virtual_board.plant import state_space, tf_110

__all__ = [
    "OpenLoopResult", "make_board", "run_sawtooth", "run_ramp", "run_vstep",
    "speedmap", "freqresp", "step_law_m",
]

#: time left at rest after a drive before the displacement is read (s)
SETTLE_S = 5e-3


def make_board(seed: int = 0, noise_m: float = 1e-9, **overrides: Any) -> VirtualBoard:
    """A board for an open-loop study: watchdog and drive lease off (the study drives the
    board directly, no firmware refreshes it), given seed and sensor noise."""
    cfg = replace(BoardConfig(), watchdog_timeout_s=0.0, drive_lease_periods=0, noise_rms_m=noise_m, **overrides)
    return VirtualBoard(cfg, seed=seed)


def step_law_m(amplitude_v: float, config: BoardConfig | None = None) -> float:
    """The chapter's (1.18) step per period: alpha (U - sgn(U) U0), 0 inside the dead zone (m)."""
    cfg = config or BoardConfig()
    if abs(amplitude_v) <= cfg.u0_v:
        return 0.0
    return cfg.alpha_m_per_v * (amplitude_v - math.copysign(cfg.u0_v, amplitude_v))


@dataclass(frozen=True)
class OpenLoopResult:
    """Result of one open-loop run. Lengths in nm, voltages in V, times in s."""

    displacement_nm: float  #: true body displacement at rest (w + x_sub)
    measured_displacement_nm: float  #: what the interferometer saw (counts x 1.24 nm, noisy)
    slip_nm: float  #: accumulated slip w (the plastic part of the displacement)
    slip_events: int
    max_abs_voltage_v: float
    clamp_count: int
    periods: int = 0
    step_nm: float = 0.0  #: mean net step per completed period
    predicted_step_nm: float = 0.0  #: (1.18)
    duration_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _sample_at(board: VirtualBoard, t_s: float) -> BoardSnapshot:
    """Integrate to ``t_s`` and take one sample there (reading and ground truth)."""
    board.advance_to(t_s)
    return board.sample()


def _finish(board: VirtualBoard, start_counts: int, **extra: Any) -> OpenLoopResult:
    end = _sample_at(board, board.t_s + SETTLE_S)
    status = board.status()
    return OpenLoopResult(
        displacement_nm=end.position_m * 1e9,
        measured_displacement_nm=(end.counts - start_counts) * board.config.count_m * 1e9,
        slip_nm=end.w_m * 1e9,
        slip_events=end.slip_events,
        max_abs_voltage_v=status.max_abs_voltage_v,
        clamp_count=status.clamp_count,
        **extra,
    )


def run_sawtooth(
    amplitude_v: float,
    frequency_hz: float,
    duration_s: float,
    *,
    rise_fraction: float | None = None,
    seed: int = 0,
    noise_m: float = 1e-9,
    **overrides: Any,
) -> OpenLoopResult:
    """Run the board's sawtooth for ``duration_s``, stop, settle.

    A period still running at the end is completed (the generator ends at 0 V), so
    ``periods`` is ceil(duration x f) for the default waveform."""
    if not (duration_s > 0.0 and math.isfinite(duration_s)):
        raise ValueError(f"duration {duration_s!r} s must be > 0")
    board = make_board(seed, noise_m, **overrides)
    start = _sample_at(board, 0.0).counts
    board.drive_sawtooth(amplitude_v, frequency_hz, rise_fraction)
    # stop 1 ns early so a period boundary that coincides with the end (20 ms at 500 Hz)
    # is not taken, through float rounding, as the start of one more period
    board.advance_to(max(0.0, duration_s - 1e-9))
    board.drive_stop()
    # let the last period run to its end at 0 V (the generator never stops mid-edge)
    t_guard = duration_s + (2.0 / frequency_hz if frequency_hz > 0 else 0.0) + 1e-3
    while board.status().sawtooth_active and board.t_s < t_guard:
        board.advance_to(board.t_s + 1e-5)
    periods = board.amplifier.periods_completed
    lim = board.config.v_limit_v
    applied = max(-lim, min(lim, amplitude_v))  # what the clamped generator actually ran
    result = _finish(board, start, periods=periods, duration_s=duration_s,
                     predicted_step_nm=step_law_m(applied, board.config) * 1e9)
    step = result.displacement_nm / periods if periods else 0.0
    return replace(result, step_nm=step)


def run_ramp(to_v: float, rate_v_per_s: float, *, seed: int = 0, noise_m: float = 1e-9) -> OpenLoopResult:
    """Ramp the DC output from 0 V to ``to_v`` at ``rate_v_per_s`` (capped by the slew), settle."""
    if not (rate_v_per_s > 0.0 and math.isfinite(rate_v_per_s)):
        raise ValueError(f"ramp rate {rate_v_per_s!r} V/s must be > 0")
    board = make_board(seed, noise_m)
    start = _sample_at(board, 0.0).counts
    ramp_s = abs(to_v) / rate_v_per_s
    board.drive_dc(to_v, ramp_s)
    board.advance_to(max(ramp_s, abs(to_v) / board.config.slew_v_per_s))
    return _finish(board, start, duration_s=ramp_s)


def run_vstep(to_v: float, *, seed: int = 0, noise_m: float = 1e-9) -> OpenLoopResult:
    """An instantaneous jump from 0 V to ``to_v``: arrives at the amplifier's slew limit."""
    board = make_board(seed, noise_m)
    start = _sample_at(board, 0.0).counts
    board.drive_dc(to_v, 0.0)
    return _finish(board, start)


_AMPLITUDES_V: tuple[float, ...] = tuple(float(u) for u in range(0, 151, 10))


def speedmap(
    amplitudes_v: tuple[float, ...] = _AMPLITUDES_V,
    amplitude_freqs_hz: tuple[float, ...] = (1_000.0, 5_000.0, 10_000.0),
    frequencies_hz: tuple[float, ...] = (100.0, 500.0, 1e3, 2e3, 4e3, 6e3, 8e3, 10e3, 11e3,
                                         12e3, 13e3, 14e3, 15e3, 17e3, 20e3),
    frequency_amplitudes_v: tuple[float, ...] = (75.0, 150.0),
    periods: int = 200,
    seed: int = 0,
) -> dict[str, Any]:
    """Speed against amplitude and frequency with (1.18) beside each point (Fig. 1.14).

    Each point runs ``periods`` sawtooth periods on a fresh board (friction map on) and
    reports the true displacement at rest divided by the run time, in mm/s.
    """

    def point(u: float, f: float) -> dict[str, float]:
        r = run_sawtooth(u, f, periods / f, seed=seed, noise_m=0.0)
        speed = r.displacement_nm * 1e-6 / (r.periods / f) if r.periods else 0.0
        return {
            "amplitude_v": u,
            "frequency_hz": f,
            "speed_mm_s": speed,
            "predicted_mm_s": f * step_law_m(u) * 1e3,
            "slip_events": r.slip_events,
        }

    return {
        "periods_per_point": periods,
        "seed": seed,
        "vs_amplitude": [point(u, f) for f in amplitude_freqs_hz for u in amplitudes_v],
        "vs_frequency": [point(u, f) for u in frequency_amplitudes_v for f in frequencies_hz],
    }


def freqresp(
    frequencies_hz: tuple[float, ...] | None = None,
    *,
    pieces_per_period: int = 64,
    seed: int = 0,
) -> dict[str, Any]:
    """Gain and phase of x_sub/U from a harmonic experiment on the board (Fig. 1.9).

    A sine, built from ``pieces_per_period`` linear DC ramps per period with an amplitude
    small enough that its peak slope stays at half the stick limit (at most 75 V, the
    chapter's choice), drives the board; after the transient dies out, a lock-in over
    whole periods of the true x_sub gives gain (nm/V) and phase (deg). (1.10) and the
    state-space model are evaluated beside each point.
    """
    if frequencies_hz is None:
        frequencies_hz = tuple(float(f) for f in np.round(np.logspace(1, math.log10(20e3), 25), 1))
    a, b, c, _ = state_space()
    points = []
    for f in frequencies_hz:
        if not (0.0 < f <= 1e6):
            raise ValueError(f"frequency {f!r} Hz outside (0, 1e6]")
        board = make_board(seed, 0.0)
        cfg = board.config
        amp = min(75.0, 0.5 * cfg.stick_limit_v_per_s / (2 * math.pi * f))
        dt = 1.0 / (f * pieces_per_period)
        settle_periods = max(3, math.ceil(5e-3 * f))
        measure_periods = max(3, math.ceil(2e-3 * f))
        acc = 0j
        n_total = (settle_periods + measure_periods) * pieces_per_period
        for k in range(1, n_total + 1):
            t = k * dt
            board.drive_dc(amp * math.sin(2 * math.pi * f * t), dt)
            s = _sample_at(board, t)
            if k > settle_periods * pieces_per_period:
                acc += s.x_sub_m * cmath.exp(-2j * math.pi * f * t)
        n_meas = measure_periods * pieces_per_period
        # u = amp sin(wt) = amp * Im(e^{jwt}); lock-in of x against e^{-jwt} gives (n/2) X e^{j(phi - 90deg)}
        h_meas = acc * 2.0 / n_meas / amp * 1j
        w = 2 * math.pi * f
        h_ss = complex((c @ np.linalg.solve(1j * w * np.eye(4) - a, b))[0, 0])
        h_ref = complex(tf_110(1j * w))
        points.append({
            "frequency_hz": f,
            "amplitude_v": amp,
            "gain_nm_per_v": abs(h_meas) * 1e9,
            "phase_deg": math.degrees(cmath.phase(h_meas)),
            "gain_110_nm_per_v": abs(h_ref) * 1e9,
            "phase_110_deg": math.degrees(cmath.phase(h_ref)),
            "gain_state_space_nm_per_v": abs(h_ss) * 1e9,
            "phase_state_space_deg": math.degrees(cmath.phase(h_ss)),
            "slip_events": s.slip_events,
        })
    return {"pieces_per_period": pieces_per_period, "points": points}
