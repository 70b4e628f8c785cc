"""Endpoint URLs -> UDP transports: the one place where the proxy opens sockets.

The URL forms are pymavlink's, resolved through one table (mavp2p style)::

    udpin:HOST:PORT    bind HOST:PORT; every address a datagram comes from becomes a
                       peer, and what the proxy sends goes to every peer (peers silent
                       for PEER_TIMEOUT wall seconds are dropped, the last one is kept).
                       PORT 0 binds a free port; ``Transport.url`` names the real one.
    udp:HOST:PORT      the same as udpin (pymavlink's alias)
    udpout:HOST:PORT   send to HOST:PORT from an ephemeral port; replies are accepted
                       from that address only (anything else on the socket is dropped
                       and counted: a udpout end talks to one peer)

Anything else (tcp, serial, a typo) is a ``LinkError``: the user's mistake, reported in
one line.  Sockets are non-blocking; ``recv`` drains what is waiting, ``send`` never
blocks (a datagram the kernel refuses is counted, never retried: UDP semantics).
"""

from __future__ import annotations

import errno
import ipaddress
import socket
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable, Optional

__all__ = ["LinkError", "Endpoint", "Transport", "UdpIn", "UdpOut", "SCHEMES", "parse_url", "open_link",
           "PEER_TIMEOUT"]

PEER_TIMEOUT = 10.0  # wall seconds
MAX_PEERS = 16
MAX_DATAGRAM = 65535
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


def parse_url(url: str) -> Endpoint:
    """``udpin:HOST:PORT`` / ``udp:HOST:PORT`` / ``udpout:HOST:PORT`` -> ``Endpoint``."""
    if not isinstance(url, str) or url.count(":") != 2:
        raise LinkError(f"bad URL {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    scheme, host, port_s = url.split(":")
    if scheme not in SCHEMES:
        hint = " (only UDP links are supported)" if scheme in ("tcp", "tcpin", "serial", "udpbcast") else ""
        raise LinkError(f"bad URL {url!r}: scheme must be one of {', '.join(SCHEMES)}{hint}")
    if not host:
        raise LinkError(f"bad URL {url!r}: missing host")
    try:
        port = int(port_s)
    except ValueError:
        raise LinkError(f"bad URL {url!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise LinkError(f"bad URL {url!r}: port must be 0..65535")
    if scheme == "udpout" and port == 0:
        raise LinkError(f"bad URL {url!r}: udpout needs the peer's port, not 0")
    return Endpoint(scheme, host, port)


def _resolve(host: str, port: int, url: str) -> Address:
    try:
        infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise LinkError(f"bad URL {url!r}: cannot resolve host {host!r} ({exc.strerror})") from None
    return infos[0][4][:2]


def _open_error(url: str, port: int, host: str, exc: OSError) -> LinkError:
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


class UdpIn(Transport):
    """Listen on HOST:PORT and answer every address that sends to it."""

    def __init__(self, endpoint: Endpoint, clock: Callable[[], float] = time.monotonic):
        super().__init__(endpoint)
        self._clock = clock
        self._peers: dict[Address, float] = {}
        self._peer_list: list[Address] = []
        self._next_expiry = 0.0
        addr = _resolve(endpoint.host, endpoint.port, endpoint.url)
        try:
            self.sock.bind(addr)
        except OSError as exc:
            self.sock.close()
            raise _open_error(endpoint.url, endpoint.port, endpoint.host, exc) from None
        self.sock.setblocking(False)

    @property
    def url(self) -> str:
        host, port = self.local_address
        shown = self.endpoint.host if self.endpoint.host not in ("0.0.0.0", "") else host
        return f"udpin:{shown}:{port}"

    @property
    def peers(self) -> list[Address]:
        return list(self._peer_list)

    def _learn(self, addr: Address, now: float) -> None:
        if addr not in self._peers:
            if len(self._peers) >= MAX_PEERS:
                del self._peers[min(self._peers, key=self._peers.get)]
            self._peers[addr] = now
            self._peer_list = list(self._peers)
        else:
            self._peers[addr] = now

    def _expire(self, now: float) -> None:
        self._next_expiry = now + 1.0
        if len(self._peers) > 1:
            stale = [a for a, t in self._peers.items() if now - t > PEER_TIMEOUT]
            if len(stale) == len(self._peers):
                stale.remove(max(stale, key=self._peers.get))
            for a in stale:
                del self._peers[a]
            if stale:
                self._peer_list = list(self._peers)

    def recv(self, limit: int = 64) -> list[tuple[bytes, Address]]:
        out = []
        recvfrom = self.sock.recvfrom
        for _ in range(limit):
            try:
                data, addr = recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:  # ICMP from an earlier send to a peer now gone
                continue
            except OSError:
                break
            out.append((data, addr))
        if out:
            now = self._clock()
            last = None
            for data, addr in out:
                self.rx_bytes += len(data)
                if addr != last:
                    self._learn(addr, now)
                    last = addr
                else:
                    self._peers[addr] = now
            self.rx_datagrams += len(out)
        return out

    def recv_one(self):
        """One waiting datagram, or None (the hot loop forwards each as soon as it is read)."""
        recvfrom = self.sock.recvfrom
        while True:
            try:
                data, addr = recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return None
            except ConnectionRefusedError:
                continue
            except OSError:
                return None
            self.rx_bytes += len(data)
            self.rx_datagrams += 1
            p = self._peers
            if addr in p:
                p[addr] = self._clock()
            else:
                self._learn(addr, self._clock())
            return data

    def send(self, data: bytes) -> None:
        peers = self._peer_list
        if not peers:
            self.tx_errors += 1
            return
        if len(peers) > 1:
            now = self._clock()
            if now >= self._next_expiry:
                self._expire(now)
                peers = self._peer_list
        sendto = self.sock.sendto
        for addr in peers:
            try:
                sendto(data, addr)
                self.tx_datagrams += 1
                self.tx_bytes += len(data)
            except OSError:
                self.tx_errors += 1


class UdpOut(Transport):
    """Send to HOST:PORT; accept datagrams from that address only."""

    def __init__(self, endpoint: Endpoint):
        super().__init__(endpoint)
        self._peer = _resolve(endpoint.host, endpoint.port, endpoint.url)
        local = "127.0.0.1" if ipaddress.ip_address(self._peer[0]).is_loopback else "0.0.0.0"
        try:
            self.sock.bind((local, 0))
        except OSError as exc:
            self.sock.close()
            raise _open_error(endpoint.url, 0, local, exc) from None
        self.sock.setblocking(False)

    @property
    def url(self) -> str:
        return self.endpoint.url

    @property
    def peers(self) -> list[Address]:
        return [self._peer]

    def recv(self, limit: int = 64) -> list[tuple[bytes, Address]]:
        out = []
        recvfrom = self.sock.recvfrom
        peer = self._peer
        for _ in range(limit):
            try:
                data, addr = recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:  # the peer is not up (yet): ICMP port unreachable
                continue
            except OSError:
                break
            if addr != peer:
                self.rx_foreign += 1
                continue
            self.rx_bytes += len(data)
            out.append((data, addr))
        self.rx_datagrams += len(out)
        return out

    def recv_one(self):
        recvfrom = self.sock.recvfrom
        peer = self._peer
        while True:
            try:
                data, addr = recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return None
            except ConnectionRefusedError:
                continue
            except OSError:
                return None
            if addr != peer:
                self.rx_foreign += 1
                continue
            self.rx_bytes += len(data)
            self.rx_datagrams += 1
            return data

    def send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self._peer)
            self.tx_datagrams += 1
            self.tx_bytes += len(data)
        except OSError:
            self.tx_errors += 1


#: scheme -> transport class: the URL table.
SCHEMES: dict[str, type] = {"udpin": UdpIn, "udp": UdpIn, "udpout": UdpOut}


def open_link(url: str) -> Transport:
    """Open the transport a URL names (``LinkError`` for the user's mistakes)."""
    ep = parse_url(url)
    return SCHEMES[ep.scheme](ep)
