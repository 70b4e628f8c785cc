"""Shared test helpers: random pymavlink messages of every msgid, and frame fabrication.

Everything is seeded; a helper takes a ``random.Random`` so each test owns its stream.
``test_support.py`` checks the helpers themselves (a generator that only ever produced
one message type would make the splitting tests vacuous).
"""

from __future__ import annotations

import random
import struct

from pymavlink.dialects.v20 import ardupilotmega as dialect

from mavguard.protocol.crc import frame_crc

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))

_INT_RANGES = {
    "int8_t": (-(1 << 7), (1 << 7) - 1),
    "uint8_t": (0, (1 << 8) - 1),
    "int16_t": (-(1 << 15), (1 << 15) - 1),
    "uint16_t": (0, (1 << 16) - 1),
    "int32_t": (-(1 << 31), (1 << 31) - 1),
    "uint32_t": (0, (1 << 32) - 1),
    "int64_t": (-(1 << 63), (1 << 63) - 1),
    "uint64_t": (0, (1 << 64) - 1),
}


def f32(value: float) -> float:
    """Round to float32, as the wire does."""
    return struct.unpack("<f", struct.pack("<f", value))[0]


def random_value(rng: random.Random, ftype: str, zero_bias: float = 0.3):
    """A random value of a MAVLink scalar type; zeros are frequent so that
    MAVLink 2 zero-truncation actually happens."""
    if rng.random() < zero_bias:
        return 0.0 if ftype in ("float", "double") else 0
    if ftype == "float":
        return f32(rng.uniform(-1e4, 1e4))
    if ftype == "double":
        return rng.uniform(-1e9, 1e9)
    lo, hi = _INT_RANGES[ftype]
    return rng.randint(lo, hi)


def random_message(rng: random.Random, cls=None, *, text_min: int = 0, text_lo: int = 32):
    """A pymavlink message of class ``cls`` (random class if None) with random fields;
    char fields hold ``text_min``.. characters from ``text_lo``..126."""
    if cls is None:
        cls = dialect.mavlink_map[rng.choice(sorted(dialect.mavlink_map))]
    args = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        n = cls.array_lengths[cls.ordered_fieldnames.index(name)]
        if ftype == "char":
            args.append(bytes(rng.randint(text_lo, 126) for _ in range(rng.randint(text_min, n or 1))))
        elif n:
            args.append([random_value(rng, ftype) for _ in range(n)])
        else:
            args.append(random_value(rng, ftype))
    return cls(*args)


def packer(sysid: int = 1, compid: int = 1, seq: int = 0, key: bytes | None = None,
           link_id: int = 0, timestamp: int = 0):
    """A pymavlink MAVLink object used only to pack (and optionally sign)."""
    mav = dialect.MAVLink(None, sysid, compid)
    mav.seq = seq
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.link_id = link_id
        mav.signing.timestamp = timestamp
        mav.signing.sign_outgoing = True
    return mav


def pack(msg, *, version: int = 2, sysid: int = 1, compid: int = 1, seq: int = 0,
         key: bytes | None = None, link_id: int = 0, timestamp: int = 0) -> bytes:
    """Serialise with pymavlink's own encoder (the reference)."""
    mav = packer(sysid, compid, seq, key, link_id, timestamp)
    return bytes(msg.pack(mav, force_mavlink1=(version == 1)))


def receiver(key: bytes | None = None, timestamp: int = 0):
    """A pymavlink parser; with ``key`` it enforces signatures."""
    mav = dialect.MAVLink(None)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.timestamp = timestamp
    return mav


def parse_one(data: bytes, key: bytes | None = None, timestamp: int = 0):
    """Parse ``data`` with pymavlink; it must hold exactly one message."""
    msgs = receiver(key, timestamp).parse_buffer(data)
    assert msgs is not None and len(msgs) == 1, msgs
    return msgs[0]


def fabricate_v2(msgid: int, payload: bytes, *, seq: int = 7, sysid: int = 9, compid: int = 190,
                 crc: int | None = None, incompat: int = 0, compat: int = 0,
                 crc_extra: int | None = None) -> bytes:
    """A v2 frame built by hand (for msgids no dialect knows, or broken CRCs)."""
    head = bytes((0xFD, len(payload), incompat, compat, seq, sysid, compid,
                  msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))
    if crc is None:
        crc = frame_crc(head[1:] + payload, crc_extra if crc_extra is not None else 0)
    return head + payload + struct.pack("<H", crc)


def marker_free_garbage(rng: random.Random, max_len: int = 12) -> bytes:
    """Random bytes without 0xFD/0xFE: they cannot start a candidate frame."""
    return bytes(rng.choice([b for b in range(256) if b not in (0xFD, 0xFE)])
                 for _ in range(rng.randint(0, max_len)))
