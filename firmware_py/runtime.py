"""The firmware as a running program: executive, control task, host server, listener.

:class:`FirmwareRuntime` registers the tasks on one :class:`~firmware_py.executive.Executive`:

====================  ======  ========  =====================================================
task                  period  priority  does
====================  ======  ========  =====================================================
``control``           1       0         the control tick (board exchange, loops, supervisor)
``host``              1       10        host messages in, status/telemetry out (never blocks)
``accept``            ~20 ms  20        a new host connection becomes a session (TCP listener)
====================  ======  ========  =====================================================

It runs until ``stop()`` is true, checked between chunks of slots, then ramps the output
to 0 V below the stick limit (a stick-slip stage holds by friction at 0 V) before the
links close. The tick source decides wall clock or lock-step; nothing here reads a clock.
"""

from __future__ import annotations

import contextlib
import logging
import select
from collections.abc import Callable
from typing import Any

from firmware_py.clocks import TickSource
from firmware_py.executive import Executive, ExecutiveStats
from firmware_py.firmware import Firmware
from firmware_py.host_server import FirmwareServer
from protocol.errors import LinkError
from protocol.links.base import Link
from protocol.links.tcp import TcpServer

__all__ = ["FirmwareRuntime", "HostListener"]

log = logging.getLogger("firmware_py.runtime")


class HostListener:
    """Where hosts connect: a TCP listener (up to
    :data:`~firmware_py.host_server.MAX_HOST_CLIENTS` sessions, at most one in control) or
    a fixed link (pty master, CAN bus) attached once."""

    def __init__(self, *, tcp: TcpServer | None = None, link: Link[Any] | None = None) -> None:
        if (tcp is None) == (link is None):
            raise ValueError("give exactly one of tcp= or link=")
        self.tcp = tcp
        self.link = link

    @property
    def url(self) -> str:
        if self.tcp is not None:
            return self.tcp.url
        assert self.link is not None
        return self.link.name

    def poll_new(self) -> Link[Any] | None:
        """A newly connected host link, if any (never blocks)."""
        if self.link is not None:
            link, self.link = self.link, None
            return link
        if self.tcp is None:
            return None  # the fixed link has been handed out: no other host can come
        ready, _, _ = select.select([self.tcp.sock], [], [], 0)
        if not ready:
            return None
        try:
            return self.tcp.accept(timeout=0)
        except (OSError, LinkError):
            return None

    def close(self) -> None:
        if self.tcp is not None:
            self.tcp.close()
        if self.link is not None:
            self.link.close()


class FirmwareRuntime:
    """Run ``firmware`` on ``clock`` serving hosts from ``listener``; ``token``: what TCP
    hosts must present in their SESSION (None: no token)."""

    def __init__(self, firmware: Firmware, clock: TickSource, listener: HostListener, *, node_id: int = 0,
                 token: int | None = None) -> None:
        self.firmware = firmware
        self.clock = clock
        self.listener = listener
        # a fixed link (pty, CAN bus) is its own trust boundary: the token guards the TCP port
        self.server = FirmwareServer(firmware, node_id=node_id, token=token if listener.tcp is not None else None)
        self.executive = Executive(clock)
        firmware.use_executive(self.executive)
        self.executive.add_task("control", firmware.tick, period_ticks=1, priority=0)
        self.executive.add_task("host", self.server.tick, period_ticks=1, priority=10)
        accept_every = max(1, round(0.02 / clock.period_s))
        self.executive.add_task("accept", self._accept, period_ticks=accept_every, priority=20)

    def _accept(self, t_s: float) -> None:
        link = self.listener.poll_new()
        if link is not None:
            log.info("host connected on %s", link.name)
            self.server.attach(link)

    def run(self, stop: Callable[[], bool], *, chunk_slots: int = 50) -> ExecutiveStats:
        """Run until ``stop()``; then ramp to 0 V and return the executive's statistics."""
        while not stop():
            self.executive.run(chunk_slots)
        return self.executive.stats()

    def shutdown(self, *, ramp_slots: int | None = None) -> None:
        """Ramp the output to 0 V (emergency-stop path: below the stick limit) and close."""
        fw = self.firmware
        with contextlib.suppress(Exception):
            fw.estop()
            # 150 V at the stop ramp rate, plus margin
            n = ramp_slots if ramp_slots is not None else int(2e-3 / self.clock.period_s) + 400
            self.executive.run(n)
        self.server.detach()
        self.listener.close()
        fw.board.close()
