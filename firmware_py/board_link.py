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
from protocol.enums import ErrorCode
from protocol.errors import LinkError, LinkTimeout, NackError, SchemaMismatch
from protocol.messages import Message, Role, spec
from protocol.peer import Handler, HandlerResult, Peer

__all__ = ["LinkBoardPort"]

#: a longer gap between two samples may hide a wrap of the 8-bit period counter (s)
_MAX_UNWRAP_GAP_S = 5e-3
#: re-anchor on the 32-bit counter at least this often (s)
_ANCHOR_S = 0.1
#: the per-tick request, and its generated positional encoder (range checks included)
_ADVANCE = spec("ADVANCE")
_pack_advance = _ADVANCE.pack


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
            if kind is DriveDC:
                assert isinstance(drive, DriveDC)
                peer.send("DRIVE_DC", volts=max(-300.0, min(300.0, drive.volts)),
                          ramp_time=min(1.0, max(0.0, drive.ramp_s)))
            elif kind is DriveSawtooth:
                assert isinstance(drive, DriveSawtooth)
                peer.send("DRIVE_SAWTOOTH", amplitude=max(-300.0, min(300.0, drive.amplitude_v)),
                          frequency=min(50_000.0, max(0.0, drive.frequency_hz)),
                          rise_fraction=drive.rise_fraction, leased=drive.lease_end is not None,
                          lease_end=(drive.lease_end or 0) & 0x7F)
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
