"""A passive CAN listener that decodes every node: ``stickslip monitor can:INTERFACE:CHANNEL``.

It opens one python-can bus with no filters and never sends. Every frame is written to
the log (a python-can writer: ``.asc``, ``.blf`` or ``.log`` = candump, chosen by
:func:`can.Logger` from the extension) as received, then decoded
(:class:`~host.monitor.rows.CanDecoder`) and handed to the sinks. The bus' own receive
queue is the buffer between the bus and a slow sink.

On a python-can ``virtual`` channel the stack's :class:`~host.stack.can_stack.AcceptingVirtualBus`
buses still deliver every frame to a plain ``virtual`` bus such as this one.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from host.monitor.rows import CanDecoder, Row

__all__ = ["CanMonitor", "CAN_LOG_SUFFIXES", "open_bus", "parse_can_source"]

#: CAN log formats (python-can writers and readers, chosen by extension)
CAN_LOG_SUFFIXES = (".asc", ".blf", ".log")


def parse_can_source(source: str) -> tuple[str, str, dict[str, Any]]:
    """``can:INTERFACE:CHANNEL[?bitrate=N]`` -> ``(interface, channel, options)``.

    ``ValueError`` for a malformed source, a ``node`` option (the monitor hears every
    node) or python-can's ``udp_multicast`` (its frames leave the loopback interface)."""
    from protocol.links import parse_can_url

    interface, channel, opts = parse_can_url(source)
    if "node" in opts:
        raise ValueError(f"{source!r}: the monitor listens to every node; drop ?node=")
    if interface == "udp_multicast":
        raise ValueError("udp_multicast is refused: its frames leave the loopback interface")
    return interface, channel, opts


def open_bus(source: str) -> Any:
    """A python-can bus for ``can:INTERFACE:CHANNEL`` (no filters, never sends)."""
    import can

    interface, channel, opts = parse_can_source(source)
    return can.Bus(interface=interface, channel=channel, **opts)


def open_can_log(path: str | Path) -> Any:
    """A python-can writer for ``path`` (by extension, :data:`CAN_LOG_SUFFIXES`)."""
    import can

    suffix = Path(path).suffix.lower()
    if suffix not in CAN_LOG_SUFFIXES:
        raise ValueError(f"CAN log {str(path)!r}: use one of {', '.join(CAN_LOG_SUFFIXES)} "
                         "(python-can ASC, BLF, candump)")
    return can.Logger(str(path))


class CanMonitor:
    """Receive every frame of ``bus`` in a thread: log it, decode it, hand the row to ``sinks``.

    ``bus``: an open python-can bus (``own_bus``: shut down on :meth:`close`). ``log``: a
    CAN log path (:data:`CAN_LOG_SUFFIXES`) or None. ``max_frames``: stop after this many
    (None: until :meth:`close`). ``poll_s``: receive every this many seconds (a frame is
    shown at most that late). :attr:`done` is set when it has stopped by itself.
    """

    def __init__(self, bus: Any, *, sinks: Sequence[Callable[[Row], None]] = (), log: str | Path | None = None,
                 own_bus: bool = True, max_frames: int | None = None, poll_s: float = 0.01) -> None:
        self.bus = bus
        self.sinks = list(sinks)
        self.decoder = CanDecoder()
        self.frames = 0
        self.max_frames = max_frames
        self.poll_s = poll_s
        self._own_bus = own_bus
        self._writer = open_can_log(log) if log is not None else None
        self._stop = threading.Event()
        self.done = threading.Event()
        self._closed = False
        self.errors: list[BaseException] = []
        self._thread = threading.Thread(target=self._run, name="can-monitor", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import can

        bus, writer, row_of, sinks = self.bus, self._writer, self.decoder.message_row, self.sinks
        try:
            while not self._stop.wait(self.poll_s):
                # poll, then drain: one wake-up per poll_s rather than per frame (a waiting
                # receiver is woken by every frame, which on an in-process bus costs the stack)
                m = bus.recv(0)
                while m is not None:
                    if writer is not None:
                        writer.on_message_received(m)
                    row = row_of(m)
                    self.frames += 1
                    for sink in sinks:
                        sink(row)
                    if self.max_frames is not None and self.frames >= self.max_frames:
                        return
                    m = bus.recv(0)
        except (can.CanError, OSError, ValueError) as exc:
            self.errors.append(exc)
        finally:
            self.done.set()

    def drain(self, quiet_s: float = 0.1, timeout_s: float = 5.0) -> None:
        """Wait until no frame has arrived for ``quiet_s`` (or ``timeout_s`` passed)."""
        deadline = time.monotonic() + timeout_s
        last, since = self.frames, time.monotonic()
        while time.monotonic() < deadline and not self.done.is_set():
            time.sleep(0.01)
            if self.frames != last:
                last, since = self.frames, time.monotonic()
            elif time.monotonic() - since >= quiet_s:
                return

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop receiving, close the log and (``own_bus``) the bus. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(timeout_s)
        if self._writer is not None:
            self._writer.stop()
        if self._own_bus:
            with contextlib.suppress(Exception):
                self.bus.shutdown()

    def __enter__(self) -> CanMonitor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
