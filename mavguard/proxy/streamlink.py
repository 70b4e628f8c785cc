"""What the byte-stream links (TCP, serial) share: an epoll set the loop waits on,
per-connection framing and send queues (``StreamTransport``), and the client end that a
thread (re)opens with backoff (``ReconnectingStream``)."""

from __future__ import annotations

import os
import select
import threading
import time
from abc import abstractmethod
from collections import deque
from typing import Optional

from .transport import Address, Endpoint, Transport

__all__ = ["Connection", "StreamTransport", "ReconnectingStream", "close_quietly", "RECONNECT_MIN",
           "RECONNECT_MAX", "CONNECT_TIMEOUT", "TX_LIMIT", "READ_CHUNK"]

RECONNECT_MIN = 0.1  # wall s: first retry of a lost tcp/serial link, doubled up to
RECONNECT_MAX = 5.0  # (pymavlink's mavtcp waits reconnect_delay = 1 s between tries)
CONNECT_TIMEOUT = 2.0  # wall s for one TCP connect attempt
TX_LIMIT = 1 << 20  # bytes queued per stream connection before whole sends are dropped
READ_CHUNK = 65536


class Connection:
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


class StreamTransport(Transport):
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
        self._conns: dict[int, Connection] = {}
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
                close_quietly(obj)
                return
            conn = Connection(fd, obj, addr)
            self._ep.register(fd, _IN)
            self._conns = {**self._conns, fd: conn}
            self.connects += 1

    def _drop(self, conn: Connection) -> None:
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
            close_quietly(conn.obj)
            self.disconnects += 1
        self._lost(conn)

    def _lost(self, conn: Connection) -> None:
        """A connection went away (the client end reconnects)."""

    # -- I/O -----------------------------------------------------------------------------
    def _read(self, conn: Connection) -> None:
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

    def _flush(self, conn: Connection) -> None:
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
                close_quietly(c.obj)
            if self.sock is not None:
                close_quietly(self.sock)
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


def close_quietly(obj) -> None:
    try:
        obj.close()
    except OSError:
        pass


class ReconnectingStream(StreamTransport):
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

    def _lost(self, conn: Connection) -> None:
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
