"""Fine (sub-step) mode: discrete PI with anti-windup, clamp and rate limiter, and the
selectable 2-DOF controller (model feedforward + the same PI on the residual). SPEC §3.2.

Discretisation. K_PI(s) = Kp (1 + Ki/s) (chapter (1.11): Kp = 383,749,529 V/m,
Ki = 7,940 1/s). The proportional path is direct; the integrator is trapezoidal (Tustin):

    I_k = I_{k-1} + Kp Ki dt_k (e_k + e_{k-1}) / 2,     u_k = FF_k + Kp e_k + I_k

with dt_k the real time between the samples (the tick's actual start times: time is an
argument), clamped to ``MAX_DT_TICKS`` (2) nominal ticks T (below). Tustin keeps the
continuous design's phase at the crossover (~2.7e3 rad/s, where Ki T/2 ~ 0.2 rad adds
< 1 deg of error), unlike forward Euler.

Output path (in this order): clamp |u| <= ``fine.voltage_limit`` (150 V), then the rate
limiter |u_k - v_k| <= R dt_k, where v_k is the *board's reported output* at the sample:
the limiter is in volts per second of real time (``fine.rate_limit`` R, default 1e6 V/s,
below the 1.7e6 V/s stick limit), so a late tick (jitter, dt_k > T) gets the voltage its
longer interval allows and the drive is not slower than designed. The command is sent as
``DriveDC(u_k, ramp_s)`` with ramp_s = max(T, |u_k - v_k| / R), which the board ramps from
its present output: the slope the contact sees is at most R whatever the interval (a
change bigger than R T, allowed after a late tick, is ramped over longer than a tick, and
the next tick starts from wherever that ramp is). R carries a 0.1 % margin for DAC
quantisation. With ``fine.rate_limit_enabled`` = 0 the command is a bare jump
(ramp_s = 0): it slips beyond ~35 V (for study only).

Why dt_k is clamped to 2 T. A tick up to one period late is jitter: the executive runs it
and the limiter grants its whole interval. Anything longer means slots were missed (the
executive skipped them, SPEC §3.1) or the firmware stalled, and the loop must not catch
up in a burst: granted R x 50 ms after a 50 ms stall, the limiter would bound nothing
(50 kV) and one stale sample would commit the PI's whole demand, plus an integrator that
integrated the error across the gap (Kp Ki x 50 ms = 1.5e11 V/m: 150 V for 1 nm), to an
open-loop ramp tens of ticks long: no slip (the ramp is at R), but motion the loop did not
decide tick by tick. Clamped, the loop resumes at its designed rate after any gap: the
limiter grants at most 2 R T, the integrator adds at most two ticks' worth, and both use
the same dt_k, so P, I and the limiter stay on one time base (anti-windup as below).

Loop delay (``fine.delay_comp``, on by default, both controllers). The loop above is
designed for a sample taken when last tick's command has just been reached. On the wall
clock a sample is older than the tick and a drive reaches the board later (a pty, a late
process): extra delay. With 2-3 ticks of it at 2 kHz the designed PI overshoots a 100 nm
step by 25-42 nm, and from 5 it never settles (``simulate_step``). The compensation is a
Smith predictor: the loop is fed

    y_hat_k = y_k + m(t_k) - m_act(s_k)

``m`` being the first-order model (g = ``fine.model_gain``, 0.947 nm/V; p =
``fine.model_pole``, 5,132 rad/s: the feedforward's model) on the *ideal path*, the voltage
the board would have output had each command acted at its own tick (ramped from the ideal
path's voltage there to u_k over ramp_s, as the board ramps), and ``m_act(s_k)`` the same
model on the path the board actually took, up to the instant s_k its sample was taken: the
position the stage would have now without the delay. The firmware does not know s_k (a
BOARD_SAMPLE carries no time), but the board reports its output v_k at each sample, and the
ideal path says where that voltage was: the sample is *placed* on the path at the instant
t_eq whose voltage is v_k (on the piece nearest the usual sample age, ``AGE_SMOOTHING``,
when the path held v_k more than once; at the usual age on a flat stretch). ``m_act``
follows the ideal path's voltages from the last sample's place to this one's over the real
time between the two (``sample_t_s``: the tick at which the firmware took the sample in):
at their own pace, the rest of the time held at the first vertex on the way (a drive that
came late: the board sat at the end of its last ramp), or compressed when the time is
shorter (a late ramp cut short by a drive on time). So a sample taken in the middle of a
ramp counts as such: placed by its voltage, it is worth the part of the ramp already run.

It replaced a prediction from the pending voltage d_k = u_{k-1} - v_k alone (the model's
response to d, ramped linearly between samples; until 2026-12-25). That one is exact for
samples at tick instants and a whole number of ticks of delay, and there the two agree: the
design's z-domain model below, and every stored gain, are unchanged. But d_k mixes the
command's voltage now with the board's at the sample: taken mid-ramp (the board's sample
clock has its own phase), the sample made the loop end its transient ~3 V short, and the
integrator closed the rest in ~0.6 ms (BENCHMARKS.md "A Smith predictor that places the
sample on its ramp").

In lock-step the board is on the ideal path at every sample (to the wire's 5 mV,
``DELAY_COMP_DEADBAND_V``) and no sample has shown an age, so the prediction is exactly 0
and the loop is bit for bit the one without it, jittered ticks included. With a sample D
whole ticks old at the tick instants the loop gain becomes C(z) [z^-D P(z) + M(z) z^-1 (1 -
z^-D)], M the model sampled with the ramp (:func:`host.analysis.loop_models.discrete_loop_response`):
only the model error (the plant's faster modes, a gain mismatch) is delayed, and the step is
the delay-free one shifted by the delay (100 nm at 2 kHz with the stored wall-clock gains:
PI 2.1 ms + 0.5 ms per tick of delay, 2-DOF 0.8 ms + 0.5 ms, overshoot < 0.6 nm up to 7
ticks). A prediction is as good as its model: on a stage 30 % stronger the same gains
overshoot by 4-30 nm, which the design scores (docs/design.md §8). The ideal path keeps
``PATH_VERTICES`` vertices whether the compensation is on or off, so switching it carries
no stale state.
``error_m`` is the error the loop sees (with z).

Anti-windup: conditional integration (clamping). Whenever the applied output differs
from the unlimited command (clamp *or* rate limiter active) and the tick's integrator
increment would push the command further the same way, only the part of the increment
that brings the command exactly to the applied output is kept (none if it points the
other way). Dropping the whole increment instead freezes the integrator short of the
limit when one tick's increment is large (1-2 kHz ticks), a standing error.
The integrator state is also bounded to +-``fine.voltage_limit``. Saturation (``saturated``)
means the clamp is active; the supervisor hands back to coarse mode on persistent
saturation.

2-DOF. On a setpoint change the feedforward planner (:mod:`firmware_py.feedforward`)
produces a voltage profile that brings the model's x_sub to the target at rest; the
reference is the model's response r(t) = x0 + m(t) (x0: the rest position the model
frame is anchored to), so the PI only sees the residual e = r - x (model error,
disturbances, noise) and the step itself never excites it. Once the profile ends r
equals the target. Components (P, I, FF in V) are exposed for telemetry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_py.feedforward import SubStepModel, plan_profile
from protocol.enums import FineController
from protocol.messages import VOLT_SCALE_V

__all__ = ["FineConfig", "FineOutput", "PIController", "FineLoop", "rate_limit", "RATE_MARGIN", "MAX_DT_TICKS",
           "DELAY_COMP_DEADBAND_V", "PATH_VERTICES", "AGE_SMOOTHING"]

#: the rate limiter uses this share of fine.rate_limit (DAC-quantisation margin)
RATE_MARGIN = 0.999

#: a last command within this of the board's reported output has been reached (V): the
#: wire carries volts in 5 mV steps (``protocol.messages.VOLT_SCALE_V``), and rounding is no
#: delay (so the compensation leaves lock-step's ticks bit for bit as they were)
DELAY_COMP_DEADBAND_V = VOLT_SCALE_V

#: the delay compensation's ideal path keeps this many vertices (two a tick: ramp end and
#: tick; 16 ticks, 8 ms at 2 kHz, 1.6 ms at 10 kHz: a sample older than that is placed at the
#: path's oldest vertex)
PATH_VERTICES = 32

#: each sample placed on the ideal path moves the usual sample age this share of the way
#: to its own (an exponential mean over ~4 samples: it only picks between two places a
#: voltage was held, so it needs to follow the board's phase, not each sample's jitter)
AGE_SMOOTHING = 0.25

#: the interval a tick's limiter and integrator use is clamped to this many nominal ticks
#: (a late tick gets its real interval; a stall or missed slots never a burst: see the module)
MAX_DT_TICKS = 2.0

# FineController.TWO_DOF as a module constant: an Enum member read through its class costs
# ~65 ns on Python 3.11 (EnumType.__getattr__ disables the fast attribute path), and
# :meth:`FineLoop.step` tests it every tick
_TWO_DOF = FineController.TWO_DOF


def rate_limit(command_v: float, present_v: float, max_step_v: float) -> float:
    """``command_v`` moved no further than ``max_step_v`` (>= 0) from ``present_v``."""
    return min(present_v + max_step_v, max(present_v - max_step_v, command_v))


@dataclass(frozen=True, slots=True)
class FineConfig:
    """Fine-loop settings, from the parameter table (units as there)."""

    kp_v_per_m: float = 383_749_529.0
    ki_per_s: float = 7_940.0
    rate_limit_v_per_s: float = 1.0e6
    rate_limit_enabled: bool = True
    voltage_limit_v: float = 150.0
    controller: FineController = FineController.PI
    delay_comp: bool = True
    model_gain_m_per_v: float = 0.947e-9
    model_pole_rad_s: float = 5_132.0
    ff_rate_fraction: float = 0.9
    ff_voltage_limit_v: float = 145.0


@dataclass(slots=True)  # not frozen (frozen costs 5x to build); treat as immutable
class FineOutput:
    """One fine-loop step: the DC command and its parts (V), the error (m) and flags.
    :meth:`FineLoop.update` returns one; the firmware's :meth:`FineLoop.step` builds it
    only when asked (:meth:`FineLoop.last_output`)."""

    volts: float  #: command sent (clamped, rate-limited)
    ramp_s: float  #: ramp time for the DriveDC command
    p_v: float
    i_v: float
    ff_v: float
    error_m: float  #: reference - the position the PI sees (measured, plus the delay compensation)
    reference_m: float
    saturated: bool  #: the +-voltage_limit clamp is active
    rate_limited: bool


class PIController:
    """Kp (1 + Ki/s), Tustin integrator, conditional-integration anti-windup (see module)."""

    def __init__(self, kp_v_per_m: float, ki_per_s: float, integrator_limit_v: float = 150.0) -> None:
        self.kp = kp_v_per_m
        self.ki = ki_per_s
        self.integrator_limit_v = integrator_limit_v
        self.integrator_v = 0.0
        self._e_prev: float | None = None

    def reset(self, integrator_v: float = 0.0, error_m: float | None = None) -> None:
        """Set the integrator (bumpless transfer) and forget the previous error."""
        lim = self.integrator_limit_v
        self.integrator_v = max(-lim, min(lim, integrator_v))
        self._e_prev = error_m

    def increment(self, error_m: float, dt_s: float) -> float:
        """The integrator increment this tick would add (V)."""
        e_prev = error_m if self._e_prev is None else self._e_prev
        return self.kp * self.ki * max(dt_s, 0.0) * 0.5 * (error_m + e_prev)

    def commit(self, error_m: float, increment_v: float) -> None:
        """Accept (possibly a zero) increment and remember the error."""
        lim = self.integrator_limit_v
        self.integrator_v = max(-lim, min(lim, self.integrator_v + increment_v))
        self._e_prev = error_m


class FineLoop:
    """The fine-mode loop on the DC output. One :meth:`update` per tick.

    Lifecycle: :meth:`start` (bumpless, from the board's present output, holding a
    position) -> :meth:`set_target` on every setpoint change -> :meth:`update` (or
    :meth:`step`) each tick.
    """

    def __init__(self, config: FineConfig, tick_s: float) -> None:
        if not tick_s > 0.0:
            raise ValueError("tick_s must be > 0")
        self.tick_s = tick_s
        self.config = config
        self.pi = PIController(config.kp_v_per_m, config.ki_per_s, config.voltage_limit_v)
        self.kind = FineController(config.controller)  # the member itself: tested by identity
        self.target_m = 0.0
        self._t_prev: float | None = None
        self._last_volts = 0.0
        #: the last step's output was clamped at +-voltage_limit (FineOutput.saturated)
        self.saturated = False
        #: the last step's ramp time for its DriveDC command (FineOutput.ramp_s), s
        self.ramp_s = 0.0
        # the rest of the last step's FineOutput: (p_v, i_v, ff_v, error_m, reference_m,
        # rate_limited), None before the first step
        self._last_parts: tuple[float, float, float, float, float, bool] | None = None
        # 2-DOF state: model x_sub (m) in a frame anchored at rest position x0, ff voltage
        self._model = SubStepModel(config.model_gain_m_per_v, config.model_pole_rad_s)
        self._x0 = 0.0
        self._m = 0.0
        self._ff_v = 0.0  # feedforward voltage reached at the present instant
        self._ff_cmd = 0.0  # feedforward voltage being ramped to
        self._profile: list[float] = []
        self._offset_m = 0.0  # unreachable remainder left to the feedback (fallback profile)
        # delay compensation (module: "Loop delay"): the ideal path, the voltage the board would
        # have output had each command acted at its tick, as the vertices of a polyline (time s,
        # voltage V, the model's x_sub m at that vertex), oldest first; its open tail ramps from
        # the last vertex to _tail_v over _tail_ramp_s, then holds. _age_s: the smoothed age of
        # the samples placed on it (s); _pred_m: the last tick's prediction z (m)
        self._path_t: list[float] = [0.0]
        self._path_v: list[float] = [0.0]
        self._path_m: list[float] = [0.0]
        self._tail_v = 0.0
        self._tail_ramp_s = 0.0
        self._age_s = 0.0
        self._pred_m = 0.0
        # the model on the board's actual path, at the last fresh sample: its x_sub (m), the
        # sample's board time (s; None: no sample placed yet), the ideal-path instant it was
        # placed at (s) and its voltage (V)
        self._act_m = 0.0
        self._act_tb: float | None = None
        self._act_teq = 0.0
        self._act_v = 0.0

    def configure(self, config: FineConfig) -> None:
        """Take new gains/limits; a changed controller kind takes effect at the next start.
        The delay compensation's ideal path is kept whether it is on or off (it is the
        commands' own history), so switching it on needs no warm-up and carries no stale state;
        a new model (gain, pole) re-anchors the path at rest at its last vertex."""
        if config.model_gain_m_per_v != self.config.model_gain_m_per_v or \
                config.model_pole_rad_s != self.config.model_pole_rad_s:
            self._path_t, self._path_v = self._path_t[-1:], self._path_v[-1:]
            self._path_m = [config.model_gain_m_per_v * self._path_v[0]]
            self._act_tb = None
        self.config = config
        self.pi.kp, self.pi.ki = config.kp_v_per_m, config.ki_per_s
        self.pi.integrator_limit_v = config.voltage_limit_v
        self._model = SubStepModel(config.model_gain_m_per_v, config.model_pole_rad_s)

    @property
    def last_volts(self) -> float:
        return self._last_volts

    @property
    def profile_active(self) -> bool:
        """A 2-DOF feedforward profile is still playing."""
        return bool(self._profile)

    @property
    def reference_m(self) -> float:
        if self.kind is _TWO_DOF:
            return self._x0 + self._m + self._offset_m
        return self.target_m

    def start(self, t_s: float, hold_m: float, position_m: float, board_v: float) -> None:
        """Begin fine control at ``t_s`` holding ``hold_m`` with the board at ``board_v``
        and the sensor at ``position_m``; the first output equals ``board_v`` (bumpless)."""
        cfg = self.config
        self.kind = FineController(cfg.controller)  # the member itself: tested by identity
        self.target_m = hold_m
        self._t_prev = t_s
        self._last_volts = board_v
        self._profile = []
        self._offset_m = 0.0
        self._path_t, self._path_v = [t_s], [board_v]
        self._path_m = [self._model.gain_m_per_v * board_v]  # at rest at the present output
        self._tail_v, self._tail_ramp_s = board_v, 0.0
        self._age_s = self._pred_m = 0.0
        self._act_tb = None
        if self.kind is _TWO_DOF:
            # model at rest at the present voltage, anchored so that r = hold_m now
            self._m = self._model.gain_m_per_v * board_v
            self._x0 = hold_m - self._m
            self._ff_v = self._ff_cmd = board_v
            self.pi.reset(0.0, hold_m - position_m)
        else:
            e = hold_m - position_m
            self.pi.reset(board_v - self.pi.kp * e, e)

    def set_target(self, target_m: float) -> None:
        """New setpoint (m, interferometer frame). 2-DOF: plans the feedforward profile."""
        self.target_m = target_m
        if self.kind is not _TWO_DOF:
            return
        cfg = self.config
        samples, exact = plan_profile(
            self._model,
            self._ff_cmd,
            self._m,
            target_m - self._x0,
            self.tick_s,
            cfg.ff_rate_fraction * cfg.rate_limit_v_per_s * RATE_MARGIN,
            min(cfg.ff_voltage_limit_v, cfg.voltage_limit_v),
            max_ticks=max(2, min(200, math.ceil(5e-3 / self.tick_s))),
        )
        self._profile = list(samples)
        final_v = samples[-1] if samples else self._ff_cmd
        self._offset_m = 0.0 if exact else (target_m - self._x0) - self._model.gain_m_per_v * final_v

    def update(self, t_s: float, position_m: float, board_v: float, sample_t_s: float | None = None) -> FineOutput:
        """One tick at ``t_s``: the sample's position ``position_m`` (m) and board output
        ``board_v`` (V), taken (or taken in) at ``sample_t_s`` (s, None: at ``t_s``); a sample
        given again with the same ``sample_t_s`` is the held one (no fresh sample this tick)."""
        self.step(t_s, position_m, board_v, sample_t_s)
        out = self.last_output()
        assert out is not None
        return out

    def step(self, t_s: float, position_m: float, board_v: float, sample_t_s: float | None = None) -> float:
        """:meth:`update` without building its :class:`FineOutput` (the firmware's per-tick
        form): returns the command (V); :attr:`ramp_s` and :attr:`saturated` are this
        step's, :meth:`last_output` builds the whole output on demand."""
        cfg = self.config
        pi = self.pi
        tick_s = self.tick_s
        t_prev = self._t_prev
        dt = tick_s if t_prev is None else t_s - t_prev  # real time since the last sample
        self._t_prev = t_s
        enabled = cfg.rate_limit_enabled
        ff = 0.0
        if self.kind is _TWO_DOF:
            # the model followed last tick's feedforward ramp (over that command's ramp time)
            # for the real dt: the model is a simulation of the stage, not a controller state
            last_ramp = self.ramp_s if self._last_parts is not None else (tick_s if enabled else 0.0)
            self._m, self._ff_v = self._model.advance(self._m, self._ff_v, self._ff_cmd, last_ramp, dt)
            if self._profile:
                self._ff_cmd = self._profile.pop(0)
            ff = self._ff_cmd
            ref = self._x0 + self._m + self._offset_m  # reference_m
        else:
            ref = self.target_m
        # the ideal path up to now (module: "Loop delay"), kept whether the compensation is on
        # or not; then the prediction: where on it the sample lies
        v_now, m_now = self._extend_path(t_s)
        if cfg.delay_comp:
            z = self._prediction(t_s, board_v, v_now, m_now, t_s if sample_t_s is None else sample_t_s)
            self._pred_m = z
            position_m += z
        # the interval the integrator and the limiter use: real, clamped (module: "Why dt_k
        # is clamped"); max(0, min(dt, MAX_DT_TICKS T)), written out
        dt_max = MAX_DT_TICKS * tick_s
        dt = dt_max if dt > dt_max else (dt if dt > 0.0 else 0.0)
        e = ref - position_m
        p_v = pi.kp * e
        # PIController.increment, inlined (same expression)
        e_prev = pi._e_prev
        inc = pi.kp * pi.ki * dt * 0.5 * (e + (e if e_prev is None else e_prev))
        lim = cfg.voltage_limit_v
        rate = cfg.rate_limit_v_per_s * RATE_MARGIN
        max_step = rate * dt  # the rate limiter's, in V/s of real time
        base = ff + p_v + pi.integrator_v
        u_free = base + inc
        u = max(-lim, min(lim, u_free))  # _limit, inlined: the clamp, then the rate limiter
        if enabled:
            u = min(board_v + max_step, max(board_v - max_step, u))
        saturated = abs(u_free) > lim
        if u != u_free and inc != 0.0 and (inc > 0.0) == (u_free > u):
            # Conditional integration: never wind up against a limit. Keep the part of
            # the increment that brings the output exactly to the limit: dropping it all
            # would freeze the integrator short of the limit whenever one tick's
            # increment is large (slow ticks), leaving a standing error.
            room = u - base
            inc = room if room * inc > 0.0 and abs(room) < abs(inc) else 0.0
            u_free = base + inc
            u = self._limit(u_free, board_v, lim, max_step, enabled)
        # PIController.commit, inlined
        ilim = pi.integrator_limit_v
        pi.integrator_v = i_v = max(-ilim, min(ilim, pi.integrator_v + inc))
        pi._e_prev = e
        rate_limited = enabled and abs(max(-lim, min(lim, u_free)) - u) > 1e-12
        if enabled:
            # ramped over a tick, or longer when the change is bigger than R T (a late
            # tick's): the slope stays <= R whatever the interval
            change = u - board_v if u > board_v else board_v - u
            ramp_s = change / rate if change > rate * tick_s else tick_s
        else:
            ramp_s = 0.0
        self._last_volts = u
        self.ramp_s = ramp_s
        self._tail_v, self._tail_ramp_s = u, ramp_s  # the ideal board ramps from v_now to u
        self.saturated = saturated
        self._last_parts = (p_v, i_v, ff, e, ref, rate_limited)
        return u

    def _extend_path(self, t_s: float) -> tuple[float, float]:
        """The ideal path carried on to ``t_s``: returns its (voltage V, model x_sub m) there,
        and adds the vertices it passed (the tail's ramp end, ``t_s`` itself)."""
        ts, vs, ms = self._path_t, self._path_v, self._path_m
        t0, v0, m0 = ts[-1], vs[-1], ms[-1]
        dt = t_s - t0
        if dt <= 0.0:
            return v0, m0  # a second step at the same instant: its command replaces the tail
        model = self._model
        vt, r = self._tail_v, self._tail_ramp_s
        if r <= 0.0:  # a jump at t0 (rate limiter off)
            if vt != v0:
                ts.append(t0)
                vs.append(vt)
                ms.append(m0)
            v, m = vt, model.ramp(m0, vt, 0.0, dt)
        else:
            slope = (vt - v0) / r
            if dt < r:
                v, m = v0 + slope * dt, model.ramp(m0, v0, slope, dt)
            else:
                m_r = model.ramp(m0, v0, slope, r)
                if dt > r:
                    ts.append(t0 + r)
                    vs.append(vt)
                    ms.append(m_r)
                v, m = vt, model.ramp(m_r, vt, 0.0, dt - r)
        ts.append(t_s)
        vs.append(v)
        ms.append(m)
        extra = len(ts) - PATH_VERTICES
        if extra > 0:
            del ts[:extra], vs[:extra], ms[:extra]
        return v, m

    def _prediction(self, t_s: float, board_v: float, v_now: float, m_now: float, sample_t_s: float) -> float:
        """The delay compensation's z (m) at ``t_s`` for a sample with the board at ``board_v``
        taken at ``sample_t_s`` (board clock): the ideal path's model now less the model on
        the board's actual path at the sample (module: "Loop delay"). 0 when the board is at
        the ideal path's present voltage and no sample has shown an age (lock-step)."""
        ts, vs = self._path_t, self._path_v
        tol = DELAY_COMP_DEADBAND_V
        age = self._age_s
        n = len(ts)
        t_eq = t_s - age
        if v_now - tol <= board_v <= v_now + tol:
            # at the present voltage: the sample is on the path's last flat stretch, at the
            # usual age, but never before the stretch began
            if age == 0.0:
                self._act_m, self._act_tb, self._act_teq, self._act_v = m_now, sample_t_s, t_s, board_v
                return 0.0
            j = n - 1
            while j > 0 and vs[j - 1] - tol <= board_v <= vs[j - 1] + tol:
                j -= 1
            t_eq = max(t_eq, ts[j])
        else:
            # the piece of the path whose voltages hold board_v, at the age closest to the
            # usual one (a path that rises and falls back holds a voltage more than once)
            found = False
            score = 0.0
            for i in range(n - 2, -1, -1):
                t1 = ts[i + 1]
                if found and (t_s - t1) - age > score:
                    break  # older pieces are farther from the usual age still
                va, vb = vs[i], vs[i + 1]
                lo, hi = (va, vb) if va < vb else (vb, va)
                if hi - lo > tol and lo - tol <= board_v <= hi + tol:
                    f = (board_v - va) / (vb - va)
                    f = 0.0 if f < 0.0 else (1.0 if f > 1.0 else f)
                    tc = ts[i] + f * (t1 - ts[i])
                    d = abs((t_s - tc) - age)
                    if not found or d < score:
                        found, score, t_eq = True, d, tc
            if found:
                self._age_s = age + AGE_SMOOTHING * ((t_s - t_eq) - age)
        t_eq = ts[0] if t_eq < ts[0] else (t_s if t_eq > t_s else t_eq)
        tb = self._act_tb
        if tb is None or sample_t_s < tb:
            # the first sample placed (or a board clock that went back): the board's path
            # up to it taken as the ideal one, shifted
            self._act_m = self._path_model(t_eq)
        elif sample_t_s > tb:
            self._act_m = self._replay(self._act_teq, t_eq, sample_t_s - tb, board_v)
        else:
            return m_now - self._act_m  # the sample of last tick again: the ideal path moved on
        self._act_tb, self._act_teq, self._act_v = sample_t_s, t_eq, board_v
        return m_now - self._act_m

    def _piece_at(self, t: float) -> int:
        """The index i of the ideal path's piece [ts[i], ts[i+1]] that holds ``t`` (0 for an
        instant before the path; -1 while the path is a single vertex)."""
        ts = self._path_t
        i = len(ts) - 2
        while i > 0 and ts[i] > t:
            i -= 1
        return i

    def _path_model(self, t: float) -> float:
        """The model's x_sub (m) on the ideal path at ``t`` (within the path)."""
        ts, vs, ms = self._path_t, self._path_v, self._path_m
        i = self._piece_at(t)
        if i < 0 or t <= ts[0]:
            return ms[0]
        span = ts[i + 1] - ts[i]
        slope = (vs[i + 1] - vs[i]) / span if span > 0.0 else 0.0
        return self._model.ramp(ms[i], vs[i], slope, t - ts[i])

    def _replay(self, a: float, b: float, board_s: float, board_v: float) -> float:
        """The actual-path model from the last fresh sample (placed at ``a`` on the ideal
        path) to this one (placed at ``b``), ``board_s`` of board time later. The board plays
        the ideal path's voltages between ``a`` and ``b``: at their own pace with the time
        left over held at the first vertex on the way (a drive that reached the board late:
        the board sat at the end of its last ramp meanwhile), or compressed when ``board_s``
        is shorter (a late ramp cut short by a drive on time). A sample placed no later than
        the last one (the board went back along the path: noise, or an ambiguous place) gets
        the board's own two voltages, ramped linearly."""
        model = self._model
        m = self._act_m
        if b <= a:
            return model.ramp(m, self._act_v, (board_v - self._act_v) / board_s, board_s)
        ts, vs = self._path_t, self._path_v
        n = len(ts)
        i = self._piece_at(a)
        k = board_s / (b - a)
        hold = 0.0
        if k > 1.0:
            h = i if ts[i] >= a else i + 1
            if h < n and ts[h] <= b:
                k, hold = 1.0, board_s - (b - a)
        while i < n - 1 and ts[i] < b:
            t0, t1 = ts[i], ts[i + 1]
            if hold > 0.0 and t0 >= a:
                m = model.ramp(m, vs[i], 0.0, hold)  # the late drive's wait, at this vertex
                hold = 0.0
            lo = a if a > t0 else t0
            hi = b if b < t1 else t1
            if hi > lo:
                slope = (vs[i + 1] - vs[i]) / (t1 - t0)
                m = model.ramp(m, vs[i] + slope * (lo - t0), slope / k, (hi - lo) * k)
            i += 1
        if hold > 0.0:  # the vertex is b itself: the board waited there
            m = model.ramp(m, vs[i] if i < n else vs[-1], 0.0, hold)
        return m

    def last_output(self) -> FineOutput | None:
        """The :class:`FineOutput` of the last :meth:`step` (None before the first)."""
        parts = self._last_parts
        if parts is None:
            return None
        p_v, i_v, ff_v, error_m, reference_m, rate_limited = parts
        return FineOutput(self._last_volts, self.ramp_s, p_v, i_v, ff_v, error_m, reference_m, self.saturated,
                          rate_limited)

    @staticmethod
    def _limit(u: float, board_v: float, lim: float, step: float, enabled: bool) -> float:
        u = max(-lim, min(lim, u))
        return rate_limit(u, board_v, step) if enabled else u
