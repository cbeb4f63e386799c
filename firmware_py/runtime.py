"""The firmware as a running program: executive, control task, host server, listener.

:class:`FirmwareRuntime` registers the tasks on one :class:`~firmware_py.executive.Executive`:

================  ======  ========  ==========================================================
task              period  priority  does
================  ======  ========  ==========================================================
``control``       1       0         the control tick (board sample in, loops, supervisor)
``board_out``     1       1         a streaming board port only: sends the drive the control
                                    tick has just computed (it does not wait for the next tick)
``host``          1       10        host messages in (at most HOST_MESSAGES_PER_TICK), status
                                    and telemetry out: budgeted, never blocks
``accept``        ~20 ms  20        a new host connection becomes a session (TCP listener)
``housekeeping``  ~50 ms  30        the garbage collector, out of the tick (:meth:`realtime`),
                                    and the missed-tick watch (``on_late``)
================  ======  ========  ==========================================================

It runs until ``stop()`` is true, checked between chunks of slots, then ramps the output
to 0 V below the stick limit (a stick-slip stage holds by friction at 0 V) before the
links close. The tick source decides wall clock or lock-step; nothing here reads a clock.

:meth:`FirmwareRuntime.realtime` prepares the process for a shared machine (SPEC §3.1):
optional CPU pinning, ``gc.freeze()`` after start-up with the automatic collector off (the
``housekeeping`` task collects every 50 ms at the lowest priority: the youngest generation,
every 10th time the middle one, every 100th all of them), SCHED_FIFO
when asked and permitted, and otherwise, when asked, a short SCHED_OTHER time slice (Linux
>= 6.12's EEVDF scheduler: a task with a shorter slice gets an earlier virtual deadline,
so its wake-up takes a CPU from a longer-slice task sooner; no privilege needed); what was
refused is reported, never assumed.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import logging
import os
import select
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from firmware_py.clocks import TickSource
from firmware_py.executive import Executive, ExecutiveStats
from firmware_py.firmware import Firmware
from firmware_py.host_server import FirmwareServer
from firmware_py.timing import MissedTickWatch
from protocol.errors import LinkError
from protocol.links.base import Link
from protocol.links.tcp import TcpServer

__all__ = ["FirmwareRuntime", "HostListener", "RealtimeReport", "set_sched_slice", "SLICE_MIN_NS", "SLICE_MAX_NS"]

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


@dataclass(frozen=True)
class RealtimeReport:
    """What :meth:`FirmwareRuntime.realtime` got: ``cpus`` pinned to (None: not pinned),
    ``sched`` ("fifo" or "other"), ``gc_frozen`` objects, ``slice_ns``: the SCHED_OTHER time
    slice the kernel reports after a request (ns; None: not asked for, or not granted), and
    ``refused``: one line per request the OS refused (empty if none)."""

    cpus: tuple[int, ...] | None
    sched: str
    gc_frozen: int
    refused: tuple[str, ...] = ()
    slice_ns: int | None = None

    def line(self) -> str:
        """``cpus=0 sched=fifo gc=frozen`` style text for the ready line (`` slice_us=100``
        after it when a slice was granted)."""
        cpus = ",".join(map(str, self.cpus)) if self.cpus is not None else "any"
        text = f"cpus={cpus} sched={self.sched} gc=frozen"
        return text + (f" slice_us={self.slice_ns / 1e3:g}" if self.slice_ns is not None else "")


#: (sched_setattr, sched_getattr) syscall numbers by machine: the C library has no wrapper
_SCHED_ATTR_SYSCALLS = {"x86_64": (314, 315), "aarch64": (274, 275)}
#: the slice range Linux accepts for SCHED_OTHER (ns): 0.1 ms .. 100 ms
SLICE_MIN_NS, SLICE_MAX_NS = 100_000, 100_000_000


class _SchedAttr(ctypes.Structure):
    """``struct sched_attr`` (SCHED_ATTR_SIZE_VER1, 56 bytes)."""

    _fields_ = [("size", ctypes.c_uint32), ("sched_policy", ctypes.c_uint32), ("sched_flags", ctypes.c_uint64),
                ("sched_nice", ctypes.c_int32), ("sched_priority", ctypes.c_uint32),
                ("sched_runtime", ctypes.c_uint64), ("sched_deadline", ctypes.c_uint64),
                ("sched_period", ctypes.c_uint64), ("sched_util_min", ctypes.c_uint32),
                ("sched_util_max", ctypes.c_uint32)]


def set_sched_slice(slice_ns: int) -> int:
    """Ask for SCHED_OTHER with a time slice of ``slice_ns`` (ns, in [:data:`SLICE_MIN_NS`,
    :data:`SLICE_MAX_NS`]) for the calling thread, keeping its nice value; returns the slice
    the kernel reports afterwards (ns). Raises ``OSError`` if the call is refused or missing,
    and when the kernel ignores the request (before 6.12 ``sched_runtime`` means nothing to
    SCHED_OTHER)."""
    if not SLICE_MIN_NS <= slice_ns <= SLICE_MAX_NS:
        raise ValueError(f"slice {slice_ns!r} ns outside [{SLICE_MIN_NS}, {SLICE_MAX_NS}]")
    numbers = _SCHED_ATTR_SYSCALLS.get(os.uname().machine)
    if numbers is None:
        raise OSError(f"sched_setattr: not known on {os.uname().machine}")
    libc = ctypes.CDLL(None, use_errno=True)
    attr = _SchedAttr()
    if libc.syscall(numbers[1], 0, ctypes.byref(attr), ctypes.sizeof(attr), 0) != 0:
        raise OSError(ctypes.get_errno(), f"sched_getattr: {os.strerror(ctypes.get_errno())}")
    nice = attr.sched_nice
    attr = _SchedAttr(size=ctypes.sizeof(_SchedAttr), sched_policy=os.SCHED_OTHER, sched_nice=nice,
                      sched_runtime=int(slice_ns))
    if libc.syscall(numbers[0], 0, ctypes.byref(attr), 0) != 0:
        raise OSError(ctypes.get_errno(), f"sched_setattr: {os.strerror(ctypes.get_errno())}")
    got = _SchedAttr()
    if libc.syscall(numbers[1], 0, ctypes.byref(got), ctypes.sizeof(got), 0) != 0:
        raise OSError(ctypes.get_errno(), f"sched_getattr: {os.strerror(ctypes.get_errno())}")
    if got.sched_runtime != slice_ns:
        raise OSError(f"the kernel ignored the slice (it reports {got.sched_runtime} ns; EEVDF slices need Linux >= 6.12)")
    return int(got.sched_runtime)


#: slots a shutdown always runs (the ESTOP ramp's drive sent and its effect sampled), and the
#: chunk it runs in while it waits for the board's output to reach 0 V
_SHUTDOWN_MIN_SLOTS = 8
_SHUTDOWN_CHUNK_SLOTS = 4
#: the housekeeping task's collections (every 50 ms): the middle generation every this many,
#: all generations every this many (the youngest on the others)
GC_MIDDLE_EVERY = 10
GC_FULL_EVERY = 100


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
        # host_in before control (a setpoint that arrived since the last tick acts in this
        # one), host after board_out
        self.server.add_tasks(self.executive)
        self.executive.add_task("control", firmware.tick, period_ticks=1, priority=0)
        post = getattr(firmware.board, "post", None)
        if post is not None:  # a streaming port: the drive leaves as soon as it is computed
            def board_out(t_s: float) -> None:
                post(t_s, firmware.drive)

            self.executive.add_task("board_out", board_out, period_ticks=1, priority=1)
        accept_every = max(1, round(0.02 / clock.period_s))
        self.executive.add_task("accept", self._accept, period_ticks=accept_every, priority=20)
        #: called with the missed fraction of a 1 s window above 5 % (``stickslip up`` warns)
        self.on_late: Callable[[float], None] | None = None
        self.watch = MissedTickWatch(self.executive, window_slots=max(1, round(1.0 / clock.period_s)))
        self._collect = False
        self._gc_calls = 0
        house_every = max(1, round(0.05 / clock.period_s))
        self.executive.add_task("housekeeping", self._housekeeping, period_ticks=house_every, priority=30,
                                phase=house_every // 2)

    def _housekeeping(self, t_s: float) -> None:
        if self._collect:
            # everything from start-up is frozen; of what is new, the youngest generation each
            # call, the middle one every 10th and all every 100th (5 s). A full collection
            # each call walked everything that survived since start-up: the task took 120 us
            # on average at 2 kHz (42 us so; 33 us with no collection) and 240-260 us at
            # 5 kHz, longer than a tick there (BENCHMARKS.md, "MOVE_STARTED ...; the collector")
            self._gc_calls = n = self._gc_calls + 1
            gc.collect(2 if n % GC_FULL_EVERY == 0 else 1 if n % GC_MIDDLE_EVERY == 0 else 0)
        late = self.watch.check()
        if late is not None and self.on_late is not None:
            self.on_late(late)

    def realtime(self, *, cpus: Iterable[int] | None = None, fifo_priority: int | None = None,
                 slice_ns: int | None = None) -> RealtimeReport:
        """Prepare the process for its loop: pin to ``cpus`` (None: leave), freeze what
        start-up allocated and keep the automatic collector out of the tick, and switch to
        SCHED_FIFO at ``fifo_priority`` (1..99; None: stay SCHED_OTHER). ``slice_ns``: while
        SCHED_OTHER (no FIFO asked for, or refused), ask for this time slice (ns, 100 us ..
        100 ms; None: the kernel's default, 0.7-3 ms): :func:`set_sched_slice`. Call once,
        after start-up, before :meth:`run`. A refusal by the OS is reported in the result."""
        if slice_ns is not None and not SLICE_MIN_NS <= slice_ns <= SLICE_MAX_NS:
            raise ValueError(f"time slice {slice_ns} ns outside [{SLICE_MIN_NS}, {SLICE_MAX_NS}]")
        refused: list[str] = []
        pinned: tuple[int, ...] | None = None
        if cpus is not None:
            want = sorted(set(cpus))
            try:
                os.sched_setaffinity(0, want)
                pinned = tuple(sorted(os.sched_getaffinity(0)))
            except (OSError, ValueError) as exc:
                refused.append(f"CPU pinning to {want} refused: {exc}")
        sched = "other"
        if fifo_priority is not None:
            if not 1 <= fifo_priority <= 99:
                raise ValueError(f"SCHED_FIFO priority {fifo_priority} outside [1, 99]")
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
                sched = "fifo"
            except (OSError, AttributeError) as exc:
                refused.append(f"SCHED_FIFO refused ({exc}): running SCHED_OTHER")
        granted: int | None = None
        if slice_ns is not None and sched == "other":  # (sched_setattr to OTHER would end FIFO)
            try:
                granted = set_sched_slice(slice_ns)
            except OSError as exc:
                refused.append(f"time slice of {slice_ns / 1e3:g} us not granted ({exc}): the kernel's default")
        gc.collect()
        gc.freeze()
        gc.disable()
        self._collect = True
        return RealtimeReport(pinned, sched, gc.get_freeze_count(), tuple(refused), granted)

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
            # at most 150 V at the stop ramp rate, plus margin; done as soon as the board's
            # samples show 0 V and the generator idle (0.2 s of every stop at 2 kHz before),
            # after a few slots for the ramp's drive to have gone out and been sampled
            n = ramp_slots if ramp_slots is not None else int(2e-3 / self.clock.period_s) + 400
            least = min(n, _SHUTDOWN_MIN_SLOTS)
            self.executive.run(least)
            done = least
            while done < n and not fw.output_at_rest:
                step = min(_SHUTDOWN_CHUNK_SLOTS, n - done)
                self.executive.run(step)
                done += step
        self.server.detach()
        self.listener.close()
        fw.board.close()
        if self._collect:
            self._collect = False
            gc.enable()
            gc.unfreeze()
