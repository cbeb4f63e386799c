"""In-process links: two connected ends in one process, for tests and lock-step runs.

Messages are still encoded and decoded (so range checks and float32 rounding are the same
as on a wire); the unit is ``(seq, msg_id, payload)``. Two delivery modes per end:

* queued (default): :meth:`send` puts the unit into the peer's thread-safe queue, and the
  peer's :meth:`recv` takes it, in any thread;
* synchronous: after ``peer.set_handler(fn)``, :meth:`send` decodes the unit and calls
  ``fn(message)`` in the sender's thread before returning, which is deterministic
  lock-step. With both ends synchronous (``Peer.handle`` as each end's handler, as
  ``host.sim.lockstep`` wires them) a firmware tick's ADVANCE runs the board's handler,
  whose BOARD_SAMPLE reaches the firmware's Peer before the firmware's ``send`` returns:
  the request is answered with no queue and no clock read. A message the handler does not
  consume (``fn`` returns it) is queued for :meth:`recv`.
"""

from __future__ import annotations

import queue
from collections.abc import Callable, Mapping
from typing import Any

from protocol.errors import DecodeError, LinkClosed
from protocol.links.base import InvalidFrame, Link
from protocol.messages import _BY_NAME, Message, MessageSpec, decode, spec

__all__ = ["InProcessLink"]

_Unit = tuple[int, int, bytes]
_CLOSED = (-1, -1, b"")  # sentinel put into the peer's queue when an end closes


class InProcessLink(Link[_Unit]):
    """One end of an in-process pair; make both with :meth:`pair`."""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self._queue: queue.SimpleQueue[_Unit] = queue.SimpleQueue()
        self._peer: InProcessLink | None = None
        self._handler: Callable[[Message], Message | None] | None = None
        # (the other end's synchronous handler, the other end): set by its set_handler
        self._sync: tuple[Callable[[Message], Message | None], InProcessLink] | None = None
        self._peer_closed = False

    @classmethod
    def pair(cls, name: str = "inproc") -> tuple[InProcessLink, InProcessLink]:
        """Two connected ends ``name.a`` and ``name.b``."""
        a, b = cls(f"{name}.a"), cls(f"{name}.b")
        a._peer, b._peer = b, a
        return a, b

    def set_handler(self, handler: Callable[[Message], Message | None] | None) -> None:
        """Deliver messages sent by the peer synchronously to ``handler`` (None: queue them).
        What ``handler`` returns (a message it did not consume, e.g. ``Peer.handle``'s) is
        queued for :meth:`recv`, as if it had arrived."""
        self._handler = handler
        peer = self._peer
        if peer is not None:
            peer._sync = None if handler is None or self._closed or peer._closed else (handler, self)

    def send(self, msg: Message) -> None:
        """As :meth:`Link.send`; with a synchronous peer (lock-step) in one step: encode
        (or take the message's payload), decode it as the peer would a frame, hand it over."""
        s = _BY_NAME.get(msg.name)
        if self._sync is None or s is None:
            super().send(msg)  # queued delivery, and every error path
            return
        self.send_encoded(s, msg.values, msg.seq, msg.node, msg.payload)

    def send_encoded(self, s: MessageSpec, values: Mapping[str, Any], seq: int, node: int,
                     payload: bytes | None) -> None:
        """As :meth:`Link.send_encoded`. With a synchronous peer no :class:`Message` is built
        on this side: the payload (encoded here if None) is decoded as the peer would a
        frame, and the peer's handler gets that message before this returns."""
        sync = self._sync
        if sync is None:
            super().send_encoded(s, values, seq, node, payload)  # queued delivery, and every error path
            return
        if payload is None:
            payload = s.encode(values)
        seq &= 0xFF
        stats = self.stats
        stats.tx_messages += 1
        stats.tx_bytes += len(payload)
        handler, peer = sync
        try:
            received = s.decode_message(payload, seq, 0)
        except DecodeError as exc:
            peer._invalid(InvalidFrame(seq, s.id, 0, exc))
            return
        peer.stats.rx_messages += 1
        unconsumed = handler(received)
        if unconsumed is not None:
            peer._rx.append(unconsumed)
            peer.stats.rx_messages -= 1  # counted again when recv() delivers it

    def _encode(self, msg: Message) -> _Unit:
        s = spec(msg.name)
        payload = msg.payload
        return (msg.seq & 0xFF, s.id, s.encode(msg.values) if payload is None else payload)

    def _decode(self, unit: _Unit) -> Message | InvalidFrame:
        try:
            return decode(unit[1], unit[2], unit[0])
        except DecodeError as exc:
            return InvalidFrame(unit[0], unit[1], 0, exc)

    def _send_internal(self, unit: _Unit) -> None:
        peer = self._peer
        if peer is None or peer._closed:
            raise LinkClosed(f"{self.name}: the other end is closed")
        self.stats.tx_bytes += len(unit[2])
        peer._queue.put(unit)  # synchronous delivery is send()'s own path

    def _recv_internal(self, timeout: float | None) -> list[_Unit]:
        if self._peer_closed:
            raise LinkClosed(f"{self.name}: the other end is closed")
        try:
            unit = self._queue.get(timeout=timeout) if timeout != 0 else self._queue.get_nowait()
        except queue.Empty:
            return []
        if unit is _CLOSED:
            self._peer_closed = True
            raise LinkClosed(f"{self.name}: the other end is closed")
        units = [unit]
        while True:  # drain what is already there: one wake-up, many messages
            try:
                unit = self._queue.get_nowait()
            except queue.Empty:
                break
            if unit is _CLOSED:
                self._peer_closed = True
                break
            units.append(unit)
        return units

    def _close_internal(self) -> None:
        peer = self._peer
        if peer is not None and not peer._closed:
            peer._queue.put(_CLOSED)
        self._handler = None
        self._sync = None
        if peer is not None:
            peer._sync = None  # nothing is delivered to or from a closed end synchronously
