"""The TCP ends: ``tcpin`` (a server for up to MAX_PEERS clients) and ``tcp`` (a client
that reconnects with backoff)."""

from __future__ import annotations

import select
import socket

from .streamlink import CONNECT_TIMEOUT, Connection, ReconnectingStream, StreamTransport
from .transport import MAX_PEERS, Address, Endpoint, open_error, resolve

__all__ = ["TcpIn", "TcpOut"]


class TcpIn(StreamTransport):
    """Listen on HOST:PORT; every client's frames are read, sends go to every client."""

    def __init__(self, endpoint: Endpoint):
        super().__init__(endpoint)
        addr = resolve(endpoint.host, endpoint.port, endpoint.url, socket.SOCK_STREAM)
        self.refused = 0
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(addr)
            sock.listen(MAX_PEERS)
        except OSError as exc:
            sock.close()
            self._ep.close()
            raise open_error(endpoint.url, endpoint.port, endpoint.host, exc) from None
        sock.setblocking(False)
        self.sock = sock
        self._ep.register(sock.fileno(), select.EPOLLIN)

    @property
    def local_address(self) -> Address:
        return self.sock.getsockname()[:2]

    @property
    def url(self) -> str:
        host, port = self.local_address
        shown = self.endpoint.host if self.endpoint.host not in ("0.0.0.0", "") else host
        return f"tcpin:{shown}:{port}"

    def _accept(self) -> None:
        while True:
            try:
                s, addr = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if len(self._conns) >= MAX_PEERS:
                self.refused += 1
                s.close()
                continue
            s.setblocking(False)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._add(s.fileno(), s, addr[:2])

    def _lost(self, conn: Connection) -> None:
        self._garbage_lost += conn.framer.garbage_bytes

    def counters(self) -> dict:
        c = super().counters()
        c["refused"] = self.refused
        return c


class TcpOut(ReconnectingStream):
    """Connect to a TCP server at HOST:PORT; reconnect with backoff while it is lost."""

    def __init__(self, endpoint: Endpoint):
        super().__init__(endpoint)
        self._peer = resolve(endpoint.host, endpoint.port, endpoint.url, socket.SOCK_STREAM)
        self._start()

    @property
    def url(self) -> str:
        return self.endpoint.url

    @property
    def peers(self) -> list:
        return [self._peer]

    def _open(self):
        s = socket.create_connection(self._peer, timeout=CONNECT_TIMEOUT)
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return s.fileno(), s, self._peer
