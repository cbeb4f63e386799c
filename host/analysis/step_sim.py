"""Time-domain runs of the fine loop: the firmware's own loop on the virtual board.

Every step here runs :class:`firmware_py.fine.FineLoop` (its PI, clamp, rate limiter,
anti-windup and, for 2-DOF, its feedforward planner
:func:`firmware_py.feedforward.plan_profile`) against a :class:`virtual_board.VirtualBoard`
with the interferometer noise set to 0: its amplifier reconstructs each
``DriveDC(u_k, ramp_s)`` (a linear ramp over one tick, DAC-quantised and clamped; a bare
jump at the amplifier's slew when the firmware's rate limiter is disabled), its
:class:`virtual_board.plant.SubStepPlant` integrates the sub-step model exactly over each
linear piece, and its contact decides stick or slip. Nothing of the control law or of the
plant is re-implemented here: this module only sequences the two and measures.

The sequence per tick is the firmware's (``firmware_py/board_port.py``): at ``t_k = k T``
read the board's sample (position and output voltage), ``FineLoop.update(t_k, x, v)``,
send the command, let the board run to ``t_{k+1}``. The step starts with the loop holding
at rest (``FineLoop.start`` one tick earlier) and the setpoint changing at ``t = 0``, as a
move arrives in fine mode. The position is also sampled ``substeps`` times within each
tick for the settle measurement.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_py.fine import FineConfig, FineLoop
from host.analysis.loop_models import check_delay, check_gains, check_tick
from protocol.enums import FineController
from virtual_board import BoardConfig, VirtualBoard

__all__ = [
    "COUNT_M",
    "ON_TARGET_M",
    "fine_config",
    "StepResult",
    "simulate_step",
    "FeedforwardProfile",
    "feedforward_profile",
]

#: interferometer count (m): the board's resolution
COUNT_M = BoardConfig().count_m
#: the default on-target window (+-2 counts, m; the firmware's ``ontarget.window``)
ON_TARGET_M = 2.0 * COUNT_M

_DEFAULTS = FineConfig()


def fine_config(
    kp: float,
    ki: float,
    *,
    two_dof: bool = False,
    rate_v_per_s: float | None = _DEFAULTS.rate_limit_v_per_s,
    v_limit_v: float = _DEFAULTS.voltage_limit_v,
    delay_comp: bool = _DEFAULTS.delay_comp,
) -> FineConfig:
    """The firmware's fine-loop settings for these gains (``rate_v_per_s=None``: limiter
    disabled; ``delay_comp``: ``fine.delay_comp``); everything else at the firmware's defaults."""
    return FineConfig(
        kp_v_per_m=kp,
        ki_per_s=ki,
        rate_limit_v_per_s=_DEFAULTS.rate_limit_v_per_s if rate_v_per_s is None else rate_v_per_s,
        rate_limit_enabled=rate_v_per_s is not None,
        voltage_limit_v=v_limit_v,
        controller=FineController.TWO_DOF if two_dof else FineController.PI,
        delay_comp=delay_comp,
    )


@dataclass(frozen=True)
class StepResult:
    """A simulated fine step (true body position, noise-free).

    ``settle_time_s``: from the setpoint change until |x - target| stays within
    ``window_m`` to the end of the run (None if it never does); ``overshoot_m``: largest
    excursion past the target; ``final_error_m`` at the end; ``max_slew_v_per_s`` and
    ``max_abs_voltage_v``: the steepest slope and the largest |output| the board's
    amplifier produced; ``slip_events``: the board's slip count (0 whenever the rate
    limiter is on); ``t_s``/``x_m``: the position trace (sub-sampled within each tick);
    ``u_v``: the firmware's command at each tick."""

    settle_time_s: float | None
    overshoot_m: float
    final_error_m: float
    max_slew_v_per_s: float
    max_abs_voltage_v: float
    slip_events: int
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


def simulate_step(
    kp: float,
    ki: float,
    tick_hz: float,
    *,
    step_m: float = 100e-9,
    feedforward: bool = False,
    rate_v_per_s: float | None = _DEFAULTS.rate_limit_v_per_s,
    v_limit_v: float = _DEFAULTS.voltage_limit_v,
    duration_s: float = 0.02,
    window_m: float = ON_TARGET_M,
    quantise: bool = False,
    substeps: int = 8,
    delay_ticks: int = 0,
    delay_comp: bool = _DEFAULTS.delay_comp,
    plant_gain_scale: float = 1.0,
) -> StepResult:
    """A step of ``step_m`` (m) from rest: the firmware's ``FineLoop`` (PI, or 2-DOF with
    ``feedforward=True``) on the virtual board (module docstring), for ``duration_s``.

    The firmware is fed the true position, or with ``quantise`` the interferometer's
    counts (1.24 nm) as on the wire; ``rate_v_per_s=None`` disables the firmware's rate
    limiter (bare jumps at the amplifier's slew: they slip beyond ~35 V). ``delay_ticks``: the
    board receives each command that many ticks after it was computed (the wall-clock loop's
    extra delay); ``delay_comp``: the firmware's ``fine.delay_comp`` (on by default, as there);
    ``plant_gain_scale``: the board's stage gain relative to the model the firmware's gains and
    its delay compensation assume (``BoardConfig.plant_gain_scale``, 0.1-10).

    The loop never leaves fine mode here: a step beyond the fine reach from 0 V (about
    +-142 nm at the +-150 V clamp on the nominal stage: the stage's static gain times 150 V)
    ends clamped short of the target, and ``settle_time_s`` is None. In the firmware such a
    target is a coarse move."""
    check_gains(kp, ki)
    check_tick(tick_hz)
    if not (substeps >= 1 and duration_s > 0.0 and math.isfinite(step_m)):
        raise ValueError("simulate_step needs substeps >= 1, duration_s > 0 and a finite step")
    t = 1.0 / float(tick_hz)
    loop = FineLoop(fine_config(kp, ki, two_dof=feedforward, rate_v_per_s=rate_v_per_s, v_limit_v=v_limit_v,
                                delay_comp=delay_comp), t)
    board = VirtualBoard(BoardConfig(noise_rms_m=0.0, plant_gain_scale=plant_gain_scale))
    count = board.config.count_m
    check_delay(delay_ticks)
    pending: deque[tuple[float, float]] = deque()
    loop.start(-t, 0.0, 0.0, 0.0)
    loop.set_target(step_m)
    n = int(math.ceil(duration_s / t))
    h = t / substeps
    xs = np.empty(n * substeps + 1)
    us = np.empty(n)
    s = board.sample()
    xs[0] = s.position_m
    for k in range(n):
        u = loop.step(k * t, s.counts * count if quantise else s.position_m, s.voltage_v)  # update() without its FineOutput
        pending.append((u, loop.ramp_s))
        if len(pending) > delay_ticks:
            volts, ramp = pending.popleft()
            board.drive_dc(volts, ramp)
        us[k] = u
        # between ticks only the true position is judged: read it as sample() does (w +
        # x_sub) without the reading sample() also takes (a third of a design's time); the
        # tick's own instant takes the whole sample the loop is fed
        base = k * substeps
        for j in range(1, substeps):
            board.advance_to((base + j) * h)
            xs[base + j] = board.contact.w + board.plant.x_sub()
        board.advance_to((base + substeps) * h)
        s = board.sample()
        xs[base + substeps] = s.position_m
    status = board.status()
    return _step_result(xs, us, h, step_m, window_m, board.amplifier.take_max_rate(), status.max_abs_voltage_v,
                        status.slip_events)


def _step_result(xs: np.ndarray, us: np.ndarray, h: float, step_m: float, window_m: float,
                 max_slew: float, max_abs_v: float, slips: int) -> StepResult:
    ts = np.arange(xs.size) * h
    err = xs - step_m
    outside = np.nonzero(np.abs(err) > window_m)[0]
    if outside.size == 0:
        settle: float | None = 0.0
    elif outside[-1] == xs.size - 1:
        settle = None
    else:
        settle = float(ts[outside[-1] + 1])
    sgn = 1.0 if step_m >= 0 else -1.0
    return StepResult(
        settle_time_s=settle,
        overshoot_m=float(max(0.0, np.max(sgn * err))),
        final_error_m=float(err[-1]),
        max_slew_v_per_s=float(max_slew),
        max_abs_voltage_v=float(max_abs_v),
        slip_events=int(slips),
        t_s=ts,
        x_m=xs,
        u_v=us,
    )


# --------------------------------------------------------------------------- 2-DOF feedforward


@dataclass(frozen=True)
class FeedforwardProfile:
    """The firmware's 2-DOF feedforward for a step from rest, as ``FineLoop`` plays it.

    ``u_v[k]``: the feedforward voltage of tick k (``FineOutput.ff_v``; the board's ramp
    reaches it at ``t_{k+1}``); ``y_ref_m[k]``: the firmware model's position at ``t_k``,
    the reference its PI tracks (``FineOutput.reference_m``); ``u_final_v``: the static
    voltage of the target in the firmware's model; ``u_peak_v``: the profile's extreme;
    ``t_arrive_s``: when the last planned sample is reached (the model is then at rest on
    the target); ``max_slope_v_per_s``: the profile's steepest slope (the planner keeps it
    within ``fine.ff_rate_fraction`` of the rate limit); ``model_gain_m_per_v``,
    ``model_pole_rad_s``, ``v_limit_v``: the firmware's model and feedforward voltage limit."""

    u_v: np.ndarray
    y_ref_m: np.ndarray
    u_final_v: float
    u_peak_v: float
    t_arrive_s: float
    max_slope_v_per_s: float
    model_gain_m_per_v: float
    model_pole_rad_s: float
    v_limit_v: float


def feedforward_profile(step_m: float, tick_hz: float, *, n_ticks: int = 0,
                        config: FineConfig | None = None) -> FeedforwardProfile:
    """The 2-DOF feedforward ``FineLoop`` (``config``, default the firmware's defaults with
    the 2-DOF controller) plays for a step of ``step_m`` (m) from rest at ``tick_hz``.

    The feedforward is open loop (it does not depend on the measurement), so the loop is
    fed its own last reference and its PI output is ignored. At least ``n_ticks`` ticks,
    and two past the profile's end."""
    cfg = config if config is not None else fine_config(_DEFAULTS.kp_v_per_m, _DEFAULTS.ki_per_s, two_dof=True)
    if cfg.controller != FineController.TWO_DOF:
        raise ValueError("feedforward_profile needs a 2-DOF fine configuration")
    check_tick(tick_hz)
    t = 1.0 / float(tick_hz)
    loop = FineLoop(cfg, t)
    loop.start(-t, 0.0, 0.0, 0.0)
    loop.set_target(step_m)
    ff: list[float] = []
    ref: list[float] = []
    n_profile = 0
    while loop.profile_active or len(ff) < max(int(n_ticks), n_profile + 2):
        playing = loop.profile_active  # this tick takes the next planned sample
        out = loop.update(len(ff) * t, loop.reference_m, loop.last_volts)
        ff.append(out.ff_v)
        ref.append(out.reference_m)
        if playing:
            n_profile = len(ff)
    u = np.array(ff)
    return FeedforwardProfile(
        u_v=u,
        y_ref_m=np.array(ref),
        u_final_v=float(u[-1]),
        u_peak_v=float(u[int(np.argmax(np.abs(u)))]),
        t_arrive_s=n_profile * t,
        max_slope_v_per_s=float(np.max(np.abs(np.diff(u, prepend=0.0)))) / t,
        model_gain_m_per_v=cfg.model_gain_m_per_v,
        model_pole_rad_s=cfg.model_pole_rad_s,
        v_limit_v=cfg.ff_voltage_limit_v,
    )
