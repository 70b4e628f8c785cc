"""The UDP ends: ``udpin`` (listen, answer every sender) and ``udpout`` (one peer)."""

from __future__ import annotations

import ipaddress
import time
from typing import Callable

from .transport import MAX_PEERS, Address, Endpoint, Transport, open_error, resolve

__all__ = ["UdpIn", "UdpOut", "PEER_TIMEOUT", "MAX_DATAGRAM"]

PEER_TIMEOUT = 10.0  # wall seconds
MAX_DATAGRAM = 65535


class UdpIn(Transport):
    """Listen on HOST:PORT and answer every address that sends to it."""

    def __init__(self, endpoint: Endpoint, clock: Callable[[], float] = time.monotonic):
        super().__init__(endpoint)
        self._clock = clock
        self._peers: dict[Address, float] = {}
        self._peer_list: list[Address] = []
        self._next_expiry = 0.0
        addr = resolve(endpoint.host, endpoint.port, endpoint.url)
        try:
            self.sock.bind(addr)
        except OSError as exc:
            self.sock.close()
            raise open_error(endpoint.url, endpoint.port, endpoint.host, exc) from None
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
        self._peer = resolve(endpoint.host, endpoint.port, endpoint.url)
        local = "127.0.0.1" if ipaddress.ip_address(self._peer[0]).is_loopback else "0.0.0.0"
        try:
            self.sock.bind((local, 0))
        except OSError as exc:
            self.sock.close()
            raise open_error(endpoint.url, 0, local, exc) from None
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
