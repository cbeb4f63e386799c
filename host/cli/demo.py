"""``stickslip demo``: the main job. No hardware, no configuration.

Starts the stack as it runs for real -- the virtual board and the firmware as two OS
processes talking the framed protocol over a pty, the firmware on the wall clock at
2 kHz with gains designed for that rate -- connects the Python client over loopback TCP,
and runs a short scripted session: a 100 nm fine step, a 1 mm coarse move, -0.5 mm and
back to 0. It prints a table (target, settle time, final error, slips) and exits 0 only
if every target was reached.

Figures are what a host can see: settle time is the wall time from the move command
until the firmware reports the move complete (on target within +-2 counts for its
settle time), observed by polling status every ~2 ms; final error is the mean measured
(interferometer) position over 20 ms after arrival, minus the target; slips are the
board's slip counter over the move (0 for a fine step; one per sawtooth period in coarse
mode).
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

from host.cli.common import CliError, emit, seed_type

__all__ = ["register", "DEMO_TARGETS_M", "run_demo"]

#: the scripted session: absolute targets (m)
DEMO_TARGETS_M = (100e-9, 1e-3, -0.5e-3, 0.0)
_TELEMETRY_HZ = 1_000.0


def run_demo(*, lockstep: bool = False, seed: int = 0, timeout_s: float = 10.0) -> dict[str, Any]:
    """Run the session on a fresh process stack; returns the report (and stops the stack)."""
    from host.client import MoveFailed, MoveTimeout, Positioner
    from host.stack.processes import Stack

    t_start = time.monotonic()
    rows: list[dict[str, Any]] = []
    trace: dict[str, list[float]] = {"t_s": [], "position_m": [], "target_m": [], "voltage_v": []}
    with Stack(lockstep=lockstep, seed=seed) as stack, Positioner(stack.host_url) as axis:
        info = stack.info()
        axis.set_param("telemetry.rate_hz", _TELEMETRY_HZ)
        t0_us: int | None = None
        wrap = 0
        last_us = 0

        def collect() -> list[float]:
            nonlocal t0_us, wrap, last_us
            positions = []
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
                positions.append(s.position_m)
            return positions

        for target in DEMO_TARGETS_M:
            before = axis.status()
            t_cmd = time.monotonic()
            move = axis.move_to(target)
            reached, reason, settle = False, "", None
            deadline = t_cmd + max(timeout_s, 2.0 * move.expected_time_s + 2.0)
            try:
                while True:
                    collect()
                    st = move.poll()
                    if st is not None:
                        settle = time.monotonic() - t_cmd
                        reached = True
                        break
                    if time.monotonic() > deadline:
                        raise MoveTimeout(f"not on target within {deadline - t_cmd:.1f} s")
                    time.sleep(0.002)
            except (MoveFailed, MoveTimeout) as exc:
                reason = str(exc)
            # final error: mean measured position over 20 ms after arrival
            samples: list[float] = []
            t_end = time.monotonic() + 0.02
            while time.monotonic() < t_end:
                samples += collect()
                time.sleep(0.002)
            after = axis.status()
            final = (statistics.fmean(samples) if samples else after.position_m) - target
            rows.append({
                "target_nm": target * 1e9,
                "reached": reached,
                "settle_time_ms": None if settle is None else settle * 1e3,
                "final_error_nm": final * 1e9,
                "slip_events": (after.slip_events - before.slip_events) & 0xFFFF,
                "reason": reason,
            })
        collect()
        status = axis.status()
    return {
        "targets": rows,
        "all_reached": all(r["reached"] for r in rows),
        "stack": {k: info.get(k) for k in ("tick_hz", "kp", "ki", "lockstep")},
        "tick_overruns": status.tick_overruns,
        "faults": status.faults,
        "wall_time_s": time.monotonic() - t_start,
        "trace": trace,
    }


def _cmd_demo(args: argparse.Namespace) -> int:
    from host.stack.processes import StackError

    try:
        report = run_demo(lockstep=args.lockstep, seed=args.seed)
    except StackError as exc:
        raise CliError(str(exc), code=3) from None
    trace = report.pop("trace")
    if args.plot:
        from host.analysis.plots import plot_trace

        plot_trace(trace["t_s"], trace["position_m"], trace["target_m"], trace["voltage_v"], args.plot,
                   title="stickslip demo (board and firmware processes, 2 kHz wall clock)",
                   position_label="position (interferometer, via telemetry)")
    rows = [("target", "settle time    final error   slips")]
    for r in report["targets"]:
        settle = f"{r['settle_time_ms']:8.1f} ms" if r["settle_time_ms"] is not None else "  not reached"
        rows.append((f"{r['target_nm'] / 1e3:10.3f} um",
                     f"{settle}   {r['final_error_nm']:+8.2f} nm   {r['slip_events']:5d}"
                     + (f"   {r['reason']}" if r["reason"] else "")))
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
    p.set_defaults(func=_cmd_demo)
