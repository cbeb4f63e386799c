"""A transparent TCP relay that decodes what passes: ``stickslip monitor --tap``.

A pty cannot be sniffed and a TCP connection has two ends, so the monitor sits between
them: a client connects to the tap (``socket://127.0.0.1:LISTEN_PORT``, loopback only)
instead of the firmware, and the tap connects to the firmware (``--to``) and forwards
every byte both ways unchanged (TCP_NODELAY on all four ends, one ``sendall`` per
``recv``). The client's IDENTIFY and SESSION (with its token) pass through like any other
bytes; the tap never originates a frame.

Forwarding never waits for decoding: each forwarding thread counts the chunk it has just
read and hands it to a bounded queue (``queue_size`` chunks) without blocking, then
sends it on, and one decoder
thread deframes both directions (:class:`~host.monitor.rows.StreamDecoder`) and calls the
sinks (printer, CSV log). A slow terminal therefore costs the monitor, never the relay:
when the queue is full chunks are not decoded (:attr:`TapStats.dropped_chunks`, and a
row says so), but they are still forwarded.
"""

from __future__ import annotations

import contextlib
import itertools
import queue
import select
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from urllib.parse import urlsplit

from host.monitor.rows import FROM_DEVICE, TO_DEVICE, Row, SeqTracker, StreamDecoder

__all__ = ["Tap", "TapStats", "parse_socket_url"]


def parse_socket_url(url: str) -> tuple[str, int]:
    """``socket://HOST:PORT`` -> ``(HOST, PORT)``; ``ValueError`` for anything else."""
    parts = urlsplit(url)
    if parts.scheme != "socket" or not parts.hostname or parts.port is None or parts.path or parts.query:
        raise ValueError(f"{url!r} is not a socket://HOST:PORT URL (the tap relays TCP)")
    return parts.hostname, parts.port


@dataclass
class TapStats:
    """Counters of a :class:`Tap` (bytes per direction, frames decoded, chunks not decoded)."""

    connections: int = 0
    bytes_to_device: int = 0
    bytes_from_device: int = 0
    rows: int = 0
    dropped_chunks: int = 0


_Item = tuple[int, str, float, bytes] | None


class Tap:
    """Relay ``socket://127.0.0.1:listen_port`` <-> ``upstream``, decoding both directions.

    ``sinks``: called with every :class:`Row`, in order, from the decoder thread.
    ``listen_port``: 0 = any free port (:attr:`url` says which). Each accepted client gets
    its own upstream connection; closing either end closes both. ``queue_size``: chunks
    waiting for the decoder at most; ``poll_s``: the decoder looks for them this often
    (a row appears at most that late). Starts at once;
    :meth:`close` (or leaving ``with``) stops it and is safe to call twice.
    """

    def __init__(self, upstream: str, listen_port: int = 0, *, sinks: Sequence[Callable[[Row], None]] = (),
                 queue_size: int = 4096, connect_timeout_s: float = 2.0, poll_s: float = 0.005) -> None:
        self.upstream = upstream
        self._up_addr = parse_socket_url(upstream)
        if not 0 <= listen_port <= 65535:
            raise ValueError(f"listen port {listen_port} outside [0, 65535]")
        self.sinks = list(sinks)
        self.stats = TapStats()
        self._connect_timeout = connect_timeout_s
        self.poll_s = poll_s
        self._queue: queue.Queue[_Item] = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._conns: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._ids = itertools.count(1)
        self._closed = False
        self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._server.bind(("127.0.0.1", listen_port))
            self._server.listen(4)
        except OSError:
            self._server.close()
            raise
        self.port: int = self._server.getsockname()[1]
        self._decoder = threading.Thread(target=self._decode_loop, name="tap-decoder", daemon=True)
        self._decoder.start()
        self._acceptor = threading.Thread(target=self._accept_loop, name="tap-accept", daemon=True)
        self._acceptor.start()

    @property
    def url(self) -> str:
        """Where clients connect: ``socket://127.0.0.1:PORT``."""
        return f"socket://127.0.0.1:{self.port}"

    # ------------------------------------------------------------------ relay
    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._server], [], [], 0.1)
                if not ready:
                    continue
                client, _ = self._server.accept()
            except OSError:
                return
            try:
                up = socket.create_connection(self._up_addr, timeout=self._connect_timeout)
            except OSError:
                client.close()  # the firmware is not there: the client sees the connection end
                continue
            up.settimeout(None)
            for s in (client, up):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = next(self._ids)
            with self._lock:
                if self._stop.is_set():
                    client.close()
                    up.close()
                    return
                self.stats.connections += 1
                self._conns += [client, up]
                ends = [2]  # forwarding threads still running: the last one closes both sockets
                for src, dst, d in ((client, up, TO_DEVICE), (up, client, FROM_DEVICE)):
                    t = threading.Thread(target=self._forward, args=(conn, src, dst, d, ends),
                                         name=f"tap-{conn}-{d}", daemon=True)
                    self._threads.append(t)
                    t.start()

    def _forward(self, conn: int, src: socket.socket, dst: socket.socket, direction: str,
                 ends: list[int]) -> None:
        stats = self.stats
        put = self._queue.put_nowait
        to_device = direction == TO_DEVICE
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                # count and queue before relaying: whoever has received these bytes may at
                # once ask the tap (stats, drain) and must find them counted and queued. Seen
                # in CI: a client read the whole reply, drained, and bytes_from_device was 0
                t = time.time()
                if to_device:
                    stats.bytes_to_device += len(data)
                else:
                    stats.bytes_from_device += len(data)
                try:
                    put((conn, direction, t, data))
                except queue.Full:
                    stats.dropped_chunks += 1
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):  # one end gone: end the other (the peer's thread sees EOF)
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
            with self._lock:
                ends[0] -= 1
                if ends[0] == 0 and not self._closed:
                    for s in (src, dst):
                        self._conns.remove(s)
                        s.close()

    # ------------------------------------------------------------------ decoding
    def _decode_loop(self) -> None:
        decoders: dict[tuple[int, str], StreamDecoder] = {}
        trackers: dict[int, SeqTracker] = {}
        dropped = 0
        get = self._queue.get_nowait
        while True:
            try:
                item = get()
            except queue.Empty:
                # poll rather than wait: a waiting decoder would be woken (and take the GIL
                # from the relay) for every chunk; this way it wakes every poll_s and drains
                if self._stop.is_set():
                    return
                time.sleep(self.poll_s)
                continue
            if item is None:
                return
            conn, direction, t, data = item
            rows: list[Row] = []
            if self.stats.dropped_chunks != dropped:
                missed = self.stats.dropped_chunks - dropped
                dropped = self.stats.dropped_chunks
                rows.append(Row(t, "tap", "", "?", None, "", f"monitor overrun: {missed} chunks relayed, "
                                "not decoded", b""))
                for each in decoders.values():
                    each.deframer.reset()
            dec = decoders.get((conn, direction))
            if dec is None:
                tracker = trackers.setdefault(conn, SeqTracker()) if direction == TO_DEVICE else None
                dec = decoders[(conn, direction)] = StreamDecoder(direction, tracker, f"tcp#{conn}")
            rows += dec.feed(data, t)
            try:
                for row in rows:
                    self.stats.rows += 1
                    for sink in self.sinks:
                        sink(row)
            finally:
                self._queue.task_done()

    def drain(self, timeout_s: float = 2.0) -> bool:
        """Wait until every chunk forwarded so far has been decoded (True) or ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while self._queue.unfinished_tasks:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.002)
        return True

    # ------------------------------------------------------------------ lifecycle
    def close(self, timeout_s: float = 5.0) -> None:
        """Stop accepting, close every connection, decode what was queued, join the threads."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._stop.set()
            conns = list(self._conns)
        with contextlib.suppress(OSError):
            self._server.close()
        self._acceptor.join(timeout_s)
        for s in conns:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
        for t in self._threads:
            t.join(timeout_s)
        for s in conns:
            s.close()  # closing twice is harmless
        with contextlib.suppress(queue.Full):
            self._queue.put(None, timeout=timeout_s)
        self._decoder.join(timeout_s)

    def __enter__(self) -> Tap:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
