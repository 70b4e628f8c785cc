"""Which address is a side's trusted peer: the address rules (``parse_peer``), the
trust and its re-trust after silence (``PeerTrust``), a peer's name in the ledger."""

from __future__ import annotations

import socket
from collections import deque
from typing import Optional

__all__ = ["Address", "PeerTrust", "parse_peer", "peer_name"]

Address = tuple


def peer_name(addr) -> str:
    if addr is None:
        return "-"
    if isinstance(addr, tuple) and len(addr) >= 2:
        return f"{addr[0]}:{addr[1]}"
    return str(addr)


def parse_peer(text: str, what: str) -> Optional[tuple]:
    """"HOST:PORT" or "HOST" -> (ip, port or None); "" -> None.  ``ValueError`` with a
    one-line message for a bad one."""
    if not text:
        return None
    host, sep, port_s = text.rpartition(":")
    if not sep:
        host, port = text, None
    else:
        try:
            port = int(port_s)
        except ValueError:
            raise ValueError(f"{what} {text!r}: port {port_s!r} is not a number") from None
        if not 1 <= port <= 65535:
            raise ValueError(f"{what} {text!r}: port must be 1..65535")
    try:
        ip = socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
    except (socket.gaierror, IndexError):
        raise ValueError(f"{what} {text!r}: cannot resolve host {host!r}") from None
    return (ip, port)


class PeerTrust:
    """Which address is the trusted peer of one side, and when it may change.

    ``fixed``: the only address there is (a udpout link's peer).  ``pattern``: (ip, port
    or None) the trusted peer must match.  ``retrust_after``: wall seconds of silence
    of the trusted peer after which another (matching) one may take its place; 0 never.
    ``changes`` collects (kind, old, new, wall) for the stage to report."""

    def __init__(self, pattern: Optional[tuple] = None, retrust_after: float = 10.0,
                 fixed: Optional[Address] = None):
        self.pattern = pattern
        self.retrust_after = retrust_after
        self.addr: Optional[Address] = fixed
        self.fixed = fixed is not None
        self.last: Optional[float] = None
        self.since: Optional[float] = None
        self.changes: deque = deque(maxlen=64)

    def matches(self, addr) -> bool:
        p = self.pattern
        if p is None:
            return True
        if not isinstance(addr, tuple) or len(addr) < 2:
            return False
        return addr[0] == p[0] and (p[1] is None or addr[1] == p[1])

    def seen(self, addr, now: float) -> bool:
        """True if ``addr`` is the trusted peer (its last-seen time is updated)."""
        if addr == self.addr:
            self.last = now
            return True
        return False

    def may_take(self, addr, now: float) -> bool:
        """Could ``addr`` become the trusted peer now?"""
        if self.fixed or not self.matches(addr):
            return False
        if self.addr is None:
            return True
        return (self.retrust_after > 0 and self.last is not None
                and now - self.last >= self.retrust_after)

    def take(self, addr, now: float) -> None:
        old = self.addr
        self.addr, self.last, self.since = addr, now, now
        self.changes.append(("trusted" if old is None else "retrusted", old, addr, now))

    def describe(self) -> dict:
        return {"trusted": peer_name(self.addr), "since": self.since, "last_seen": self.last,
                "address_rule": None if self.pattern is None else
                (self.pattern[0] if self.pattern[1] is None else peer_name(self.pattern)),
                "retrust_after": self.retrust_after}
