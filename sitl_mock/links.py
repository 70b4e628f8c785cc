"""Endpoint URLs -> UDP transports: the one place that opens sockets for sitl_mock.

The URL forms are pymavlink's:

* ``udpin:HOST:PORT``  -- bind HOST:PORT and answer whoever talks to it.  Every
  address a valid datagram came from becomes a peer; what the process sends goes to
  all of its peers (peers silent for ``PEER_TIMEOUT`` wall seconds are dropped, the
  last one is always kept), as pymavlink's ``udpin`` does.  ``PORT`` 0 binds a free
  port; ``Link.url`` then names the port actually bound.
* ``udpout:HOST:PORT`` -- send to HOST:PORT from an ephemeral local port and accept
  replies from anywhere (the usual "client" end).

Only these two schemes exist here; anything else is a ``LinkError`` (the user's
mistake), as is a port already in use or a host that does not resolve.
"""

from __future__ import annotations

import errno
import socket
import time
from dataclasses import dataclass
from typing import Optional

SCHEMES = ("udpin", "udpout")
PEER_TIMEOUT = 10.0  # wall seconds
MAX_PEERS = 16
MAX_DATAGRAM = 65535
# Large enough that a burst of small datagrams (a fuzz run, a parameter download)
# is not dropped by the kernel before the loop reads it.  The kernel caps it at
# net.core.rmem_max.
RCVBUF = 4 * 1024 * 1024

Address = tuple[str, int]


class LinkError(ValueError):
    """A link URL is malformed, or its socket cannot be opened (the user's to fix)."""


@dataclass(frozen=True)
class LinkSpec:
    scheme: str
    host: str
    port: int

    @property
    def url(self) -> str:
        return f"{self.scheme}:{self.host}:{self.port}"


def parse_link(url: str) -> LinkSpec:
    """``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` -> ``LinkSpec`` (or ``LinkError``)."""
    if not isinstance(url, str) or url.count(":") != 2:
        raise LinkError(f"bad link {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    scheme, host, port_s = url.split(":")
    if scheme not in SCHEMES:
        raise LinkError(f"bad link {url!r}: scheme must be one of {', '.join(SCHEMES)}")
    if not host:
        raise LinkError(f"bad link {url!r}: missing host")
    try:
        port = int(port_s)
    except ValueError:
        raise LinkError(f"bad link {url!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise LinkError(f"bad link {url!r}: port must be 0..65535")
    if scheme == "udpout" and port == 0:
        raise LinkError(f"bad link {url!r}: udpout needs the peer's port, not 0")
    return LinkSpec(scheme, host, port)


def _resolve(host: str, port: int, url: str) -> Address:
    try:
        infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise LinkError(f"bad link {url!r}: cannot resolve host {host!r} ({exc.strerror})") from None
    return infos[0][4][:2]


class Link:
    """One UDP socket with pymavlink's udpin/udpout peer rules.

    ``recv()`` returns the datagrams waiting (non-blocking); ``learn(addr)`` makes an
    address a peer (the caller decides what counts as a valid datagram); ``send(data)``
    goes to every peer.
    """

    def __init__(self, spec: LinkSpec):
        self.spec = spec
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
        except OSError:
            pass
        self._peers: dict[Address, float] = {}
        self._fixed: Optional[Address] = None
        try:
            if spec.scheme == "udpin":
                addr = _resolve(spec.host, spec.port, spec.url)
                self.sock.bind(addr)
            else:
                self._fixed = _resolve(spec.host, spec.port, spec.url)
                self.sock.bind(("0.0.0.0", 0))
        except OSError as exc:
            self.sock.close()
            if isinstance(exc, LinkError):
                raise
            if exc.errno == errno.EADDRINUSE:
                raise LinkError(f"cannot open {spec.url}: port {spec.port} is already in use") from None
            if exc.errno == errno.EADDRNOTAVAIL:
                raise LinkError(f"cannot open {spec.url}: {spec.host} is not an address of this machine") from None
            raise LinkError(f"cannot open {spec.url}: {exc.strerror}") from None
        self.sock.setblocking(False)
        self.tx_datagrams = 0
        self.tx_errors = 0

    # -- addresses ---------------------------------------------------------------
    @property
    def local_address(self) -> Address:
        return self.sock.getsockname()[:2]

    @property
    def url(self) -> str:
        """The URL with the port actually bound (udpin) or the peer (udpout)."""
        if self.spec.scheme == "udpin":
            host, port = self.local_address
            return f"udpin:{self.spec.host if self.spec.host != '0.0.0.0' else host}:{port}"
        return self.spec.url

    @property
    def peers(self) -> list[Address]:
        if self._fixed is not None:
            return [self._fixed]
        return list(self._peers)

    def learn(self, addr: Address, now: Optional[float] = None) -> None:
        if self._fixed is not None:
            return
        now = time.monotonic() if now is None else now
        if addr not in self._peers and len(self._peers) >= MAX_PEERS:
            oldest = min(self._peers, key=self._peers.get)
            del self._peers[oldest]
        self._peers[addr] = now

    def _expire(self, now: float) -> None:
        if len(self._peers) > 1:
            stale = [a for a, t in self._peers.items() if now - t > PEER_TIMEOUT]
            if len(stale) == len(self._peers):
                stale.remove(max(stale, key=self._peers.get))
            for a in stale:
                del self._peers[a]

    # -- I/O -----------------------------------------------------------------------
    def fileno(self) -> int:
        return self.sock.fileno()

    def recv(self, limit: int = 256) -> list[tuple[bytes, Address]]:
        out = []
        for _ in range(limit):
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                # An ICMP port-unreachable from an earlier send (udpout peer not up yet).
                continue
            except OSError:
                break
            out.append((data, addr[:2]))
        return out

    def send(self, data: bytes, now: Optional[float] = None) -> None:
        if self._fixed is None:
            self._expire(time.monotonic() if now is None else now)
        for addr in self.peers:
            try:
                self.sock.sendto(data, addr)
                self.tx_datagrams += 1
            except (BlockingIOError, ConnectionRefusedError, InterruptedError):
                self.tx_errors += 1
            except OSError:
                self.tx_errors += 1

    def close(self) -> None:
        self.sock.close()


def open_link(url: str) -> Link:
    return Link(parse_link(url))
