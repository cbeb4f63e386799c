"""The firmware parameter table: the ids a host reads and writes with GET_PARAM/SET_PARAM.

One row per parameter: stable id (u16 on the wire), dotted name, unit, kind, range,
default and meaning. The firmware validates writes against this table (out of range ->
nack OUT_OF_RANGE, unknown id -> UNKNOWN_PARAM, read-only -> READ_ONLY), the host CLI
resolves names with it, and PROTOCOL.md is generated from it. Values travel as float32.

A few *safety* parameters (the rate limiter's switch, the board watchdog, the stop ramp,
the host watchdog) also carry a safe range inside their range: a host writes outside it
only at the engineering level (SESSION ENGINEERING, like PI's command levels), otherwise
the write is refused LOCKED and nothing changes. The firmware sets the status flag
SAFETY_UNLOCKED while any of them is outside its safe range.

Ids are part of the wire contract: never renumber, only append.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType

__all__ = ["Param", "PARAMS", "PARAMS_BY_NAME", "SAFETY_PARAMS", "param", "validate_value", "outside_safe_range"]


@dataclass(frozen=True)
class Param:
    """One firmware parameter. ``kind`` is ``"float"``, ``"int"``, ``"bool"`` or ``"enum"``."""

    id: int
    name: str
    unit: str
    kind: str
    minimum: float
    maximum: float
    default: float
    doc: str
    writable: bool = True
    choices: tuple[str, ...] = ()  #: names of enum values 0..n-1 (kind == "enum")
    #: the safe range of a safety parameter (None: the whole range is safe); a write
    #: outside it needs the engineering level
    safe_minimum: float | None = None
    safe_maximum: float | None = None
    #: why the safe range is what it is (shown in PROTOCOL.md)
    safe_reason: str = ""

    @property
    def guarded(self) -> bool:
        """Whether part of the range needs the engineering level."""
        return self.safe_minimum is not None or self.safe_maximum is not None


_ROWS: tuple[Param, ...] = (
    # fine (sub-step) loop, SPEC §3.2; defaults are the chapter's gains (1.11)
    Param(1, "fine.kp", "V/m", "float", 0.0, 5e9, 383_749_529.0, "PI proportional gain Kp"),
    Param(2, "fine.ki", "1/s", "float", 0.0, 1e6, 7_940.0, "PI integral gain Ki = 1/Ti"),
    Param(3, "fine.rate_limit", "V/s", "float", 1e3, 1.5e6, 1.0e6,
          "fine-mode |dU/dt| limit; must stay below the board's stick limit (1.7e6 V/s)"),
    Param(4, "fine.rate_limit_enabled", "", "bool", 0, 1, 1, "0 sends bare jumps (they slip: for study only)",
          safe_minimum=1, safe_reason="without the limiter a fine step slips"),
    Param(5, "fine.controller", "", "enum", 0, 1, 0, "fine controller", choices=("pi", "2dof")),
    Param(6, "fine.voltage_limit", "V", "float", 0.0, 150.0, 150.0, "fine output clamp |U|"),
    Param(7, "fine.delay_comp", "", "bool", 0, 1, 1,
          "loop delay compensation (PI and 2-DOF), a Smith predictor: the loop sees the position plus "
          "the fine.model_gain / fine.model_pole model's motion from where the sample lies on the path of "
          "its commands (placed there by the board's output at the sample) to now; 0: without"),
    # 2-DOF fine controller: the plant model its feedforward inverts (SPEC §2.1 defaults)
    Param(70, "fine.model_gain", "m/V", "float", 1e-11, 1e-7, 0.947e-9,
          "sub-step static gain x_sub/U of the feedforward model (also the fine reach: limit x gain)"),
    Param(71, "fine.model_pole", "rad/s", "float", 100.0, 1e6, 5_132.0,
          "dominant (slow) plant pole magnitude the feedforward inverts (817 Hz)"),
    Param(72, "fine.ff_rate_fraction", "", "float", 0.1, 1.0, 0.9,
          "share of fine.rate_limit the feedforward profile may use (the rest is PI headroom)"),
    Param(73, "fine.ff_voltage_limit", "V", "float", 0.0, 150.0, 145.0,
          "feedforward profile |U| limit (<= fine.voltage_limit; the rest is PI headroom)"),
    # coarse (stepping) loop, SPEC §3.3
    Param(10, "coarse.law", "", "enum", 0, 1, 0, "stepping law", choices=("uf", "bc")),
    Param(11, "coarse.ku", "V/m", "float", 1e6, 1e11, 4.0e8,
          "U/f amplitude gain K_U (U = sat(K_U e, +-150 V)); band U0/K_U = 87.5 nm; alpha K_U = 0.63 < 1"),
    Param(12, "coarse.kf", "Hz/m", "float", 1e3, 1e12, 1.0e10,
          "frequency gain K_f (f = sat(K_f |e|, f_min, f_max)); f_max reached at |e| = 1 um"),
    Param(13, "coarse.f_max", "Hz", "float", 1.0, 20_000.0, 10_000.0,
          "sawtooth frequency limit (rise slope 150 V x f / rise_fraction <= 1.5e6 V/s < stick limit)"),
    Param(14, "coarse.amplitude", "V", "float", 36.0, 150.0, 150.0, "Breguet-Clavel constant amplitude"),
    Param(15, "coarse.rise_fraction", "", "float", 0.5, 1.0, 1.0,
          "fraction of each period spent rising; 1 = fall at the amplifier slew (fast edge slips)"),
    Param(16, "coarse.f_min", "Hz", "float", 1.0, 20_000.0, 200.0,
          "sawtooth frequency floor while stepping (bounds the latency of period-boundary updates)"),
    Param(17, "coarse.u0", "V", "float", 0.0, 150.0, 35.0,
          "stepping dead zone U0 of (1.18), for the step prediction (docs/coarse_control.md)"),
    Param(18, "coarse.alpha", "m/V", "float", 1e-11, 1e-7, 1.565e-9,
          "step gain alpha of (1.18), for predicting the step of the period in progress"),
    # supervisor hand-over, SPEC §3.4
    Param(20, "handover.fine_enter", "m", "float", 1e-9, 1e-6, 120e-9, "auto: coarse -> fine when |e| below"),
    Param(21, "handover.coarse_enter", "m", "float", 1e-9, 1e-3, 130e-9,
          "auto: fine -> coarse when the fine output is saturated and the rest error (target - rest "
          "position) exceeds this and handover.fine_enter"),
    Param(22, "handover.saturation_time", "s", "float", 0.0, 1.0, 1.0e-3,
          "fine output must stay saturated this long before handing back to coarse"),
    Param(23, "handover.max_per_move", "", "int", 0, 100, 3,
          "auto: coarse <-> fine hand-overs allowed per move; one more fails the move (MOVE_HUNTING)"),
    Param(24, "coarse.stall_periods", "", "int", 1, 10_000, 40,
          "coarse periods that may run without the stage moving half their predicted steps before "
          "the move fails (MOVE_NO_STEPS)"),
    Param(25, "coarse.last_step_window", "m", "float", 0.0, 1e-6, 30e-9,
          "auto: the last coarse period is planned (U = U0 + d/alpha) for a predicted error above this; "
          "below it fine takes over from mid-stroke"),
    # on-target definition, SPEC §6
    Param(30, "ontarget.window", "m", "float", 0.0, 1e-3, 2.48e-9, "on-target window (+-), default 2 counts; once on target the flag holds until 2 x the window"),
    Param(31, "ontarget.settle_time", "s", "float", 0.0, 10.0, 0.2e-3, "time inside the window to be on target"),
    Param(32, "ontarget.filter_time", "s", "float", 0.0, 0.1, 0.1e-3,
          "time constant of the error filter the on-target test uses (0 = raw samples)"),
    # soft limits and safety
    Param(40, "limits.soft_min", "m", "float", -0.2, 0.2, -0.1, "lower soft travel limit"),
    Param(41, "limits.soft_max", "m", "float", -0.2, 0.2, 0.1, "upper soft travel limit"),
    Param(42, "safety.stop_ramp_rate", "V/s", "float", 1e3, 1.5e6, 1.0e6,
          "ramp rate to 0 V on stop / emergency stop / board fault (below the stick limit)",
          safe_minimum=1e4, safe_reason="150 V to 0 within 15 ms"),
    Param(50, "watchdog.host_timeout", "s", "float", 0.0, 60.0, 0.0,
          "host link silence before hold (0 = off; a lost controlling client stops its move regardless)",
          safe_maximum=10.0, safe_reason="a silent host is noticed within 10 s"),
    Param(51, "watchdog.board_timeout", "s", "float", 1e-3, 10.0, 0.2,
          "board link silence before fault (below the board's own 0.3 s watchdog)",
          safe_maximum=0.25, safe_reason="the firmware notices a lost board before the board's 0.3 s watchdog"),
    # referencing (REFERENCE, PROTOCOL.md "Referencing")
    Param(100, "reference.speed", "m/s", "float", 1e-6, 1.5e-3, 1e-3,
          "stepping speed of the search for the reference mark: full steps (fine.voltage_limit) at "
          "speed / step Hz, at most coarse.f_max"),
    Param(101, "reference.range", "m", "float", 1e-6, 0.2, 1e-3,
          "search distance per direction when REFERENCE gives none (range 0); the default board's "
          "mark is within 0.5 mm of its power-up position"),
    # host link
    Param(80, "telemetry.rate_hz", "Hz", "float", 0.0, 20_000.0, 0.0,
          "TELEMETRY + TELEMETRY_AUX pairs per second to the host (0 = off; at most the tick rate)"),
    Param(81, "telemetry.heartbeat_hz", "Hz", "float", 0.0, 100.0, 10.0, "HEARTBEAT messages per second (0 = off)"),
    # read-only facts
    Param(60, "info.tick_hz", "Hz", "float", 1.0, 1e6, 20_000.0, "firmware tick rate, read-only: 20 kHz in lock-step (the default shown), 2 kHz on the wall "
          "clock unless --tick-hz says otherwise; read it, do not assume it", writable=False),
)

PARAMS: MappingProxyType[int, Param] = MappingProxyType({p.id: p for p in _ROWS})
#: the parameters with a safe range (ids)
SAFETY_PARAMS: tuple[int, ...] = tuple(p.id for p in _ROWS if p.guarded)
PARAMS_BY_NAME: MappingProxyType[str, Param] = MappingProxyType({p.name: p for p in _ROWS})

assert len(PARAMS) == len(_ROWS) and len(PARAMS_BY_NAME) == len(_ROWS), "duplicate parameter id or name"


def param(key: int | str) -> Param:
    """Look a parameter up by id or name; ``KeyError`` names what was asked for."""
    table: MappingProxyType[int, Param] | MappingProxyType[str, Param]
    table = PARAMS if isinstance(key, int) else PARAMS_BY_NAME
    try:
        return table[key]  # type: ignore[index]
    except KeyError:
        raise KeyError(f"unknown parameter {key!r}") from None


def validate_value(p: Param, value: float) -> float:
    """Return ``value`` checked against ``p`` (finite, in range, integral for int/bool/enum).

    Raises ``ValueError`` with a one-line message naming the parameter.
    """
    if not math.isfinite(value):
        raise ValueError(f"{p.name}: {value!r} is not finite")
    if p.kind in ("int", "bool", "enum") and value != int(value):
        raise ValueError(f"{p.name}: {value!r} must be an integer")
    if not (p.minimum <= value <= p.maximum):
        raise ValueError(f"{p.name}: {value!r} {p.unit} outside [{p.minimum:g}, {p.maximum:g}]")
    return float(value)


def outside_safe_range(p: Param, value: float) -> bool:
    """Whether writing ``value`` (already validated) to ``p`` needs the engineering level."""
    return (p.safe_minimum is not None and value < p.safe_minimum) or (
        p.safe_maximum is not None and value > p.safe_maximum)
