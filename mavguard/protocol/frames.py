"""Split a UDP datagram into MAVLink frames and garbage, and build frames.

Wire format (MAVLink serialization spec):

    v1: FE len seq sysid compid msgid(1)                      payload crc(2)
    v2: FD len incompat compat seq sysid compid msgid(3, LE)  payload crc(2) [signature(13)]

``len`` counts payload bytes only.  In v2 the sender strips trailing zero bytes of
the payload (never the first byte); the receiver pads them back.  Incompat flag
0x01 means a 13-byte signature trailer follows the CRC; any other incompat bit is
one the spec says a receiver must not accept, because it may change the framing.

``split(datagram)`` returns items that cover every byte exactly once, in order:
``Frame`` and ``Garbage``.  ``join(items, {frame: new_bytes})`` re-assembles the
datagram, byte-identical where nothing was replaced.  Splitting never raises on
what the peer sent.

Resynchronisation rule (what a start marker inside garbage may and may not do):

1. A candidate at a 0xFD/0xFE byte whose declared length runs past the end of the
   datagram, whose v2 incompat flags carry an unknown bit, or whose msgid is known
   but whose CRC is bad, is not a frame: its first byte becomes garbage and the
   scan resumes at the next byte.  So a stray marker can never swallow the valid
   frames that follow it; a truncated frame at the end ends up as garbage
   (reason ``TRUNCATED``).
2. A candidate with an unknown msgid (no CRC_EXTRA, the CRC cannot be checked) is
   accepted as a frame with ``CrcStatus.UNKNOWN`` -- unless a CRC-verified frame
   starts inside its span, in which case rule 1 applies to it (reason
   ``OVERLAP``).  A verifiable frame always wins over an unverifiable one; this
   matters because a random v2 header almost always has an unknown 24-bit msgid.

Frames split across two datagrams are not reassembled: UDP MAVLink senders emit
whole frames per datagram, and a tail that does not fit is reported as garbage.

Cost: one datagram holding one frame costs a few microseconds (header peek, one
C-implemented CRC, one small object); see ``bench/protocol.py``.
"""

from __future__ import annotations

import enum
from typing import Mapping, Optional, Sequence, Union

from .crc import CRC_EXTRA, frame_crc
from .errors import LocalProtocolError, RemoteProtocolError

__all__ = [
    "MAGIC_V1",
    "MAGIC_V2",
    "IFLAG_SIGNED",
    "SIGNATURE_LEN",
    "CrcStatus",
    "GarbageReason",
    "Frame",
    "Garbage",
    "split",
    "frames",
    "parse_frame",
    "join",
    "build_frame",
    "truncate_payload",
]

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_LEN_V1 = 6
HEADER_LEN_V2 = 10
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13
CRC_LEN = 2


class CrcStatus(enum.Enum):
    """Outcome of the checksum check of a frame."""

    OK = "ok"
    BAD = "bad"
    #: msgid not in the CRC_EXTRA table: the frame passes through unchecked.
    UNKNOWN = "unknown"


class GarbageReason(enum.Enum):
    """Why the first byte of a garbage run is not the start of a frame."""

    NO_MARKER = "no start marker"
    TRUNCATED = "frame runs past the end of the datagram"
    BAD_CRC = "bad CRC for a known msgid"
    BAD_FLAGS = "unknown MAVLink 2 incompat flag"
    OVERLAP = "unverifiable frame would hide a CRC-verified frame"


class Frame:
    """One MAVLink frame inside a datagram; header fields are read on demand.

    ``offset`` and ``length`` place it in the datagram; ``msgid`` and
    ``crc_status`` are known from splitting.  Everything else is a property that
    reads one or two header bytes, so a frame nobody looks at costs nothing more.
    Frames compare by identity (they are keys of ``join``'s replacement map);
    compare ``raw`` to compare contents.
    """

    __slots__ = ("_data", "offset", "end", "msgid", "crc_status")

    def __init__(self, data: bytes, offset: int, end: int, msgid: int, crc_status: CrcStatus):
        self._data = data
        self.offset = offset
        self.end = end
        self.msgid = msgid
        self.crc_status = crc_status

    # --- header -------------------------------------------------------------
    @property
    def version(self) -> int:
        """1 or 2, from the start marker."""
        return 2 if self._data[self.offset] == MAGIC_V2 else 1

    @property
    def length(self) -> int:
        """Bytes on the wire, header to signature."""
        return self.end - self.offset

    @property
    def header_len(self) -> int:
        return HEADER_LEN_V2 if self._data[self.offset] == MAGIC_V2 else HEADER_LEN_V1

    @property
    def payload_len(self) -> int:
        """Payload bytes on the wire (after v2 zero-truncation)."""
        return self._data[self.offset + 1]

    @property
    def incompat_flags(self) -> int:
        return self._data[self.offset + 2] if self._data[self.offset] == MAGIC_V2 else 0

    @property
    def compat_flags(self) -> int:
        return self._data[self.offset + 3] if self._data[self.offset] == MAGIC_V2 else 0

    @property
    def signed(self) -> bool:
        d, o = self._data, self.offset
        return d[o] == MAGIC_V2 and bool(d[o + 2] & IFLAG_SIGNED)

    @property
    def seq(self) -> int:
        d, o = self._data, self.offset
        return d[o + 4] if d[o] == MAGIC_V2 else d[o + 2]

    @property
    def sysid(self) -> int:
        d, o = self._data, self.offset
        return d[o + 5] if d[o] == MAGIC_V2 else d[o + 3]

    @property
    def compid(self) -> int:
        d, o = self._data, self.offset
        return d[o + 6] if d[o] == MAGIC_V2 else d[o + 4]

    # --- bytes --------------------------------------------------------------
    @property
    def raw(self) -> bytes:
        """The frame's bytes exactly as received."""
        return self._data[self.offset : self.end]

    @property
    def header(self) -> bytes:
        return self._data[self.offset : self.offset + self.header_len]

    @property
    def payload(self) -> bytes:
        """Payload as on the wire (v2: possibly zero-truncated; decoders pad it)."""
        start = self.offset + self.header_len
        return self._data[start : start + self._data[self.offset + 1]]

    @property
    def crc(self) -> int:
        """The checksum carried by the frame (little-endian uint16)."""
        i = self.offset + self.header_len + self._data[self.offset + 1]
        return self._data[i] | (self._data[i + 1] << 8)

    @property
    def signature_block(self) -> Optional[bytes]:
        """The 13-byte trailer (link_id, timestamp, signature) of a signed frame."""
        return self._data[self.end - SIGNATURE_LEN : self.end] if self.signed else None

    @property
    def link_id(self) -> Optional[int]:
        return self._data[self.end - SIGNATURE_LEN] if self.signed else None

    @property
    def timestamp(self) -> Optional[int]:
        """Signature timestamp (10 us units since 2015-01-01 UTC) of a signed frame."""
        if not self.signed:
            return None
        return int.from_bytes(self._data[self.end - 12 : self.end - 6], "little")

    # --- checks -------------------------------------------------------------
    def crc_ok(self) -> Optional[bool]:
        """True / False, or None when the msgid's CRC_EXTRA is unknown."""
        status = self.crc_status
        return None if status is CrcStatus.UNKNOWN else status is CrcStatus.OK

    def check_crc(self, crc_extra: int) -> bool:
        """Check the checksum against an explicit CRC_EXTRA (e.g. another dialect)."""
        hl = self.header_len
        stop = self.offset + hl + self._data[self.offset + 1]
        return frame_crc(self._data[self.offset + 1 : stop], crc_extra) == self.crc

    def __repr__(self) -> str:
        return (
            f"Frame(v{self.version}, msgid={self.msgid}, sys={self.sysid}, comp={self.compid}, "
            f"seq={self.seq}, len={self.payload_len}, signed={self.signed}, "
            f"crc={self.crc_status.value}, offset={self.offset})"
        )


class Garbage:
    """A run of bytes that is not part of any frame (forwarded unchanged)."""

    __slots__ = ("_data", "offset", "end", "reason")

    def __init__(self, data: bytes, offset: int, end: int, reason: GarbageReason):
        self._data = data
        self.offset = offset
        self.end = end
        self.reason = reason

    @property
    def length(self) -> int:
        return self.end - self.offset

    @property
    def raw(self) -> bytes:
        return self._data[self.offset : self.end]

    def __repr__(self) -> str:
        return f"Garbage({self.length} bytes at {self.offset}: {self.reason.value})"


Item = Union[Frame, Garbage]

# _probe outcomes that are not frames; a frame is reported as a tuple.
_TRUNCATED = GarbageReason.TRUNCATED
_BAD_FLAGS = GarbageReason.BAD_FLAGS
_BAD_CRC = GarbageReason.BAD_CRC
_OK = CrcStatus.OK
_UNKNOWN = CrcStatus.UNKNOWN


def _probe(data: bytes, pos: int, n: int, table: Mapping[int, int]):
    """Examine a candidate at a start marker: ``(end, msgid, CrcStatus)`` or a reason."""
    if data[pos] == MAGIC_V2:
        if pos + HEADER_LEN_V2 + CRC_LEN > n:
            return _TRUNCATED
        flags = data[pos + 2]
        if flags & ~IFLAG_SIGNED:
            return _BAD_FLAGS
        stop = pos + HEADER_LEN_V2 + data[pos + 1]
        end = stop + CRC_LEN + (SIGNATURE_LEN if flags else 0)
        if end > n:
            return _TRUNCATED
        msgid = data[pos + 7] | (data[pos + 8] << 8) | (data[pos + 9] << 16)
    else:
        if pos + HEADER_LEN_V1 + CRC_LEN > n:
            return _TRUNCATED
        stop = pos + HEADER_LEN_V1 + data[pos + 1]
        end = stop + CRC_LEN
        if end > n:
            return _TRUNCATED
        msgid = data[pos + 5]
    extra = table.get(msgid)
    if extra is None:
        return end, msgid, _UNKNOWN
    if frame_crc(data[pos + 1 : stop], extra) != data[stop] | (data[stop + 1] << 8):
        return _BAD_CRC
    return end, msgid, _OK


class _Verified:
    """Answers "does a CRC-verified frame start in [lo, hi)?" for increasing ``lo``.

    Positions are examined at most once per datagram, so adversarial input full of
    start markers still costs linear time.
    """

    __slots__ = ("data", "n", "table", "scanned", "found")

    def __init__(self, data: bytes, n: int, table: Mapping[int, int]):
        self.data, self.n, self.table = data, n, table
        self.scanned = 0  # every position < scanned has been examined
        self.found = -1  # first verified start found by the last scan (>= its lo)

    def any_in(self, lo: int, hi: int) -> bool:
        if self.found >= lo:
            return self.found < hi
        data, n, table = self.data, self.n, self.table
        q = max(lo, self.scanned)
        while q < hi:
            a = data.find(b"\xfd", q, hi)
            b = data.find(b"\xfe", q, hi)
            if a < 0 and b < 0:
                break
            q = b if a < 0 or (0 <= b < a) else a
            r = _probe(data, q, n, table)
            if type(r) is tuple and r[2] is _OK:
                self.found, self.scanned = q, q + 1
                return True
            q += 1
        self.scanned = max(self.scanned, hi)
        return False


def split(datagram, crc_extra: Mapping[int, int] = CRC_EXTRA) -> list[Item]:
    """Split ``datagram`` into frames and garbage runs covering every byte once.

    ``crc_extra`` maps msgid -> CRC_EXTRA (default: common + ardupilotmega).
    Adjacent non-frame bytes are merged into one ``Garbage`` whose ``reason`` is
    that of its first byte.  Never raises on the content of ``datagram``.
    """
    data = datagram if type(datagram) is bytes else bytes(datagram)
    n = len(data)
    items: list[Item] = []
    pos = 0
    gstart = -1
    greason = None
    verified = None
    next_fd = next_fe = -2  # cached positions of the next markers (-1: none left)
    while pos < n:
        b = data[pos]
        if b != MAGIC_V2 and b != MAGIC_V1:
            if gstart < 0:
                gstart, greason = pos, GarbageReason.NO_MARKER
            if next_fd != -1 and next_fd < pos:
                next_fd = data.find(b"\xfd", pos)
            if next_fe != -1 and next_fe < pos:
                next_fe = data.find(b"\xfe", pos)
            if next_fd < 0 and next_fe < 0:
                pos = n
            elif next_fd < 0:
                pos = next_fe
            elif next_fe < 0:
                pos = next_fd
            else:
                pos = next_fd if next_fd < next_fe else next_fe
            continue
        r = _probe(data, pos, n, crc_extra)
        if type(r) is tuple:
            end, msgid, status = r
            if status is _UNKNOWN:
                if verified is None:
                    verified = _Verified(data, n, crc_extra)
                if verified.any_in(pos + 1, end):
                    r = GarbageReason.OVERLAP
            if type(r) is tuple:
                if gstart >= 0:
                    items.append(Garbage(data, gstart, pos, greason))
                    gstart = -1
                items.append(Frame(data, pos, end, msgid, status))
                pos = end
                continue
        if gstart < 0:
            gstart, greason = pos, r
        pos += 1
    if gstart >= 0:
        items.append(Garbage(data, gstart, n, greason))
    return items


def frames(datagram, crc_extra: Mapping[int, int] = CRC_EXTRA) -> list[Frame]:
    """Only the frames of ``split(datagram)``."""
    return [item for item in split(datagram, crc_extra) if type(item) is Frame]


def parse_frame(data, crc_extra: Mapping[int, int] = CRC_EXTRA) -> Frame:
    """``data`` must be exactly one frame; raises ``RemoteProtocolError`` otherwise."""
    items = split(data, crc_extra)
    if len(items) != 1 or type(items[0]) is not Frame:
        raise RemoteProtocolError(f"not exactly one MAVLink frame: {items!r}")
    return items[0]


def join(items: Sequence[Item], replacements: Optional[Mapping[Item, bytes]] = None) -> bytes:
    """Re-assemble a datagram from ``split``'s items, substituting some frames.

    ``replacements`` maps item objects (by identity) to the bytes to send instead.
    """
    if not replacements:
        return b"".join([item.raw for item in items])
    get = replacements.get
    return b"".join([get(item, item.raw) for item in items])


def truncate_payload(payload: bytes) -> bytes:
    """MAVLink 2 zero-truncation: strip trailing zero bytes, keep at least one byte.

    Same rule as pymavlink's ``MAVLink_message._pack`` and the C library.
    """
    stripped = payload.rstrip(b"\x00")
    return stripped if stripped else payload[:1]


def build_frame(
    msgid: int,
    payload: bytes,
    *,
    sysid: int,
    compid: int,
    seq: int,
    version: int = 2,
    incompat_flags: int = 0,
    compat_flags: int = 0,
    crc_extra: Optional[int] = None,
    truncate: bool = True,
) -> bytes:
    """Serialise one unsigned frame around a full-length ``payload``.

    v2 payloads are zero-truncated (``truncate=False`` keeps them as given).
    ``crc_extra`` defaults to the table entry for ``msgid``.  To sign the result
    use ``signing.Signer.sign``; asking for incompat flag 0x01 here is an error
    because the signature trailer would be missing.
    """
    if crc_extra is None:
        crc_extra = CRC_EXTRA.get(msgid)
        if crc_extra is None:
            raise LocalProtocolError(f"no CRC_EXTRA known for msgid {msgid}; pass crc_extra")
    for name, value, top in (("sysid", sysid, 255), ("compid", compid, 255), ("seq", seq, 255)):
        if not 0 <= value <= top:
            raise LocalProtocolError(f"{name}={value} out of range 0..{top}")
    if version == 2:
        if not 0 <= msgid < 1 << 24:
            raise LocalProtocolError(f"msgid {msgid} does not fit MAVLink 2's 24 bits")
        if incompat_flags & IFLAG_SIGNED:
            raise LocalProtocolError("build unsigned, then sign with signing.Signer")
        if incompat_flags & ~0xFF or compat_flags & ~0xFF:
            raise LocalProtocolError("flags are one byte each")
        if truncate:
            payload = truncate_payload(payload)
        if len(payload) > 255:
            raise LocalProtocolError(f"payload of {len(payload)} bytes > 255")
        head = bytes(
            (MAGIC_V2, len(payload), incompat_flags, compat_flags, seq, sysid, compid,
             msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16)
        )
    elif version == 1:
        if not 0 <= msgid <= 255:
            raise LocalProtocolError(f"msgid {msgid} cannot be sent in MAVLink 1 (max 255)")
        if incompat_flags or compat_flags:
            raise LocalProtocolError("MAVLink 1 has no flags")
        if len(payload) > 255:
            raise LocalProtocolError(f"payload of {len(payload)} bytes > 255")
        head = bytes((MAGIC_V1, len(payload), seq, sysid, compid, msgid))
    else:
        raise LocalProtocolError(f"MAVLink version must be 1 or 2, not {version!r}")
    body = head + payload
    crc = frame_crc(body[1:], crc_extra)
    return body + bytes((crc & 0xFF, crc >> 8))
