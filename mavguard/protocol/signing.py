"""MAVLink 2 message signing: sign frames, verify them, reject replays.

Spec (mavlink.io, "Message Signing"):

- A signed frame has incompat flag 0x01 and a 13-byte trailer after the CRC:
  link_id (1 byte), timestamp (6 bytes, little-endian), signature (6 bytes).
  Because the flag is in the header, setting it changes the CRC.
- signature = first 6 bytes of SHA-256(secret_key(32) + header + payload + CRC
  + link_id + timestamp); "header" starts at the 0xFD marker.
- timestamp: 48 bits, units of 10 us since 2015-01-01 00:00:00 UTC.  A sender
  increases it on every frame of a link, never goes backwards, and never below
  its clock.
- A receiver keeps the last timestamp per stream (sysid, compid, link_id) and
  rejects a frame whose timestamp is not greater; a new stream is accepted only
  if its timestamp is at most one minute behind the receiver's own timestamp;
  the receiver's timestamp follows the largest accepted one.

This module checks the signature before it looks at (or records) the
timestamp, as the C library does: a forged frame must not be able to move a
stream's replay state forward and lock the real sender out.
"""

from __future__ import annotations

import enum
import hashlib
import time
from typing import Callable, Optional, Union

from .crc import CRC_EXTRA, frame_crc
from .errors import LocalProtocolError, RemoteProtocolError
from .frames import HEADER_LEN_V2, IFLAG_SIGNED, MAGIC_V2, SIGNATURE_LEN, Frame, parse_frame

__all__ = [
    "MAVLINK_EPOCH_UNIX",
    "TICKS_PER_SECOND",
    "ONE_MINUTE",
    "mavlink_timestamp",
    "signature",
    "sign_frame",
    "signature_valid",
    "Signer",
    "Verdict",
    "Verifier",
]

#: 2015-01-01 00:00:00 UTC as a Unix time.
MAVLINK_EPOCH_UNIX = 1420070400
#: Signing timestamps count 10 us ticks.
TICKS_PER_SECOND = 100_000
#: The spec's tolerance for a new stream's timestamp (6,000,000 ticks).
ONE_MINUTE = 60 * TICKS_PER_SECOND
_TS_MAX = (1 << 48) - 1

Clock = Callable[[], int]


def mavlink_timestamp(unix_time: Optional[float] = None) -> int:
    """Signing timestamp (10 us ticks since 2015-01-01 UTC) of a Unix time (default: now)."""
    if unix_time is None:
        unix_time = time.time()
    return max(0, int((unix_time - MAVLINK_EPOCH_UNIX) * TICKS_PER_SECOND))


def _check_key(key: bytes) -> bytes:
    if not isinstance(key, (bytes, bytearray)) or len(key) != 32:
        raise LocalProtocolError("a MAVLink signing key is 32 bytes")
    return bytes(key)


def signature(key: bytes, signed_part: bytes) -> bytes:
    """The 6-byte signature over ``signed_part`` (frame up to and including the timestamp)."""
    return hashlib.sha256(key + signed_part).digest()[:6]


def _raw(frame: Union[Frame, bytes, bytearray, memoryview]) -> bytes:
    return frame.raw if isinstance(frame, Frame) else bytes(frame)


def sign_frame(
    frame: Union[Frame, bytes],
    key: bytes,
    link_id: int,
    timestamp: int,
    crc_extra: Optional[int] = None,
) -> bytes:
    """Return ``frame`` (MAVLink 2) signed with ``key``, ``link_id``, ``timestamp``.

    An unsigned frame gets incompat flag 0x01 and a recomputed CRC; its old CRC is
    checked first (against ``crc_extra`` or the CRC_EXTRA table), so a corrupted
    frame is never given a valid checksum and signature.  An already signed frame
    has its trailer replaced (its CRC already covers the flag).
    """
    key = _check_key(key)
    if not 0 <= link_id <= 255:
        raise LocalProtocolError(f"link_id {link_id} out of range 0..255")
    if not 0 <= timestamp <= _TS_MAX:
        raise LocalProtocolError(f"timestamp {timestamp} does not fit 48 bits")
    raw = _raw(frame)
    if len(raw) < HEADER_LEN_V2 + 2 or raw[0] != MAGIC_V2:
        raise LocalProtocolError("only MAVLink 2 frames can be signed")
    flags = raw[2]
    stop = HEADER_LEN_V2 + raw[1]
    expected = stop + 2 + (SIGNATURE_LEN if flags & IFLAG_SIGNED else 0)
    if len(raw) != expected:
        raise LocalProtocolError(f"frame is {len(raw)} bytes, its header says {expected}")
    if flags & IFLAG_SIGNED:
        base = raw[: stop + 2]
    else:
        if crc_extra is None:
            msgid = raw[7] | (raw[8] << 8) | (raw[9] << 16)
            crc_extra = CRC_EXTRA.get(msgid)
            if crc_extra is None:
                raise LocalProtocolError(f"no CRC_EXTRA known for msgid {msgid}; pass crc_extra")
        if frame_crc(raw[1:stop], crc_extra) != raw[stop] | (raw[stop + 1] << 8):
            raise LocalProtocolError("refusing to sign a frame whose CRC does not verify")
        body = raw[:2] + bytes((flags | IFLAG_SIGNED,)) + raw[3:stop]
        crc = frame_crc(body[1:], crc_extra)
        base = body + bytes((crc & 0xFF, crc >> 8))
    signed_part = base + bytes((link_id,)) + timestamp.to_bytes(6, "little")
    return signed_part + signature(key, signed_part)


def signature_valid(frame: Union[Frame, bytes], key: bytes) -> bool:
    """Does the frame carry a signature made with ``key``?  (No replay check.)"""
    key = _check_key(key)
    raw = _raw(frame)
    if len(raw) < HEADER_LEN_V2 + 2 + SIGNATURE_LEN or raw[0] != MAGIC_V2 or not raw[2] & IFLAG_SIGNED:
        return False
    if len(raw) != HEADER_LEN_V2 + raw[1] + 2 + SIGNATURE_LEN:
        return False
    return signature(key, raw[:-6]) == raw[-6:]


def _wall_clock() -> int:
    return mavlink_timestamp()


class Signer:
    """Signs outgoing frames on one link with timestamps that never go backwards.

    ``clock`` returns the current signing timestamp (default: from the wall
    clock).  Each frame gets ``max(clock(), previous + 1)``, so a clock that steps
    back, or a burst faster than one frame per 10 us, still yields increasing
    timestamps.  ``initial_timestamp`` restores a persisted value (the spec asks
    for the timestamp to be stored and restored across restarts); ``timestamp``
    is the last one used.
    """

    def __init__(self, key: bytes, link_id: int, *, clock: Optional[Clock] = None, initial_timestamp: int = 0):
        self._key = _check_key(key)
        if not 0 <= link_id <= 255:
            raise LocalProtocolError(f"link_id {link_id} out of range 0..255")
        self.link_id = link_id
        self._clock = clock or _wall_clock
        self.timestamp = initial_timestamp

    def next_timestamp(self) -> int:
        ts = max(self._clock(), self.timestamp + 1)
        if ts > _TS_MAX:
            raise LocalProtocolError("signing timestamp exhausted 48 bits")
        self.timestamp = ts
        return ts

    def sign(self, frame: Union[Frame, bytes], crc_extra: Optional[int] = None) -> bytes:
        """Sign (or re-sign) one MAVLink 2 frame with the next timestamp."""
        return sign_frame(frame, self._key, self.link_id, self.next_timestamp(), crc_extra)


class Verdict(enum.Enum):
    """Outcome of ``Verifier.verify``; only ``OK`` means authenticated."""

    OK = "ok"
    UNSIGNED = "unsigned"
    MALFORMED = "not exactly one MAVLink frame"
    BAD_SIGNATURE = "signature does not match the key"
    REPLAY = "timestamp not newer than the stream's last"
    TOO_OLD = "timestamp too far behind local time"
    TOO_NEW = "timestamp too far ahead of local time"


class Verifier:
    """Checks incoming signed frames: signature, replay, timestamp window.

    Per stream (sysid, compid, link_id) a timestamp must exceed the last accepted
    one (``REPLAY`` otherwise).  The local timestamp is ``max(clock(), largest
    accepted timestamp)``, as in the spec.  Window, MAVLink default: a new stream
    is rejected (``TOO_OLD``) if its timestamp is more than ``max_lag`` (one
    minute) behind the local timestamp.

    Two options beyond the default: ``strict_window=True`` applies the lag limit
    to every frame, not only a stream's first, so a frame that an in-path
    attacker withheld and releases later is rejected; ``max_lead`` (ticks) rejects
    timestamps that far ahead of local time (``TOO_NEW``), so one frame cannot push
    the local timestamp arbitrarily far into the future.  Unsigned frames are
    reported as ``UNSIGNED``; accepting some of them is the caller's policy.
    """

    def __init__(
        self,
        key: bytes,
        *,
        clock: Optional[Clock] = None,
        max_lag: int = ONE_MINUTE,
        strict_window: bool = False,
        max_lead: Optional[int] = None,
    ):
        self._key = _check_key(key)
        self._clock = clock or _wall_clock
        self.max_lag = max_lag
        self.strict_window = strict_window
        self.max_lead = max_lead
        self.timestamp = 0  # largest accepted timestamp
        self.streams: dict[tuple[int, int, int], int] = {}

    @property
    def local_timestamp(self) -> int:
        return max(self._clock(), self.timestamp)

    def verify(self, frame: Union[Frame, bytes]) -> Verdict:
        """Classify one frame; state changes only when the verdict is ``OK``."""
        if not isinstance(frame, Frame):
            try:
                frame = parse_frame(frame)
            except RemoteProtocolError:
                return Verdict.MALFORMED
        if not frame.signed:
            return Verdict.UNSIGNED
        raw = frame.raw
        if signature(self._key, raw[:-6]) != raw[-6:]:
            return Verdict.BAD_SIGNATURE
        ts = int.from_bytes(raw[-12:-6], "little")
        stream = (frame.sysid, frame.compid, raw[-13])
        last = self.streams.get(stream)
        if last is not None and ts <= last:
            return Verdict.REPLAY
        local = self.local_timestamp
        if (last is None or self.strict_window) and ts + self.max_lag < local:
            return Verdict.TOO_OLD
        if self.max_lead is not None and ts > local + self.max_lead:
            return Verdict.TOO_NEW
        self.streams[stream] = ts
        if ts > self.timestamp:
            self.timestamp = ts
        return Verdict.OK
