"""``stickslip board``, ``stickslip firmware`` and ``stickslip up``: the stack as processes.

* ``board``: the virtual driver board serving the protocol on a pty it creates (default;
  its path is printed), a loopback TCP port, or a CAN bus. Wall clock by default;
  ``--lockstep``: board time moves only with the firmware's ADVANCE messages.
  ``--truth socket://127.0.0.1:0``: also open the simulation-only observer port that streams
  the board's ground truth (BOARD_TRUTH) to a judge (virtual_board.observer); its URL is
  in the ready line as ``truth=``. The stack (``up``, ``demo``) always opens it.
* ``firmware``: the controller at a fixed tick on the wall clock (default 2 kHz, which
  this machine holds; fine gains designed for that rate by ``stickslip design``), or on
  a virtual clock with ``--lockstep`` (default 20 kHz, the chapter's gains).
* ``up``: both, connected by a pty; prints the host URL, advertises it for the other
  commands, and stops everything on Ctrl-C or SIGTERM.

Each server prints one ready line (``BOARD_READY url=...``, ``FIRMWARE_READY host=...``) on
stdout, then logs to stderr. This module holds the three commands' options, ``up``, and what
the servers share (the wall-clock constants, the tick source, the stop flag, the scheduling
options); the servers themselves are :mod:`host.cli.board_server` and
:mod:`host.cli.firmware_server`.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import select
import signal
import sys
import time
from typing import Any

from host.analysis.gains import DESIGNED_GAINS, firmware_gains
from host.cli.common import CliError, seed_type
from host.units import parse_quantity
from protocol.links.base import Link

__all__ = ["register", "WALL_TICK_HZ", "LOCKSTEP_TICK_HZ", "DESIGNED_GAINS", "firmware_gains"]

#: default firmware tick on the wall clock: the highest of 2, 5 and 10 kHz this 2-core machine
#: held with <= 2 % missed ticks in `stickslip bench --only wallclock` (its proposed_default_hz;
#: BENCHMARKS.md "Real-time firmware": 2 kHz 0.3 %, 5 kHz 3.1 % on the quietest run, load 1.4-2.5)
WALL_TICK_HZ = 2_000.0
#: default firmware tick in lock-step (SPEC §3.1)
LOCKSTEP_TICK_HZ = 20_000.0
#: the wall-clock tick source spins this last stretch before a deadline (ns). With the timer
#: slack at 1 us a sleep ends ~10-60 us late, and a short spin leaves the CPU to the board
#: process and the rest of a shared machine (measured: BENCHMARKS.md "Real-time firmware")
WALL_SPIN_NS = 30_000
#: the same, for a firmware on a CPU of its own (``up --isolate``, ``bench --isolate``): the
#: spin then takes CPU time from nobody, and absorbs the sleep's late wake-ups (p99 130-160 us
#: on this VM's hosts) that a 30 us spin cannot (BENCHMARKS.md "A CPU of its own")
WALL_SPIN_ISOLATED_NS = 150_000
#: the wall-clock firmware asks for this SCHED_OTHER time slice (us; ``firmware --slice-us``):
#: on Linux >= 6.12 (EEVDF) a short slice lets its wake-ups take a CPU from the board process
#: and the client (default slices 0.7-3 ms) sooner; it needs no privilege, unlike SCHED_FIFO.
#: Measured (BENCHMARKS.md "Real-time firmware", 2026-12-18): p99 lateness 411 -> 205 us and
#: missed ticks 5.4 -> 1.7 % in 6 interleaved pairs at load 2.6-4; no difference in two runs at
#: load 3-5, where the other load owns the CPUs (and no harm seen: no coarse move failed, fine
#: steps missed 4 of 5,924 against 5 of 4,432 without it)
WALL_SLICE_US = 100.0
# ``--fifo PRIO`` asks for SCHED_FIFO at PRIO (board, firmware, up; 0 or none: SCHED_OTHER).
# Not the default. It cut the missed ticks under two CPU burners on a host that kept its
# CPUs (BENCHMARKS.md "Real-time firmware": p99 lateness 0.03 x the naive loop's), but on a
# virtual machine whose hypervisor takes back 15-40 % of the CPU time it changed nothing
# measurable, and as the default (CI, 2026-12-22: two stacks of the parallel suite, four
# SCHED_FIFO processes on two vCPUs) it starved everything else: two CLI runs that refuse
# their arguments took 27 s, and a firmware flooded by a client lost its board (BOARD_LOST;
# two SCHED_FIFO processes of one priority never time-slice). BENCHMARKS.md "SCHED_FIFO by
# default".
#: the board's streamed sample rate on the wall clock (``board --sample-hz``)
DEFAULT_SAMPLE_HZ = 10_000.0
#: one-way latency of a frame across the pty between the processes (s; measured, BENCHMARKS.md)
PTY_LATENCY_S = 100e-6


class _Stop:
    """SIGINT / SIGTERM set a flag; servers poll it between work items. With
    ``$STICKSLIP_WATCH_STDIN=1`` (a child of ``stickslip up``) the end of stdin counts too:
    the parent holds the pipe's other end, so its death (even SIGKILL) stops the child
    instead of leaving it an orphan holding the port."""

    #: how often the parent's pipe is looked at (s)
    WATCH_S = 0.05

    def __init__(self) -> None:
        self.flag = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._set)
        self._watch = os.environ.get("STICKSLIP_WATCH_STDIN") == "1"
        self._next_watch = 0.0

    def _set(self, signum: int, frame: Any) -> None:
        self.flag = True

    def __call__(self) -> bool:
        if self._watch and not self.flag and (now := time.monotonic()) >= self._next_watch:
            self._next_watch = now + self.WATCH_S
            with contextlib.suppress(OSError, ValueError):
                ready, _, _ = select.select([sys.stdin.fileno()], [], [], 0)
                if ready and not os.read(sys.stdin.fileno(), 4096):
                    self.flag = True
                    print(f"stickslip {sys.argv[1] if len(sys.argv) > 1 else ''}: parent gone (stdin closed): "
                          "stopping", file=sys.stderr)
        return self.flag


def _ready(line: str) -> None:
    print(line, flush=True)


def _load_config(args: argparse.Namespace) -> Any:
    from host.config import ConfigError, StackConfig, load_config

    if not getattr(args, "config", None):
        return StackConfig()
    try:
        return load_config(args.config)
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def wall_tick_source(tick_hz: float, spin_ns: int = WALL_SPIN_NS) -> Any:
    """The wall-clock firmware's tick source: sleep with a 1 us timer slack, spin the last
    ``spin_ns`` (default :data:`WALL_SPIN_NS`; the benchmark's empty task uses the same one)."""
    from firmware_py.clocks import WallClock

    return WallClock(tick_hz, spin_ns=spin_ns, timer_slack_ns=1_000)


def isolated_spin_ns(tick_hz: float) -> int:
    """The spin of a firmware on a CPU of its own: :data:`WALL_SPIN_ISOLATED_NS`, at most half
    the tick period (the most ``--spin-us`` allows: the tick's work needs the rest)."""
    return min(WALL_SPIN_ISOLATED_NS, int(0.5e9 / tick_hz))


def spin_us_type(tick_hz: float, text: str | float) -> int:
    """``--spin-us``: the tick source's spin before each deadline, us -> ns; 0 up to half the
    tick period (a longer spin would leave the firmware no time to sleep)."""
    try:
        us = float(text)
    except ValueError:
        raise CliError(f"--spin-us: {text!r} is not a number of microseconds") from None
    limit = 0.5e6 / tick_hz
    if not (math.isfinite(us) and 0.0 <= us <= limit):
        raise CliError(f"--spin-us: {us:g} outside [0, {limit:g}] us (half the {tick_hz:g} Hz tick)")
    return round(us * 1e3)


def wall_delay_ticks(tick_hz: float) -> int:
    """Loop delay (whole ticks, beyond the lock-step model's one-tick DAC ramp) of the wall-clock
    firmware on streamed samples, rounded up: the sample is on average half a board sample
    period (the stack runs the board's sample clock at the firmware's tick; a faster one only
    shortens it) plus the pty's latency old when the tick starts, and the drive reaches the
    board a latency after it is computed (BENCHMARKS.md "Real-time firmware"). The design
    scores its step at this delay and one tick less (the real one lies between)."""
    return max(1, math.ceil((0.5 / tick_hz + 2 * PTY_LATENCY_S) * tick_hz - 1e-9))


def _cpu_list(text: str) -> list[int]:
    try:
        cpus = [int(c) for c in text.split(",") if c.strip()]
    except ValueError:
        raise CliError(f"--cpu: {text!r} is not a comma-separated list of CPU numbers") from None
    n = os.cpu_count() or 1
    bad = [c for c in cpus if not 0 <= c < n]
    if not cpus or bad:
        raise CliError(f"--cpu: {text!r}: CPUs are 0..{n - 1}")
    return cpus


def _late_line(fraction: float) -> None:
    """The missed-tick warning, a line on stdout for ``up`` (never blocks: dropped if the pipe is full)."""
    line = f"FIRMWARE_LATE missed={fraction * 100:.1f}% window=1s\n".encode()
    with contextlib.suppress(OSError):
        os.write(sys.stdout.fileno(), line)


def _node_id(given: int | None, link: Link[Any] | None) -> int:
    """The node id to announce: a CAN link's ``?node=`` (``--node-id`` must agree), else
    ``--node-id`` (default 0)."""
    can_node = getattr(link, "node", None)
    if can_node is None:
        return 0 if given is None else given
    if given is not None and given != can_node:
        if link is not None:
            link.close()
        raise CliError(f"--node-id {given} disagrees with ?node={can_node} in --listen")
    return int(can_node)


def _fifo_priority(given: int | None) -> int | None:
    """The SCHED_FIFO priority a board or firmware process asks for: ``--fifo`` as given;
    None or 0: none (SCHED_OTHER)."""
    if given is None:
        return None
    if not 0 <= given <= 99:
        raise CliError(f"--fifo: priority {given} outside [0, 99] (0: SCHED_OTHER)")
    return given or None


# ---------------------------------------------------------------------- up
#: the TCP port `up` serves hosts on unless told otherwise
DEFAULT_HOST_PORT = 7700


def _config_port(url: str) -> int:
    """The port of a config's ``[host] port = "socket://127.0.0.1:PORT"`` (``up`` serves TCP
    on loopback only)."""
    host, _, port = url.removeprefix("socket://").rpartition(":")
    if not url.startswith("socket://") or host not in ("127.0.0.1", "localhost") or not port.isdigit():
        raise CliError(f"config host.port: {url!r}: `up` serves hosts on socket://127.0.0.1:PORT only")
    return int(port)


def _cmd_up(args: argparse.Namespace) -> int:
    import os

    from host.stack.processes import Stack, StackError
    from host.stack.state import clear_state, running_stack, write_state

    tick = parse_quantity(args.tick_hz, "frequency", name="--tick-hz") if args.tick_hz else None
    cfg = _load_config(args)  # a bad --config is bad input (exit 2), before any process starts
    if args.host_port is None:  # --host-port, else the config's [host] port, else 7700
        args.host_port = _config_port(cfg.host_port) if cfg.host_port else DEFAULT_HOST_PORT
    if not 0 <= args.host_port <= 65535:
        raise CliError(f"--host-port: {args.host_port} outside [0, 65535]")
    _fifo_priority(args.fifo)  # a bad --fifo is bad input before any process starts
    if args.can and args.fifo:
        raise CliError("--fifo: not with --can (the CAN stack runs as threads of this process)")
    if args.isolate and (args.can or args.lockstep):
        raise CliError("--isolate: a wall-clock process stack only (not with --can or --lockstep)")
    running = running_stack()
    if running is not None:  # taking over would leave the first stack running unadvertised
        raise CliError(f"a stack is already up (pid {running.get('pid')}, host {running.get('host')}); stop it, "
                       f"or give this one its own state file with STICKSLIP_STATE=PATH", code=1)
    if args.can:
        return _up_can(args, tick)
    stop = _Stop()
    rt = ("--fifo", str(args.fifo)) if args.fifo is not None else ()
    try:
        stack = Stack(lockstep=args.lockstep, tick_hz=tick, seed=args.seed or 0, host_port=args.host_port,
                      config=args.config, extra_board=rt, extra_firmware=rt, isolate=args.isolate)
    except ValueError as exc:
        raise CliError(f"--isolate: {exc}") from None
    if stack.isolation is not None:
        os.sched_setaffinity(0, stack.isolation[1])  # this process (the supervisor) with the board
    try:
        stack.start()
    except StackError as exc:
        raise CliError(str(exc), code=3) from None
    try:
        info = stack.info() | {"pid": os.getpid()}
        path = write_state(info)
        print(f"stickslip up: host {stack.host_url}  (board {stack.board_url}, tick {info.get('tick_hz')} Hz, "
              f"{'lock-step' if args.lockstep else 'wall clock'}"
              + (f"; the firmware alone on CPU {stack.isolation[0]}, board and clients on "
                 f"{','.join(str(c) for c in stack.isolation[1])}" if stack.isolation is not None else "")
              + "); Ctrl-C stops", flush=True)
        print(f"stickslip up: clients of this user find the port and token in {path} (mode 0600); "
              f"elsewhere: --port {stack.host_url} with $STICKSLIP_TOKEN", flush=True)
        late = _LateRelay(stack)
        while not stop() and stack.alive():
            late.poll(0.1)
        if not stack.alive():
            print("stickslip up: a process exited; stopping", file=sys.stderr)
            return 1
        return 0
    finally:
        stack.stop()
        clear_state(os.getpid())


class _LateRelay:
    """``up``'s missed-tick warning: the firmware prints ``FIRMWARE_LATE missed=X% window=1s``
    on its stdout (a pipe only ``up`` reads) for each 1 s window with more than 5 % missed
    ticks; this turns each into one warning line on stderr."""

    def __init__(self, stack: Any) -> None:
        self.fd = stack.firmware.proc.stdout.fileno() if stack.firmware and stack.firmware.proc.stdout else None
        self.buf = b""
        self.warnings = 0

    def poll(self, timeout: float) -> None:
        if self.fd is None:
            time.sleep(timeout)
            return
        ready, _, _ = select.select([self.fd], [], [], timeout)
        if not ready:
            return
        chunk = os.read(self.fd, 4096)
        if not chunk:
            self.fd = None
            return
        self.buf += chunk
        while b"\n" in self.buf:
            line, self.buf = self.buf.split(b"\n", 1)
            parts = dict(p.partition("=")[::2] for p in line.decode(errors="replace").split()[1:])
            if line.startswith(b"FIRMWARE_LATE"):
                self.warnings += 1
                print(f"stickslip up: warning: the firmware missed {parts.get('missed', '?')} of its ticks in the "
                      "last 1 s (a loaded machine: see `stickslip status --timing`)", file=sys.stderr, flush=True)


def _up_can(args: argparse.Namespace, tick: float | None) -> int:
    """``up --can INTERFACE:CHANNEL``: boards and firmwares as threads of this process on
    one python-can bus (a ``virtual`` channel is reachable only from this process)."""
    import os

    from host.stack.can_stack import run_up_can
    from host.stack.state import clear_state, write_state
    from protocol.errors import ProtocolError

    if not 1 <= args.axes <= 8:
        raise CliError(f"--axes: {args.axes} outside [1, 8]")
    stop = _Stop()

    def advertise(info: dict[str, Any]) -> None:
        write_state(info | {"pid": os.getpid()})

    try:
        return run_up_can(args.can, axes=args.axes, lockstep=args.lockstep, tick_hz=tick, seed=args.seed or 0,
                          stop=stop, out=lambda s: print(s, flush=True), on_ready=advertise)
    except (ValueError, ProtocolError, OSError) as exc:
        raise CliError(f"--can: {exc}", code=3) from None
    finally:
        clear_state(os.getpid())


def _board_cmd(args: argparse.Namespace) -> int:
    from host.cli.board_server import cmd_board  # it imports this module's helpers

    return cmd_board(args)


def _firmware_cmd(args: argparse.Namespace) -> int:
    from host.cli.firmware_server import cmd_firmware  # it imports this module's helpers

    return cmd_firmware(args)


def register(sub: Any) -> None:
    p = sub.add_parser("board", help="run the virtual driver board as a server process")
    p.add_argument("--listen", help="pty (default), socket://127.0.0.1:PORT or can:IFACE:CHANNEL?node=N")
    p.add_argument("--seed", type=seed_type, default=None, help="friction map and noise seed (default 0)")
    p.add_argument("--noise-nm", default=None, help="interferometer noise RMS, e.g. 1nm")
    p.add_argument("--watchdog", default=None, help="board link watchdog timeout (default 300ms; 0 = off)")
    p.add_argument("--lockstep", action="store_true", help="board time moves only with ADVANCE")
    p.add_argument("--fifo", type=int, default=None, metavar="PRIO",
                   help="run SCHED_FIFO at this priority (1-99) if the OS permits, 0: SCHED_OTHER; a refusal "
                        "is one warning line (default: SCHED_OTHER)")
    p.add_argument("--cpu", default=None, metavar="N[,M...]", help="pin the board to these CPUs (default: any)")
    p.add_argument("--sample-hz", default=None,
                   help="wall clock: stream interferometer samples at this rate of the board's own clock "
                        f"(default {DEFAULT_SAMPLE_HZ:g} Hz; 0 = only on ADVANCE)")
    p.add_argument("--node-id", type=int, default=None,
                   help="node id the board announces (default: the CAN URL's ?node=, else 0)")
    p.add_argument("--truth", metavar="socket://127.0.0.1:PORT", default=None,
                   help="simulation only: stream the ground truth (BOARD_TRUTH) to an observer on this "
                        "loopback port (0 = any free one; default: off)")
    p.add_argument("--config", help="TOML config file")
    p.set_defaults(func=_board_cmd)

    p = sub.add_parser("firmware", help="run the controller firmware as a process")
    p.add_argument("--board", help="the board's link URL (pty path, socket://, can:); '-': read it from the "
                                   "first line of stdin (a supervisor starting both processes at once)")
    p.add_argument("--listen", help="host link: socket://127.0.0.1:PORT (default port: any), pty or can:...")
    p.add_argument("--tick-hz", default=None, help="tick rate (default 2 kHz wall clock, 20 kHz lock-step)")
    p.add_argument("--lockstep", action="store_true", help="virtual clock: the firmware drives the board's time")
    p.add_argument("--node-id", type=int, default=None, help="CAN node id of this axis (default 0)")
    p.add_argument("--board-timeout", type=float, default=10.0, help="seconds to wait for the board (default 10)")
    p.add_argument("--board-io", choices=("stream", "advance"), default=None,
                   help="stream: use the board's streamed samples, never wait on a round trip (wall-clock "
                        "default); advance: ask for each tick's sample and wait (lock-step default)")
    p.add_argument("--cpu", default=None, metavar="N[,M...]", help="pin the firmware to these CPUs (default: any)")
    p.add_argument("--spin-us", default=None, metavar="US",
                   help=f"wall clock: spin this last stretch before each tick instead of sleeping (default "
                        f"{WALL_SPIN_NS / 1e3:g}; {WALL_SPIN_ISOLATED_NS / 1e3:g} for a firmware on a CPU of its own)")
    p.add_argument("--fifo", type=int, default=None, metavar="PRIO",
                   help="run SCHED_FIFO at this priority (1-99) if the OS permits, 0: SCHED_OTHER; refused: "
                        "reported, SCHED_OTHER (default: SCHED_OTHER)")
    p.add_argument("--slice-us", type=float, default=None, metavar="US",
                   help="SCHED_OTHER time slice to ask for, 100-100000 us, 0: the kernel's default "
                        f"(default {WALL_SLICE_US:g} on the wall clock, 0 in lock-step; Linux >= 6.12)")
    p.add_argument("--config", help="TOML config file")
    p.add_argument("--token-file", metavar="PATH",
                   help="file (mode 0600) with the 12-hex-digit token hosts must present (default: "
                        "$STICKSLIP_TOKEN; neither: no token, any local user may connect)")
    p.set_defaults(func=_firmware_cmd)

    p = sub.add_parser("up", help="start board and firmware connected by a pty; Ctrl-C stops")
    p.add_argument("--tick-hz", default=None, help="firmware tick rate")
    p.add_argument("--lockstep", action="store_true", help="cross-process lock-step")
    p.add_argument("--seed", type=seed_type, default=0)
    p.add_argument("--host-port", type=int, default=None,
                   help="TCP port on 127.0.0.1 for hosts (default: the config's [host] port, else 7700)")
    p.add_argument("--can", metavar="INTERFACE:CHANNEL",
                   help="run the stack on a python-can bus instead (e.g. virtual:bus0, socketcan:vcan0)")
    p.add_argument("--axes", type=int, default=1, help="with --can: number of axes on the bus (default 1)")
    p.add_argument("--fifo", type=int, default=None, metavar="PRIO",
                   help="run board and firmware SCHED_FIFO at this priority (1-99) if the OS permits, 0: "
                        "SCHED_OTHER; a refusal is logged (default: SCHED_OTHER; not with --can)")
    p.add_argument("--isolate", action="store_true",
                   help="wall clock: give the firmware a CPU of its own (the highest), with a "
                        f"{WALL_SPIN_ISOLATED_NS / 1e3:g} us spin (at most half a tick); the board and this process "
                        "on the others "
                        "(run your clients there too: taskset -c). Needs 2 CPUs; not with --can or --lockstep")
    p.add_argument("--config", help="TOML config file")
    p.set_defaults(func=_cmd_up)
