"""The board's simulation-only observer port: its ground truth for a judge (SPEC §6).

Closed-loop figures are judged on the board's true body position x = w + x_sub, not on the
interferometer the controller sees. In one process a judge reads the
:class:`~virtual_board.board.VirtualBoard` directly; when board, firmware and host are
separate OS processes it connects here instead. :class:`TruthStream` listens on a loopback
TCP port (port 0: an ephemeral one, advertised by the board process), serves one observer
at a time (a newer connection replaces the older once it has identified itself: junk or
silence on a new connection never cuts the judge off), answers its IDENTIFY
(:class:`~protocol.peer.Peer`) and from then on sends ``BOARD_TRUTH`` (board time us, true
position at 0.1 nm) every ``period_s`` of board time, preceded by ``BOARD_SILENCE`` when
the link's silent time has grown. The firmware never connects here and a
real board has no such port (PROTOCOL.md marks the message simulation only).

Why it is driven and not threaded: the board is single threaded and not thread safe (the
plant state is written back at the end of an advance). :meth:`TruthStream.offer` is called
by the board server right after it integrated to an ADVANCE's instant, so each truth sample
is taken at an instant the firmware sampled the board, in the same time base, without a
lock. It reads w and x_sub directly and never calls :meth:`VirtualBoard.sample`, which would
take an interferometer noise draw and change a seeded lock-step run. The stream therefore
runs while the firmware ticks (it always does once it is up).

Why non-blocking: a judge that stops reading must never stall the board (and with it every
firmware tick). Frames are queued whole, written without blocking, and a frame that does
not fit under :data:`MAX_PENDING_BYTES` of unsent data is dropped whole (telemetry: latest
wins), so the byte stream stays framed.

Silent time (``BOARD_SILENCE``): on the wall clock the board server adds to :attr:`TruthStream.silent_s`
each gap between two commands from the firmware longer than its silence threshold
(:func:`virtual_board.server.silence_threshold_s`, 2 ms at ticks of 500 Hz and faster), less
the 1 ms the firmware keeps between commands (half the threshold), and at most the board's
watchdog timeout (a firmware silent longer is gone, not starved); the gap in progress counts
too, so that a judge whose deadline falls inside a long gap knows it. A firmware on the wall
clock sends at least one command a tick and refreshes an unchanged drive every 1 ms, so a longer gap means
that the firmware, or the board itself (its arrivals queue meanwhile), got no CPU: time in
which the emulated controller was not there to control, which a microcontroller never loses.
The stage meanwhile does what it was last told, as a real one would: stepping on to the end
of a lease, then parked, or held at a DC level. A wall-clock judge extends a segment's
timeout by the silent time within it (:func:`host.sim.truth.judge_move`), as the lock-step
judge adds the stalls it injects. Lock-step boards send 0: their time moves with ADVANCE.
"""

from __future__ import annotations

import contextlib
import select
import socket

from protocol.errors import EncodeError, LinkError, ProtocolError
from protocol.links.stream import SocketLink
from protocol.links.tcp import TcpServer
from protocol.messages import Role
from protocol.peer import Peer
from virtual_board.board import VirtualBoard

__all__ = ["TruthStream", "DEFAULT_PERIOD_S", "MAX_PENDING_BYTES"]

#: default period of BOARD_TRUTH in board time (s): every sample of a 2 kHz firmware, every
#: 10th of a 20 kHz one; fine enough for a settle time, light enough for a Python judge
DEFAULT_PERIOD_S = 0.5e-3
#: unsent bytes kept for a slow observer (~4 s of 12-byte frames at 2 kHz)
MAX_PENDING_BYTES = 1 << 16
#: u32 microseconds wrap
_US_WRAP = 1 << 32
#: board times are floats made from integer ns: an instant due on a period boundary must not
#: miss it by a rounding (s)
_EARLY_S = 1e-9


class _ObserverLink(SocketLink):
    """A :class:`SocketLink` whose writes never block: whole frames queue, the overflow is
    dropped (counted in :attr:`dropped_frames`)."""

    def __init__(self, sock: socket.socket) -> None:
        super().__init__(sock, "observer:{}:{}".format(*sock.getpeername()[:2]))
        # a small kernel queue too: seconds of stale truth help no judge (latest wins)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, MAX_PENDING_BYTES)
        self._pending = bytearray()
        self.dropped_frames = 0

    def _write(self, data: bytes) -> None:
        # ``data`` is one whole frame (StreamLink sends one frame per call); bytes of a frame
        # already partly written stay queued, so what reaches the socket is always framed
        if len(self._pending) + len(data) > MAX_PENDING_BYTES:
            self.dropped_frames += 1
        else:
            self._pending += data
        self.flush()

    def flush(self) -> None:
        """Write what the socket takes now (raises OSError if the observer is gone)."""
        if self._pending:
            try:
                n = self.sock.send(self._pending)
            except BlockingIOError:
                return
            del self._pending[:n]


class TruthStream:
    """The observer port (see the module docstring). Close it when done."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, period_s: float = DEFAULT_PERIOD_S,
                 node_id: int = 0) -> None:
        if not 0.0 < period_s <= 1.0:
            raise ValueError(f"truth period {period_s!r} s outside (0, 1]")
        self.period_s = period_s
        self.node_id = node_id
        self._server = TcpServer(host, port)
        self._link: _ObserverLink | None = None
        self._peer: Peer | None = None
        #: the newest connection that has not identified itself yet
        self._candidate: tuple[_ObserverLink, Peer] | None = None
        self._next_t = -1.0  # board time (s) of the next sample; the first offer sends
        #: board time (s) the link was silent past its threshold since this port opened (the
        #: board server adds to it; module docstring, "Silent time")
        self.silent_s = 0.0
        self._silent_sent = -1.0  # the total last sent in BOARD_SILENCE (-1: none to this observer yet)
        self.sent = 0
        """BOARD_TRUTH frames sent to observers (including the ones a slow observer's
        queue dropped: :attr:`dropped_frames`)."""

    @property
    def url(self) -> str:
        """``socket://127.0.0.1:PORT``: what an observer opens."""
        return self._server.url

    @property
    def connected(self) -> bool:
        """An observer is connected and has identified itself."""
        return self._peer is not None and self._peer.peer_identity is not None

    def offer(self, board: VirtualBoard, silent_s: float | None = None) -> None:
        """Called at each instant the board was integrated to (each ADVANCE): when a period
        of board time has passed, service the port and send one sample. ``silent_s``: the
        silent time to report (s; None: :attr:`silent_s`, the gaps that have ended)."""
        t = board.t_s
        due = self._next_t
        if t < due - _EARLY_S:
            return
        # on the period grid, so that jittered ticks (wall clock) neither skip samples nor
        # drift; after a quiet spell longer than a period, from now (no catch-up burst)
        due += self.period_s
        self._next_t = due if due > t else t + self.period_s
        self.service()
        peer = self._peer
        if peer is None or peer.peer_identity is None:
            return  # no observer, or it has not identified itself (yet)
        position = board.contact.w + board.plant.x_sub()  # = VirtualBoard.sample().position_m
        try:
            us = round(t * 1e6) % _US_WRAP
            silent = self.silent_s if silent_s is None else silent_s
            if silent != self._silent_sent:
                peer.send("BOARD_SILENCE", time_us=us, silent_us=round(silent * 1e6) % _US_WRAP)
                self._silent_sent = silent
            peer.send("BOARD_TRUTH", time_us=us, position=position)
        except EncodeError:
            return  # beyond the field's +-0.2 m: nothing a stage here can reach
        except LinkError:
            self._drop()
            return
        self.sent += 1

    def service(self) -> None:
        """Accept a new connection, answer what it sent (IDENTIFY), flush queued frames;
        never waits. A new connection is a *candidate* until it identifies itself; only then
        does it replace the observer (so a connection that sends junk, or nothing, never
        cuts a judge off its truth)."""
        watch: list[socket.socket] = [self._server.sock]
        link, cand = self._link, self._candidate
        if link is not None:
            watch.append(link.sock)
        if cand is not None:
            watch.append(cand[0].sock)
        try:
            readable, _, _ = select.select(watch, [], [], 0.0)
        except (OSError, ValueError):  # a socket closed under us
            self._drop()
            self._drop_candidate()
            return
        if self._server.sock in readable:
            self._accept()
        if cand is not None and cand is self._candidate and cand[0].sock in readable:
            try:
                # bounded to one message or one read (4 KB), ~0.1-0.3 ms here: a candidate that
                # floods the port gets ~8 MB/s at a 2 kHz tick; four a call took 2-4 ms and
                # held the board ~5x behind its sample clock
                cand[1].pump(max_messages=1)
            except (ProtocolError, OSError):
                self._drop_candidate()
            else:
                if cand[1].peer_identity is not None:  # it identified: it is the observer now
                    self._drop()
                    self._link, self._peer = cand
                    self._candidate = None
                    self._silent_sent = -1.0  # its first BOARD_TRUTH comes with the total so far
                    return
        if link is None:
            return
        try:
            link.flush()
            if link.sock in readable:
                assert self._peer is not None
                self._peer.pump(max_messages=4)
        except (ProtocolError, OSError):  # the observer went away (LinkError is both)
            self._drop()

    def _accept(self) -> None:
        try:
            conn, _ = self._server.sock.accept()
        except OSError:
            return
        self._drop_candidate()  # the newest candidate wins; the observer stays until it identifies
        try:
            link = _ObserverLink(conn)
        except OSError:  # it hung up before we could ask who it is
            conn.close()
            return
        self._candidate = (link, Peer(link, role=Role.BOARD, node_id=self.node_id))

    def _drop(self) -> None:
        if self._peer is not None:
            with contextlib.suppress(OSError):
                self._peer.close()
        self._peer = None
        self._link = None

    def _drop_candidate(self) -> None:
        if self._candidate is not None:
            with contextlib.suppress(OSError):
                self._candidate[1].close()
        self._candidate = None

    @property
    def dropped_frames(self) -> int:
        """Frames the present observer did not read in time (dropped, not queued)."""
        return self._link.dropped_frames if self._link is not None else 0

    def close(self) -> None:
        """Close the observer's link and the listening socket (idempotent)."""
        self._drop()
        self._drop_candidate()
        self._server.close()

    def __enter__(self) -> TruthStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
