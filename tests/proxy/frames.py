"""Random, valid MAVLink frames of the ardupilotmega dialect (seeded), for forwarding tests."""

from __future__ import annotations

import random
import struct

from pymavlink.dialects.v20 import ardupilotmega as M

from mavguard.protocol import CRC_EXTRA, build_frame, sign_frame

_INT = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
        "int32_t": (-2 ** 31, 2 ** 31 - 1), "uint32_t": (0, 2 ** 32 - 1), "int64_t": (-2 ** 63, 2 ** 63 - 1),
        "uint64_t": (0, 2 ** 64 - 1), "uint8_t_mavlink_version": (0, 255)}
KEY = bytes(range(32))


def _value(rng: random.Random, ftype: str, n: int):
    def one():
        if ftype in ("float", "double"):
            return struct.unpack("<f", struct.pack("<f", rng.uniform(-1e4, 1e4)))[0] if ftype == "float" \
                else rng.uniform(-1e6, 1e6)
        lo, hi = _INT[ftype]
        return rng.randint(lo, hi)
    if ftype == "char":
        return bytes(rng.choice(b"abcdefghijklmnopqrstuvwxyz0123456789 ") for _ in range(rng.randint(0, n or 1)))
    if n:
        return [one() for _ in range(n)]
    return one()


def random_message(rng: random.Random, exclude=(84,)):
    ids = [i for i in M.mavlink_map if i not in exclude]
    while True:
        cls = M.mavlink_map[rng.choice(ids)]
        args = [_value(rng, t, n) for t, n in zip(cls.fieldtypes, cls.array_lengths)]
        try:
            return cls(*args)
        except Exception:  # noqa: BLE001 - a constructor with special rules: pick another
            continue


def random_frames(n: int, seed: int, *, exclude=(84,), v1_share=0.1, signed_share=0.05,
                  unknown_share=0.02) -> list[bytes]:
    """``n`` frames: random messages, random sysid/compid/seq, some MAVLink 1, some signed,
    some of an unknown dialect (a msgid with no CRC_EXTRA here: passes unchecked)."""
    rng = random.Random(seed)
    out = []
    unknown_ids = [i for i in range(20000, 30000) if i not in CRC_EXTRA]
    while len(out) < n:
        sysid, compid, seq = rng.randint(1, 250), rng.randint(1, 250), rng.randint(0, 255)
        r = rng.random()
        if r < unknown_share:
            payload = bytes(rng.randint(0, 255) for _ in range(rng.randint(1, 40)))
            out.append(build_frame(rng.choice(unknown_ids), payload, sysid=sysid, compid=compid, seq=seq,
                                   crc_extra=rng.randint(0, 255)))
            continue
        msg = random_message(rng, exclude)
        mav = M.MAVLink(None, sysid, compid)
        mav.seq = seq
        v1 = r < unknown_share + v1_share and msg.id <= 255
        try:
            raw = bytes(msg.pack(mav, force_mavlink1=v1))
        except Exception:  # noqa: BLE001
            continue
        if not v1 and rng.random() < signed_share:
            raw = sign_frame(raw, KEY, rng.randint(0, 255), rng.randint(1, 2 ** 40))
        out.append(raw)
    return out
