"""A protocol endpoint on a link: handshake, reliable commands, requests, dispatch.

:class:`Peer` joins a :class:`~protocol.links.Link` with the pure reliability logic of
:mod:`protocol.reliable` and the handshake of :mod:`protocol.handshake`. The same class
serves both ends:

* a *commander* (host, or firmware towards the board) calls :meth:`Peer.handshake`,
  :meth:`Peer.command` (COMMAND: waits for ACK, retransmits, raises :class:`NackError`),
  :meth:`Peer.request` (REQUEST: waits for the replies, repeats on timeout) and
  :meth:`Peer.send` (STREAM / TELEMETRY / REPLY: fire and forget);
* a *device* (firmware towards the host, board) registers ``handlers`` by message name and
  calls :meth:`Peer.poll` / :meth:`Peer.serve` / :meth:`Peer.pump`: IDENTIFY is answered
  automatically, COMMANDs run through duplicate suppression (executed once, a
  retransmission gets the stored answer) and are ACKed or NACKed from the handler's
  result, REQUESTs are answered with the handler's reply messages, a COMMAND or REQUEST
  with no handler is NACKed UNKNOWN_MESSAGE, and undecodable frames are NACKed with their
  ErrorCode.

Handlers are registered per message (``handlers={"MOVE_ABS": fn, ...}``; which names a role
must cover is :mod:`protocol.dispatch`'s business); ``handler`` is an optional catch-all
for names without their own. STREAM and TELEMETRY messages with a handler are passed to
it; without one they are returned by :meth:`Peer.poll` (kept in :attr:`Peer.inbox` while
a command waits). Handler contract: ``handler(msg)`` returns ``None`` / ``ErrorCode.OK``
(ACK), another ``ErrorCode`` (NACK), a message or a sequence of messages (the replies of a
REQUEST), or raises :class:`NackError` (NACK with its code and field index). Any other
exception is answered with NACK INTERNAL and then re-raised: a bug is reported, never
silent.

The clock is injected (``clock``, default ``time.monotonic``) and only read here, at the
I/O boundary; the retransmission logic itself takes ``now`` arguments.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from protocol.enums import ErrorCode
from protocol.errors import LinkTimeout, NackError, ProtocolError, SchemaMismatch
from protocol.handshake import Identity, check_peer, identity_message
from protocol.links.base import InvalidFrame, Link
from protocol.messages import (
    _BY_NAME,
    BY_ID,
    BY_NAME,
    MESSAGES,
    SCHEMA_HASH,
    Message,
    MessageSpec,
    Reliability,
    Role,
    make,
    spec,
)
from protocol.reliable import ReliableReceiver, ReliableSender, RetransmitPolicy, Verdict

__all__ = ["Peer", "Handler", "HandlerResult"]

log = logging.getLogger("protocol.peer")

HandlerResult = ErrorCode | Message | Sequence[Message] | None
Handler = Callable[[Message], HandlerResult]

_INBOX_LIMIT = 4096  # unsolicited messages kept for poll(); oldest dropped (telemetry: latest wins)

#: reliability class by name, looked up once per received message
_RELIABILITY: dict[str, Reliability] = {m.name: m.reliability for m in MESSAGES}
_COMMAND, _REQUEST, _STREAM, _REPLY = Reliability.COMMAND, Reliability.REQUEST, Reliability.STREAM, Reliability.REPLY
_OK = ErrorCode.OK
_SENDABLE = {m.name for m in MESSAGES if m.reliability not in (_COMMAND, _REQUEST)}


class Peer:
    """One protocol endpoint on ``link`` (see the module doc)."""

    def __init__(
        self,
        link: Link[Any],
        *,
        role: Role,
        node_id: int = 0,
        handlers: Mapping[str, Handler] | None = None,
        handler: Handler | None = None,
        clock: Callable[[], float] = time.monotonic,
        policy: RetransmitPolicy | None = None,
        schema_hash: int = SCHEMA_HASH,
    ) -> None:
        self.link = link
        self.identity = Identity(role, node_id, schema_hash=schema_hash)
        self._node = self.identity.node_id  # read on every send
        #: handlers by message name (see the module doc; add more with :meth:`register`)
        self.handlers: dict[str, Handler] = {}
        #: catch-all handler for names without their own (None: such commands are NACKed)
        self.handler = handler
        # a device answers commands (and NACKs undecodable frames); a commander never does
        self._device = handler is not None
        self.register(handlers or {})
        self.clock = clock
        self.sender = ReliableSender(policy)
        self.receiver = ReliableReceiver()
        self.peer_identity: Identity | None = None
        self._refused: str | None = None  # set while the peer's schema is wrong
        self._answers: dict[int, Message] = {}  # seq -> ACK/NACK of our in-flight commands
        #: NACKs of stream messages this end sent (e.g. a drive the board refused)
        self.stream_nacks = 0
        #: replies dropped on a link without sequence numbers as out of their place (late
        #: ones of an earlier attempt: :meth:`_take_unsequenced`)
        self.stale_replies = 0
        self._replies: list[Message] = []  # collected for the request in progress
        # (seq, msg id, reply names) of the request in progress
        self._request: tuple[int, int, tuple[str, ...]] | None = None
        self._request_seq = 0
        self._stream_seq = 0
        self.inbox: deque[Message] = deque(maxlen=_INBOX_LIMIT)
        link.on_invalid = self._on_invalid

    def register(self, handlers: Mapping[str, Handler]) -> None:
        """Add handlers by message name (an endpoint that wraps a Peer made elsewhere)."""
        unknown = sorted(set(handlers) - set(BY_NAME))
        if unknown:
            raise ValueError(f"handlers for unknown message(s) {', '.join(unknown)}")
        self.handlers.update(handlers)
        self._device = self._device or any(_RELIABILITY[n] in (_COMMAND, _REQUEST, _STREAM) for n in handlers)

    # --- commander side ------------------------------------------------------------------
    def send(self, name: str, /, **values: Any) -> None:
        """Send a STREAM, TELEMETRY or REPLY message (unreliable, no answer expected)."""
        if name not in _SENDABLE:
            rel = spec(name).reliability
            raise ProtocolError(f"{name} is a {rel.value}: use command() or request()")
        self._stream_seq = seq = (self._stream_seq + 1) & 0xFF
        s = _BY_NAME[name]
        self.link.send_encoded(s, values, seq, self._node, s.encode(values))

    def command_nowait(self, name: str, /, **values: Any) -> int:
        """Send a COMMAND without waiting; returns its sequence number (see :meth:`result`)."""
        if spec(name).reliability is not Reliability.COMMAND:
            raise ProtocolError(f"{name} is not a command")
        msg = self.sender.submit(make(name, node=self.identity.node_id, **values), self.clock())
        self.link.send(msg)
        return msg.seq

    def result(self, seq: int) -> Message | None:
        """The ACK/NACK of command ``seq`` if it has arrived (consumed by this call)."""
        return self._answers.pop(seq, None)

    def command(self, name: str, /, *, timeout: float = 2.0, **values: Any) -> Message:
        """Send a COMMAND and wait for its ACK (returned). Retransmits on the RTO; raises
        :class:`NackError` on a NACK and :class:`LinkTimeout` when out of retries or time."""
        return self.wait_answer(self.command_nowait(name, **values), name, timeout=timeout)

    def wait_answer(self, seq: int, name: str, /, *, timeout: float = 2.0) -> Message:
        """Wait for the ACK of command ``seq`` (sent by :meth:`command_nowait` as ``name``)
        and return it, retransmitting on the RTO meanwhile. Raises :class:`NackError` on a
        NACK and :class:`LinkTimeout` when out of retries or ``timeout`` s."""
        deadline = self.clock() + timeout
        while True:
            answer = self._answers.pop(seq, None)
            if answer is not None:
                if answer.name == "NACK":
                    code = ErrorCode(answer["error"])
                    raise NackError(f"{name} refused: {code.name}", code, answer["field_index"])
                return answer
            now = self.clock()
            if now >= deadline:
                self.sender.reset()
                raise LinkTimeout(f"{name} (seq {seq}) not acknowledged within {timeout} s")
            self._retransmit(now)
            wake = self.sender.next_deadline()
            wait = deadline - now if wake is None else min(deadline, wake) - now
            self._wait(max(0.0, wait))

    def pump(self, max_messages: int | None = None) -> int:
        """Retransmit what is due and process what has arrived, without waiting: at most
        ``max_messages`` (None: all; the rest waits in the link for the next pump, so a
        flooding peer cannot take the caller's loop). Returns how many were processed."""
        self._retransmit(self.clock())
        count = 0
        while max_messages is None or count < max_messages:
            before = self.link.stats.rx_messages
            self._wait(0.0)
            if self.link.stats.rx_messages == before:
                break
            count += 1
        return count

    def _retransmit(self, now: float) -> None:
        try:
            due = self.sender.poll(now)
        except LinkTimeout:
            self.sender.reset()
            raise
        for msg in due:
            log.info("%s: retransmitting %s seq %d", self.link.name, msg.name, msg.seq)
            self.link.send(msg)

    def request(self, name: str, /, *, timeout: float = 0.25, retries: int = 3,
                after_send: Callable[[], None] | None = None, **values: Any) -> list[Message]:
        """Send a REQUEST and return its replies (in the table's order). The request is
        repeated up to ``retries`` times when a reply is missing after ``timeout`` seconds.
        ``after_send()`` runs once, right after the first send and before the wait: a
        caller pipelines a command behind the request there (:meth:`command_nowait`), so
        the peer, which serves its link in order, answers the request from the state before
        the command, and both round trips overlap. Raises :class:`NackError` or
        :class:`LinkTimeout`."""
        s = _BY_NAME.get(name) or spec(name)
        if s.reliability is not _REQUEST:
            raise ProtocolError(f"{name} is not a request")
        return self.request_encoded(s, values, s.encode(values), timeout=timeout, retries=retries,
                                    after_send=after_send)

    def request_encoded(self, s: MessageSpec, values: Mapping[str, Any], payload: bytes, *, timeout: float = 0.25,
                        retries: int = 3, after_send: Callable[[], None] | None = None) -> list[Message]:
        """:meth:`request` for a caller that holds the request's spec and has encoded its
        ``values`` already (``payload``, e.g. with the spec's generated ``pack``): a
        per-tick request skips the name lookup and the encoding from a mapping."""
        name = s.name
        node = self._node
        wanted = len(s.replies)
        for attempt in range(retries + 1):
            self._request_seq = seq = (self._request_seq + 1) & 0xFF
            self._request = (seq, s.id, s.replies)
            replies: list[Message] = []
            self._replies = replies
            try:
                self.link.send_encoded(s, values, seq, node, payload)
                if after_send is not None:
                    after_send()
                    after_send = None
                if len(replies) >= wanted:  # answered synchronously (in-process)
                    return replies
                deadline = self.clock() + timeout
                while len(self._replies) < wanted:
                    now = self.clock()
                    if now >= deadline:
                        break
                    self._retransmit(now)
                    self._wait(deadline - now)
                else:
                    return self._replies
            finally:
                self._request = None
            log.info("%s: %s attempt %d got %d/%d replies", self.link.name, name, attempt + 1,
                     len(self._replies), len(s.replies))
        raise LinkTimeout(f"{name}: no complete reply after {retries + 1} attempts of {timeout} s")

    def handshake(self, *, timeout: float = 0.5, retries: int = 3, expected_role: Role | None = None) -> Identity:
        """IDENTIFY the peer; return its identity or raise :class:`SchemaMismatch`."""
        me = self.identity
        try:
            (reply,) = self.request(
                "IDENTIFY",
                timeout=timeout,
                retries=retries,
                protocol_version=me.protocol_version,
                schema_hash=me.schema_hash,
                role=me.role,
                node_id=me.node_id,
            )
        except NackError as exc:
            if exc.code is ErrorCode.SCHEMA_MISMATCH:
                raise SchemaMismatch(f"{ErrorCode.SCHEMA_MISMATCH.name}: the peer refused our schema hash "
                                     f"0x{me.schema_hash:08x}") from exc
            raise
        self.peer_identity = check_peer(me, Identity.from_message(reply), expected_role)
        return self.peer_identity

    # --- receiving / device side ------------------------------------------------------------
    def poll(self, timeout: float = 0.0) -> Message | None:
        """Receive and dispatch one arrival; return it if nothing here consumed it
        (telemetry, stream messages without a handler, unsolicited replies)."""
        if self.inbox:
            return self.inbox.popleft()
        return self._receive(timeout)

    def serve(self, duration: float, *, stop: Callable[[], bool] | None = None) -> int:
        """Dispatch arrivals for ``duration`` seconds (or until ``stop()``); returns how many
        arrived. Unconsumed ones are kept for :meth:`poll`."""
        end = self.clock() + duration
        count = 0
        while (stop is None or not stop()) and (now := self.clock()) < end:
            before = self.link.stats.rx_messages
            self._wait(min(0.05, end - now))
            count += self.link.stats.rx_messages - before
        return count

    def _receive(self, timeout: float) -> Message | None:
        msg = self.link.recv(timeout)
        return None if msg is None else self._dispatch(msg)

    def _wait(self, timeout: float) -> None:
        """Receive while a command or request is in progress: keep what is not ours."""
        out = self._receive(timeout)
        if out is not None:
            self.inbox.append(out)

    def _dispatch(self, msg: Message) -> Message | None:
        """Dispatch one message received by other means (an in-process link's synchronous
        handler); returns it if it was not consumed."""
        name = msg.name
        rel = _RELIABILITY[name]
        if rel is _REPLY:
            req = self._request
            if req is not None and name in req[2]:
                if self.link.carries_seq:  # replies echo the request's seq
                    if msg.seq == req[0]:
                        self._replies.append(msg)
                        return None
                else:
                    self._take_unsequenced(msg, req[2])
                    return None
            if name == "ACK" or name == "NACK":
                self._on_answer(msg)
                return None
            return msg
        if rel is _COMMAND:
            if self._refused is not None:
                self._reply(self._nack(msg.seq, BY_NAME[name].id, ErrorCode.SCHEMA_MISMATCH))
                return None
            answer = self.receiver.handle(msg, self._execute,
                                          lambda code: self._nack(msg.seq, BY_NAME[name].id, code))
            if answer is not None:
                self._reply(answer)
            return None
        if rel is _REQUEST:
            # the request's handler called here (one call fewer per lock-step ADVANCE);
            # IDENTIFY, a refused schema and a missing handler take _on_request
            fn = self.handlers.get(name, self.handler)
            if fn is None or self._refused is not None or name == "IDENTIFY":
                self._on_request(msg)
                return None
            try:
                result = fn(msg)
            except NackError as exc:
                self._reply(self._nack(msg.seq, BY_NAME[name].id, exc.code, exc.field_index))
                return None
            except Exception:
                self._internal_error(msg)
                raise
            if type(result) is Message:  # the common case: one reply, sent with the request's seq and our node
                reply = result.name
                self.link.send_encoded(_BY_NAME.get(reply) or spec(reply), result.values, msg.seq, self._node,
                                       result.payload)
            else:
                self._send_replies(msg, result)
            return None
        # telemetry goes only to a handler of its own; the catch-all takes streams
        fn = self.handlers.get(name, self.handler if rel is _STREAM else None)
        if fn is None:
            return msg
        try:
            result = fn(msg)
        except NackError as exc:
            result = exc.code
        except Exception:
            self._internal_error(msg)
            raise
        if rel is _STREAM and result is not None and isinstance(result, ErrorCode) and result is not _OK:
            self._reply(self._nack(msg.seq, BY_NAME[name].id, result))
        return None

    handle = _dispatch  # the public name (one call, no wrapper: it is on the lock-step hot path)

    def _take_unsequenced(self, msg: Message, expected: tuple[str, ...]) -> None:
        """A reply on a link without sequence numbers (CAN). A request's replies come in the
        table's order, so a late one of an earlier attempt (a retry after a timeout on a busy
        bus) is told by its place: a reply is kept where it is the next one expected, the
        first one starts the answer over, and any other is dropped. Without this a late
        STATUS_TARGET of attempt 1 followed by attempt 2's STATUS and STATUS_TARGET made a
        "complete" answer with the wrong message in each place."""
        replies = self._replies
        name = msg.name
        if len(replies) < len(expected) and name == expected[len(replies)]:
            replies.append(msg)
        elif name == expected[0]:
            replies.clear()
            replies.append(msg)
        else:
            self.stale_replies += 1

    def _on_answer(self, msg: Message) -> None:
        target = BY_ID.get(msg["ref_id"])
        if target is not None and target.reliability is Reliability.STREAM:
            # a refused stream message (its SEQ is free-running, not a command's): counted,
            # never matched against a command in flight that happens to share the number
            self.stream_nacks += 1
            return
        req = self._request
        if target is not None and target.reliability is Reliability.REQUEST:
            if req is not None and msg.name == "NACK" and target.id == req[1] and (
                msg["ref_seq"] == req[0] or not self.link.carries_seq
            ):
                code = ErrorCode(msg["error"])
                self._request = None
                raise NackError(f"{target.name} refused: {code.name}", code, msg["field_index"])
            return
        if self.sender.on_answer(msg["ref_seq"], self.clock()) is not None:
            self._answers[msg["ref_seq"]] = msg

    def _on_identify(self, msg: Message) -> None:
        peer = Identity.from_message(msg)
        self._reply(identity_message(self.identity, reply=True, seq=msg.seq))
        try:
            self.peer_identity = check_peer(self.identity, peer)
        except SchemaMismatch as exc:
            self._refused = str(exc)
            log.warning("%s: %s", self.link.name, exc)
            self._reply(self._nack(msg.seq, 0, ErrorCode.SCHEMA_MISMATCH))
            return
        self._refused = None
        self.receiver.reset()  # a new session: accept the requester's next command seq

    def _on_request(self, msg: Message) -> None:
        """A REQUEST that :meth:`_dispatch` does not answer itself: IDENTIFY, and the
        refusals (schema mismatch, no handler)."""
        if msg.name == "IDENTIFY":
            self._on_identify(msg)
            return
        code = ErrorCode.SCHEMA_MISMATCH if self._refused is not None else ErrorCode.UNKNOWN_MESSAGE
        self._reply(self._nack(msg.seq, BY_NAME[msg.name].id, code))

    def _send_replies(self, msg: Message, result: HandlerResult) -> None:
        """Answer request ``msg`` with a handler's ``result`` other than one Message: an
        ErrorCode (NACK; OK is a handler bug: INTERNAL) or a sequence of reply messages."""
        if isinstance(result, ErrorCode):
            self._reply(self._nack(msg.seq, BY_NAME[msg.name].id,
                                   ErrorCode.INTERNAL if result is ErrorCode.OK else result))
            return
        replies = [result] if isinstance(result, Message) else list(result or ())
        with self.link.batch():  # one write for all of them on a byte stream
            for r in replies:
                self._reply(r.with_seq(msg.seq))

    def _execute(self, msg: Message) -> Message:
        s = BY_NAME[msg.name]
        fn = self.handlers.get(msg.name, self.handler)
        if fn is None:
            return self._nack(msg.seq, s.id, ErrorCode.UNKNOWN_MESSAGE)
        try:
            result = fn(msg)
        except NackError as exc:
            return self._nack(msg.seq, s.id, exc.code, exc.field_index)
        except Exception:
            self._internal_error(msg)
            raise
        if result is None or result is ErrorCode.OK or not isinstance(result, ErrorCode):
            return Message("ACK", {"ref_seq": msg.seq, "ref_id": s.id}, msg.seq, self.identity.node_id)
        return self._nack(msg.seq, s.id, result)

    def _internal_error(self, msg: Message) -> None:
        """A handler raised something other than NackError: a bug, reported, never silent."""
        log.exception("%s: handler failed on %s", self.link.name, msg)
        self._reply(self._nack(msg.seq, spec(msg.name).id, ErrorCode.INTERNAL))

    def _nack(self, seq: int, msg_id: int, code: ErrorCode, field_index: int = 255) -> Message:
        return Message(
            "NACK",
            {"ref_seq": seq, "ref_id": msg_id, "error": code, "field_index": field_index},
            seq,
            self.identity.node_id,
        )

    def _reply(self, msg: Message) -> None:
        if msg.node != self.identity.node_id:
            msg = Message(msg.name, msg.values, msg.seq, self.identity.node_id)
        self.link.send(msg)

    def _on_invalid(self, bad: InvalidFrame) -> None:
        # only a device answers (a commander never transmits ACK/NACK: one transmitter per
        # CAN id), and only for frames it could have been meant to execute
        if not self._device:
            return
        s = BY_ID.get(bad.msg_id)
        if s is not None and s.reliability in (Reliability.REPLY, Reliability.TELEMETRY):
            return
        nack = self._nack(bad.seq, bad.msg_id, bad.error.code, bad.error.field_index)
        if s is not None and s.reliability is Reliability.COMMAND:
            # a command frame refused before it could run (bad length, a field out of
            # range) consumes its SEQ like any refusal: the commander moves on (§4)
            answer = self.receiver.answer(bad.seq, bad.msg_id, lambda: nack,
                                          lambda code: self._nack(bad.seq, bad.msg_id, code))
            if answer is not None:
                self._reply(answer)
            return
        if s is None and self.receiver.classify(bad.seq) is Verdict.NEW:
            # an unknown id may have been meant as the next command: consume its SEQ so that
            # a commander that counted it goes on (anything else is NACKed and forgotten)
            self.receiver.answer(bad.seq, bad.msg_id, lambda: nack, lambda code: nack)
        self._reply(nack)

    def close(self) -> None:
        """Close the link (idempotent)."""
        self.link.close()

    def __enter__(self) -> Peer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
