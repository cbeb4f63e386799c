"""The supervisor: the firmware's phases, every way between them and why, in one place.

``Mode`` is what the host chose (IDLE, FINE, COARSE, AUTO, OPEN_LOOP, FAULT); the *phase*
is what the supervisor does for it. :class:`~firmware_py.firmware.Firmware` runs the tick
and the I/O and asks the functions below what to do; every phase change goes through
:meth:`Supervisor.go`, which checks it against :data:`TRANSITIONS` and counts it by
``(from, to, reason)``. The coarse <-> fine cycle (AUTO); every way from COARSE to FINE
passes COARSE_STOPPING, because the generator must end its period at 0 V first::

       OFF ── move in reach ──► FINE_WAIT ── generator IDLE ──► FINE
        │                           │                          │ ▲
        │ move out of reach         │ move out of reach        │ │ handover (target in
        ▼                           ▼                          │ │ fine reach) or hold
      COARSE ◄──────────────────────┴── saturated, or new ─────┘ │
        │  ▲                              target out of reach     │
        │  │ recentre (beyond half the fine reach, <= MAX_RESTEPS)│
        │  │                                                      │
        │  └──────────────────┐                                   │
        └─ arrived, halt ──► COARSE_STOPPING ─────────────────────┘
           stall, limit,      (waits for generator IDLE: the last,
           hunting            FINISHING period completes and is run)
                                  │
                                  └── coarse done (mode COARSE / IDLE) ──► OFF

    OPEN_DC, OPEN_SAWTOOTH: OPEN_LOOP only; halt or set_mode returns to OFF.
    REFERENCE: COARSE or AUTO, from any of their phases (REFERENCE command); the search of
    firmware_py/referencing.py; it ends holding: FINE (AUTO) or OFF (COARSE), "referenced"
    when the mark was found, "hold" when it failed or was stopped.
    FAULT (from any phase): OFF, safe ramp, latched until clear_fault.

Guards (the reasons, and where they are decided):

* a step is booked only for a period the board reports as run: the period in progress
  exists only while BOARD_SAMPLE.generator is RUNNING or FINISHING (never PRE_RAMP), and
  a new one begins when the board's completed-period count moves (``Firmware.tick``);
* arrival is planned, not hoped for: within one full step of the target the last period
  is U = U0 + d / alpha (:func:`firmware_py.coarse.planned_last_step`), so fine starts at
  0 V, mid-stroke, next to the target; COARSE -> COARSE_STOPPING when the predicted error
  is inside ``coarse.last_step_window`` or no step would reduce it;
* hunting guard: at most ``handover.max_per_move`` coarse <-> fine hand-overs per move
  (:class:`HandoverBudget`); one more fails the move with MOVE_HUNTING;
* stall guard: ``coarse.stall_periods`` periods run without the rest position moving half
  their predicted travel (or that long at f_min with none run) fail the move with
  MOVE_NO_STEPS (:class:`StallGuard`): never a silent loop, never a bare timeout.

A failed move stops stepping at the end of its period and holds where the stage is, with
the reason in ``last_error`` and the MOVE_FAILED status flag.
"""

from __future__ import annotations

from collections import Counter
from enum import Enum

__all__ = ["Phase", "TRANSITIONS", "Supervisor", "HandoverBudget", "StallGuard", "STALL_BATCH", "MAX_RESTEPS",
           "RECENTRE_FRACTION", "route_move", "after_coarse", "should_hand_back"]

#: re-centring steps per move when coarse arrives away from mid-stroke (then fine takes it)
MAX_RESTEPS = 3
#: coarse hands over to fine only within this share of the fine reach of the target
RECENTRE_FRACTION = 0.5


class Phase(Enum):
    """What the supervisor is doing (see the module docstring)."""

    OFF = "off"
    FINE_WAIT = "fine_wait"
    FINE = "fine"
    COARSE = "coarse"
    COARSE_STOPPING = "coarse_stopping"
    OPEN_DC = "open_dc"
    OPEN_SAWTOOTH = "open_sawtooth"
    REFERENCE = "reference"


_ANY = tuple(Phase)
_OFF, _FW, _FINE, _CO, _CS, _ODC, _OSAW, _REF = _ANY

#: every allowed phase change and the reasons it may have; anything else is a bug
#: (counted in :attr:`Supervisor.unexpected`, which the tests hold at 0)
TRANSITIONS: dict[tuple[Phase, Phase], frozenset[str]] = {
    **{(p, _OFF): frozenset({"fault"}) for p in _ANY},
    **{(p, _FW): frozenset({"set_mode"}) for p in _ANY if p is not _FINE},
    (_OFF, _OFF): frozenset({"fault", "fault_cleared", "set_mode"}),
    (_OFF, _FW): frozenset({"set_mode", "move_in_reach"}),
    (_FW, _FW): frozenset({"set_mode", "move_in_reach"}),
    (_OFF, _CO): frozenset({"move_out_of_reach"}),
    (_FW, _CO): frozenset({"move_out_of_reach"}),
    (_FINE, _CO): frozenset({"move_out_of_reach", "saturated"}),
    (_CO, _CO): frozenset({"move_out_of_reach"}),
    (_CS, _CO): frozenset({"move_out_of_reach", "recentre"}),
    (_FW, _FINE): frozenset({"generator_idle"}),
    (_CS, _FINE): frozenset({"handover", "hold"}),
    (_CO, _CS): frozenset({"arrived", "halt", "no_target", "set_mode"}),
    (_CS, _CS): frozenset({"set_mode"}),
    (_CS, _OFF): frozenset({"fault", "coarse_done", "set_mode"}),
    (_FW, _OFF): frozenset({"fault", "set_mode"}),
    (_FINE, _OFF): frozenset({"fault", "set_mode"}),
    (_ODC, _OFF): frozenset({"fault", "halt", "set_mode"}),
    (_OSAW, _OFF): frozenset({"fault", "halt", "set_mode"}),
    **{(p, _ODC): frozenset({"open_loop"}) for p in (_OFF, _ODC, _OSAW)},
    **{(p, _OSAW): frozenset({"open_loop"}) for p in (_OFF, _ODC, _OSAW)},
    **{(p, _REF): frozenset({"reference"}) for p in (_OFF, _FW, _FINE, _CO, _CS, _REF)},
    (_REF, _FINE): frozenset({"referenced", "hold"}),
    (_REF, _OFF): frozenset({"fault", "referenced", "hold", "set_mode"}),
}


class Supervisor:
    """Holds the phase and counts every change by ``(from, to, reason)``."""

    def __init__(self) -> None:
        self.phase = Phase.OFF
        self.counts: Counter[tuple[str, str, str]] = Counter()
        #: changes not in :data:`TRANSITIONS` (a supervisor bug; made, counted and logged)
        self.unexpected = 0

    def go(self, dst: Phase, reason: str) -> Phase:
        """Change to ``dst`` for ``reason``; returns ``dst``."""
        src = self.phase
        if reason not in TRANSITIONS.get((src, dst), ()):
            self.unexpected += 1
        self.counts[(src.value, dst.value, reason)] += 1
        self.phase = dst
        return dst

    def transitions(self) -> dict[str, int]:
        """The counts as ``"from->to:reason": n`` (for status reports and tests)."""
        return {f"{a}->{b}:{r}": n for (a, b, r), n in sorted(self.counts.items())}


class HandoverBudget:
    """The hunting guard: coarse <-> fine hand-overs of the present move, at most ``limit``."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.used = 0

    def reset(self) -> None:
        """A new move."""
        self.used = 0

    def spend(self) -> bool:
        """Count one hand-over; False once past the limit (the move must fail)."""
        self.used += 1
        return self.used <= self.limit


#: the stall guard looks at progress once this many periods have run since its last progress
#: (over a batch, the predicted travel is far above the rest estimate's error)
STALL_BATCH = 8


class StallGuard:
    """Does coarse stepping move the stage? Counts the periods the board reports as run
    (and their predicted travel, m) since the rest position last moved by half of it.

    The answer can change only when periods complete or time runs out, so :meth:`check`
    (the coarse tick's call) asks :meth:`stalled` only then: every :data:`STALL_BATCH`
    periods, at the limit, and once no period has run for ``max_idle_s``."""

    def __init__(self, max_periods: int, max_idle_s: float) -> None:
        self.max_periods = max_periods  #: periods without progress that fail the move
        self.max_idle_s = max_idle_s  #: time with no period run that fails it too (s)
        self.rest_m = 0.0
        self.t_s = 0.0
        self.periods = 0
        self.expected_m = 0.0
        self.due = False  #: periods have completed that :meth:`check` has not looked at

    def start(self, t_s: float, rest_m: float) -> None:
        """Stepping (re)starts, or progress was seen, at ``t_s`` from ``rest_m``."""
        self.rest_m, self.t_s = rest_m, t_s
        self.periods, self.expected_m = 0, 0.0

    def ran(self, n: int, step_m: float) -> None:
        """``n`` periods completed, each predicted to step ``step_m`` (m, >= 0)."""
        if step_m > 0.0:
            self.periods += n
            self.expected_m += n * step_m
        if self.periods >= STALL_BATCH or self.periods >= self.max_periods:
            self.due = True

    def check(self, t_s: float, rest_m: float) -> bool:
        """:meth:`stalled`, asked only when its answer can have changed (see the class doc)."""
        if not (self.due or t_s - self.t_s > self.max_idle_s):
            return False
        self.due = False
        return self.stalled(t_s, rest_m)

    def stalled(self, t_s: float, rest_m: float) -> bool:
        """True when stepping has stalled (see the class doc); progress restarts the count."""
        if self.expected_m > 0.0 and abs(rest_m - self.rest_m) >= 0.5 * self.expected_m:
            self.start(t_s, rest_m)
            return False
        return self.periods >= self.max_periods or (self.periods == 0 and t_s - self.t_s > self.max_idle_s)


def route_move(auto: bool, phase: Phase, e_rest: float, fine_reach: float, fine_enter: float) -> tuple[str, str]:
    """How a new target is reached in AUTO (``auto``) or COARSE mode (FINE mode retargets
    the fine loop and needs no decision). ``e_rest``: target - rest position (m).

    Returns ``(action, reason)``: ``("retarget", "")`` (fine keeps it), ``("fine_wait",
    "move_in_reach")``, ``("keep", "")`` (already stopping next to it), ``("complete", "")``
    (COARSE mode: already there) or ``("coarse", "move_out_of_reach")``."""
    e = abs(e_rest)
    if not auto:
        if e <= fine_enter and phase is not _CO and phase is not _CS:
            return "complete", ""
        return "coarse", "move_out_of_reach"
    if phase is _FINE and e <= fine_reach:
        return "retarget", ""
    if (phase is _OFF or phase is _FW) and e <= fine_enter:
        return "fine_wait", "move_in_reach"
    if phase is _CS and e <= fine_enter:
        return "keep", ""  # fine takes over when the sawtooth has ended
    return "coarse", "move_out_of_reach"


def after_coarse(auto: bool, fine_mode: bool, has_target: bool, e_rest: float, fine_reach: float,
                 resteps: int) -> tuple[Phase, str]:
    """The sawtooth has ended at 0 V: where next? In AUTO a target farther than half the
    fine reach (``fine_reach`` is the firmware model's) is re-centred by stepping again (at
    most :data:`MAX_RESTEPS` per move): fine then starts near mid-stroke with reach to spare
    on both sides. On a stage whose fine stroke is shorter than the model's, handing over at
    the model's full reach would end clamped short of the target, then hand back."""
    if auto:
        if has_target and resteps < MAX_RESTEPS and abs(e_rest) > RECENTRE_FRACTION * fine_reach:
            return _CO, "recentre"
        return _FINE, "handover" if has_target else "hold"
    if fine_mode:
        return _FINE, "hold"
    return _OFF, "coarse_done"


def should_hand_back(saturated_s: float | None, saturation_time_s: float, e_rest: float, coarse_enter: float,
                     fine_enter: float) -> bool:
    """AUTO, fine saturated: hand back to coarse? Only after ``saturation_time_s`` clamped,
    and only on the *rest* error (target - rest position, m): saturated, the stage is
    deflected ~140 nm, so the measured error can be small while the target is out of reach.
    At least ``fine_enter``, so that coarse really steps."""
    return (saturated_s is not None and saturated_s >= saturation_time_s
            and abs(e_rest) > max(coarse_enter, fine_enter))
