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
stdout, then logs to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import select
import signal
import stat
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


def wall_tick_source(tick_hz: float) -> Any:
    """The wall-clock firmware's tick source: sleep with a 1 us timer slack, spin the last
    :data:`WALL_SPIN_NS` (the benchmark's empty task and naive loop use the same one)."""
    from firmware_py.clocks import WallClock

    return WallClock(tick_hz, spin_ns=WALL_SPIN_NS, timer_slack_ns=1_000)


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


# ---------------------------------------------------------------------- board
def _cmd_board(args: argparse.Namespace) -> int:
    from protocol.links import open_link
    from protocol.links.pty import open_pty
    from protocol.links.stream import PtyMasterLink
    from protocol.links.tcp import TcpServer
    from virtual_board import VirtualBoard
    from virtual_board.observer import TruthStream
    from virtual_board.server import BoardServer, wall_clock

    cfg = _load_config(args)
    overrides: dict[str, float] = {}
    if args.noise_nm is not None:
        overrides["noise_rms_m"] = parse_quantity(args.noise_nm, "length", name="--noise-nm")
    if args.watchdog is not None:
        overrides["watchdog_timeout_s"] = parse_quantity(args.watchdog, "time", name="--watchdog")
    try:
        board_cfg = cfg.board_config(**overrides)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    seed = args.seed if args.seed is not None else (cfg.board_seed or 0)
    board = VirtualBoard(board_cfg, seed=seed)
    clock = None if args.lockstep else wall_clock()
    sample_hz = 0.0 if args.lockstep else DEFAULT_SAMPLE_HZ
    if args.sample_hz is not None:
        sample_hz = parse_quantity(args.sample_hz, "frequency", name="--sample-hz")
        if args.lockstep and sample_hz:
            raise CliError("--sample-hz: in lock-step the firmware's ADVANCE is the sample clock (give 0 or leave it)")
        if sample_hz and not 100.0 <= sample_hz <= 20_000.0:
            raise CliError(f"--sample-hz: {sample_hz:g} Hz outside [100 Hz, 20 kHz] (0: no stream)")
    stop = _Stop()
    listen = args.listen or cfg.board_listen or "pty"
    logging.basicConfig(level=logging.WARNING, format="board: %(message)s", stream=sys.stderr)
    fixed: Link[Any] | None = None  # a pty or CAN bus: one link for the board's life
    tcp: TcpServer | None = None  # a TCP listener: one firmware connection at a time
    if listen == "pty":
        pty = open_pty()
        fixed, url = PtyMasterLink(pty), pty.name
    elif listen.startswith("can:"):
        try:
            fixed, url = open_link(listen), listen
        except (ValueError, OSError) as exc:
            raise CliError(f"--listen: {exc}") from None
    elif listen.startswith("socket://"):
        host, _, port = listen[len("socket://"):].rpartition(":")
        if host not in ("127.0.0.1", "localhost"):
            raise CliError(f"--listen: {listen!r}: the board binds 127.0.0.1 only")
        try:
            tcp = TcpServer("127.0.0.1", int(port))
        except (ValueError, OSError) as exc:
            raise CliError(f"--listen: cannot listen on {listen!r}: {exc}") from None
        url = tcp.url
    else:
        raise CliError(f"--listen: {listen!r} is not pty, socket://127.0.0.1:PORT or can:IFACE:CHANNEL?node=N")
    node_id = _node_id(args.node_id, fixed)
    truth: TruthStream | None = None  # the observer port (simulation only), if asked for
    if args.truth:
        truth_host, _, truth_port = args.truth[len("socket://"):].rpartition(":")
        if not args.truth.startswith("socket://") or truth_host not in ("127.0.0.1", "localhost"):
            _close_links(fixed, tcp)
            raise CliError(f"--truth: {args.truth!r} is not socket://127.0.0.1:PORT (loopback only)")
        try:
            truth = TruthStream("127.0.0.1", int(truth_port), node_id=node_id)
        except (ValueError, OSError) as exc:
            _close_links(fixed, tcp)
            raise CliError(f"--truth: cannot listen on {args.truth!r}: {exc}") from None
    sched = _board_fifo(_fifo_priority(args.fifo))
    # the power-up position and the mark (stage frame, m): a judge's named frames (virtual_board/index.py)
    _ready(f"BOARD_READY url={url} lockstep={int(args.lockstep)} sample_hz={sample_hz:g} sched={sched}"
           + (f" truth={truth.url}" if truth is not None else "")
           + f" powerup_m={board.index.powerup_m!r} mark_m={board.index.reference_m!r}")
    try:
        while not stop():
            if fixed is not None:
                link = fixed
            else:
                assert tcp is not None
                try:
                    link = tcp.accept(timeout=0.2)
                except Exception:  # noqa: BLE001 - timeout or a failed accept: keep listening
                    if clock is not None:
                        board.advance_to(max(board.t_s, clock()))
                    continue
            server = BoardServer(board, link, clock=clock, node_id=node_id, truth=truth, sample_hz=sample_hz)

            def done(conn: Link[Any] = link) -> bool:
                return stop() or conn.closed

            try:
                server.serve(done)
            except OSError:
                pass  # the firmware went away: wait for the next one
            finally:
                server.close()
            if fixed is not None:
                break
    finally:
        if tcp is not None:
            tcp.close()
        if truth is not None:
            truth.close()
    return 0


def _fifo_priority(given: int | None) -> int | None:
    """The SCHED_FIFO priority a board or firmware process asks for: ``--fifo`` as given;
    None or 0: none (SCHED_OTHER)."""
    if given is None:
        return None
    if not 0 <= given <= 99:
        raise CliError(f"--fifo: priority {given} outside [0, 99] (0: SCHED_OTHER)")
    return given or None


def _board_fifo(priority: int | None) -> str:
    """The board's scheduling (``board --fifo PRIO``, :func:`_fifo_priority`): the board is the
    hardware of this simulation; a SCHED_FIFO firmware on a board starved by SCHED_OTHER load
    would only find stale samples. None: SCHED_OTHER. A refusal is one warning line."""
    if priority is None:
        return "other"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        logging.getLogger("board").warning("SCHED_FIFO refused (%s): running SCHED_OTHER", exc)
        return "other"
    return "fifo"


def _close_links(link: Link[Any] | None, tcp: Any) -> None:
    """Release what ``board`` opened before a late option error."""
    if link is not None:
        link.close()
    if tcp is not None:
        tcp.close()


# ---------------------------------------------------------------------- firmware
#: how long ``firmware --board -`` waits for the URL line on stdin (s): a board's start-up
_BOARD_URL_WAIT_S = 30.0


def _board_url_from_stdin(timeout_s: float) -> str:
    """``--board -``: the first line of standard input is the board's URL. A supervisor
    (:class:`~host.stack.processes.Stack`, ``up``) starts board and firmware at once and
    writes it when the board is ready, so the two processes' imports (~0.5 s each) overlap.
    Reads byte by byte up to the newline, so nothing after it is taken from the pipe."""
    fd = sys.stdin.fileno()
    deadline = time.monotonic() + timeout_s
    line = b""
    while not line.endswith(b"\n"):
        left = deadline - time.monotonic()
        ready, _, _ = select.select([fd], [], [], max(0.0, left))
        if not ready:
            raise CliError(f"--board -: no board URL on stdin within {timeout_s:g} s")
        byte = os.read(fd, 1)
        if not byte:
            raise CliError("--board -: stdin ended before a board URL")
        line += byte
        if len(line) > 4096:
            raise CliError("--board -: the first line of stdin is not a URL (over 4096 bytes)")
    url = line.decode(errors="replace").strip()
    if not url:
        raise CliError("--board -: the first line of stdin is empty")
    return url


#: how long a lock-step firmware waits for each try of its board's answer (s of wall time; a
#: board that never answers is lost after three tries, one that closed the link at once)
_LOCKSTEP_BOARD_WAIT_S = 2.0


def _connect_board(url: str, timeout_s: float, stream: bool = False, lockstep: bool = True) -> Any:
    from firmware_py.board_link import LinkBoardPort, StreamBoardPort
    from protocol.errors import LinkError, ProtocolError, SchemaMismatch
    from protocol.links import open_link
    from protocol.messages import Role
    from protocol.peer import Peer

    deadline = time.monotonic() + timeout_s
    last = ""
    while time.monotonic() < deadline:
        try:
            link = open_link(url)
        except (LinkError, ValueError, OSError) as exc:
            last = str(exc)
            time.sleep(0.1)
            continue
        # on CAN, firmware<->board frames carry the board's node id (the device's)
        kind = StreamBoardPort if stream else LinkBoardPort
        # the board's answer: on the wall clock within 50 ms (three tries: then the tick has no
        # sample, and the board watchdog counts that time). In lock-step the board's time is the
        # firmware's, which waits for it: a late answer (a starved board process on a loaded
        # host) costs wall time only, where 50 ms a try once cost the tick its sample
        # (tests/test_processes.py: a board stopped 0.4 s, 1 timeout before, 0 now)
        wait_s = _LOCKSTEP_BOARD_WAIT_S if lockstep else 0.05
        port = kind(Peer(link, role=Role.FIRMWARE, node_id=getattr(link, "node", 0)), timeout_s=wait_s, retries=2)
        try:
            port.handshake(timeout_s=0.3)
            if not isinstance(port, StreamBoardPort) and not lockstep:
                # a wall-clock board streams after IDENTIFY until it hears ADVANCE: ask once
                # now and drop what it streamed before, so no stale sample is taken for a reply
                with contextlib.suppress(TimeoutError):
                    port.exchange(0.0, None)
                port.peer.inbox.clear()
            elif isinstance(port, StreamBoardPort) and not port.wait_first_sample(1.0):
                port.close()
                raise CliError(f"--board: the board on {url!r} streams no samples (a lock-step board, or one "
                               "started with --sample-hz 0): run both with --lockstep, or this one with "
                               "--board-io advance", code=3)
            return port
        except SchemaMismatch as exc:
            port.close()
            raise CliError(f"--board: {exc}") from None
        except (ProtocolError, OSError) as exc:
            last = str(exc)
            port.close()
    raise CliError(f"--board: no board answered on {url!r} within {timeout_s:g} s ({last})", code=3)


def _firmware_token(path: str | None) -> int | None:
    """The firmware's access token: ``--token-file`` (12 hex digits; the file must not be
    readable by others), else ``$STICKSLIP_TOKEN``, else None (no token required)."""
    import os

    from host.stack.state import TOKEN_ENV, parse_token

    if path:
        try:
            st = os.stat(path)
            text = open(path).read(64)  # noqa: SIM115 - a short read of a small file
        except (OSError, UnicodeDecodeError) as exc:
            raise CliError(f"--token-file: cannot read {path!r}: {exc}") from None
        if st.st_mode & 0o077:
            raise CliError(f"--token-file: {path!r} is readable by others (mode {st.st_mode & 0o777:o}); chmod 600 it")
        try:
            return parse_token(text, "--token-file")
        except ValueError as exc:
            raise CliError(str(exc)) from None
    env = os.environ.get(TOKEN_ENV)
    if env:
        try:
            return parse_token(env, f"${TOKEN_ENV}")
        except ValueError as exc:
            raise CliError(str(exc)) from None
    return None


def _cmd_firmware(args: argparse.Namespace) -> int:
    from firmware_py.clocks import VirtualClock
    from firmware_py.firmware import Firmware
    from firmware_py.runtime import SLICE_MAX_NS, SLICE_MIN_NS, FirmwareRuntime, HostListener
    from protocol.links import open_link
    from protocol.links.pty import open_pty
    from protocol.links.stream import PtyMasterLink
    from protocol.links.tcp import TcpServer

    cfg = _load_config(args)
    tick_text = args.tick_hz or (f"{cfg.firmware_tick_hz:g}" if cfg.firmware_tick_hz else None)
    tick = parse_quantity(tick_text, "frequency", name="--tick-hz") if tick_text else (
        LOCKSTEP_TICK_HZ if args.lockstep else WALL_TICK_HZ)
    if not 100.0 <= tick <= 100_000.0:
        raise CliError(f"--tick-hz: {tick:g} Hz outside [100 Hz, 100 kHz]")
    board_io = args.board_io or ("advance" if args.lockstep else "stream")
    if args.lockstep and board_io == "stream":
        raise CliError("--board-io stream: in lock-step the firmware's ADVANCE drives the board's time")
    cpus = _cpu_list(args.cpu) if args.cpu else None
    fifo = _fifo_priority(args.fifo)
    slice_us = args.slice_us if args.slice_us is not None else (0.0 if args.lockstep else WALL_SLICE_US)
    if slice_us != 0.0 and not (math.isfinite(slice_us) and SLICE_MIN_NS <= slice_us * 1e3 <= SLICE_MAX_NS):
        raise CliError(f"--slice-us: {args.slice_us:g} outside [{SLICE_MIN_NS / 1e3:g}, {SLICE_MAX_NS / 1e3:g}] us "
                       "(0: the kernel's default)")
    board_url = args.board or cfg.firmware_board
    if not board_url:
        raise CliError("--board URL is required (the board's pty path, socket:// or can: URL)")
    listen = args.listen or cfg.firmware_listen or "socket://127.0.0.1:0"
    node_given = args.node_id if args.node_id is not None else cfg.firmware_node_id
    params: dict[str | int, float] = {}
    params.update(firmware_gains(tick, wall_delay_ticks(tick) if board_io == "stream" else None))
    params.update(cfg.firmware_params)
    logging.basicConfig(level=logging.WARNING, format="firmware: %(message)s", stream=sys.stderr)
    token = _firmware_token(args.token_file)
    # host side first, so a bad --listen fails before the board is touched
    if listen.startswith("socket://"):
        host, _, port_text = listen[len("socket://"):].rpartition(":")
        if host not in ("127.0.0.1", "localhost"):
            raise CliError(f"--listen: {listen!r}: the firmware binds 127.0.0.1 only")
        try:
            listener = HostListener(tcp=TcpServer("127.0.0.1", int(port_text)))
        except (ValueError, OSError) as exc:
            raise CliError(f"--listen: cannot listen on {listen!r}: {exc}") from None
    elif listen == "pty":
        listener = HostListener(link=PtyMasterLink(open_pty()))
    elif listen.startswith("can:"):
        try:
            listener = HostListener(link=open_link(listen))
        except (ValueError, OSError) as exc:
            raise CliError(f"--listen: {exc}") from None
    else:
        raise CliError(f"--listen: {listen!r} is not socket://127.0.0.1:PORT, pty or can:IFACE:CHANNEL?node=N")
    try:
        node_id = _node_id(node_given, listener.link)
        if board_url == "-":
            board_url = _board_url_from_stdin(_BOARD_URL_WAIT_S)
        port = _connect_board(board_url, args.board_timeout, stream=board_io == "stream", lockstep=args.lockstep)
        try:
            firmware = Firmware(port, tick_hz=tick, params=params)
        except (KeyError, ValueError) as exc:
            port.close()
            raise CliError(f"firmware parameters: {exc}") from None
    except BaseException:
        listener.close()
        raise
    clock = VirtualClock(tick) if args.lockstep else wall_tick_source(tick)
    runtime = FirmwareRuntime(firmware, clock, listener, node_id=node_id, token=token)
    if token is None and listener.tcp is not None:
        logging.getLogger("firmware").warning(
            "no token ($STICKSLIP_TOKEN or --token-file): any local user may connect to %s", listener.url)
    stop = _Stop()
    kp, ki = firmware.params["fine.kp"], firmware.params["fine.ki"]
    if not args.lockstep:
        with contextlib.suppress(OSError):
            if stat.S_ISFIFO(os.fstat(sys.stdout.fileno()).st_mode):
                os.set_blocking(sys.stdout.fileno(), False)  # our own pipe: a full one drops a warning
        runtime.on_late = _late_line
    report = runtime.realtime(cpus=cpus, fifo_priority=fifo, slice_ns=round(slice_us * 1e3) or None)
    for line in report.refused:
        logging.getLogger("firmware").warning("%s", line)
    _ready(f"FIRMWARE_READY host={listener.url} tick_hz={tick:g} lockstep={int(args.lockstep)} "
           f"kp={kp:.6g} ki={ki:.6g} board_io={board_io} {report.line()}")
    try:
        stats = runtime.run(stop)
    finally:
        runtime.shutdown()
    print(f"firmware: {stats.ticks_run} ticks, {stats.missed_ticks} missed, {stats.overruns} overruns, "
          f"lateness p50 {stats.lateness_p50_ns / 1e3:.1f} us p99 {stats.lateness_p99_ns / 1e3:.1f} us "
          f"max {stats.lateness_max_ns / 1e3:.1f} us, "
          f"{runtime.firmware.status().counters.board_timeouts} board timeouts", file=sys.stderr)
    return 0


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
    running = running_stack()
    if running is not None:  # taking over would leave the first stack running unadvertised
        raise CliError(f"a stack is already up (pid {running.get('pid')}, host {running.get('host')}); stop it, "
                       f"or give this one its own state file with STICKSLIP_STATE=PATH", code=1)
    if args.can:
        return _up_can(args, tick)
    stop = _Stop()
    rt = ("--fifo", str(args.fifo)) if args.fifo is not None else ()
    stack = Stack(lockstep=args.lockstep, tick_hz=tick, seed=args.seed or 0, host_port=args.host_port,
                  config=args.config, extra_board=rt, extra_firmware=rt)
    try:
        stack.start()
    except StackError as exc:
        raise CliError(str(exc), code=3) from None
    try:
        info = stack.info() | {"pid": os.getpid()}
        path = write_state(info)
        print(f"stickslip up: host {stack.host_url}  (board {stack.board_url}, tick {info.get('tick_hz')} Hz, "
              f"{'lock-step' if args.lockstep else 'wall clock'}); Ctrl-C stops", flush=True)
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
    p.add_argument("--sample-hz", default=None,
                   help="wall clock: stream interferometer samples at this rate of the board's own clock "
                        f"(default {DEFAULT_SAMPLE_HZ:g} Hz; 0 = only on ADVANCE)")
    p.add_argument("--node-id", type=int, default=None,
                   help="node id the board announces (default: the CAN URL's ?node=, else 0)")
    p.add_argument("--truth", metavar="socket://127.0.0.1:PORT", default=None,
                   help="simulation only: stream the ground truth (BOARD_TRUTH) to an observer on this "
                        "loopback port (0 = any free one; default: off)")
    p.add_argument("--config", help="TOML config file")
    p.set_defaults(func=_cmd_board)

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
    p.set_defaults(func=_cmd_firmware)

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
    p.add_argument("--config", help="TOML config file")
    p.set_defaults(func=_cmd_up)
