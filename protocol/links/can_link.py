"""A link over a python-can bus: one message = one classic CAN frame (:mod:`protocol.can`)."""

from __future__ import annotations

import time
from typing import Any

from protocol.can import EXT_MSG_BITS, MAX_NODE, MSG_BITS, decode_can, encode_can, is_extended
from protocol.errors import DecodeError, LinkError
from protocol.links.base import InvalidFrame, Link
from protocol.messages import Message, spec

__all__ = ["CanLink"]


class CanLink(Link[Any]):
    """Messages to and from CAN node ``node`` on a python-can bus.

    Only data frames of that node pass, standard ids (messages 0..31) and extended ids
    (messages 32..255) (a hardware filter where the interface has one, else python-can's
    software filter); error, remote and FD frames are counted in ``stats.rx_ignored``. ``own_bus``: shut the bus down on :meth:`close`.
    """

    carries_seq = False

    def __init__(self, bus: Any, node: int, *, own_bus: bool = True, name: str | None = None) -> None:
        if not 0 <= node <= MAX_NODE:
            raise ValueError(f"CAN node id {node!r} outside [0, {MAX_NODE}]")
        super().__init__(name or f"can:{bus.channel_info}:node{node}")
        self.bus = bus
        self.node = node
        self._own_bus = own_bus
        #: frames of other nodes the bus delivered and this link dropped (software filter)
        self.foreign_frames = 0
        bus.set_filters([
            {"can_id": node << MSG_BITS, "can_mask": MAX_NODE << MSG_BITS, "extended": False},
            {"can_id": node << EXT_MSG_BITS, "can_mask": 0x1FFFFFFF & ~0xFF, "extended": True},
        ])

    def _encode(self, msg: Message) -> Any:
        import can  # lazily: python-can is needed only for CAN links

        arb, data = encode_can(msg, self.node)
        return can.Message(arbitration_id=arb, data=data, is_extended_id=is_extended(spec(msg.name).id), is_fd=False)

    def _decode(self, unit: Any) -> Message | InvalidFrame:
        ext = bool(unit.is_extended_id)
        try:
            return decode_can(unit.arbitration_id, bytes(unit.data), ext)
        except DecodeError as exc:
            if ext:
                return InvalidFrame(0, unit.arbitration_id & 0xFF, unit.arbitration_id >> EXT_MSG_BITS & MAX_NODE, exc)
            return InvalidFrame(0, unit.arbitration_id & 0x1F, unit.arbitration_id >> MSG_BITS, exc)

    def _send_internal(self, unit: Any) -> None:
        import can

        try:
            self.bus.send(unit, timeout=1.0)
        except can.CanError as exc:
            raise LinkError(f"{self.name}: CAN send failed: {exc}") from exc
        self.stats.tx_bytes += len(unit.data)

    def _recv_internal(self, timeout: float | None) -> list[Any]:
        # Not ``bus.recv(timeout)``: for interfaces that filter in software (virtual, slcan,
        # serial) it returns None after the first frame of another node when timeout is 0,
        # even with frames of ours queued behind it, so a per-tick poll falls further behind
        # every tick. Call the bus's receive hook until a frame of ours, an empty queue or
        # the deadline -- what BusABC.recv does, without giving up early.
        import can

        bus = self.bus
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                frame, filtered = bus._recv_internal(timeout=remaining)
            except can.CanError as exc:
                raise LinkError(f"{self.name}: CAN receive failed: {exc}") from exc
            if frame is None:
                return []
            if not (filtered or bus._matches_filters(frame)):
                self.foreign_frames += 1
                continue
            if frame.is_error_frame or frame.is_remote_frame or frame.is_fd:
                self.stats.rx_ignored += 1
                return []
            return [frame]

    def _close_internal(self) -> None:
        if self._own_bus:
            self.bus.shutdown()
