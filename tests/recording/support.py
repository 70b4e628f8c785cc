"""Shared helpers for the recording tests: seeded pymavlink traffic (checked by test_support.py).

Frames are made by pymavlink's own encoder (the reference): many message types,
MAVLink 1 and 2, signed MAVLink 2, and a few frames of a msgid no dialect knows.
"""

from __future__ import annotations

import random
import struct

from pymavlink.dialects.v20 import ardupilotmega as dialect

from mavguard.protocol.crc import frame_crc

from ..protocol.support import KEY, pack
from ..protocol.support import random_message as _random_message

#: 2023-11-14 22:13:20 UTC, in microseconds: a plausible tlog time
T0_US = 1_700_000_000_000_000
UNKNOWN_MSGID = 0xABCDE  # in no dialect



def random_message(rng: random.Random, cls=None):
    """A pymavlink message of ``cls`` (random if None); text fields non-empty, without spaces."""
    return _random_message(rng, cls, text_min=1, text_lo=33)


def unknown_frame(rng: random.Random, seq: int) -> bytes:
    """A well-formed v2 frame of a msgid no dialect knows (its CRC cannot be checked)."""
    payload = bytes(rng.randint(1, 255) for _ in range(rng.randint(1, 40)))
    head = bytes((0xFD, len(payload), 0, 0, seq & 0xFF, 42, 1,
                  UNKNOWN_MSGID & 0xFF, (UNKNOWN_MSGID >> 8) & 0xFF, UNKNOWN_MSGID >> 16))
    crc = frame_crc(head[1:] + payload, 0)
    return head + payload + struct.pack("<H", crc)


def traffic(rng: random.Random, n: int, *, unknown: bool = True):
    """``n`` items ``(kind, msg_or_None, frame_bytes)``; kind is v1, v2, signed or unknown.

    ``msg`` is the pymavlink message after packing (its header is set), to
    compare with what a decoder returns.
    """
    v1_classes = [c for i, c in sorted(dialect.mavlink_map.items()) if i < 256]
    out = []
    ts = 1000
    for i in range(n):
        r = rng.random()
        if unknown and r < 0.05:
            out.append(("unknown", None, unknown_frame(rng, i)))
            continue
        if r < 0.35:
            msg = random_message(rng, rng.choice(v1_classes))
            out.append(("v1", msg, pack(msg, version=1, seq=i & 0xFF, sysid=1, compid=1)))
        elif r < 0.55:
            ts += rng.randint(1, 1000)
            msg = random_message(rng)
            out.append(("signed", msg, pack(msg, seq=i & 0xFF, sysid=255, compid=190, key=KEY,
                                            link_id=2, timestamp=ts)))
        else:
            msg = random_message(rng)
            out.append(("v2", msg, pack(msg, seq=i & 0xFF, sysid=rng.choice((1, 255)), compid=1)))
    return out
