"""Byte-stream links: serial ports and ptys (pyserial), TCP sockets, pyserial URLs.

Every message travels as one frame of :mod:`protocol.framing`, written with one write call
(so TCP sends one segment per frame). Reading feeds whatever bytes arrived into a
:class:`~protocol.framing.Deframer`, which drops garbage and resynchronises.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import select
import socket
import struct
import termios
import time
import tty
from abc import abstractmethod
from collections.abc import Iterator
from typing import Any

from protocol.errors import DecodeError, LinkClosed, LinkError
from protocol.framing import Deframer, Frame
from protocol.links.base import InvalidFrame, Link
from protocol.messages import BY_NAME, Message, Reliability, decode, decode_frame, frame_message

__all__ = ["StreamLink", "SerialLink", "SocketLink", "PtyMasterLink", "set_raw"]

_READ_CHUNK = 4096


def set_raw(fd: int) -> None:
    """Put a tty (pty) in raw mode: no echo, no signals, no line editing, no CR/LF mapping,
    8 bits, reads return what is there (VMIN = VTIME = 0). A cooked pty corrupts binary
    frames (0x03 raises SIGINT, echo sends bytes back), so this runs before any traffic."""
    tty.setraw(fd, termios.TCSANOW)
    attrs = termios.tcgetattr(fd)
    attrs[3] &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
    attrs[6][termios.VMIN] = 0
    attrs[6][termios.VTIME] = 0
    termios.tcsetattr(fd, termios.TCSANOW, attrs)



def _read_fd(fd: int, timeout: float | None, *, gone: str = "") -> bytes:
    """What a non-blocking ``fd`` holds (one ``os.read`` of up to ``_READ_CHUNK`` bytes),
    waiting up to ``timeout`` s for it (None: forever; 0: never): b"" if nothing came. With
    ``gone``, an fd that select() calls readable but that reads nothing (the other end
    closed) raises :class:`LinkError` with that text instead of returning b"" (plain
    ``os.read`` / ``select`` on ttys: pyserial's wrappers cost twice as much per tick)."""
    try:
        return os.read(fd, _READ_CHUNK)
    except BlockingIOError:
        if timeout == 0:
            return b""
    ready, _, _ = select.select([fd], [], [], timeout)
    if not ready:
        return b""
    try:
        data = os.read(fd, _READ_CHUNK)
    except BlockingIOError:
        return b""
    if not data and gone:
        raise LinkError(gone)
    return data

class StreamLink(Link[Any]):
    """A link over a byte stream. Backends implement :meth:`_write` and :meth:`_read`."""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        # checks and decodes each frame in one step: messages come out, and a Frame only
        # for an intact frame that did not decode (answered with a NACK)
        self.deframer: Deframer[Message | Frame] = Deframer(decode_frame)
        self._batched: list[bytes] | None = None  # frames held by batch(), None outside one

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """:meth:`Link.batch`: the frames sent inside go out in one write when the
        (outermost) block ends, also when it ends in an error (as they would have one by
        one). A pty or socket write can hand the CPU to the woken reader: 3 replies written
        one by one woke the client 3 times inside the firmware's host task."""
        if self._batched is not None:  # nested: the outer block writes
            yield
            return
        held: list[bytes] = []
        self._batched = held
        try:
            yield
        finally:
            self._batched = None
            if held and not self._closed:
                try:
                    self._write(b"".join(held))
                except LinkError:
                    raise
                except (OSError, ValueError) as exc:
                    raise LinkError(f"{self.name}: send failed: {exc}") from exc

    def _encode(self, msg: Message) -> bytes:
        return frame_message(msg)

    def _decode(self, unit: Message | Frame) -> Message | InvalidFrame:
        if type(unit) is Message:
            return unit
        assert isinstance(unit, Frame)
        try:
            return decode(unit.msg_id, unit.payload, unit.seq)
        except DecodeError as exc:
            return InvalidFrame(unit.seq, unit.msg_id, 0, exc)

    def _send_internal(self, unit: bytes) -> None:
        held = self._batched
        if held is None:
            self._write(unit)
        else:
            held.append(unit)
        self.stats.tx_bytes += len(unit)

    def _recv_internal(self, timeout: float | None) -> list[Message | Frame]:
        data = self._read(timeout)
        return self.deframer.feed(data) if data else []

    def write_raw(self, data: bytes) -> None:
        """Write bytes that are not a frame (tests inject garbage with this)."""
        self._write(data)

    @abstractmethod
    def _write(self, data: bytes) -> None:
        """Write all of ``data`` (one frame)."""

    @abstractmethod
    def _read(self, timeout: float | None) -> bytes:
        """Return the bytes available, waiting up to ``timeout`` s for the first (None: forever)."""


class SerialLink(StreamLink):
    """A pyserial port or URL (``/dev/pts/N``, ``socket://host:port``, ``loop://``, ``spy://``).

    The port is used non-blocking (``timeout=0``) and waited on with ``select`` where it has
    a file descriptor, because pyserial's blocking ``read(n)`` waits for all ``n`` bytes.
    """

    def __init__(self, port: Any, name: str | None = None) -> None:
        super().__init__(name or str(port.port))
        self.port = port
        port.timeout = 0
        port.write_timeout = 2.0  # a stuck peer surfaces as an error, not a hang
        try:
            self._fd: int | None = port.fileno()
        except Exception:  # loop:// has no descriptor
            self._fd = None
        # a terminal (a pty, a serial device; pyserial opens it O_NONBLOCK) is read and written
        # with plain os.read / os.write: pyserial's read(n) and write() wrap each call in
        # select and timeout objects, ~4x the cost, on the per-tick path of the firmware
        self._tty = self._fd is not None and os.isatty(self._fd) and not os.get_blocking(self._fd)

    def _write(self, data: bytes) -> None:
        if not self._tty:
            self.port.write(data)
            return
        fd = self._fd
        assert fd is not None
        view = memoryview(data)
        while view:
            try:
                n = os.write(fd, view)
            except BlockingIOError:
                _, ready, _ = select.select([], [fd], [], self.port.write_timeout)
                if not ready:
                    raise LinkError(f"{self.name}: write timed out after {self.port.write_timeout:g} s") from None
                continue
            view = view[n:]

    def _read(self, timeout: float | None) -> bytes:
        port = self.port
        if self._tty:
            assert self._fd is not None
            # readable, yet nothing: the other end is gone (as pyserial reports it)
            return _read_fd(self._fd, timeout,
                            gone=f"{self.name}: device reports readiness to read but returned no data")
        if self._fd is not None:
            data = port.read(_READ_CHUNK)
            if data or timeout == 0:
                return bytes(data)
            ready, _, _ = select.select([self._fd], [], [], timeout)
            return bytes(port.read(_READ_CHUNK)) if ready else b""
        n = port.in_waiting
        if n or timeout == 0:
            return bytes(port.read(n))
        port.timeout = timeout
        try:
            data = port.read(1)
        finally:
            port.timeout = 0
        n = port.in_waiting
        return bytes(data) + (bytes(port.read(n)) if n else b"")

    def _close_internal(self) -> None:
        port = self.port
        sock = getattr(port, "_socket", None)
        if isinstance(sock, socket.socket) and port.is_open:
            # pyserial's socket:// close() shuts the socket down, closes it, then sleeps 0.3 s
            # "in case of quick reconnects" (for servers that accept one client at a time,
            # such as ser2net). Ours accept at once, and the wait was 0.3 s at the end of
            # every CLI command and a quarter of the test suite's time: the same steps here,
            # without the wait
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()
            port._socket = None
            port.is_open = False
            return
        port.close()


#: bytes a SocketLink queues for a slow reader before it drops telemetry (counted)
OUT_SOFT_BYTES = 16 * 1024
#: bytes queued for a peer that does not read at all: the link fails (the server disconnects)
OUT_HARD_BYTES = 256 * 1024
#: seconds queued bytes may wait without the kernel taking any: the link fails too (a peer
#: that neither reads nor sends can leave a small queue stuck for ever: TCP keeps its zero
#: window and the queue never reaches OUT_HARD_BYTES)
OUT_STALL_S = 2.0


class SocketLink(StreamLink):
    """A connected TCP socket (the server end of a ``socket://`` link), TCP_NODELAY set.

    Writes never block (the firmware serves hosts from its control loop): what the kernel
    does not take is queued here and sent on the next write or read. Past
    :data:`OUT_SOFT_BYTES` queued, telemetry is dropped (``stats.tx_dropped``); past
    :data:`OUT_HARD_BYTES`, or when nothing queued has been taken for :data:`OUT_STALL_S`,
    the peer is not reading and the link fails with ``LinkError``.
    """

    def __init__(self, sock: socket.socket, name: str | None = None) -> None:
        super().__init__(name or "tcp:{}:{}".format(*sock.getpeername()[:2]))
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # a bounded kernel buffer, so that "the peer does not read" is found within a
        # bounded backlog (loopback would otherwise buffer megabytes first)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, OUT_SOFT_BYTES * 4)
        sock.setblocking(False)
        self.sock = sock
        self._out = bytearray()  # bytes the kernel has not taken yet
        self._stalled_since: float | None = None  # monotonic time the queue stopped moving
        #: the peer does not read: close with a reset (a FIN would wait behind the unsent
        #: queue for ever, and the peer would never learn it was dropped)
        self._abort = False

    def send(self, msg: Message) -> None:
        if len(self._out) > OUT_SOFT_BYTES and BY_NAME[msg.name].reliability is Reliability.TELEMETRY:
            self.stats.tx_dropped += 1  # latest wins: a slow reader loses samples, not the loop
            return
        super().send(msg)

    def _flush(self) -> None:
        while self._out:
            try:
                n = self.sock.send(self._out)
            except BlockingIOError:
                now = time.monotonic()
                if self._stalled_since is None:
                    self._stalled_since = now
                elif now - self._stalled_since > OUT_STALL_S:
                    self._abort = True
                    raise LinkError(f"{self.name}: the peer does not read ({len(self._out)} bytes unsent for "
                                    f"{now - self._stalled_since:.1f} s)") from None
                return
            except OSError as exc:
                raise LinkClosed(f"{self.name}: {exc}") from exc
            self._stalled_since = None
            del self._out[:n]

    def _write(self, data: bytes) -> None:
        self._flush()
        if not self._out:
            try:
                n = self.sock.send(data)
            except BlockingIOError:
                n = 0
            except OSError as exc:
                raise LinkClosed(f"{self.name}: {exc}") from exc
            data = data[n:]
        if data:
            if len(self._out) + len(data) > OUT_HARD_BYTES:
                self._abort = True
                raise LinkError(f"{self.name}: the peer does not read ({len(self._out)} bytes queued)")
            self._out += data

    def _read(self, timeout: float | None) -> bytes:
        if self._out:
            self._flush()
        try:
            data = self.sock.recv(_READ_CHUNK)
        except BlockingIOError:
            if timeout == 0:
                return b""
            ready, _, _ = select.select([self.sock], [], [], timeout)
            if not ready:
                return b""
            data = self.sock.recv(_READ_CHUNK)
        if not data:
            raise LinkClosed(f"{self.name}: peer closed the connection")
        return data

    def _close_internal(self) -> None:
        if self._abort:  # RST now, dropping the queue: the peer's next call fails
            with contextlib.suppress(OSError):
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            self.sock.close()
            return
        with contextlib.suppress(OSError):  # already disconnected
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()



class PtyMasterLink(StreamLink):
    """The master end of a raw pty this process created (:func:`protocol.links.pty.open_pty`).

    The device side of a virtual serial port, as Klipper's Linux MCU does it: the process
    serves on the master and prints the slave's path (``pty.name``) for the peer to open
    with pyserial. The slave fd stays open here, so the master never sees EIO while no
    peer is connected. Closing the link closes the pty.
    """

    def __init__(self, pty: Any, name: str | None = None) -> None:
        super().__init__(name or pty.name)
        self.pty = pty
        os.set_blocking(pty.master_fd, False)

    def tx_backlog(self) -> int:
        """Bytes written here that the peer has not read yet (the slave's input queue)."""
        try:
            return struct.unpack("i", fcntl.ioctl(self.pty.slave_fd, termios.FIONREAD, b"\0\0\0\0"))[0]
        except OSError:
            return 0

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.pty.master_fd, view)
            except BlockingIOError:
                select.select([], [self.pty.master_fd], [], 1.0)
                continue
            except OSError as exc:
                raise LinkError(f"{self.name}: write failed: {exc}") from exc
            view = view[n:]

    def _read(self, timeout: float | None) -> bytes:
        return _read_fd(self.pty.master_fd, timeout)

    def _close_internal(self) -> None:
        self.pty.close()
