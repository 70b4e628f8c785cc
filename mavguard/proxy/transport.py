"""What every link is: its endpoint (a parsed URL), the ``Transport`` interface the
forwarding loop uses, and the errors of opening one (``LinkError``).

The URL table and ``open_link`` are in ``links.py``; the transports themselves in
``udp.py`` (udpin, udpout), ``tcp.py`` (tcpin, tcp) and ``serialport.py`` (serial), the
byte streams' common part in ``streamlink.py``.
"""

from __future__ import annotations

import errno
import socket
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Optional

__all__ = ["LinkError", "Endpoint", "Transport", "Address", "MAX_PEERS", "resolve", "open_error"]

MAX_PEERS = 16  # a listening end's peers (udpin) or clients (tcpin) at once
# Room for a burst (a parameter download, a replayed log) before the kernel drops.
BUFFER = 4 * 1024 * 1024

Address = tuple[str, int]


class LinkError(ValueError):
    """A URL is malformed or its socket cannot be opened (the user's to fix)."""


@dataclass(frozen=True)
class Endpoint:
    scheme: str
    host: str
    port: int

    @property
    def url(self) -> str:
        return f"{self.scheme}:{self.host}:{self.port}"


def resolve(host: str, port: int, url: str, kind: int = socket.SOCK_DGRAM) -> Address:
    try:
        infos = socket.getaddrinfo(host, port, socket.AF_INET, kind)
    except socket.gaierror as exc:
        raise LinkError(f"bad URL {url!r}: cannot resolve host {host!r} ({exc.strerror})") from None
    return infos[0][4][:2]


def open_error(url: str, port: int, host: str, exc: OSError) -> LinkError:
    if exc.errno == errno.EADDRINUSE:
        return LinkError(f"cannot open {url}: port {port} is already in use")
    if exc.errno == errno.EADDRNOTAVAIL:
        return LinkError(f"cannot open {url}: {host} is not an address of this machine")
    if exc.errno == errno.EACCES:
        return LinkError(f"cannot open {url}: permission denied (port {port} is privileged?)")
    return LinkError(f"cannot open {url}: {exc.strerror}")


class Transport(ABC):
    """One non-blocking UDP socket.  ``recv()`` -> [(datagram, address)], ``send(data)``."""

    endpoint: Endpoint

    def __init__(self, endpoint: Endpoint):
        self.endpoint = endpoint
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, opt, BUFFER)
            except OSError:
                pass
        self.rx_datagrams = 0
        self.rx_bytes = 0
        self.tx_datagrams = 0
        self.tx_bytes = 0
        self.tx_errors = 0
        self.rx_foreign = 0  # udpout: datagrams from an address other than the peer

    # -- addresses ---------------------------------------------------------------
    @property
    def local_address(self) -> Address:
        return self.sock.getsockname()[:2]

    @property
    @abstractmethod
    def url(self) -> str:
        """The URL of this end, in pymavlink's form."""

    @property
    @abstractmethod
    def peers(self) -> list[Address]:
        """The addresses datagrams go to."""

    def fileno(self) -> int:
        return self.sock.fileno()

    # -- I/O ---------------------------------------------------------------------------
    @abstractmethod
    def recv(self, limit: int = 64) -> list[tuple[bytes, Address]]:
        """Up to ``limit`` waiting datagrams with their senders; never blocks."""

    @abstractmethod
    def recv_one(self) -> Optional[bytes]:
        """One waiting datagram (None: nothing waits); never blocks."""

    @abstractmethod
    def send(self, data: bytes) -> None:
        """Send ``data`` to the peers; never blocks."""

    def close(self) -> None:
        self.sock.close()

    def counters(self) -> dict:
        return {"rx_datagrams": self.rx_datagrams, "rx_bytes": self.rx_bytes,
                "tx_datagrams": self.tx_datagrams, "tx_bytes": self.tx_bytes,
                "tx_errors": self.tx_errors, "rx_foreign": self.rx_foreign}
