"""The virtual board on a link: the protocol's board side (SPEC §2.5, PROTOCOL.md).

:class:`BoardServer` answers the firmware's messages with a :class:`VirtualBoard`:
DRIVE_DC / DRIVE_SAWTOOTH (stream), DRIVE_STOP and CLEAR_BOARD_FAULT (commands),
ADVANCE -> BOARD_SAMPLE and GET_BOARD_STATUS -> BOARD_STATUS + BOARD_COUNTERS + BOARD_INDEX (requests). Every valid
message feeds the board's link watchdog. It sends a HEARTBEAT every 100 ms of board time.

Two time bases, chosen at construction, never inside the physics:

* lock-step (``clock=None``): board time moves only on ADVANCE, to the instant it names
  (the firmware's virtual clock): bit-for-bit deterministic for a seed;
* wall clock (``clock`` given, seconds): before any message is applied the board is
  integrated to ``clock()``, ADVANCE samples at ``clock()`` and ignores its time field,
  and :meth:`BoardServer.housekeeping` keeps integrating while the link is quiet so the
  watchdog fires on time. Real scheduling jitter then reaches the plant.

Streamed samples (wall clock only, ``sample_hz`` > 0): the board samples the interferometer
on its own fixed sample clock, as a real driver board does, and sends each sample as an
unrequested BOARD_SAMPLE (seq: a free-running sample counter) once a firmware has
identified itself on the link; the firmware uses the newest it holds and never waits on a
round trip (SPEC §2.5). A sample instant that passed while the board was descheduled is
skipped and counted (``samples_skipped``), never sent late in a burst; a sample the reader
has not drained (more than :data:`STREAM_BACKLOG_BYTES` unread on a pty) is dropped and
counted (``samples_dropped``): a stalled firmware costs itself stale samples, never the
board its sample clock. ADVANCE is still answered (a sample at the present instant), and it
ends the stream until the next IDENTIFY: a firmware that asks for each sample itself
(``firmware --board-io advance``) gets no unrequested ones beside its replies.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from protocol.enums import ErrorCode
from protocol.errors import NackError
from protocol.links.base import Link
from protocol.messages import BY_NAME, Message, Role, make
from protocol.peer import Handler, HandlerResult, Peer
from virtual_board.board import DriveRefused, VirtualBoard
from virtual_board.observer import TruthStream

__all__ = ["BoardServer", "HEARTBEAT_S", "STREAM_BACKLOG_BYTES", "MAX_SAMPLE_HZ", "silence_threshold_s",
           "SILENCE_MIN_S", "SILENCE_SAMPLE_PERIODS"]

#: the board's HEARTBEAT period (s of board time), as the firmware's default
HEARTBEAT_S = 0.1
_BOARD_SAMPLE = BY_NAME["BOARD_SAMPLE"]
#: streamed samples are dropped while more than this many bytes wait unread on a pty
#: (about 70 samples: a bounded queue, so a stalled reader finds fresh samples when it returns)
STREAM_BACKLOG_BYTES = 1024
#: arrivals handled before each due sample at most (the firmware sends one drive a tick; the
#: bound keeps a flooding link from holding the sample clock in turn)
_DRAIN_MAX = 8
#: highest streamed sample rate (Hz): what one Python board process can integrate and send
MAX_SAMPLE_HZ = 20_000.0
#: a gap between firmware commands up to this long is not silence (s): twice the 1 ms refresh
#: of an unchanged drive (PROTOCOL.md "Board link"), so a tick's jitter never counts
SILENCE_MIN_S = 2e-3
#: ... nor one up to this many periods of the board's sample clock (a firmware ticking slower
#: than 1 kHz sends once a tick)
SILENCE_SAMPLE_PERIODS = 4


def _refused(name: str, exc: ValueError) -> NackError:
    """A value the board refuses (e.g. a rise fraction): NACK OUT_OF_RANGE, never half-applied."""
    return NackError(f"{name}: {exc}", ErrorCode.OUT_OF_RANGE, 0)


def silence_threshold_s(sample_hz: float) -> float:
    """The longest gap between two firmware commands that is not silence (s; BOARD_SILENCE,
    virtual_board/observer.py): twice the firmware's 1 ms drive refresh, or 4 periods of the
    board's sample clock (the firmware's tick, as ``up`` starts them: a slow tick sends once
    a tick), whichever is longer. A longer gap counts as silent but for half this (the
    interval the firmware keeps). ``sample_hz``: 0 for none."""
    return max(SILENCE_MIN_S, SILENCE_SAMPLE_PERIODS / sample_hz) if sample_hz > 0.0 else SILENCE_MIN_S


class BoardServer:
    """Serve ``board`` on ``link`` (see the module docstring)."""

    def __init__(
        self,
        board: VirtualBoard,
        link: Link[Any],
        *,
        clock: Callable[[], float] | None = None,
        node_id: int = 0,
        truth: TruthStream | None = None,
        sample_hz: float = 0.0,
    ) -> None:
        if not (sample_hz == 0.0 or 100.0 <= sample_hz <= MAX_SAMPLE_HZ):
            raise ValueError(f"sample_hz {sample_hz!r}: 0 (no stream) or in [100, {MAX_SAMPLE_HZ:g}] Hz")
        if sample_hz and clock is None:
            raise ValueError("streamed samples need the wall clock: in lock-step the firmware's ADVANCE is the sample clock")
        self.board = board
        self.clock = clock
        #: streamed sample rate (Hz, 0: samples only on ADVANCE)
        self.sample_hz = float(sample_hz)
        #: streamed samples sent, sample instants skipped (board descheduled), samples dropped (reader behind)
        self.samples_sent = 0
        self.samples_skipped = 0
        self.samples_dropped = 0
        self._sample_seq = 0
        self._backlog = getattr(link, "tx_backlog", None)  # unread bytes on the link, where it can tell
        self._no_stream_for: object = None  # the identity (session) that sent ADVANCE: no stream to it
        self.node_id = node_id
        #: the simulation-only observer port (virtual_board.observer), or None
        self.truth = truth
        self._silence_s = silence_threshold_s(self.sample_hz)
        self._heard_t: float | None = None  # board time of the last command (wall clock, with an observer)
        self.messages = 0
        self._pack_sample = BY_NAME["BOARD_SAMPLE"].pack  # positional: the reply of every tick
        #: one handler per firmware->board message (protocol.dispatch checks the coverage)
        self.handlers: dict[str, Handler] = {
            "DRIVE_DC": self._drive_dc,
            "DRIVE_SAWTOOTH": self._drive_sawtooth,
            "DRIVE_STOP": self._drive_stop,
            "CLEAR_BOARD_FAULT": self._clear_fault,
            "ADVANCE": self._advance,
            "GET_BOARD_STATUS": self._status,
        }
        if truth is not None:  # only then: the plain ADVANCE stays the lock-step hot path
            self.handlers["ADVANCE"] = self._advance_observed
        self.peer = Peer(link, role=Role.BOARD, node_id=node_id, handlers=self.handlers)
        self._next_heartbeat = 0.0  # board time of the next HEARTBEAT (s)

    @property
    def lockstep(self) -> bool:
        return self.clock is None

    def _catch_up(self) -> None:
        if self.clock is not None:
            now = self.clock()
            if now > self.board.t_s:
                self.board.advance_to(now)

    def _arrived(self) -> VirtualBoard:
        """Every valid message: integrate to now (wall clock) and feed the link watchdog."""
        board = self.board
        if self.clock is not None:
            self._catch_up()
            truth = self.truth
            if truth is not None:  # the silent time (virtual_board/observer.py)
                truth.silent_s += self._silent_gap()
                self._heard_t = board.t_s
        board.note_command()
        self.messages += 1
        return board

    # ------------------------------------------------------------------ handlers
    def _drive_dc(self, msg: Message) -> HandlerResult:
        v = msg.values
        try:
            self._arrived().drive_dc(v["volts"], v["ramp_time"])
        except ValueError as exc:
            raise _refused("DRIVE_DC", exc) from exc
        except DriveRefused as exc:
            raise NackError(str(exc), ErrorCode.FAULT_ACTIVE, 255) from exc
        return None

    def _drive_sawtooth(self, msg: Message) -> HandlerResult:
        v = msg.values
        try:
            self._arrived().drive_sawtooth(v["amplitude"], v["frequency"], v["rise_fraction"],
                                           int(v["lease_end"]) if v["leased"] else None)
        except ValueError as exc:
            raise _refused("DRIVE_SAWTOOTH", exc) from exc
        except DriveRefused as exc:
            raise NackError(str(exc), ErrorCode.FAULT_ACTIVE, 255) from exc
        return None

    def _drive_stop(self, msg: Message) -> HandlerResult:
        try:
            self._arrived().drive_stop(float(msg.values["ramp_rate"]))
        except ValueError as exc:
            raise _refused("DRIVE_STOP", exc) from exc
        return None

    def _clear_fault(self, msg: Message) -> HandlerResult:
        self._arrived().clear_faults()
        return None

    def _advance(self, msg: Message) -> HandlerResult:
        if self.sample_hz:
            self._no_stream_for = self.peer.peer_identity
        if self.clock is None:  # lock-step: the firmware's clock says where board time is
            self.messages += 1
            t_s = msg.values["time_ns"] * 1e-9
            try:  # note_command, advance_to, read: one call (refuses going back in time)
                counts, valid, volts, periods, generator, faults = self.board.advance_read(t_s)
            except ValueError as exc:
                raise NackError(f"ADVANCE into the past: {exc}", ErrorCode.OUT_OF_RANGE, 0) from exc
        else:
            board = self._arrived()
            t_s = board.t_s
            counts, valid, volts, periods, generator, faults = board.read()
        if t_s >= self._next_heartbeat:  # (the board is at t_s; a heartbeat reads, never draws)
            self._heartbeat()
        values, payload = self._sample(counts, valid, volts, periods, generator, faults)
        # the reply already echoes the request's seq and carries our node: sent as it is
        return Message("BOARD_SAMPLE", values, msg.seq, self.node_id, payload)

    def _sample(self, counts: int, valid: bool, volts: float, periods: int, generator: int,
                faults: int) -> tuple[dict[str, Any], bytes]:
        """BOARD_SAMPLE's values and payload from one reading (ADVANCE's reply and the stream)."""
        if not -160.0 <= volts <= 160.0:  # the field's range (the amplifier never leaves +-150 V)
            volts = max(-160.0, min(160.0, volts))
        periods &= 0xFF
        index = self.board.index.crossings & 1 == 1  # the index bit: toggles at each crossing of the mark
        return ({"counts": counts, "voltage": volts, "periods": periods, "valid": valid, "generator": generator,
                 "faults": faults, "index": index},
                self._pack_sample(counts, volts, periods, valid, generator, faults, index))

    def _status(self, msg: Message) -> HandlerResult:
        board = self._arrived()
        st = board.status()
        board.clear_clamped()
        return [make("BOARD_STATUS", mode=st.mode, faults=st.faults, clamp_count=st.clamp_count & 0xFFFF,
                     generator=st.generator),
                make("BOARD_COUNTERS", slip_count=st.slip_events & 0xFFFFFFFF,
                     period_count=st.periods & 0xFFFFFFFF),
                self._index_reply(board)]

    @staticmethod
    def _index_reply(board: VirtualBoard) -> Message:
        """BOARD_INDEX: the mark's crossing counter and the count latched at the last crossing."""
        crossings, latched = board.index_state()
        return make("BOARD_INDEX", crossings=crossings & 0xFFFFFFFF, latched=latched)

    def _silent_gap(self) -> float:
        """The silent time of the gap since the last command, up to now (s): the whole gap
        but the interval the firmware keeps (half the threshold: its 1 ms refresh, or two
        periods of a slow tick) once it is longer than the threshold, and never more than
        the board's watchdog timeout (1 s with the watchdog off): a firmware silent that
        long is gone, not starved, and a judge must not wait for it forever."""
        last = self._heard_t
        if last is None:
            return 0.0
        gap = self.board.t_s - last
        if gap <= self._silence_s:
            return 0.0
        cap = self.board.config.watchdog_timeout_s or 1.0
        return (gap if gap < cap else cap) - 0.5 * self._silence_s

    def _offer_truth(self) -> None:
        """Offer the ground truth at the board's present instant on the wall clock, with the
        silent time so far (the gap in progress included: a judge's deadline may fall inside it)."""
        truth = self.truth
        if truth is not None:
            truth.offer(self.board, truth.silent_s + self._silent_gap())

    def _advance_observed(self, msg: Message) -> HandlerResult:
        """ADVANCE with an observer port: the sample, then the ground truth offered at the
        same board instant (the instants the firmware samples the board; no noise draw)."""
        reply = self._advance(msg)
        assert self.truth is not None
        self.truth.offer(self.board)
        return reply

    def housekeeping(self) -> None:
        """Integrate to the present (wall-clock mode): lets the watchdog act on a quiet link,
        and keeps the ground truth flowing to an observer while no ADVANCE comes (a dead or
        stopped firmware: what the stage does alone is what a fault test judges)."""
        self._catch_up()
        if self.clock is not None:
            self._offer_truth()
        if self.board.t_s >= self._next_heartbeat:
            self._heartbeat()

    def _heartbeat(self) -> None:
        """HEARTBEAT every :data:`HEARTBEAT_S` of board time (in lock-step from ADVANCE, on
        the wall clock from :meth:`housekeeping`): uptime, BoardMode, BoardFault bits."""
        board = self.board
        t = board.t_s
        self._next_heartbeat = t + HEARTBEAT_S
        self.peer.send("HEARTBEAT", uptime=min(t, 4294967.295), mode=int(board.amplifier.mode),
                       flags=board.status().faults & 0xFFFF)

    def serve(self, stop: Callable[[], bool], *, poll_s: float = 0.005) -> None:
        """Serve until ``stop()`` is true: dispatch arrivals, integrate between them, and
        stream samples on the sample clock if ``sample_hz`` is set."""
        if self.sample_hz:
            self._serve_streaming(stop, poll_s)
            return
        while not stop():
            self.peer.poll(poll_s)
            self.housekeeping()

    def _serve_streaming(self, stop: Callable[[], bool], poll_s: float) -> None:
        assert self.clock is not None
        clock, poll = self.clock, self.peer.poll
        period = 1.0 / self.sample_hz
        origin = clock()
        k = 1  # index of the next sample instant, origin + k * period
        while not stop():
            ident = self.peer.peer_identity
            if ident is None or ident is self._no_stream_for:  # nobody to stream to: serve as usual
                poll(poll_s)
                self.housekeeping()
                origin, k = clock(), 1
                continue
            due = origin + k * period
            wait = due - clock()
            if wait > 0.0:
                poll(min(wait, poll_s))  # returns at the first arrival: drives act at once
                continue
            # a sample is due: what has arrived acts first. A board behind its sample clock
            # (a flooded observer port, a busy machine) reaches this branch on every pass;
            # without this it streamed on and left its drives unread until its own watchdog
            # tripped (210-300 ms without one at 2 kHz, test_fault_matrix's garbage test)
            self.peer.pump(_DRAIN_MAX)
            self._catch_up()
            self._stream_sample()
            now = self.board.t_s
            # the next instant on the grid after now: instants that passed are skipped, never burst
            nxt = int((now - origin) / period) + 1
            if nxt > k + 1:
                self.samples_skipped += nxt - k - 1
            k = max(k + 1, nxt)
            self._offer_truth()
            if now >= self._next_heartbeat:
                self._heartbeat()

    def _stream_sample(self) -> None:
        """Send the sample at the board's present instant, unless the reader is behind."""
        ident = self.peer.peer_identity
        if ident is None or ident is self._no_stream_for:
            return  # no firmware has identified itself, or it asks for its samples (ADVANCE)
        backlog = self._backlog
        if backlog is not None and backlog() > STREAM_BACKLOG_BYTES:
            self.samples_dropped += 1
            return
        values, payload = self._sample(*self.board.read())
        self._sample_seq = seq = (self._sample_seq + 1) & 0xFF
        self.peer.link.send_encoded(_BOARD_SAMPLE, values, seq, self.node_id, payload)
        self.samples_sent += 1

    def close(self) -> None:
        self.peer.close()


def wall_clock() -> Callable[[], float]:
    """A board clock: monotonic seconds since this call."""
    t0 = time.monotonic()
    return lambda: time.monotonic() - t0
