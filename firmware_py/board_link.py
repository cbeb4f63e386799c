"""A :class:`~firmware_py.board_port.BoardPort` that speaks the protocol over a link.

Each tick sends the drive as a stream message (DRIVE_DC / DRIVE_SAWTOOTH: latest wins) or
the acknowledged DRIVE_STOP command, then the ADVANCE request whose BOARD_SAMPLE reply is
the tick's sample. A drive is sent when it changes (the firmware builds a new one) and an
unchanged one (the same object: the firmware reuses it) is refreshed every ``refresh_s``
(1 ms by default), so a long coarse move at a constant command, or a hold at 0 V, costs no
frame per tick while the board still hears it well within its watchdog and lease. Every
repeat would be a no-op on the board: sawtooth parameters latch at period boundaries and a
stop is a state. A missing reply surfaces as ``TimeoutError``,
which the firmware's board watchdog counts. The 8-bit period counter of BOARD_SAMPLE is
unwrapped into a running count here; because a scheduling stall on a wall-clock link can
hide whole wraps (256 periods are 26 ms of a 10 kHz sawtooth), the count is re-anchored on
BOARD_COUNTERS' 32-bit counter after any gap over 5 ms, every 100 ms and when the firmware
asks (:meth:`LinkBoardPort.resync`, at its phase changes). The same read refreshes the
board's running slip count, which is not on the sample (a real board cannot sense slips).
"""

from __future__ import annotations

import contextlib

from firmware_py.board_port import BoardPort, BoardSample, Drive, DriveDC, DriveSawtooth, DriveStop
from protocol.enums import BoardFault, ErrorCode
from protocol.errors import LinkError, LinkTimeout, NackError, SchemaMismatch
from protocol.messages import Message, Role, spec
from protocol.peer import Handler, HandlerResult, Peer

__all__ = ["LinkBoardPort", "StreamBoardPort"]

#: a longer gap between two samples may hide a wrap of the 8-bit period counter (s)
_MAX_UNWRAP_GAP_S = 5e-3
#: re-anchor on the 32-bit counter at least this often (s)
_ANCHOR_S = 0.1
#: the per-tick request, and its generated positional encoder (range checks included)
_ADVANCE = spec("ADVANCE")
_pack_advance = _ADVANCE.pack


def _send_stream_drive(peer: Peer, drive: DriveDC | DriveSawtooth) -> None:
    """Send a DC or sawtooth drive as its stream message (latest wins), clamped into the
    fields' ranges (the firmware's own limits are tighter) and with the drive's own lease."""
    if type(drive) is DriveDC:
        peer.send("DRIVE_DC", volts=max(-300.0, min(300.0, drive.volts)),
                  ramp_time=min(1.0, max(0.0, drive.ramp_s)))
    else:
        assert isinstance(drive, DriveSawtooth)
        peer.send("DRIVE_SAWTOOTH", amplitude=max(-300.0, min(300.0, drive.amplitude_v)),
                  frequency=min(50_000.0, max(0.0, drive.frequency_hz)),
                  rise_fraction=drive.rise_fraction, leased=drive.lease_end is not None,
                  lease_end=(drive.lease_end or 0) & 0x7F)


class LinkBoardPort(BoardPort):
    """The board behind ``peer`` (a commander-side :class:`protocol.peer.Peer`).

    ``timeout_s``: how long one ADVANCE may take before it is repeated; ``retries``: how
    often. Lock-step in-process links answer at once; serial links within a tick.
    """

    def __init__(self, peer: Peer, *, timeout_s: float = 0.02, retries: int = 1, refresh_s: float = 1e-3) -> None:
        if not refresh_s >= 0.0:
            raise ValueError(f"refresh_s {refresh_s!r} must be >= 0")
        self.peer = peer
        self.timeout_s = timeout_s
        self.retries = retries
        #: an unchanged drive is re-sent after this long (s; 0 = every exchange)
        self.refresh_s = float(refresh_s)
        self._sent: Drive | None = None  # the drive last sent, and when
        self._sent_t = -1.0
        #: drives sent and unchanged drives not re-sent (refresh pending), for tests and stats
        self.drives_sent = 0
        self.drives_skipped = 0
        #: handshakes repeated after the board refused us with SCHEMA_MISMATCH
        self.reidentified = 0
        self._periods = 0  # running period count, unwrapped
        self._period_raw: int | None = None  # the last sample's 8-bit count
        self._slips = 0  # the board's slip count at the last anchor
        self._t_prev: float | None = None
        self._t_anchor = -1.0
        self._resync = False
        self._clear_pending = False
        self._index: tuple[int, int] | None = None  # BOARD_INDEX at the last anchor
        #: the board's last HEARTBEAT: (uptime s, BoardMode value, BoardFault bits), None before
        self.board_heartbeat: tuple[float, int, int] | None = None
        #: one handler per board->firmware message the Peer does not consume itself
        #: (BOARD_SAMPLE, BOARD_STATUS and BOARD_COUNTERS are the replies its requests collect)
        self.handlers: dict[str, Handler] = {"HEARTBEAT": self._on_heartbeat}
        peer.register(self.handlers)

    def _on_heartbeat(self, msg: Message) -> HandlerResult:
        v = msg.values
        self.board_heartbeat = (v["uptime"], v["mode"], v["flags"])
        return None

    def handshake(self, timeout_s: float = 0.5) -> None:
        """Check the board's identity and schema (raises ``SchemaMismatch``)."""
        self.peer.handshake(timeout=timeout_s, expected_role=Role.BOARD)

    def exchange(self, t_s: float, drive: Drive | None) -> BoardSample:
        peer = self.peer
        try:
            # values are clamped to the wire's ranges (wider than anything the firmware
            # commands: the board clamps to +-150 V and counts)
            kind: type | None = type(drive)
            if drive is self._sent and t_s - self._sent_t < self.refresh_s:
                kind = None  # unchanged and recently sent: the board has it
                self.drives_skipped += 1
            if kind is DriveDC or kind is DriveSawtooth:
                assert isinstance(drive, (DriveDC, DriveSawtooth))
                _send_stream_drive(peer, drive)
            elif kind is DriveStop:
                assert isinstance(drive, DriveStop)
                peer.command("DRIVE_STOP", timeout=max(self.timeout_s * (self.retries + 1), 0.05),
                             ramp_rate=int(min(1e8, max(1.0, drive.ramp_rate_v_per_s))))
            if kind is not None and drive is not None:
                self._sent, self._sent_t = drive, t_s
                self.drives_sent += 1
            if self._clear_pending:
                peer.command("CLEAR_BOARD_FAULT", timeout=max(self.timeout_s * (self.retries + 1), 0.05))
                self._clear_pending = False
            ns = round(t_s * 1e9)
            if ns < 0:  # max(0, ns), written out
                ns = 0
            (reply,) = peer.request_encoded(_ADVANCE, {"time_ns": ns}, _pack_advance(ns),
                                            timeout=self.timeout_s, retries=self.retries)
        except NackError as exc:
            if exc.code is ErrorCode.SCHEMA_MISMATCH:
                # the board refuses us since someone else's IDENTIFY (a stray client on the
                # board link, a board restarted under us): identify again, so that the next
                # exchange works and a board-lost fault can be cleared
                self._reidentify()
            raise TimeoutError(f"board refused: {exc}") from exc
        except LinkTimeout as exc:
            raise TimeoutError(f"board did not answer: {exc}") from exc
        except LinkError as exc:  # closed, lost or garbled: the board watchdog's business, not a crash
            raise TimeoutError(f"board link failed: {exc}") from exc
        v = reply.values
        raw = v["periods"]
        t_prev, self._t_prev = self._t_prev, t_s
        period_raw = self._period_raw
        if (period_raw is None or t_prev is None or t_s - t_prev > _MAX_UNWRAP_GAP_S
                or t_s - self._t_anchor >= _ANCHOR_S or self._resync):
            self._anchor(t_s, raw)
        else:
            self._periods += (raw - period_raw) & 0xFF
            self._period_raw = raw
        # generator and faults stay the decoded enums (ints): no conversion per tick
        return BoardSample(t_s, v["counts"], v["valid"], v["voltage"], self._periods, v["generator"], v["faults"],
                           self._slips, v["index"])

    def _reidentify(self) -> None:
        """Handshake again (counted in ``reidentified``); a failure is the next exchange's."""
        self.reidentified += 1
        with contextlib.suppress(LinkTimeout, NackError, LinkError, SchemaMismatch):
            self.handshake(timeout_s=max(self.timeout_s, 0.05))

    def resync(self) -> None:
        """Anchor on BOARD_COUNTERS at the next exchange (fresh slip count)."""
        self._resync = True

    def index_state(self) -> tuple[int, int] | None:
        """BOARD_INDEX as read at the last anchor (:meth:`resync` asks for a fresh one)."""
        return self._index

    def clear_faults(self) -> None:
        """Send CLEAR_BOARD_FAULT before the next exchange's ADVANCE."""
        self._clear_pending = True

    def _anchor(self, t_s: float, raw: int) -> None:
        """Take the running counts from BOARD_COUNTERS (u32: no wrap ambiguity)."""
        try:
            _, counters, index = self.peer.request("GET_BOARD_STATUS", timeout=self.timeout_s, retries=self.retries)
        except (LinkTimeout, NackError):
            # no counters now: unwrap as usual and try again on the next exchange
            if self._period_raw is not None:
                self._periods += (raw - self._period_raw) & 0xFF
            else:
                self._periods = raw
            self._period_raw = raw
            return
        count = int(counters["period_count"])
        # read after the sample: it may include a period the sample has not; the sample's
        # low byte says how many (a period completes between the two only in wall-clock mode)
        count -= (count - raw) & 0xFF
        self._periods = count
        self._period_raw = raw
        self._slips = int(counters["slip_count"])
        self._index = (int(index["crossings"]), int(index["latched"]))
        self._t_anchor = t_s
        self._resync = False

    def close(self) -> None:
        self.peer.close()


#: the board's latched fault bits (cleared by CLEAR_BOARD_FAULT)
_LATCHED = int(BoardFault.WATCHDOG | BoardFault.LEASE)
#: after a stall of the firmware, the first exchange waits at most this long for a current sample (s)
_RESUME_WAIT_S = 2e-3
#: the latched bits of samples are masked at most this long after CLEAR_BOARD_FAULT (s),
#: unless the board answers first. Below the board's 0.3 s watchdog, so a WATCHDOG bit seen
#: sooner predates the clear (a new trip needs 0.3 s without a drive after it); 50 ms was too
#: short on a slow host, where samples sent before the clear still arrived later and latched
#: the fault again (test_fault_matrix's SIGSTOP case in CI)
_CLEAR_MASK_S = 0.25
#: GET_BOARD_STATUS, sent without waiting by the streaming port
_GET_BOARD_STATUS = spec("GET_BOARD_STATUS")
_SAMPLE = spec("BOARD_SAMPLE")


class StreamBoardPort(LinkBoardPort):
    """The board behind ``peer`` streaming its samples (wall clock): a tick never waits.

    The board samples on its own clock and sends each sample unrequested (its server's
    ``sample_hz``). :meth:`exchange` sends the drive if it changed (or is due for its
    refresh; :meth:`post` sends it right after the control tick computed it, so it does not
    wait a tick), takes in whatever has arrived, without waiting, and returns the newest
    sample it holds. Every arrival is processed in order, so the 8-bit period counter is
    unwrapped on every sample, not only the used ones. Commands (DRIVE_STOP,
    CLEAR_BOARD_FAULT) go out without waiting for their ACK (retransmitted by the Peer);
    the 32-bit counters (period count, slips) are asked for without waiting and applied when
    they arrive. The loop delay this adds (a sample is up to one sample period plus the
    link's latency old) is part of ``stickslip design``'s model (``--delay-ticks``).

    When nothing new has arrived, :meth:`exchange` returns the same sample object as last
    time (counted in ``stale_ticks``): the firmware takes none of it in twice and holds its
    output for that tick, except that a fine loop with its delay compensation runs on the
    held sample's prediction (firmware_py/firmware.py); its board watchdog counts the time without a
    fresh one. Before the first sample it raises ``TimeoutError``. ``max_drain``: messages
    taken in per exchange at most (a backlog after a stall is worked off over a few ticks,
    never in one burst).
    """

    def __init__(self, peer: Peer, *, timeout_s: float = 0.02, retries: int = 1, refresh_s: float = 1e-3,
                 max_drain: int = 64) -> None:
        super().__init__(peer, timeout_s=timeout_s, retries=retries, refresh_s=refresh_s)
        if max_drain < 1:
            raise ValueError(f"max_drain {max_drain!r} must be >= 1")
        self.max_drain = int(max_drain)
        self._newest: BoardSample | None = None
        self._fresh = False
        self._sample_seq: int | None = None
        self._commands: list[int] = []  # seqs of commands in flight (ACK/NACK collected later)
        # CLEAR_BOARD_FAULT in flight: samples sent before the board executed it still carry
        # the latched bits, which must not latch the firmware's fault again (the blocking port
        # waits for the ACK before its next sample; this one masks them until the answer)
        self._clearing: int | None = None
        self._clearing_t = 0.0
        self._clear_mask = _LATCHED
        #: exchanges that followed a stall of this firmware (their queued samples were old)
        self.resumes = 0
        self.samples_flushed = 0
        self._status_asked_t: float | None = None  # GET_BOARD_STATUS in flight since
        self._t_now = 0.0
        #: samples taken in, samples the board sent that never arrived (seq gaps), ticks without
        #: a fresh sample, commands the board refused, counter reads asked for
        self.samples = 0
        self.samples_lost = 0
        self.stale_ticks = 0
        self.commands_refused = 0
        self.anchors_asked = 0

    def wait_first_sample(self, timeout_s: float) -> bool:
        """Block (at start-up only) until the first streamed sample arrives; False if none
        came within ``timeout_s`` (the board does not stream: lock-step, or no sample rate)."""
        end = self.peer.clock() + timeout_s
        while self.peer.clock() < end:
            msg = self.peer.poll(0.01)
            if msg is not None and msg.name == "BOARD_SAMPLE":
                self._take(msg, 0.0)
                return True
        return False

    def post(self, t_s: float, drive: Drive | None) -> None:
        """Send ``drive`` now if it changed or its refresh is due (no wait, no sample)."""
        # a failed link is the next exchange's to report (TimeoutError): the watchdog's business
        with contextlib.suppress(LinkError):
            self._send_drive(t_s, drive)

    def _send_drive(self, t_s: float, drive: Drive | None) -> None:
        if drive is None or (drive is self._sent and t_s - self._sent_t < self.refresh_s):
            if drive is not None:
                self.drives_skipped += 1
            return
        if type(drive) is DriveDC or type(drive) is DriveSawtooth:
            _send_stream_drive(self.peer, drive)
        elif type(drive) is DriveStop and not self._command(
                "DRIVE_STOP", ramp_rate=int(min(1e8, max(1.0, drive.ramp_rate_v_per_s)))):
            return  # the window is full (the board is not answering): try again next tick
        self._sent, self._sent_t = drive, t_s
        self.drives_sent += 1

    def _command(self, name: str, **values: float) -> bool:
        peer = self.peer
        if not peer.sender.can_submit():
            return False
        self._commands.append(peer.command_nowait(name, **values))
        return True

    def clear_faults(self) -> None:
        """Send CLEAR_BOARD_FAULT with the next exchange; until it is answered, the latched
        bits the newest sample shows now are masked in the samples still in flight."""
        self._clear_pending = True
        newest = self._newest
        self._clear_mask = int(newest.faults) & _LATCHED if newest is not None and newest.faults else _LATCHED

    def exchange(self, t_s: float, drive: Drive | None) -> BoardSample:
        gap = t_s - self._t_now
        self._t_now = t_s
        self._fresh = False
        peer = self.peer
        if gap > _MAX_UNWRAP_GAP_S and self._newest is not None:
            self._resume(t_s)
        try:
            self._send_drive(t_s, drive)
            if self._clear_pending and self._command("CLEAR_BOARD_FAULT"):
                self._clear_pending = False
                self._clearing, self._clearing_t = self._commands[-1], t_s
            if self._commands:
                try:
                    peer.pump(0)  # retransmit what is due (commands in flight only)
                except LinkTimeout:  # out of retransmissions: the board is not answering
                    peer.sender.reset()
                    self._commands.clear()
                    self._clearing = None
            inbox = peer.inbox  # what arrived while someone waited (a handshake, a command)
            while inbox:
                self._arrived(inbox.popleft(), t_s)
            recv, handle = peer.link.recv, peer.handle
            for _ in range(self.max_drain):
                msg = recv(0)
                if msg is None:
                    break
                if msg.name == "BOARD_SAMPLE":  # the stream: no Peer bookkeeping for it
                    self._take(msg, t_s)
                    continue
                out = handle(msg)  # ACKs, NACKs, HEARTBEAT (handler); unsolicited replies come back
                if out is not None:
                    self._arrived(out, t_s)
                elif self._clearing is not None and self._clearing in peer._answers:
                    self._clearing = None  # answered: the samples after this one are post-clear
            if self._commands:
                self._collect_answers()
            if self._clearing is not None and (self._clearing not in self._commands
                                               or t_s - self._clearing_t > _CLEAR_MASK_S):
                self._clearing = None  # answered, given up, or too long: the bits count again
            if (self._resync or t_s - self._t_anchor >= _ANCHOR_S) and (
                    self._status_asked_t is None or t_s - self._status_asked_t > self.timeout_s):
                self._ask_counters(t_s)
        except LinkError as exc:  # closed, lost or garbled: the board watchdog's business, not a crash
            raise TimeoutError(f"board link failed: {exc}") from exc
        newest = self._newest
        if newest is None:
            raise TimeoutError("no board sample yet")
        if not self._fresh:
            self.stale_ticks += 1  # the same object again: the firmware holds this tick
        return newest

    def _resume(self, t_s: float) -> None:
        """The firmware was away (a stall longer than 5 ms between two exchanges): what the
        link holds was sent while it was gone, up to the board's backlog bound, and is old.
        Take the answers in it, drop its samples and the held one, ask for the counters (the
        8-bit period count may have wrapped over the gap), and wait for the board's next
        sample -- at most :data:`_RESUME_WAIT_S`, once, on this recovery path only -- so that
        the firmware acts on the board as it is now (a latched watchdog, where the stage went)."""
        self.resumes += 1
        peer = self.peer
        recv, handle = peer.link.recv, peer.handle
        with contextlib.suppress(LinkError):
            while (msg := recv(0)) is not None:
                if msg.name == "BOARD_SAMPLE":
                    self.samples_flushed += 1
                    self._sample_seq = msg.seq
                    continue
                handle(msg)
            self._newest = None
            self._resync = True  # (the period count goes on from the last sample; the anchor corrects it)
            self._ask_counters(t_s)
            end = peer.clock() + _RESUME_WAIT_S
            while (left := end - peer.clock()) > 0.0:
                msg = recv(left)
                if msg is None:
                    break
                if msg.name == "BOARD_SAMPLE":
                    self._take(msg, t_s)
                    break
                out = handle(msg)
                if out is not None:
                    self._arrived(out, t_s)

    def _arrived(self, msg: Message, t_s: float) -> None:
        name = msg.name
        if name == "BOARD_SAMPLE":
            self._take(msg, t_s)
        elif name == "BOARD_COUNTERS":
            self._on_counters(msg)
        elif name == "BOARD_INDEX":  # the third reply of GET_BOARD_STATUS: the reference mark's latch
            v = msg.values
            self._index = (int(v["crossings"]), int(v["latched"]))

    def _take(self, msg: Message, t_s: float) -> None:
        """One streamed sample, in arrival order: unwrap the period counter, keep it as the newest."""
        seq = msg.seq
        if self._sample_seq is not None and self.peer.link.carries_seq:
            gap = (seq - self._sample_seq - 1) & 0xFF
            self.samples_lost += gap
        self._sample_seq = seq
        v = msg.values
        raw = v["periods"]
        if self._period_raw is None:
            self._periods = raw
        else:
            self._periods += (raw - self._period_raw) & 0xFF
        self._period_raw = raw
        self.samples += 1
        faults = v["faults"]
        if faults and (self._clearing is not None or self._clear_pending):
            # a clear asked for and not yet answered (or not even sent: the sender's window was
            # full): the latched bits of samples still in flight are the old fault's
            faults = int(faults) & ~self._clear_mask
        self._newest = BoardSample(t_s, v["counts"], v["valid"], v["voltage"], self._periods, v["generator"],
                                   faults, self._slips, v["index"])
        self._fresh = True

    def _ask_counters(self, t_s: float) -> None:
        """GET_BOARD_STATUS without waiting: the replies are applied as they arrive."""
        peer = self.peer
        peer._request_seq = seq = (peer._request_seq + 1) & 0xFF
        peer.link.send_encoded(_GET_BOARD_STATUS, {}, seq, peer._node, _GET_BOARD_STATUS.pack())
        self._status_asked_t = t_s
        self.anchors_asked += 1

    def _on_counters(self, msg: Message) -> None:
        """BOARD_COUNTERS: re-anchor the period count on the 32-bit counter (read after the
        last sample that arrived before it, so its low byte tells how many periods that
        sample had not seen) and take the slip count."""
        count = int(msg.values["period_count"])
        raw = self._period_raw
        if raw is not None:
            self._periods = count - ((count - raw) & 0xFF)
        self._slips = int(msg.values["slip_count"])
        self._t_anchor = self._t_now
        self._status_asked_t = None
        self._resync = False

    def _collect_answers(self) -> None:
        peer = self.peer
        still: list[int] = []
        for seq in self._commands:
            answer = peer.result(seq)
            if answer is None:
                if seq in peer.sender._pending:
                    still.append(seq)
                continue
            if answer.name == "NACK":
                self.commands_refused += 1
                code = ErrorCode(answer["error"])
                if code is ErrorCode.SCHEMA_MISMATCH:
                    self._reidentify()
        self._commands = still
