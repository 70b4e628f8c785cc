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

This module is the table and the entry point (``open_link``, ``parse_url``,
``is_local``); the parts are in their own modules: ``transport.py`` (``Endpoint``,
``LinkError``, the ``Transport`` interface), ``udp.py`` (udpin, udpout), ``streamlink.py``
(what TCP and serial share, the reconnecting client end), ``tcp.py`` (tcpin, tcp) and
``serialport.py`` (serial).  The names of ``__all__`` are importable from here.
"""

from __future__ import annotations

import ipaddress

from .serialport import SerialLink
from .tcp import TcpIn, TcpOut
from .transport import Endpoint, LinkError, Transport
from .udp import PEER_TIMEOUT, UdpIn, UdpOut

__all__ = ["LinkError", "Endpoint", "Transport", "UdpIn", "UdpOut", "TcpIn", "TcpOut", "SerialLink",
           "SCHEMES", "parse_url", "open_link", "is_local", "PEER_TIMEOUT"]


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
