"""Reliable delivery of COMMAND messages: pure logic, time passed in as ``now`` (seconds).

Go-back-N with in-order execution, as Klipper's serial queue:

* the sender numbers commands 0..255 (wrapping) and keeps at most ``window`` unacknowledged;
  when the oldest one has waited a retransmission timeout (RTO) without ACK/NACK, it resends
  every unacknowledged command in order and doubles the RTO (back-off); after
  ``max_retries`` resends of the same command it gives up (:class:`LinkTimeout`);
* the RTO follows TCP (RFC 6298): ``srtt``/``rttvar`` with gains 1/8 and 1/4,
  ``rto = srtt + 4 rttvar`` clamped to ``[rto_min, rto_max]``; round trips of retransmitted
  commands are not sampled (Karn);
* the receiver executes only the next expected sequence number, answers a duplicate (a
  retransmission whose ACK was lost) by replaying the stored ACK/NACK without executing it
  again, and drops a command from the future (a gap: the sender will go back).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

from protocol.enums import ErrorCode
from protocol.errors import LinkTimeout, ProtocolError
from protocol.messages import _BY_NAME, Message

__all__ = ["RetransmitPolicy", "Pending", "ReliableSender", "Verdict", "ReliableReceiver", "SEQ_MOD"]

SEQ_MOD = 256


@dataclass(frozen=True)
class RetransmitPolicy:
    """Timing of retransmissions (seconds). Defaults suit a local serial/CAN link."""

    rto_initial: float = 0.05  #: before any round trip was measured
    rto_min: float = 0.025  #: as Klipper: below this a slow scheduler causes spurious resends
    rto_max: float = 2.0
    max_retries: int = 6  #: resends of one command before the link is declared dead
    window: int = 8  #: unacknowledged commands in flight (well below SEQ_MOD / 2)

    def __post_init__(self) -> None:
        if not (0 < self.rto_min <= self.rto_initial <= self.rto_max):
            raise ValueError("need 0 < rto_min <= rto_initial <= rto_max")
        if not 1 <= self.window <= SEQ_MOD // 4:
            raise ValueError(f"window must be 1..{SEQ_MOD // 4}")


@dataclass
class Pending:
    """A command sent and not yet acknowledged."""

    msg: Message  #: with its sequence number
    first_sent: float
    last_sent: float
    retries: int = 0


@dataclass
class SenderStats:
    sent: int = 0
    retransmissions: int = 0
    completed: int = 0
    stale_acks: int = 0  #: ACK/NACK for nothing in flight (a duplicate answer)
    srtt: float | None = None
    rttvar: float = 0.0
    samples: list[float] = field(default_factory=list, repr=False)


class ReliableSender:
    """Sequence numbering, acknowledgement tracking and retransmission of commands."""

    def __init__(self, policy: RetransmitPolicy | None = None, first_seq: int = 0) -> None:
        self.policy = policy or RetransmitPolicy()
        self._next = first_seq % SEQ_MOD
        self._pending: OrderedDict[int, Pending] = OrderedDict()
        self.rto = self.policy.rto_initial
        self._backoff = 1
        self.stats = SenderStats()

    @property
    def in_flight(self) -> int:
        return len(self._pending)

    def can_submit(self) -> bool:
        return len(self._pending) < self.policy.window

    def submit(self, msg: Message, now: float) -> Message:
        """Assign the next sequence number; return the message to transmit now."""
        if not self.can_submit():
            raise ProtocolError(f"{self.policy.window} commands already in flight; wait for acknowledgements")
        seq = self._next
        self._next = (seq + 1) % SEQ_MOD
        out = msg.with_seq(seq)
        self._pending[seq] = Pending(out, now, now)
        self.stats.sent += 1
        return out

    def on_answer(self, seq: int, now: float) -> Pending | None:
        """An ACK or NACK for ``seq`` arrived: return the completed command, or None if stale."""
        p = self._pending.pop(seq, None)
        if p is None:
            self.stats.stale_acks += 1
            return None
        self.stats.completed += 1
        if p.retries == 0:  # Karn: only unambiguous round trips update the estimate
            self._sample(now - p.first_sent)
        self._backoff = 1
        return p

    def _sample(self, rtt: float) -> None:
        st = self.stats
        if st.srtt is None:
            st.srtt, st.rttvar = rtt, rtt / 2
        else:
            st.rttvar += (abs(st.srtt - rtt) - st.rttvar) / 4
            st.srtt += (rtt - st.srtt) / 8
        pol = self.policy
        self.rto = min(pol.rto_max, max(pol.rto_min, st.srtt + 4 * st.rttvar))

    def next_deadline(self) -> float | None:
        """When :meth:`poll` will next have something to resend (None: nothing in flight)."""
        if not self._pending:
            return None
        oldest = next(iter(self._pending.values()))
        return oldest.last_sent + min(self.policy.rto_max, self.rto * self._backoff)

    def poll(self, now: float) -> list[Message]:
        """Commands to retransmit at ``now`` (every unacknowledged one, in order, go-back-N).

        Raises :class:`LinkTimeout` naming the command once it has been resent
        ``max_retries`` times without an answer (it stays pending; call :meth:`reset`).
        """
        deadline = self.next_deadline()
        if deadline is None or now < deadline:
            return []
        oldest = next(iter(self._pending.values()))
        if oldest.retries >= self.policy.max_retries:
            raise LinkTimeout(
                f"{oldest.msg.name} (seq {oldest.msg.seq}) not acknowledged after "
                f"{oldest.retries} retransmissions over {now - oldest.first_sent:.3f} s"
            )
        self._backoff = min(self._backoff * 2, 64)
        out = []
        for p in self._pending.values():
            p.retries += 1
            p.last_sent = now
            out.append(p.msg)
        self.stats.retransmissions += len(out)
        return out

    def pending(self) -> list[Pending]:
        return list(self._pending.values())

    def reset(self, first_seq: int | None = None) -> list[Pending]:
        """Forget everything in flight (returned) and optionally restart numbering."""
        dropped = list(self._pending.values())
        self._pending.clear()
        self._backoff = 1
        if first_seq is not None:
            self._next = first_seq % SEQ_MOD
        return dropped


class Verdict(Enum):
    NEW = "new"  #: the next expected command: execute it
    DUPLICATE = "duplicate"  #: already executed: replay its answer
    OUT_OF_ORDER = "out_of_order"  #: a gap before it: drop, the sender goes back


class ReliableReceiver:
    """Duplicate suppression and in-order execution of commands by sequence number."""

    def __init__(self, history: int = 32) -> None:
        self.history = history
        self._expected: int | None = None  # None: not synchronised, accept any sequence number
        self._answers: OrderedDict[int, tuple[int, Message]] = OrderedDict()  # seq -> (msg id, answer)
        self.executed = 0
        self.duplicates = 0
        self.dropped = 0
        self.refused = 0  #: NACKed BAD_SEQUENCE

    @property
    def expected(self) -> int | None:
        return self._expected

    def reset(self) -> None:
        """Forget the sequence state (the peer sent IDENTIFY: a new session)."""
        self._expected = None
        self._answers.clear()

    def classify(self, seq: int) -> Verdict:
        if self._expected is None:
            return Verdict.NEW
        d = (seq - self._expected) % SEQ_MOD
        if d == 0:
            return Verdict.NEW
        if d >= SEQ_MOD - self.history:
            return Verdict.DUPLICATE
        return Verdict.OUT_OF_ORDER

    def handle(self, msg: Message, execute: Callable[[Message], Message],
               refuse: Callable[[ErrorCode], Message]) -> Message | None:
        """Run ``execute`` (which returns the ACK/NACK) once per command; the answer to send,
        or None (ahead of the expected SEQ: dropped, the commander goes back). ``refuse(code)``
        builds the NACK of a frame that is refused without being executed."""
        return self.answer(msg.seq, _BY_NAME[msg.name].id, lambda: execute(msg), refuse)

    def answer(self, seq: int, msg_id: int, execute: Callable[[], Message],
               refuse: Callable[[ErrorCode], Message]) -> Message | None:
        """The rule of PROTOCOL.md §4 for a command frame ``(seq, msg_id)`` that arrived intact:

        * the expected SEQ: ``execute()`` once (its ACK or NACK), SEQ consumed;
        * one of the last ``history`` SEQs *with the same message id*: a duplicate (its
          answer was lost): the stored answer again, not executed again;
        * behind otherwise (another command reusing an old SEQ, or one too old to
          remember): NACK BAD_SEQUENCE, nothing executed, nothing consumed;
        * ahead of the expected SEQ (a gap): None, dropped; the commander goes back.

        A frame refused before execution (bad length, a field out of range, an unknown id)
        is answered through here too, so it consumes its SEQ like any refusal."""
        verdict = self.classify(seq)
        if verdict is Verdict.DUPLICATE:
            stored = self._answers.get(seq)
            if stored is not None and stored[0] == msg_id:
                self.duplicates += 1
                return stored[1]
            self.refused += 1
            return refuse(ErrorCode.BAD_SEQUENCE)
        if verdict is Verdict.OUT_OF_ORDER:
            self.dropped += 1
            return None
        answer = execute()
        self._expected = (seq + 1) % SEQ_MOD
        self.executed += 1
        self._answers[seq] = (msg_id, answer)
        self._answers.move_to_end(seq)
        while len(self._answers) > self.history:
            self._answers.popitem(last=False)
        return answer

