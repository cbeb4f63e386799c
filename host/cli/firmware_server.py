"""``stickslip firmware``: the controller as a process (SPEC §3).

On the wall clock it ticks at ``--tick-hz`` (default :data:`host.cli.stack.WALL_TICK_HZ`,
with the fine gains designed for that rate and the loop's delay on streamed samples), on
the tick source :func:`host.cli.stack.wall_tick_source`, and serves one host at a time on a
loopback TCP port; ``--lockstep`` runs it on a virtual clock (default 20 kHz, the chapter's
gains) that drives the board's time with ADVANCE. It connects to its board (``--board URL``,
or ``-``: the URL line on stdin, as ``up`` gives it), prints ``FIRMWARE_READY host=...
tick_hz=... lockstep=...`` on stdout and logs to stderr. The options are registered in
:mod:`host.cli.stack`, with those of ``board`` and ``up``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import select
import stat
import sys
import time
from typing import Any

from host.analysis.gains import with_designed_gains
from host.cli.common import CliError
from host.cli.stack import (
    LOCKSTEP_TICK_HZ,
    WALL_SLICE_US,
    WALL_SPIN_NS,
    WALL_TICK_HZ,
    _cpu_list,
    _fifo_priority,
    _late_line,
    _load_config,
    _node_id,
    _ready,
    _Stop,
    spin_us_type,
    wall_delay_ticks,
    wall_tick_source,
)
from host.units import parse_quantity

__all__ = ["cmd_firmware"]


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


def cmd_firmware(args: argparse.Namespace) -> int:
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
    if args.spin_us is not None and args.lockstep:
        raise CliError("--spin-us: the wall-clock tick source's; a lock-step firmware does not wait")
    spin_ns = spin_us_type(tick, args.spin_us) if args.spin_us is not None else WALL_SPIN_NS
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
    params = with_designed_gains(tick, cfg.firmware_params, wall_delay_ticks(tick) if board_io == "stream" else None)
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
    clock = VirtualClock(tick) if args.lockstep else wall_tick_source(tick, spin_ns)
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
           f"kp={kp:.6g} ki={ki:.6g} board_io={board_io} spin_us={0 if args.lockstep else spin_ns / 1e3:g} "
           f"{report.line()}")
    try:
        stats = runtime.run(stop)
    finally:
        runtime.shutdown()
    print(f"firmware: {stats.ticks_run} ticks, {stats.missed_ticks} missed, {stats.overruns} overruns, "
          f"lateness p50 {stats.lateness_p50_ns / 1e3:.1f} us p99 {stats.lateness_p99_ns / 1e3:.1f} us "
          f"max {stats.lateness_max_ns / 1e3:.1f} us, "
          f"{runtime.firmware.status().counters.board_timeouts} board timeouts", file=sys.stderr)
    return 0

