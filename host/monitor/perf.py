"""Does the monitor keep up, and does it slow the stack? The figures in ``docs/monitor.md``.

``python -m host.monitor.perf tap [SECONDS] [RATE_HZ] [NICE]``: a wall-clock process
:class:`~host.stack.processes.Stack` (firmware tick 2 kHz); a client streams telemetry at
RATE_HZ (TELEMETRY + TELEMETRY_AUX: 2 x RATE_HZ frames/s) for SECONDS, first directly,
then through ``stickslip monitor --tap`` run as its own process (table to a file, CSV
log). Prints the client's sample rate and the firmware's tick overruns for both, and the
rows per second the monitor decoded and printed.

``python -m host.monitor.perf can [SECONDS]``: a lock-step :class:`~host.stack.can_stack.CanStack`
on a ``virtual`` channel (in this process, so the monitor shares its GIL); the stack's
ticks per wall second without and with a :class:`~host.monitor.canbus.CanMonitor`
printing every frame to a file, and the monitor's rows per second.
"""

from __future__ import annotations

import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from typing import Any

__all__ = ["measure_tap", "measure_can"]


def _stream(url: str, token: int | None, seconds: float, rate_hz: float) -> dict[str, Any]:
    from host.client import Positioner

    with Positioner(url, token=token) as p:
        before = p.status().tick_overruns
        t0 = time.monotonic()
        n = sum(1 for _ in p.telemetry(rate_hz, duration_s=seconds))
        wall = time.monotonic() - t0
        after = p.status().tick_overruns
    return {"samples_per_s": round(n / wall, 1), "tick_overruns": after - before, "seconds": round(wall, 2)}


def measure_tap(seconds: float = 5.0, rate_hz: float = 1000.0, nice: int = 0) -> dict[str, Any]:
    """Telemetry at ``rate_hz`` for ``seconds``, direct and through a monitor process
    (run at niceness ``nice``)."""
    from host.stack.processes import Stack

    out: dict[str, Any] = {"rate_hz": rate_hz, "nice": nice}
    with Stack(lockstep=False) as stack, tempfile.TemporaryDirectory() as tmp:
        out["direct"] = _stream(stack.host_url, stack.token, seconds, rate_hz)
        cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the stack's children have not exited
        table = open(os.path.join(tmp, "table.txt"), "w")  # noqa: SIM115 - closed below
        mon = subprocess.Popen(
            [*(["nice", "-n", str(nice)] if nice else []), sys.executable, "-m", "host.cli", "monitor", "--tap", "0", "--to", stack.host_url, "--duration",
             f"{seconds + 4:g}", "--log", os.path.join(tmp, "tap.csv"), "--colour", "never"],
            stdout=table, stderr=subprocess.PIPE, text=True)
        try:
            assert mon.stderr is not None
            ready = mon.stderr.readline()
            m = re.search(r"tap (socket://\S+)", ready)
            if m is None:
                raise RuntimeError(f"monitor did not start: {ready.strip()}")
            out["tapped"] = _stream(m.group(1), stack.token, seconds, rate_hz)
            err = mon.communicate(timeout=seconds + 20)[1]
            cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        finally:
            if mon.poll() is None:
                mon.kill()
                mon.wait()
            table.close()
        summary = re.search(r"monitor: (\d+) rows \((\d+)/s\).*?(\d+) with problems", err)
        with open(os.path.join(tmp, "tap.csv"), encoding="utf-8") as f:
            lines = f.read().splitlines()[2:]
        times = [float(line.split(",", 1)[0]) for line in lines if ",TELEMETRY," in line]
        span = times[-1] - times[0] if len(times) > 1 else 0.0
        out["monitor"] = {
            "rows": int(summary.group(1)) if summary else None,
            "problems": int(summary.group(3)) if summary else None,
            "telemetry_rows_per_s": round((len(times) - 1) / span, 1) if span > 0 else 0.0,
            "frames_per_s_while_streaming": round(2 * (len(times) - 1) / span, 1) if span > 0 else 0.0,
            "cpu_s": round(cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime, 2),
            "stderr": err.strip().splitlines()[-1] if err.strip() else "",
        }
    return out


def measure_can(seconds: float = 5.0) -> dict[str, Any]:
    """Lock-step ticks per wall second of a CanStack, without and with a monitor."""
    import can

    from host.monitor.canbus import CanMonitor
    from host.monitor.rows import TablePrinter
    from host.stack.can_stack import CanStack

    ch = f"stickslip-perf-{os.getpid()}"
    out: dict[str, Any] = {}
    with CanStack(f"virtual:{ch}", lockstep=True, pace=None) as stack:
        time.sleep(0.5)
        t0, n0 = time.monotonic(), stack.stats(0).ticks_run
        time.sleep(seconds)
        out["ticks_per_s_alone"] = round((stack.stats(0).ticks_run - n0) / (time.monotonic() - t0))
        with tempfile.TemporaryFile("w+") as f:
            printer = TablePrinter(f, colour=False)
            mon = CanMonitor(can.Bus(interface="virtual", channel=ch), sinks=[printer])
            try:
                time.sleep(0.5)
                t0, n0, r0 = time.monotonic(), stack.stats(0).ticks_run, mon.frames
                time.sleep(seconds)
                wall = time.monotonic() - t0
                out["ticks_per_s_monitored"] = round((stack.stats(0).ticks_run - n0) / wall)
                out["monitor_rows_per_s"] = round((mon.frames - r0) / wall)
            finally:
                mon.close()
    return out


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "tap"
    secs = float(sys.argv[2]) if len(sys.argv) > 2 else 5.0
    if what == "tap":
        rate = float(sys.argv[3]) if len(sys.argv) > 3 else 1000.0
        print(json.dumps(measure_tap(secs, rate, int(sys.argv[4]) if len(sys.argv) > 4 else 0), indent=1))
    elif what == "can":
        print(json.dumps(measure_can(secs), indent=1))
    else:
        sys.exit("usage: python -m host.monitor.perf tap|can [SECONDS] [RATE_HZ]")
