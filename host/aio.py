"""An asyncio client: :class:`AsyncPositioner`, the :class:`~host.client.Positioner` API as
coroutines, for applications built on an event loop (ophyd-async, a Qt/asyncio GUI, a
service that drives several axes at once).

It does not reimplement the protocol. Each :class:`AsyncPositioner` owns one synchronous
:class:`~host.client.Positioner` and runs its calls on worker threads, so the event loop
never blocks on the link. A lock serializes the calls, because one link carries one
conversation at a time. A waiting call (:meth:`AsyncMove.wait`) gives up the lock while it
sleeps between two status reads, so ``status()``, ``stop()`` or ``estop()`` from another
task get through while a move is being waited on. Several axes move concurrently with
``asyncio.gather``.

Semantics are the synchronous client's, exception tree included (:class:`MoveFailed`,
:class:`MoveTimeout`, :class:`CommandRefused`, ...): ``await axis.move_to("1mm")`` returns
an :class:`AsyncMove` once the firmware has accepted the move; ``await move.wait(timeout)``
returns the final :class:`~host.client.Status`, and a timeout stops the axis unless
``stop_on_timeout=False``. Cancelling the task that awaits ``wait`` ends the wait within one
poll interval and leaves the axis moving (as leaving a sync wait loop would); call
``stop()`` to stop it.

Example::

    async with AsyncPositioner("socket://127.0.0.1:7700") as x, AsyncPositioner(url_y) as y:
        moves = await asyncio.gather(x.move_to("1mm"), y.move_to("-20um"))
        await asyncio.gather(*(m.wait(10) for m in moves))
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

from host.client import MoveStatus, Positioner, PositionerError, Status
from protocol.enums import Mode
from protocol.telemetry import TelemetrySample

__all__ = ["AsyncMove", "AsyncPositioner"]

T = TypeVar("T")

#: worker threads per positioner: one call in progress plus one waiting move and one slack
_WORKERS = 3


class _WaitCancelled(Exception):
    """Raised inside a worker's sleep when the awaiting task was cancelled."""


class AsyncMove:
    """A move in progress (the awaitable face of :class:`~host.client.MoveStatus`)."""

    def __init__(self, owner: AsyncPositioner, status: MoveStatus) -> None:
        self._owner = owner
        #: the synchronous move status (read its fields through :meth:`done` and friends)
        self.sync = status
        self.target_m = status.target_m
        self.distance_m = status.distance_m

    async def done(self) -> bool:
        """The move has ended (reached or failed); reads the status."""
        return await self._owner._call(lambda: self.sync.done)

    async def on_target(self) -> bool:
        """The firmware says on target and the move has ended; reads the status."""
        return await self._owner._call(lambda: self.sync.on_target)

    async def wait(self, timeout: float | None = None, *, poll_s: float = 0.01, stop_on_timeout: bool = True,
                   clock: Callable[[], float] | None = None, stall_s: float = 10.0) -> Status:
        """Wait for the move to end: as :meth:`host.client.MoveStatus.wait` (``timeout`` in s,
        default 2 x the nominal time + 2 s; ``clock``: e.g. the positioner's
        ``firmware_clock()``). Raises :class:`~host.client.MoveFailed` or
        :class:`~host.client.MoveTimeout`."""
        cancel = threading.Event()

        def run() -> Status:
            self._owner._tls.cancel = cancel
            try:
                return self.sync.wait(timeout, poll_s=poll_s, stop_on_timeout=stop_on_timeout, clock=clock,
                                      stall_s=stall_s)
            except _WaitCancelled:  # nobody awaits this result any more
                return self._owner.sync.last_status  # type: ignore[return-value]
            finally:
                self._owner._tls.cancel = None

        try:
            return await self._owner._call(run)
        except asyncio.CancelledError:
            cancel.set()  # the worker leaves the wait at its next sleep
            raise


class AsyncPositioner:
    """One axis, as coroutines. Arguments are :class:`~host.client.Positioner`'s (``url``
    None finds the stack as the CLI does; ``token``, ``take_over``, ``node_id``,
    ``timeout`` in s per command). Use ``async with`` or :meth:`open` / :meth:`close`."""

    def __init__(self, url: str | None = None, **kwargs: Any) -> None:
        if "sleep" in kwargs or "link" in kwargs:
            raise TypeError("AsyncPositioner takes a URL; its sleep is its own (it yields the link)")
        self._url = url
        self._kwargs = kwargs
        self._lock = threading.Lock()
        self._tls = threading.local()
        self._executor: ThreadPoolExecutor | None = None
        self._sync: Positioner | None = None

    # ------------------------------------------------------------------ plumbing
    def _sleep(self, seconds: float) -> None:
        """The sync client's sleep inside a call: the link is free meanwhile."""
        cancel = getattr(self._tls, "cancel", None)
        self._lock.release()
        try:
            if cancel is not None and cancel.wait(seconds):
                raise _WaitCancelled
            if cancel is None:
                time.sleep(seconds)
        finally:
            self._lock.acquire()

    async def _call(self, fn: Callable[[], T]) -> T:
        if self._executor is None:
            raise PositionerError("the AsyncPositioner is not open (use `async with` or `await open()`)")

        def locked() -> T:
            with self._lock:
                return fn()

        return await asyncio.get_running_loop().run_in_executor(self._executor, locked)

    @property
    def sync(self) -> Positioner:
        """The synchronous client underneath (for attributes such as ``identity``)."""
        if self._sync is None:
            raise PositionerError("the AsyncPositioner is not open")
        return self._sync

    async def open(self) -> AsyncPositioner:
        """Connect (handshake and session on a worker thread)."""
        if self._executor is None:
            self._executor = ThreadPoolExecutor(_WORKERS, thread_name_prefix="stickslip-aio")
        try:
            self._sync = await self._call(lambda: Positioner(self._url, sleep=self._sleep, **self._kwargs))
        except BaseException:
            await self.close()
            raise
        return self

    async def close(self) -> None:
        """Close the link (a move this client controls is stopped, as the sync client's
        close does) and the worker threads."""
        if self._sync is not None:
            sync, self._sync = self._sync, None
            await self._call(sync.close)
        if self._executor is not None:
            executor, self._executor = self._executor, None
            executor.shutdown(wait=True)

    async def __aenter__(self) -> AsyncPositioner:
        return await self.open()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ the API
    async def status(self) -> Status:
        """STATUS, STATUS_TARGET and STATUS_COUNTERS as one :class:`~host.client.Status`."""
        return await self._call(lambda: self.sync.status())

    async def position(self) -> float:
        """The measured position (m, rounded to the interferometer's 1.24 nm count)."""
        return await self._call(lambda: self.sync.position)

    async def move_to(self, target: float | str) -> AsyncMove:
        """Start a closed-loop move to ``target`` (m or ``"1mm"``); returns once accepted."""
        return AsyncMove(self, await self._call(lambda: self.sync.move_to(target)))

    async def move_by(self, distance: float | str) -> AsyncMove:
        """Start a relative move of ``distance`` from the present target."""
        return AsyncMove(self, await self._call(lambda: self.sync.move_by(distance)))

    async def reference(self, direction: int | str = "both", search_range: float | str | None = None) -> AsyncMove:
        """Start the reference search (:meth:`host.client.Positioner.reference`: direction
        ``"forward"``, ``"backward"`` or ``"both"``, up to ``search_range``); ``await
        move.wait(timeout)`` ends when the mark is found and the position zeroed on it."""
        status = await self._call(lambda: self.sync.reference(direction, search_range, wait=False))
        assert isinstance(status, MoveStatus)
        return AsyncMove(self, status)

    async def referenced(self) -> bool:
        """Positions are relative to the reference mark (reads the status)."""
        return (await self.status()).referenced

    async def stop(self) -> None:
        """Stop the move and hold the present position."""
        await self._call(lambda: self.sync.stop())

    async def estop(self) -> None:
        """Emergency stop: drive to 0 V and latch until :meth:`clear`."""
        await self._call(lambda: self.sync.estop())

    async def clear(self) -> None:
        """Clear a latched fault or emergency stop."""
        await self._call(lambda: self.sync.clear())

    async def set_mode(self, mode: Mode | str) -> None:
        """Request a firmware mode (``"auto"``, ``"idle"``, ...)."""
        await self._call(lambda: self.sync.set_mode(mode))

    async def step(self, count: int, amplitude: float | str = "150V", frequency: float | str = "1kHz",
                   **kwargs: Any) -> None:
        """Open-loop stepping by ``count`` sawtooth periods (sign = direction)."""
        await self._call(lambda: self.sync.step(count, amplitude, frequency, **kwargs))

    async def set_velocity(self, velocity: float | str) -> float:
        """Coarse speed limit (m/s or ``"200um/s"``); returns the value in force."""
        return await self._call(lambda: self.sync.set_velocity(velocity))

    async def velocity(self) -> float:
        """The coarse speed limit in force (m/s)."""
        return await self._call(lambda: self.sync.velocity)

    async def get_param(self, name: str) -> float:
        """A firmware parameter's value (SI units)."""
        return await self._call(lambda: self.sync.get_param(name))

    async def set_param(self, name: str, value: float | str) -> float:
        """Write a firmware parameter; returns the value in force."""
        return await self._call(lambda: self.sync.set_param(name, value))

    async def take_control(self, *, take_over: bool = False) -> None:
        """Become the controlling client (``take_over``: from another client, who is told)."""
        await self._call(lambda: self.sync.take_control(take_over=take_over))

    async def release(self) -> None:
        """Give up control (a move in progress goes on)."""
        await self._call(lambda: self.sync.release())

    async def telemetry(self, rate_hz: float, duration_s: float | None = None, *,
                        poll_s: float = 0.02) -> AsyncIterator[TelemetrySample]:
        """Stream telemetry at ``rate_hz`` for ``duration_s`` (or until the caller stops
        iterating), collected every ``poll_s``; the firmware's rate is restored when the
        stream ends. To stop early, iterate inside ``contextlib.aclosing(...)`` so that
        happens at once rather than when the generator is collected."""
        sync = self.sync
        previous = await self.get_param("telemetry.rate_hz")
        await self.set_param("telemetry.rate_hz", rate_hz)
        loop = asyncio.get_running_loop()
        end = None if duration_s is None else loop.time() + duration_s
        try:
            while end is None or loop.time() < end:
                for sample in await self._call(sync.pending_telemetry):
                    yield sample
                await asyncio.sleep(poll_s if end is None else max(0.0, min(poll_s, end - loop.time())))
            for sample in await self._call(sync.pending_telemetry):
                yield sample
        finally:
            if self._sync is not None:
                with contextlib.suppress(PositionerError):  # the link is gone: nothing to restore
                    await self.set_param("telemetry.rate_hz", previous)
