"""The judge across processes: the board's ground truth over its observer port, SPEC §6.

Closed-loop figures are computed on the board's true body position, never on the
interferometer the controller sees. In one process the judge reads the board object
(:mod:`host.sim.lockstep`); when board, firmware and host are OS processes
(:class:`host.stack.processes.Stack`, ``stickslip up``) it connects a :class:`TruthClient`
to the board's simulation-only observer port (:mod:`virtual_board.observer`), which streams
``BOARD_TRUTH`` (board time, true position at 0.1 nm) every 0.5 ms of board time.
:func:`judge_move` then feeds that stream to the one judge, :class:`~host.sim.metrics.SegmentTracker`.

Frames: BOARD_TRUTH is the true position relative to the power-up position (the frame of the
raw interferometer and of a firmware that has not referenced). The board advertises its
power-up position and reference mark (``BOARD_READY ... powerup_m= mark_m=``, stage frame),
from which :func:`virtual_board.index.frame_origins` gives the other named frames; pass them
as ``origins`` and judge in ``frame="mark"`` a firmware that has referenced (its zero is the
mark). The default frame stays ``powerup``.

Time base: samples carry board time (the firmware's virtual clock in lock-step, the board's
monotonic clock on the wall clock), and so does every figure. SPEC §6 counts a settle time
from the setpoint change, and a segment starts at the latest board instant that cannot be
after it:

* on the wall clock (``TruthClient(..., wall_clock=True)``), the instant the client began
  the command, mapped onto board time. Board and host read the same CLOCK_MONOTONIC, so
  board time = host time - a constant offset; the client takes the offset as the smallest
  (arrival - board time) of every sample it received, which is the true offset plus the
  link's smallest latency (~50 us on loopback). The mapped instant is therefore early by
  that latency, never late, and never before the newest sample drained first;
* otherwise (lock-step, where board time is not the host's clock), the board time of the
  newest sample drained just before the command is sent: early by up to one stream period
  (0.5 ms) plus the link latency.

Either way a settle time is over-estimated, never under-estimated: the judge errs against
the controller, never for it. ``TruthClient.start_lead_s`` keeps how far the last segment's
start lay after that newest sample, so a caller can give the older, more conservative figure
too (``stickslip bench`` does).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

from host.sim.metrics import DEFAULT_DWELL_S, DEFAULT_WINDOW_M, SegmentTracker, TargetResult
from protocol.errors import LinkError, ProtocolError
from protocol.links import Link, open_link
from protocol.messages import Message, Role
from protocol.peer import Peer
from virtual_board.index import TRUTH_FRAMES

__all__ = ["TruthSample", "TruthClient", "TruthError", "judge_move"]

_US_WRAP = 1 << 32


class TruthError(RuntimeError):
    """No ground truth: the observer port does not answer, or its stream went silent."""


class TruthSample(NamedTuple):
    """One BOARD_TRUTH: board time (s, unwrapped), true body position (m), and the link's
    silent time so far (s, unwrapped; the newest BOARD_SILENCE: board time the firmware's
    commands were missing past the board's threshold, virtual_board/observer.py; 0 in
    lock-step)."""

    t_s: float
    position_m: float
    silent_s: float = 0.0


class TruthClient:
    """An observer on the board's observer port ``url`` (``socket://127.0.0.1:PORT``), or
    on an open ``link`` (tests).

    Connects and identifies itself (IDENTIFY, role host; the board must answer as a board);
    raises :class:`TruthError` if it cannot. Use it as a context manager, or close it.
    ``origins``: each named frame's origin in the power-up frame (m,
    :func:`virtual_board.index.frame_origins`; :attr:`host.stack.processes.Stack.truth_origins`);
    without it only ``powerup`` is known. ``wall_clock``: the board runs on the wall clock,
    its time being ``clock()`` (CLOCK_MONOTONIC, s) less a constant, as a board process of a
    :class:`~host.stack.processes.Stack` without ``lockstep`` does; only then
    :meth:`board_time` maps an instant of ``clock`` onto board time (module docstring).
    """

    def __init__(self, url: str | None = None, *, link: Link[Any] | None = None, timeout_s: float = 0.5,
                 retries: int = 5, origins: Mapping[str, float] | None = None, wall_clock: bool = False,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if (url is None) == (link is None):
            raise ValueError("give exactly one of url or link")
        self.url = url or (link.name if link is not None else "")
        #: origin of each known frame in the power-up frame (m)
        self.origins: dict[str, float] = {"powerup": 0.0, **(origins or {})}
        unknown = sorted(set(self.origins) - set(TRUTH_FRAMES))
        if unknown:
            raise ValueError(f"unknown truth frame(s) {', '.join(unknown)} (known: {', '.join(TRUTH_FRAMES)})")
        self._pending: list[TruthSample] = []
        self.latest: TruthSample | None = None
        """The newest sample received (None before the first)."""
        self.received = 0
        self._wrap = 0
        self._last_us = -1
        self._silent_wrap = 0
        self._last_silent_us = 0
        self._silent_s = 0.0  # the newest BOARD_SILENCE total, unwrapped (s)
        self.wall_clock = wall_clock
        self.clock = clock  #: the host clock board time is mapped from (s)
        # smallest (arrival on clock - board time) seen (s): clock's offset plus the least latency
        self._lag_min = math.inf
        #: how far the last judged segment's start lay after the newest sample drained before
        #: its command (s; 0 when it started at that sample): the judge's start, module docstring
        self.start_lead_s = 0.0
        if link is None:
            try:
                link = open_link(self.url)
            except (ProtocolError, ValueError, OSError) as exc:
                raise TruthError(f"cannot open the board's observer port {url!r}: {exc}") from exc
        #: the observer role's handlers (protocol.dispatch checks the coverage)
        self.handlers = {"BOARD_TRUTH": self._on_truth, "BOARD_SILENCE": self._on_silence}
        self.peer = Peer(link, role=Role.HOST, handlers=self.handlers)
        try:
            # the board answers between its firmware's ticks: allow for a slow start-up
            self.peer.handshake(timeout=timeout_s, retries=retries, expected_role=Role.BOARD)
        except (ProtocolError, OSError) as exc:
            self.peer.close()
            raise TruthError(f"no board identified itself on {self.url!r}: {exc}") from exc

    def _on_silence(self, msg: Message) -> None:
        silent = msg.values["silent_us"]
        if silent < self._last_silent_us:  # u32 microseconds wrapped
            self._silent_wrap += _US_WRAP
        self._last_silent_us = silent
        self._silent_s = (silent + self._silent_wrap) * 1e-6

    def _on_truth(self, msg: Message) -> None:
        us = msg.values["time_us"]
        if us < self._last_us:  # u32 microseconds wrapped (every 71.6 min)
            self._wrap += _US_WRAP
        self._last_us = us
        sample = TruthSample((us + self._wrap) * 1e-6, msg.values["position"], self._silent_s)
        if self.wall_clock:
            lag = self.clock() - sample.t_s
            if lag < self._lag_min:
                self._lag_min = lag
        self._pending.append(sample)
        self.latest = sample
        self.received += 1

    def poll(self, timeout_s: float = 0.0) -> list[TruthSample]:
        """The samples that arrived since the last call, in order (waiting up to
        ``timeout_s`` for the first if there are none). Raises :class:`TruthError` if the
        link failed."""
        try:
            if timeout_s > 0.0 and not self._pending:
                self.peer.serve(timeout_s, stop=lambda: bool(self._pending))
            self.peer.pump()
        except (LinkError, OSError) as exc:
            raise TruthError(f"observer link {self.url!r} failed: {exc}") from exc
        out, self._pending = self._pending, []
        return out

    def board_time(self, t_s: float) -> float | None:
        """The board time (s) of the instant ``t_s`` of this client's clock, early by the
        link's smallest latency, never late; None unless ``wall_clock`` and a sample has arrived."""
        if not self.wall_clock or self._lag_min == math.inf:
            return None
        return t_s - self._lag_min

    @property
    def silent_s(self) -> float:
        """The link's silent time up to the newest sample (s; 0 before the first): what a
        judge extended its timeouts by is this after a segment less this before it."""
        return self.latest.silent_s if self.latest is not None else 0.0

    def origin(self, frame: str) -> float:
        """The origin of ``frame`` in the power-up frame (m): a position in ``frame`` is the
        sample's minus this. Raises ValueError for a frame this client was not given."""
        if frame not in self.origins:
            raise ValueError(f"truth frame {frame!r} not known here (known: {', '.join(sorted(self.origins))}; "
                             f"pass origins=)")
        return self.origins[frame]

    def close(self) -> None:
        """Close the link (idempotent)."""
        self.peer.close()

    def __enter__(self) -> TruthClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def judge_move(
    truth: TruthClient,
    command: Callable[[], Any],
    target_m: float,
    *,
    window_m: float = DEFAULT_WINDOW_M,
    dwell_s: float = DEFAULT_DWELL_S,
    poll_s: float = 0.002,
    stall_s: float = 2.0,
    on_poll: Callable[[], None] | None = None,
    frame: str = "powerup",
) -> TargetResult:
    """Judge one setpoint change on the ground truth, SPEC §6.

    Drains the stream, takes the start position from the newest sample, calls ``command()``
    (which sends the setpoint; an exception it raises propagates, and nothing is judged),
    starts the segment at the instant the call began (mapped onto board time on the wall
    clock, else at that sample; module docstring), then feeds every later sample to a
    :class:`SegmentTracker` until the
    segment ends: settled within ``window_m`` (m) for ``dwell_s`` (s), or its timeout
    2 d / v_max + 50 ms of board time, extended by the link's silent time since the segment
    began (``TruthSample.silent_s``: board time in which the firmware's commands were missing,
    the firmware or the board without a CPU; virtual_board/observer.py), as the lock-step
    judge adds the stalls it injects. What the extension was is :attr:`TruthClient.silent_s`
    after the call less before it. ``on_poll()`` runs between polls (every ``poll_s``
    s of wall time: telemetry, the firmware's status). Raises :class:`TruthError` if no
    sample of the segment (none from before its start) arrives for ``stall_s`` s of wall
    time (a stopped board or firmware: board time stands still, so the segment would never
    time out). ``frame``: the frame ``target_m`` is
    in (``powerup``, the default: an unreferenced firmware's; ``mark``: a referenced one's;
    :meth:`TruthClient.origin`).
    """
    offset = truth.origin(frame)
    truth.poll()
    start = truth.latest
    if start is None:
        first = truth.poll(stall_s)
        if not first:
            raise TruthError(f"no ground truth from {truth.url!r} within {stall_s:g} s")
        start = first[-1]
    began = truth.board_time(truth.clock())
    command()
    # the segment starts at the setpoint change (SPEC §6), never after it and never before
    # the sample its start position is from; samples older than that start precede it
    t0 = start.t_s if began is None or began < start.t_s else began
    truth.start_lead_s = t0 - start.t_s
    tracker = SegmentTracker(t0, start.position_m - offset, target_m, window_m=window_m, dwell_s=dwell_s)
    timeout, silent0 = tracker.timeout, start.silent_s
    heard = time.monotonic()
    while True:
        samples = truth.poll()
        now = time.monotonic()
        fed = False  # a sample of the segment arrived (one from before its start is none)
        for s in samples:
            if s.t_s < t0:
                continue
            fed = True
            tracker.timeout = timeout + (s.silent_s - silent0)
            if tracker.update(s.t_s, s.position_m - offset):
                return tracker.result()
        if fed:
            heard = now
        elif now - heard > stall_s:
            raise TruthError(f"ground truth from {truth.url!r} silent for {stall_s:g} s "
                             f"(board time {tracker.t0:.6f} s + {(truth.latest or start).t_s - tracker.t0:.3f} s)")
        if on_poll is not None:
            on_poll()
        time.sleep(poll_s)
