"""Links: whole protocol messages over serial ports, TCP, CAN or in-process queues.

:func:`open_link` picks the transport from a URL and imports its backend lazily (pyserial
only for serial URLs, python-can only for CAN), so a missing optional dependency fails only
when that transport is chosen:

============================================  ==================================================
URL                                           link
============================================  ==================================================
``/dev/pts/3``, ``/dev/ttyUSB0``              serial port or pty via pyserial; put in raw mode
``socket://127.0.0.1:PORT``                   TCP client (pyserial), TCP_NODELAY set on our side
``loop://``                                   pyserial loopback: reads back its own writes
``spy:///dev/pts/3?raw``                      pyserial hexdump tap (any pyserial URL works)
``can:INTERFACE:CHANNEL[?node=N&...]``        python-can bus, e.g. ``can:virtual:bus0?node=1``,
                                              ``can:socketcan:vcan0?node=2``
============================================  ==================================================

In-process pairs are not made from a URL: use :meth:`InProcessLink.pair`. Serial options:
``baudrate`` (keyword). CAN options (query string): ``node`` (0..63, default 0),
``bitrate``, ``receive_own_messages``, ``rx_queue_size``; anything else is refused.
"""

from __future__ import annotations

import socket
from collections.abc import Callable
from typing import Any
from urllib.parse import parse_qsl

from protocol.links.base import InvalidFrame, Link, LinkStats
from protocol.links.inprocess import InProcessLink

__all__ = [
    "Link",
    "LinkStats",
    "InvalidFrame",
    "InProcessLink",
    "open_link",
    "open_serial",
    "open_can",
    "parse_can_url",
]

def _flag(text: str) -> bool:
    if text.lower() in ("1", "true", "yes"):
        return True
    if text.lower() in ("0", "false", "no"):
        return False
    raise ValueError(text)


_CAN_OPTIONS: dict[str, Callable[[str], Any]] = {"node": int, "bitrate": int, "receive_own_messages": _flag,
                                                 "rx_queue_size": int}


def open_link(url: str, **options: Any) -> Link[Any]:
    """Open the link named by ``url`` (see the module doc). Raises ``ValueError`` for a
    malformed URL or unknown option, :class:`~protocol.errors.LinkError` if it cannot open."""
    if url.startswith("can:"):
        return open_can(url, **options)
    if url.startswith(("inproc:", "inprocess:")):
        raise ValueError("in-process links have no URL: use InProcessLink.pair()")
    return open_serial(url, **options)


def open_serial(url: str, baudrate: int = 115200) -> Link[Any]:
    """A :class:`~protocol.links.stream.SerialLink` on a pyserial port name or URL."""
    import serial  # lazily

    from protocol.errors import LinkError
    from protocol.links.stream import SerialLink, set_raw

    try:
        port = serial.serial_for_url(url, baudrate=baudrate, timeout=0, exclusive=None)
    except (serial.SerialException, ValueError, OSError) as exc:
        raise LinkError(f"cannot open {url!r}: {exc}") from exc
    try:
        sock = getattr(port, "_socket", None)
        if isinstance(sock, socket.socket):
            # pyserial's socket:// handler leaves Nagle on (pyserial #768): one frame per
            # segment, now
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        elif not url.startswith(("loop://", "rfc2217://")):
            try:
                fd = port.fileno()
            except Exception:  # URL handlers without a descriptor
                fd = None
            if fd is not None:
                import os

                if os.isatty(fd):
                    set_raw(fd)
                    port.reset_input_buffer()  # drop anything that arrived while cooked
        return SerialLink(port, name=url)
    except BaseException:
        port.close()
        raise


def parse_can_url(url: str) -> tuple[str, str, dict[str, Any]]:
    """``"can:virtual:bus0?node=1"`` -> ``("virtual", "bus0", {"node": 1})``."""
    rest = url[len("can:"):]
    rest, _, query = rest.partition("?")
    interface, sep, channel = rest.partition(":")
    if not interface or not sep or not channel:
        raise ValueError(f"CAN URL {url!r} must look like can:INTERFACE:CHANNEL[?node=N]")
    opts: dict[str, Any] = {}
    for key, value in parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)):
        conv = _CAN_OPTIONS.get(key)
        if conv is None:
            raise ValueError(f"CAN URL {url!r}: unknown option {key!r} (known: {', '.join(_CAN_OPTIONS)})")
        try:
            opts[key] = conv(value)
        except ValueError as exc:
            raise ValueError(f"CAN URL {url!r}: bad value for {key}: {value!r}") from exc
    return interface, channel, opts


def open_can(url: str, *, link_class: type[Any] | None = None, bus_class: type[Any] | None = None,
             **options: Any) -> Link[Any]:
    """A :class:`~protocol.links.can_link.CanLink` on a python-can bus named by ``url``.

    ``link_class``: a CanLink subclass to build instead; ``bus_class``: a bus class to
    instantiate as ``bus_class(channel, **options)`` instead of ``can.Bus(interface=...)``
    (e.g. a virtual bus with delivery-side filtering)."""
    import can  # lazily

    from protocol.errors import LinkError
    from protocol.links.can_link import CanLink

    interface, channel, opts = parse_can_url(url)
    for key in options:
        if key not in _CAN_OPTIONS:
            raise ValueError(f"unknown CAN option {key!r} (known: {', '.join(_CAN_OPTIONS)})")
    opts.update(options)
    node = int(opts.pop("node", 0))
    try:
        if bus_class is not None:
            bus = bus_class(channel, **opts)
        else:
            bus = can.Bus(interface=interface, channel=channel, **opts)
    except (can.CanError, ValueError, OSError, ImportError) as exc:
        raise LinkError(f"cannot open {url!r}: {exc}") from exc
    try:
        return (link_class or CanLink)(bus, node, name=url)
    except BaseException:
        bus.shutdown()
        raise
