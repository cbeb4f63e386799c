"""Pseudo-terminals for serial links without hardware.

:func:`open_pty` makes one raw pty (both ends raw before any traffic). :class:`PtyPair` is a
null-modem cable: two raw ptys whose master ends a small thread cross-connects, so each
side opens an ordinary device path (``/dev/pts/N``) with pyserial, as two processes (or a
process launcher's children) would -- the role ``socat pty,raw,echo=0 pty,raw,echo=0``
plays elsewhere. Baud rates are ignored by ptys (bytes move instantly).
"""

from __future__ import annotations

import contextlib
import os
import selectors
import threading
from dataclasses import dataclass
from types import TracebackType

from protocol.links.stream import set_raw

__all__ = ["Pty", "open_pty", "PtyPair"]


@dataclass
class Pty:
    """A pty: ``master_fd``, ``slave_fd`` (kept open so the master never sees EIO while the
    device is closed) and ``name``, the slave's path."""

    master_fd: int
    slave_fd: int
    name: str

    def close(self) -> None:
        for fd in (self.master_fd, self.slave_fd):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master_fd = self.slave_fd = -1


def open_pty() -> Pty:
    """A new pty with both ends in raw mode; the caller closes it."""
    master, slave = os.openpty()
    try:
        set_raw(slave)
        set_raw(master)
        return Pty(master, slave, os.ttyname(slave))
    except BaseException:
        os.close(master)
        os.close(slave)
        raise


class PtyPair:
    """Two raw ptys connected back to back; ``names`` are the two device paths.

    Bytes written to one device arrive at the other. Use as a context manager or call
    :meth:`close` (idempotent), which stops the forwarding thread and closes every fd.
    """

    def __init__(self) -> None:
        self._ptys = [open_pty()]
        try:
            self._ptys.append(open_pty())
        except BaseException:
            self._ptys[0].close()
            raise
        self.names: tuple[str, str] = (self._ptys[0].name, self._ptys[1].name)
        for p in self._ptys:
            os.set_blocking(p.master_fd, False)
        self._wake_r, self._wake_w = os.pipe()
        self._stop = False
        self.forwarded = [0, 0]  #: bytes moved a->b and b->a
        self._thread = threading.Thread(target=self._run, name=f"pty-pair {self.names}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        a, b = self._ptys[0].master_fd, self._ptys[1].master_fd
        pending = {a: bytearray(), b: bytearray()}  # bytes waiting to be written to that fd
        other = {a: b, b: a}
        sel = selectors.DefaultSelector()
        try:
            sel.register(self._wake_r, selectors.EVENT_READ)
            while not self._stop:
                for fd in (a, b):
                    events = selectors.EVENT_READ | (selectors.EVENT_WRITE if pending[fd] else 0)
                    try:
                        sel.modify(fd, events)
                    except KeyError:
                        sel.register(fd, events)
                for key, ev in sel.select():
                    fd = key.fd
                    if fd == self._wake_r:
                        continue
                    if ev & selectors.EVENT_READ:
                        try:
                            data = os.read(fd, 4096)
                        except (BlockingIOError, InterruptedError):
                            data = b""
                        except OSError:  # EIO: nobody has the device open; nothing to move
                            data = b""
                        if data:
                            pending[other[fd]] += data
                            self.forwarded[0 if fd == a else 1] += len(data)
                    if ev & selectors.EVENT_WRITE and pending[fd]:
                        try:
                            n = os.write(fd, pending[fd])
                            del pending[fd][:n]
                        except (BlockingIOError, InterruptedError):
                            pass
                        except OSError:
                            pending[fd].clear()
        finally:
            sel.close()

    def close(self) -> None:
        """Stop forwarding and close every descriptor (safe to call twice)."""
        if self._stop:
            return
        self._stop = True
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=5.0)
        for p in self._ptys:
            p.close()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def __enter__(self) -> PtyPair:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
