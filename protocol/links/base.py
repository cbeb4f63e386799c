"""The one link interface: whole messages in and out, whatever the transport.

A template method, as python-can's ``BusABC``: the public :meth:`Link.send` and
:meth:`Link.recv` own validation, timeouts, statistics, logging and error translation,
and call a few small protected hooks that each backend overrides:

* ``_encode(msg) -> unit`` and ``_decode(unit) -> Message | InvalidFrame`` (the transport's
  unit: a framed byte string, a CAN frame, an in-process tuple);
* ``_send_internal(unit)``, ``_recv_internal(timeout) -> list[unit]`` (may return early
  or with nothing; the base loops until the deadline) and ``_close_internal()``.

Threading: one thread may send while another receives; two concurrent receivers are not
supported (as for a serial port).
"""

from __future__ import annotations

import contextlib
import logging
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Generic, TypeVar

from protocol.errors import DecodeError, LinkClosed, LinkError
from protocol.messages import Message, MessageSpec

__all__ = ["Link", "LinkStats", "InvalidFrame", "InvalidHandler"]

log = logging.getLogger("protocol.link")

U = TypeVar("U")


@dataclass(frozen=True, slots=True)
class InvalidFrame:
    """A transport unit that arrived intact (CRC/CAN checked) but could not be decoded:
    unknown id, wrong length or a field out of range. A device answers it with a NACK."""

    seq: int
    msg_id: int
    node: int
    error: DecodeError


InvalidHandler = Callable[[InvalidFrame], None]


@dataclass
class LinkStats:
    tx_messages: int = 0
    rx_messages: int = 0
    tx_bytes: int = 0  #: payload-carrying bytes handed to the transport
    tx_dropped: int = 0  #: telemetry not sent because the peer reads too slowly (latest wins)
    rx_invalid: int = 0  #: intact but undecodable units (see :class:`InvalidFrame`)
    rx_ignored: int = 0  #: units that are not ours (CAN error/remote/extended frames)
    recv_timeouts: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class Link(ABC, Generic[U]):
    """Base class of every transport; use :func:`protocol.links.open_link` to make one."""

    #: every message carries its sequence number (serial, in-process); on CAN only COMMANDs do
    carries_seq: bool = True

    def __init__(self, name: str) -> None:
        self.name = name
        self.stats = LinkStats()
        #: called for every :class:`InvalidFrame` (after counting and logging it)
        self.on_invalid: InvalidHandler | None = None
        self._closed = False
        self._rx: deque[Message] = deque()

    # --- public template methods ------------------------------------------------------
    def send(self, msg: Message) -> None:
        """Encode and transmit one message. Raises :class:`~protocol.errors.EncodeError` for
        a bad value (nothing is sent), :class:`LinkClosed`, or :class:`LinkError`."""
        if self._closed:
            raise LinkClosed(f"{self.name}: link is closed")
        unit = self._encode(msg)
        try:
            self._send_internal(unit)
        except LinkError:
            raise
        except (OSError, ValueError) as exc:  # pyserial raises SerialException(OSError)
            raise LinkError(f"{self.name}: send failed: {exc}") from exc
        self.stats.tx_messages += 1
        if log.isEnabledFor(logging.DEBUG):
            log.debug("%s tx seq=%d %s", self.name, msg.seq, msg)

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """Send the frames sent inside this block together, in one write where the
        transport is a byte stream (:class:`~protocol.links.stream.StreamLink`): a request's
        replies reach the reader as one wakeup, not one per frame. Elsewhere (CAN: a frame
        is a frame; in-process) frames go out as they are sent."""
        yield

    def send_encoded(self, s: MessageSpec, values: Mapping[str, Any], seq: int, node: int,
                     payload: bytes | None) -> None:
        """:meth:`send` of the message ``s`` given by its parts (``payload``: its encoded
        ``values``, or None to encode them here): what a per-tick request or reply calls.
        A backend that hands payloads over as they are (the in-process link) delivers them
        without building the :class:`Message`; the others send one."""
        self.send(Message(s.name, values, seq, node, payload))

    def recv(self, timeout: float | None = None) -> Message | None:
        """The next message, or None if none arrived within ``timeout`` seconds
        (``None`` waits forever, 0 polls). Undecodable units are counted, logged and passed
        to :attr:`on_invalid`, never returned."""
        if self._rx:
            return self._deliver()
        if self._closed:
            raise LinkClosed(f"{self.name}: link is closed")
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                units = self._recv_internal(remaining)
            except LinkError:
                raise
            except (OSError, ValueError) as exc:
                raise LinkError(f"{self.name}: receive failed: {exc}") from exc
            for unit in units:
                self._accept(unit)
            if self._rx:
                return self._deliver()
            if remaining is not None and remaining <= 0.0:
                self.stats.recv_timeouts += 1
                return None

    def close(self) -> None:
        """Release the transport. Safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        try:
            self._close_internal()
        finally:
            log.debug("%s closed", self.name)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Link[U]:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<{type(self).__name__} {self.name} {state}>"

    # --- shared helpers for backends -------------------------------------------------------
    def _accept(self, unit: U) -> None:
        """Decode one unit into the receive queue (also used by synchronous delivery)."""
        m = self._decode(unit)
        if isinstance(m, InvalidFrame):
            self._invalid(m)
        else:
            self._rx.append(m)

    def _invalid(self, bad: InvalidFrame) -> None:
        self.stats.rx_invalid += 1
        log.info("%s rx invalid frame seq=%d id=%d: %s", self.name, bad.seq, bad.msg_id, bad.error)
        if self.on_invalid is not None:
            self.on_invalid(bad)

    def _deliver(self) -> Message:
        m = self._rx.popleft()
        self.stats.rx_messages += 1
        if log.isEnabledFor(logging.DEBUG):
            log.debug("%s rx seq=%d %s", self.name, m.seq, m)
        return m

    # --- hooks -------------------------------------------------------------------------------
    @abstractmethod
    def _encode(self, msg: Message) -> U:
        """The transport unit of ``msg`` (raise EncodeError for bad values)."""

    @abstractmethod
    def _decode(self, unit: U) -> Message | InvalidFrame:
        """The message in ``unit``, or an InvalidFrame saying why not."""

    @abstractmethod
    def _send_internal(self, unit: U) -> None:
        """Transmit one unit."""

    @abstractmethod
    def _recv_internal(self, timeout: float | None) -> list[U]:
        """Units that arrived within ``timeout`` (may be fewer, or none, or return early)."""

    @abstractmethod
    def _close_internal(self) -> None:
        """Release the transport (called once)."""


def describe_unit(unit: Any) -> str:  # pragma: no cover - debugging aid
    return repr(unit)
