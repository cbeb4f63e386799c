"""``stickslip demo``: the main job. No hardware, no configuration.

Starts the stack as it runs for real -- the virtual board and the firmware as two OS
processes talking the framed protocol over a pty, the firmware on the wall clock at
2 kHz with gains designed for that rate -- connects the Python client over loopback TCP,
and runs a short scripted session: a 100 nm fine step, a 1 mm coarse move, -0.5 mm and
back to 0. It prints a table (target, reached, settle time, final error, overshoot, slips,
what the firmware said) and exits 0 only if every target was reached.

"Reached" and the figures are judged as SPEC §6 says, on the board's ground truth, not on
the firmware's own on-target flag nor the interferometer: the judge reads the board's true
position from its simulation-only observer port (BOARD_TRUTH every 0.5 ms of board time,
:mod:`host.sim.truth`) and feeds it to :class:`host.sim.metrics.SegmentTracker`. A target
is reached when the true position stays within +-2 counts (+-2.48 nm) for a 5 ms dwell
before the timeout 2 d / v_max + 50 ms (board time), extended by the time the board heard
nothing from a firmware that got no CPU ("silent", per target; virtual_board/observer.py:
on a shared or virtual machine whose hypervisor takes back CPU time the stack loses whole
milliseconds that a microcontroller never does, and the lock-step judge likewise adds the
stalls it injects); settle time runs from the setpoint
change to entering the window for the last time; final error is target - true position at
the end of the segment; overshoot is the largest excursion past the target. Slips are the
board's slip counter over the move (0 for a fine step; one per sawtooth period in coarse
mode). The firmware's verdict is reported beside the judge's, never instead of it.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from functools import partial
from typing import Any

from host.cli.common import CliError, emit, seed_type

__all__ = ["register", "DEMO_TARGETS_M", "run_demo"]

#: the scripted session: absolute targets (m)
DEMO_TARGETS_M = (100e-9, 1e-3, -0.5e-3, 0.0)
_TELEMETRY_HZ = 1_000.0
#: how long the demo waits, after the judge's verdict, for the firmware's own (s): its
#: on-target dwell and a status round trip, with room for a loaded machine
_FIRMWARE_VERDICT_S = 0.5


class _FirmwareVerdict:
    """What the firmware says about one move, reported beside the judge's verdict (never
    instead of it): ``said`` is moving, on-target, failed or refused."""

    def __init__(self, axis: Any, collect: Callable[[], None]) -> None:
        self.axis = axis
        self.collect = collect
        self.move: Any = None
        self.said = "moving"
        self.reason = ""
        self._polled = 0.0

    def command(self, target_m: float) -> None:
        self.move = self.axis.move_to(target_m)

    def poll(self) -> None:
        """Between the judge's polls: telemetry, and every ~5 ms (a round trip) the move's status."""
        self.collect()
        now = time.monotonic()
        if self.move is None or self.said != "moving" or now - self._polled < 0.005:
            return
        self._polled = now
        self._ask()

    def settle(self, timeout_s: float = _FIRMWARE_VERDICT_S) -> None:
        """After the judge's verdict: give the firmware up to ``timeout_s`` (s) to say its own.
        Truth settles first (the judge's 5 ms hold), the firmware's on-target dwell ends
        later, so a table taken at the judge's instant said "moving" for every target."""
        end = time.monotonic() + timeout_s
        while self.move is not None and self.said == "moving" and time.monotonic() < end:
            self._ask()
            if self.said == "moving":
                time.sleep(0.005)

    def _ask(self) -> None:
        from host.client import ControlLost, MoveFailed

        try:
            if self.move.poll() is not None:  # the final status: the firmware says on target
                self.said = "on-target"
        except (MoveFailed, ControlLost) as exc:
            self.said, self.reason = "failed", str(exc)


def run_demo(*, lockstep: bool = False, seed: int = 0, timeout_s: float = 10.0,
             config: str | None = None) -> dict[str, Any]:
    """Run the session on a fresh process stack; returns the report (and stops the stack).

    ``config``: a TOML file as for ``stickslip up`` (``[board.physics]`` changes the stage,
    e.g. one that cannot step); ``timeout_s``: wall-clock bound on a silent truth stream.
    Raises :class:`~host.sim.truth.TruthError` if the board's ground truth goes silent.
    """
    from host.client import CommandRefused
    from host.sim.metrics import DEFAULT_DWELL_S, DEFAULT_WINDOW_M, TargetResult
    from host.sim.truth import judge_move
    from host.stack.processes import Stack

    t_start = time.monotonic()
    rows: list[dict[str, Any]] = []
    trace: dict[str, list[float]] = {"t_s": [], "position_m": [], "target_m": [], "voltage_v": []}
    with Stack(lockstep=lockstep, seed=seed, config=config) as stack, stack.positioner() as axis, \
            stack.truth_client() as truth:
        info = stack.info()
        axis.set_param("telemetry.rate_hz", _TELEMETRY_HZ)
        # closed loop before the first target, as a move would switch it: the switch (a command
        # and two status round trips, 10-30 ms on a loaded machine) is not part of the first
        # target's settle time, which SPEC §6 counts from the setpoint change
        axis.set_mode("auto")
        t0_us: int | None = None
        wrap = 0
        last_us = 0

        def collect() -> None:
            nonlocal t0_us, wrap, last_us
            for s in axis.pending_telemetry():
                if t0_us is None:
                    t0_us = s.time_us
                if s.time_us < last_us:
                    wrap += 1 << 32
                last_us = s.time_us
                trace["t_s"].append((s.time_us + wrap - t0_us) * 1e-6)
                trace["position_m"].append(s.position_m)
                trace["target_m"].append(s.target_m)
                trace["voltage_v"].append(s.voltage_v)

        for target in DEMO_TARGETS_M:
            before = axis.status()
            fw = _FirmwareVerdict(axis, collect)
            truth.poll()
            silent0 = truth.silent_s
            try:
                row = judge_move(truth, partial(fw.command, target), target, on_poll=fw.poll,
                                 stall_s=timeout_s).as_dict()
                fw.settle()
            except CommandRefused as exc:  # nothing moved: not reached, nothing to judge
                row = {name: None for name in TargetResult.__dataclass_fields__}
                row |= {"target_nm": target * 1e9, "reached": False}
                fw.said, fw.reason = "refused", str(exc)
            after = axis.status()
            rows.append(row | {
                "silent_ms": (truth.silent_s - silent0) * 1e3,
                "slip_events": (after.slip_events - before.slip_events) & 0xFFFF,
                "firmware": fw.said,
                "reason": fw.reason,
            })
        collect()
        status = axis.status()
    return {
        "targets": rows,
        "all_reached": all(r["reached"] for r in rows),
        "judge": {"source": "board ground truth (BOARD_TRUTH)", "window_nm": DEFAULT_WINDOW_M * 1e9,
                  "dwell_ms": DEFAULT_DWELL_S * 1e3, "truth_samples": truth.received},
        "stack": {k: info.get(k) for k in ("tick_hz", "kp", "ki", "lockstep")},
        "tick_overruns": status.tick_overruns,
        "faults": status.faults,
        "wall_time_s": time.monotonic() - t_start,
        "trace": trace,
    }


def _cmd_demo(args: argparse.Namespace) -> int:
    from host.cli.stack import _load_config
    from host.sim.truth import TruthError
    from host.stack.processes import StackError

    _load_config(args)  # a bad --config: one line, exit 2, before any process starts
    if args.plot:  # --plot without matplotlib: say so now, not after the whole demo
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise CliError("--plot needs matplotlib: pip install 'stickslip[plot]'") from None

    try:
        report = run_demo(lockstep=args.lockstep, seed=args.seed, config=args.config)
    except (StackError, TruthError) as exc:
        raise CliError(str(exc), code=3) from None
    trace = report.pop("trace")
    if args.plot:
        from host.analysis.plots import plot_trace

        st = report["stack"]
        clock = "cross-process lock-step" if args.lockstep else "wall clock"
        plot_trace(trace["t_s"], trace["position_m"], trace["target_m"], trace["voltage_v"], args.plot,
                   zoom_targets=True, title=f"stickslip demo (board and firmware processes, {clock}, "
                                            f"firmware tick {st['tick_hz']} Hz)",
                   position_label="position (interferometer, via telemetry)",
                   drive_label="drive as commanded (DC level; sawtooth: its amplitude)")
    rows = [("target", "reached  settle time   final error   overshoot   slips   silent  firmware")]
    for r in report["targets"]:
        settle = f"{r['settle_time_ms']:8.1f} ms" if r["settle_time_ms"] is not None else "         --"
        final = f"{r['final_error_nm']:+8.2f} nm" if r["final_error_nm"] is not None else "         --"
        over = f"{r['overshoot_nm']:7.2f} nm" if r["overshoot_nm"] is not None else "        --"
        rows.append((f"{r['target_nm'] / 1e3:10.3f} um",
                     f"{'yes' if r['reached'] else 'NO ':7}  {settle}   {final}  {over}   {r['slip_events']:5d}  "
                     f"{r['silent_ms']:4.0f} ms  "
                     f"{r['firmware']}" + (f" ({r['reason']})" if r["reason"] else "")))
    judge = report["judge"]
    rows.append(("judge", f"board ground truth, SPEC §6: within +-{judge['window_nm']:.2f} nm for "
                          f"{judge['dwell_ms']:g} ms before 2 d / v_max + 50 ms + silent"))
    st = report["stack"]
    rows.append(("stack", f"board + firmware processes over a pty, tick {st['tick_hz']} Hz, "
                          f"Kp {st['kp']} V/m, Ki {st['ki']} 1/s"))
    rows.append(("result", ("all targets reached" if report["all_reached"] else "NOT all targets reached")
                 + f" in {report['wall_time_s']:.1f} s"))
    emit(args, report, rows)
    return 0 if report["all_reached"] else 1


def register(sub: Any) -> None:
    p = sub.add_parser("demo", help="the main job: start the stack, run a scripted session, print a table")
    p.add_argument("--plot", metavar="PNG", help="draw position, target and voltage against time")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--lockstep", action="store_true", help="cross-process lock-step instead of wall clock")
    p.add_argument("--seed", type=seed_type, default=0, help="board seed (friction map, noise)")
    p.add_argument("--config", help="TOML config file, as for `up` ([board.physics] changes the stage)")
    p.set_defaults(func=_cmd_demo)
