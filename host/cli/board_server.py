"""``stickslip board``: the virtual driver board as a process (SPEC §2, §2.5).

It serves the protocol's board side (:class:`virtual_board.server.BoardServer`) on a pty it
creates (default; its path is printed), a loopback TCP port (one firmware at a time), or a
CAN bus; on the wall clock by default, in lock-step with ``--lockstep`` (board time moves
only with the firmware's ADVANCE). ``--truth socket://127.0.0.1:0`` also opens the
simulation-only observer port that streams the board's ground truth to a judge. Its ready
line is ``BOARD_READY url=... lockstep=... sample_hz=... sched=... [truth=...] powerup_m=...
mark_m=...`` on stdout; it logs to stderr. The options are registered in
:mod:`host.cli.stack`, with those of ``firmware`` and ``up``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from typing import Any

from host.cli.common import CliError
from host.cli.stack import DEFAULT_SAMPLE_HZ, _cpu_list, _fifo_priority, _load_config, _node_id, _ready, _Stop
from host.units import parse_quantity
from protocol.links.base import Link

__all__ = ["cmd_board"]


def cmd_board(args: argparse.Namespace) -> int:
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
    cpus = _cpu_list(args.cpu) if args.cpu else None  # bad input before any link is opened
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
    if cpus is not None:
        try:
            os.sched_setaffinity(0, cpus)
        except OSError as exc:  # a CPU this process may not use (a container's cpuset)
            _close_links(fixed, tcp)
            if truth is not None:
                truth.close()
            raise CliError(f"--cpu: cannot pin the board to {cpus}: {exc}") from None
    # the power-up position and the mark (stage frame, m): a judge's named frames (virtual_board/index.py)
    _ready(f"BOARD_READY url={url} lockstep={int(args.lockstep)} sample_hz={sample_hz:g} sched={sched}"
           + (f" cpus={','.join(str(c) for c in sorted(os.sched_getaffinity(0)))}" if cpus is not None else "")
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

