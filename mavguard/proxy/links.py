"""Endpoint URLs -> transports: the one place where the proxy opens sockets and ports.

The URL forms are pymavlink's and mavlink-router's, resolved through one table
(``SCHEMES``, mavp2p style)::

    udpin:HOST:PORT    bind HOST:PORT; every address a datagram comes from becomes a
                       peer, and what the proxy sends goes to every peer (peers silent
                       for PEER_TIMEOUT wall seconds are dropped, the last one is kept).
                       PORT 0 binds a free port; ``Transport.url`` names the real one.
    udp:HOST:PORT      the same as udpin (pymavlink's alias)
    udpout:HOST:PORT   send to HOST:PORT from an ephemeral port; replies are accepted
                       from that address only (anything else on the socket is dropped
                       and counted: a udpout end talks to one peer)
    tcpin:HOST:PORT    listen on HOST:PORT (PORT 0: a free port); up to MAX_PEERS clients
                       at once, each one's frames are read, what the proxy sends goes to
                       every client (MAVProxy's and mavlink-router's TCP server)
    tcp:HOST:PORT      connect to a TCP server there; reconnect with backoff
                       (RECONNECT_MIN doubling to RECONNECT_MAX) whenever it is lost
                       or refused (pymavlink's ``tcp:``, mavlink-router's TcpEndpoint)
    serial:DEVICE:BAUD a serial port (pyserial), raw 8N1, reopened with the same backoff
                       if it goes away (a USB radio unplugged); DEVICE may contain ':'
                       (/dev/serial/by-path/...), BAUD is after the last one

Anything else (a typo, udpbcast) is a ``LinkError``: the user's mistake, reported in
one line.  Every transport is non-blocking and gives the forwarding loop one
descriptor to wait on (``fileno``); ``recv_one`` returns one datagram (UDP) or one
whole MAVLink frame (TCP, serial: the byte stream is cut into frames by
``protocol.stream.StreamFramer``, which resynchronises on garbage and drops it), so
the guard always sees whole frames.  ``send`` never blocks: a datagram the kernel
refuses is counted, never retried (UDP semantics); on a stream what the kernel does
not take at once is queued (at most TX_LIMIT bytes per connection; beyond, whole
sends are dropped and counted, never a part of a frame).
"""

from __future__ import annotations

import errno
import ipaddress
import os
import select
import socket
import threading
import time
from collections import deque
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable, Optional

__all__ = ["LinkError", "Endpoint", "Transport", "UdpIn", "UdpOut", "TcpIn", "TcpOut", "SerialLink",
           "SCHEMES", "parse_url", "open_link", "is_local", "PEER_TIMEOUT"]

PEER_TIMEOUT = 10.0  # wall seconds
MAX_PEERS = 16
MAX_DATAGRAM = 65535
# Room for a burst (a parameter download, a replayed log) before the kernel drops.
BUFFER = 4 * 1024 * 1024
RECONNECT_MIN = 0.1  # wall s: first retry of a lost tcp/serial link, doubled up to
RECONNECT_MAX = 5.0  # (pymavlink's mavtcp waits reconnect_delay = 1 s between tries)
CONNECT_TIMEOUT = 2.0  # wall s for one TCP connect attempt
TX_LIMIT = 1 << 20  # bytes queued per stream connection before whole sends are dropped
READ_CHUNK = 65536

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
    """``udpin|udp|udpout|tcpin|tcp:HOST:PORT`` or ``serial:DEVICE:BAUD`` -> ``Endpoint``
    (for serial, ``host`` is the device and ``port`` the baud rate)."""
    if isinstance(url, str) and url.startswith("serial:"):
        dev, _, baud_s = url[len("serial:"):].rpartition(":")
        if not dev or not baud_s:
            raise LinkError(f"bad URL {url!r}: expected serial:DEVICE:BAUD (serial:/dev/ttyUSB0:57600)")
        try:
            baud = int(baud_s)
        except ValueError:
            raise LinkError(f"bad URL {url!r}: baud rate {baud_s!r} is not a number") from None
        if not baud > 0:
            raise LinkError(f"bad URL {url!r}: baud rate must be positive")
        return Endpoint("serial", dev, baud)
    if not isinstance(url, str) or url.count(":") != 2:
        raise LinkError(f"bad URL {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcpin:HOST:PORT, "
                        "tcp:HOST:PORT or serial:DEVICE:BAUD")
    scheme, host, port_s = url.split(":")
    if scheme not in SCHEMES:
        raise LinkError(f"bad URL {url!r}: scheme must be one of {', '.join(SCHEMES)}")
    if not host:
        raise LinkError(f"bad URL {url!r}: missing host")
    try:
        port = int(port_s)
    except ValueError:
        raise LinkError(f"bad URL {url!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise LinkError(f"bad URL {url!r}: port must be 0..65535")
    if scheme in ("udpout", "tcp") and port == 0:
        raise LinkError(f"bad URL {url!r}: {scheme} needs the peer's port, not 0")
    return Endpoint(scheme, host, port)


def _resolve(host: str, port: int, url: str, kind: int = socket.SOCK_DGRAM) -> Address:
    try:
        infos = socket.getaddrinfo(host, port, socket.AF_INET, kind)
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


# -- byte streams: TCP and serial ------------------------------------------------------

class _Conn:
    """One stream connection: its descriptor, framer and send queue."""

    __slots__ = ("fd", "obj", "addr", "framer", "tx", "writing")

    def __init__(self, fd: int, obj, addr):
        from mavguard.protocol.stream import StreamFramer

        self.fd, self.obj, self.addr = fd, obj, addr
        self.framer = StreamFramer()
        self.tx = bytearray()
        self.writing = False  # registered for EPOLLOUT


_IN = select.EPOLLIN | select.EPOLLRDHUP
_DEAD = select.EPOLLHUP | select.EPOLLERR | select.EPOLLRDHUP


class _Stream(Transport):
    """What TCP and serial share: an epoll descriptor the loop waits on (readable when
    any connection, the listening socket or a queued send needs attention), a queue of
    whole frames read, per-connection framing and send queues.

    Connections are added by the connector thread (``tcp``, ``serial``) or on accept
    (``tcpin``) and removed by the loop's thread; the dict is replaced, never mutated,
    so the loop always iterates a consistent copy."""

    def __init__(self, endpoint: Endpoint):  # no UDP socket: Transport.__init__ is not called
        self.endpoint = endpoint
        self.sock = None
        self._ep = select.epoll()
        self._conns: dict[int, _Conn] = {}
        self._rx: deque = deque()
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self.rx_datagrams = self.rx_bytes = self.tx_datagrams = self.tx_bytes = 0
        self.tx_errors = self.rx_foreign = 0
        self.rx_frames = 0
        self.connects = self.disconnects = self.connect_failures = 0
        self.tx_dropped = 0  # whole sends dropped: a connection's queue was full

    def fileno(self) -> int:
        return self._ep.fileno()

    @property
    def local_address(self) -> Address:
        return (self.endpoint.host, self.endpoint.port)

    @property
    def peers(self) -> list:
        return [c.addr for c in self._conns.values()]

    @property
    def connected(self) -> int:
        return len(self._conns)

    # -- connections -------------------------------------------------------------------
    def _add(self, fd: int, obj, addr) -> None:
        with self._lock:
            if self._closing.is_set():
                _close_quietly(obj)
                return
            conn = _Conn(fd, obj, addr)
            self._ep.register(fd, _IN)
            self._conns = {**self._conns, fd: conn}
            self.connects += 1

    def _drop(self, conn: _Conn) -> None:
        with self._lock:
            if conn.fd not in self._conns:
                return
            conns = dict(self._conns)
            del conns[conn.fd]
            self._conns = conns
            try:
                self._ep.unregister(conn.fd)
            except (OSError, ValueError):
                pass
            _close_quietly(conn.obj)
            self.disconnects += 1
        self._lost(conn)

    def _lost(self, conn: _Conn) -> None:
        """A connection went away (the client end reconnects)."""

    # -- I/O -----------------------------------------------------------------------------
    def _read(self, conn: _Conn) -> None:
        try:
            data = os.read(conn.fd, READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(conn)
            return
        if not data:
            self._drop(conn)
            return
        self.rx_bytes += len(data)
        frames = conn.framer.feed(data)
        if frames:
            self.rx_frames += len(frames)
            addr = conn.addr
            self._rx.extend((f, addr) for f in frames)

    def _flush(self, conn: _Conn) -> None:
        tx = conn.tx
        while tx:
            try:
                n = os.write(conn.fd, tx)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._drop(conn)
                return
            del tx[:n]
        want = bool(tx)
        if want != conn.writing:
            conn.writing = want
            try:
                self._ep.modify(conn.fd, _IN | (select.EPOLLOUT if want else 0))
            except (OSError, ValueError):
                pass

    def _accept(self) -> None:
        """tcpin only."""

    def _poll(self) -> None:
        try:
            events = self._ep.poll(0, 64)
        except InterruptedError:
            return
        conns = self._conns
        lsock = self.sock
        for fd, ev in events:
            if lsock is not None and fd == lsock.fileno():
                self._accept()
                continue
            conn = conns.get(fd)
            if conn is None:
                continue
            if ev & select.EPOLLIN:
                self._read(conn)
            elif ev & _DEAD:
                self._drop(conn)
                continue
            if ev & select.EPOLLOUT and conn.fd in self._conns:
                self._flush(conn)

    def recv(self, limit: int = 64) -> list[tuple[bytes, Address]]:
        if not self._rx:
            self._poll()
        out = []
        rx = self._rx
        while rx and len(out) < limit:
            out.append(rx.popleft())
        self.rx_datagrams += len(out)
        return out

    def recv_one(self) -> Optional[bytes]:
        """One whole MAVLink frame read from any connection, or None."""
        rx = self._rx
        if not rx:
            self._poll()
            if not rx:
                return None
        self.rx_datagrams += 1
        return rx.popleft()[0]

    def send(self, data: bytes) -> None:
        conns = self._conns
        if not conns:
            self.tx_errors += 1
            return
        for conn in list(conns.values()):
            if len(conn.tx) + len(data) > TX_LIMIT:
                self.tx_dropped += 1
                continue
            conn.tx += data
            self.tx_datagrams += 1
            self.tx_bytes += len(data)
            self._flush(conn)

    def close(self) -> None:
        self._closing.set()
        with self._lock:
            conns, self._conns = self._conns, {}
            for c in conns.values():
                _close_quietly(c.obj)
            if self.sock is not None:
                _close_quietly(self.sock)
        self._stop_thread()
        self._ep.close()

    def _stop_thread(self) -> None:
        pass

    def counters(self) -> dict:
        c = super().counters()
        c.update({"rx_frames": self.rx_frames, "connected": len(self._conns), "connects": self.connects,
                  "disconnects": self.disconnects, "connect_failures": self.connect_failures,
                  "tx_dropped": self.tx_dropped,
                  "rx_garbage_bytes": self._garbage})
        return c

    _garbage_lost = 0

    @property
    def _garbage(self) -> int:
        return self._garbage_lost + sum(c.framer.garbage_bytes for c in self._conns.values())


def _close_quietly(obj) -> None:
    try:
        obj.close()
    except OSError:
        pass


class TcpIn(_Stream):
    """Listen on HOST:PORT; every client's frames are read, sends go to every client."""

    def __init__(self, endpoint: Endpoint):
        super().__init__(endpoint)
        addr = _resolve(endpoint.host, endpoint.port, endpoint.url, socket.SOCK_STREAM)
        self.refused = 0
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(addr)
            sock.listen(MAX_PEERS)
        except OSError as exc:
            sock.close()
            self._ep.close()
            raise _open_error(endpoint.url, endpoint.port, endpoint.host, exc) from None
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

    def _lost(self, conn: _Conn) -> None:
        self._garbage_lost += conn.framer.garbage_bytes

    def counters(self) -> dict:
        c = super().counters()
        c["refused"] = self.refused
        return c


class _Reconnecting(_Stream):
    """A client end (tcp, serial): one connection, (re)opened by a thread with backoff.

    The thread only opens; it hands the descriptor over and waits until the loop's
    thread reports the connection lost.  All reading and writing stay in the loop."""

    def __init__(self, endpoint: Endpoint):
        super().__init__(endpoint)
        self._lost_ev = threading.Event()
        self._lost_ev.set()
        self.last_error: Optional[str] = None
        self._thread = threading.Thread(target=self._connector, name=f"mavguard-{endpoint.scheme}", daemon=True)

    def _start(self) -> None:
        self._thread.start()

    @abstractmethod
    def _open(self):
        """(fd, object, address) of a new connection; OSError if it cannot be made."""

    def _connector(self) -> None:
        delay = RECONNECT_MIN
        while not self._closing.is_set():
            if not self._lost_ev.wait(0.5):
                continue
            try:
                fd, obj, addr = self._open()
            except OSError as exc:
                self.connect_failures += 1
                self.last_error = exc.strerror or str(exc)
                if self._closing.wait(delay):
                    return
                delay = min(2 * delay, RECONNECT_MAX)
                continue
            delay = RECONNECT_MIN
            self._lost_ev.clear()
            self._add(fd, obj, addr)

    def _lost(self, conn: _Conn) -> None:
        self._garbage_lost += conn.framer.garbage_bytes
        self._lost_ev.set()

    def _stop_thread(self) -> None:
        self._lost_ev.set()
        if self._thread.is_alive():
            self._thread.join(timeout=CONNECT_TIMEOUT + 1.0)

    def wait_connected(self, timeout: float) -> bool:
        """Block until connected (tests, tools); False at ``timeout``."""
        deadline = time.monotonic() + timeout
        while not self._conns:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def counters(self) -> dict:
        c = super().counters()
        c["last_error"] = self.last_error
        return c


class TcpOut(_Reconnecting):
    """Connect to a TCP server at HOST:PORT; reconnect with backoff while it is lost."""

    def __init__(self, endpoint: Endpoint):
        super().__init__(endpoint)
        self._peer = _resolve(endpoint.host, endpoint.port, endpoint.url, socket.SOCK_STREAM)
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


class SerialLink(_Reconnecting):
    """A serial port (pyserial), raw, 8N1, no flow control; reopened if it goes away."""

    def __init__(self, endpoint: Endpoint):
        super().__init__(endpoint)
        try:
            import serial  # pyserial
        except ImportError:
            self._ep.close()
            raise LinkError(f"cannot open {self.url}: pyserial is not installed (pip install pyserial)") from None
        self._serial = serial
        try:
            first = self._open()
        except OSError as exc:
            self._ep.close()
            raise LinkError(f"cannot open {self.url}: {exc.strerror or exc}") from None
        self._lost_ev.clear()
        self._add(*first)
        self._start()

    @property
    def url(self) -> str:
        return f"serial:{self.endpoint.host}:{self.endpoint.port}"

    @property
    def peers(self) -> list:
        return [(self.endpoint.host, self.endpoint.port)]

    def _open(self):
        serial = self._serial
        try:
            port = serial.Serial(self.endpoint.host, self.endpoint.port, timeout=0, write_timeout=0,
                                 exclusive=True)
        except serial.SerialException as exc:
            raise OSError(getattr(exc, "errno", None) or errno.EIO,
                          str(exc.args[1] if len(exc.args) > 1 else exc)) from None
        except ValueError as exc:  # pyserial: a baud rate the port does not take
            raise OSError(errno.EINVAL, str(exc)) from None
        return port.fileno(), port, (self.endpoint.host, self.endpoint.port)


def is_local(t: Transport) -> bool:
    """Can only this machine reach the transport?  A socket bound to (or talking only to)
    a loopback address, or a serial port.  (The signing policy's "local" link: this
    says where a sender is, not who it is.)"""
    if isinstance(t, SerialLink):
        return True
    try:
        if isinstance(t, (UdpOut, TcpOut)):
            host = t.peers[0][0]
        else:
            host = t.local_address[0]
        return ipaddress.ip_address(host).is_loopback
    except (ValueError, IndexError, OSError, AttributeError):  # AttributeError: a stand-in link
        return False


#: scheme -> transport class: the URL table.
SCHEMES: dict[str, type] = {"udpin": UdpIn, "udp": UdpIn, "udpout": UdpOut, "tcpin": TcpIn, "tcp": TcpOut,
                            "serial": SerialLink}


def open_link(url: str) -> Transport:
    """Open the transport a URL names (``LinkError`` for the user's mistakes)."""
    ep = parse_url(url)
    return SCHEMES[ep.scheme](ep)
