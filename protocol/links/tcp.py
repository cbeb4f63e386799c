"""The server end of ``socket://127.0.0.1:PORT`` links (pyserial's URL handler is client only)."""

from __future__ import annotations

import select
import socket
from types import TracebackType

from protocol.errors import LinkTimeout
from protocol.links.stream import SocketLink

__all__ = ["listen_tcp", "TcpServer"]


def listen_tcp(host: str = "127.0.0.1", port: int = 0, backlog: int = 1) -> socket.socket:
    """A listening TCP socket bound to ``host`` (loopback by default) with TCP_NODELAY set.

    TCP_NODELAY matters: without it a write-write-read exchange stalls ~40 ms per side on
    Nagle's algorithm and delayed ACKs. Linux copies the option to accepted sockets;
    :class:`SocketLink` sets it again anyway.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.bind((host, port))
        sock.listen(backlog)
    except BaseException:
        sock.close()
        raise
    return sock


class TcpServer:
    """A listening socket that hands out :class:`SocketLink` s; ``url`` is what the client
    passes to :func:`protocol.links.open_link`."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        self.sock = listen_tcp(host, port)
        self.host, self.port = self.sock.getsockname()[:2]

    @property
    def url(self) -> str:
        return f"socket://{self.host}:{self.port}"

    def accept(self, timeout: float | None = 5.0) -> SocketLink:
        """Wait for one client; raises :class:`LinkTimeout`."""
        ready, _, _ = select.select([self.sock], [], [], timeout)
        if not ready:
            raise LinkTimeout(f"no client connected to {self.url} within {timeout} s")
        conn, _ = self.sock.accept()
        return SocketLink(conn)

    def close(self) -> None:
        self.sock.close()  # idempotent

    def __enter__(self) -> TcpServer:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
