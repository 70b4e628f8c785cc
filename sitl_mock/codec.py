"""The mock's MAVLink wire: tolerant decoding of whole datagrams, packing with our identity.

Both ends of sitl_mock use it: the vehicle decodes what it receives and packs what it
sends; the attacker decodes the setpoints it tampers with by the same rules, so a frame
the vehicle would count as garbage is one the attacker relays untouched.  MAVLink 2
signing lives here too (keys, timestamps, and a parser that checks a signature before
it trusts the frame's timestamp).
"""

from __future__ import annotations

import hashlib
import time
from typing import Optional

from pymavlink.dialects.v20 import ardupilotmega as M

# MAVLink 2 signing timestamps: units of 10 us since 2015-01-01T00:00:00Z.
SIGNING_EPOCH = 1420070400


def signing_timestamp_now() -> int:
    return int((time.time() - SIGNING_EPOCH) * 100_000)


def parse_signing_key(text: str) -> bytes:
    """A MAVLink 2 signing key as 64 hex digits (32 bytes)."""
    try:
        key = bytes.fromhex(text.strip())
    except ValueError:
        raise ValueError("signing key must be 64 hex digits") from None
    if len(key) != 32:
        raise ValueError(f"signing key must be 32 bytes (64 hex digits), got {len(key)} bytes")
    return key


DECODE_COUNTERS = ("datagrams", "frames", "bad_prefix", "bad_crc", "malformed", "truncated",
                   "unknown", "unsigned", "bad_signature")


class _VerifyingMAVLink(M.MAVLink):
    """pymavlink's parser, but a frame's signature is checked before its timestamp is stored.

    pymavlink records a stream's signing timestamp before it compares the signature, so
    one forged frame with a future timestamp would make the genuine sender's next frames
    look like replays.  Here only a verified frame moves the stream's timestamp on.
    """

    def check_signature(self, msgbuf, srcSystem, srcComponent):
        h = hashlib.sha256()
        h.update(self.signing.secret_key)
        h.update(msgbuf[:-6])
        if h.digest()[:6] != bytes(msgbuf[-6:]):
            return False
        return super().check_signature(msgbuf, srcSystem, srcComponent)


class Decoder:
    """Decode one UDP datagram at a time with pymavlink's robust parser.

    Garbage is counted, never raised: bytes before a frame marker (``bad_prefix``),
    frames whose CRC does not match (``bad_crc``), frames whose length or flags are
    inconsistent or that pymavlink cannot unpack (``malformed``), a frame cut off by
    the end of the datagram (``truncated``: UDP carries whole frames, so the parser is
    reset between datagrams), message ids the dialect does not know (``unknown``).
    With a signing key, unsigned frames (``unsigned``) and frames whose signature or
    timestamp does not verify (``bad_signature``) are rejected.
    """

    def __init__(self, signing_key: Optional[bytes] = None):
        self.mav = _VerifyingMAVLink(None)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.timestamp = signing_timestamp_now()
        self.counters = dict.fromkeys(DECODE_COUNTERS, 0)

    def _reset(self) -> None:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = M.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def decode(self, data: bytes) -> list:
        c = self.counters
        c["datagrams"] += 1
        self._reset()
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # pymavlink should not raise with robust_parsing; never trust it
            c["malformed"] += 1
            self._reset()
            return []
        if self.mav.buf_len() > 0:
            c["truncated"] += 1
        self._reset()
        out = []
        for m in msgs:
            if isinstance(m, M.MAVLink_bad_data):
                reason = str(getattr(m, "reason", ""))
                if reason.startswith("Bad prefix"):
                    c["bad_prefix"] += 1
                elif "CRC" in reason:
                    c["bad_crc"] += 1
                elif "signature" in reason:
                    raw = bytes(m.data)
                    signed = len(raw) > 2 and raw[0] == M.PROTOCOL_MARKER_V2 and raw[2] & M.MAVLINK_IFLAG_SIGNED
                    c["bad_signature" if signed else "unsigned"] += 1
                else:
                    c["malformed"] += 1
            elif isinstance(m, M.MAVLink_unknown):
                c["unknown"] += 1
            else:
                c["frames"] += 1
                out.append(m)
        return out

    @property
    def errors(self) -> int:
        c = self.counters
        return c["bad_prefix"] + c["bad_crc"] + c["malformed"] + c["truncated"] + c["unsigned"] + c["bad_signature"]


class Encoder:
    """Pack messages as MAVLink 2 frames from (sysid, compid), signed if given a key."""

    def __init__(self, sysid: int, compid: int, signing_key: Optional[bytes] = None):
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 0
            self.mav.signing.timestamp = signing_timestamp_now()

    def pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf


def text_field(value) -> str:
    """A MAVLink char[] field as str: pymavlink hands them over as bytes or str, NUL-padded."""
    if isinstance(value, (bytes, bytearray)):
        value = bytes(value).decode("ascii", errors="replace")
    return str(value).split("\x00", 1)[0]
