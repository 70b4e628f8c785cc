"""Fuzz for the guard's two sides: seeded datagrams of every kind a broken or hostile
peer could send (``fuzz_datagrams``), sent paced on the receive queues of the path's
sockets (``run_fuzz``, ``udp_queues``) so that the kernel never drops one."""

from __future__ import annotations

import hashlib
import math
import random
import select
import struct
import time
from typing import Iterable, Optional, Sequence

__all__ = ["FUZZ_SYSIDS", "FUZZ_KINDS", "MAX_UDP", "fuzz_datagrams", "run_fuzz", "udp_queues"]

#: the systems the fuzz's valid frames come from (never the vehicle's 1 nor the GCS's 255)
FUZZ_SYSIDS = frozenset((250, 251, 99))
MAX_UDP = 65507  # the largest IPv4 UDP payload


def _base_frames(side: str) -> list[bytes]:
    """Valid frames of foreign systems whose mutants and copies are harmless: targets that
    are not the vehicle (99), sources that are neither the vehicle nor the GCS."""
    from pymavlink.dialects.v20 import ardupilotmega as M

    mav = M.MAVLink(None, 250, 1)
    msgs = [
        mav.heartbeat_encode(6, 8, 0, 0, 0),
        mav.system_time_encode(123456789, 1000),
        mav.ping_encode(1, 2, 99, 1),
        mav.timesync_encode(5, 7),
        mav.param_request_read_encode(99, 1, b"MPC_XY_P", -1),
        mav.command_long_encode(99, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
        mav.set_position_target_local_ned_encode(0, 99, 1, 1, 3072, 1, 2, -3, 0, 0, 0, 0, 0, 0, 0, 0),
        mav.set_position_target_global_int_encode(0, 99, 1, 6, 3576, 473977420, 85455940, 10, 0, 0, 0,
                                                  0, 0, 0, 0, 0),
        mav.statustext_encode(6, b"hello there"),
    ]
    if side == "vehicle":  # what the guard decodes from a vehicle, from a foreign system
        msgs += [
            mav.heartbeat_encode(2, 12, 0x81, 6 << 16, 4),
            mav.attitude_encode(1000, 0.1, -0.1, 0.5, 0.0, 0.0, 0.0),
            mav.local_position_ned_encode(1000, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3),
            mav.command_ack_encode(511, 0),
            mav.param_value_encode(b"MPC_XY_P", 0.95, 9, 100, 3),
        ]
    out = []
    for m in msgs:
        out.append(bytes(m.pack(mav)))
        out.append(bytes(m.pack(mav, force_mavlink1=True)))
    return out


def _signed(frame: bytes, rng: random.Random) -> bytes:
    """A MAVLink 2 frame signed with a random key (a signature nobody can verify)."""
    from mavguard.protocol.crc import CRC_EXTRA, frame_crc

    b = bytearray(frame)
    if b[0] != 0xFD:
        return frame
    b[2] |= 0x01  # the signed flag is in the CRC'd header: the CRC is made again
    msgid = b[7] | b[8] << 8 | b[9] << 16
    n = b[1]
    b[10 + n:12 + n] = struct.pack("<H", frame_crc(bytes(b[1:10 + n]), CRC_EXTRA[msgid]))
    head = bytes((rng.randrange(256),)) + rng.randrange(1 << 48).to_bytes(6, "little")
    sig = hashlib.sha256(rng.randbytes(32) + bytes(b[:12 + n]) + head).digest()[:6]
    return bytes(b[:12 + n]) + head + sig


def _random_valid(rng: random.Random, side: str) -> bytes:
    """A well-formed frame of a foreign system with random (NaN, inf, huge) field values."""
    from pymavlink.dialects.v20 import ardupilotmega as M

    vals = (math.nan, math.inf, -math.inf, 1e38, -1e38, 0.0, 1e9, rng.uniform(-100, 100))
    f = lambda: rng.choice(vals)  # noqa: E731
    mav = M.MAVLink(None, rng.choice((250, 251)), rng.randrange(256))
    mav.seq = rng.randrange(256)
    kind = rng.randrange(4 if side == "gcs" else 6)
    if kind == 0:
        m = mav.set_position_target_local_ned_encode(rng.randrange(1 << 32), 99, 1, rng.randrange(256),
                                                     rng.randrange(1 << 16), *(f() for _ in range(11)))
    elif kind == 1:
        m = mav.command_long_encode(99, 1, rng.randrange(1 << 16), rng.randrange(256), *(f() for _ in range(7)))
    elif kind == 2:
        m = mav.statustext_encode(rng.randrange(256), rng.randbytes(50))
    elif kind == 3:
        m = mav.set_position_target_global_int_encode(rng.randrange(1 << 32), 99, 1, rng.randrange(256),
                                                      rng.randrange(1 << 16), rng.randrange(-2**31, 2**31),
                                                      rng.randrange(-2**31, 2**31), *(f() for _ in range(9)))
    elif kind == 4:
        m = mav.local_position_ned_encode(rng.randrange(1 << 32), *(f() for _ in range(6)))
    else:
        m = mav.attitude_encode(rng.randrange(1 << 32), *(f() for _ in range(6)))
    return bytes(m.pack(mav, force_mavlink1=rng.random() < 0.2))


#: the kinds of fuzz datagram and their shares
FUZZ_KINDS = (("random", 0.25), ("mutated", 0.30), ("truncated", 0.15), ("header", 0.10),
              ("signed_wrong", 0.08), ("random_valid", 0.08), ("concat", 0.035), ("64k", 0.005))


def fuzz_datagrams(n: int, seed: int, side: str = "gcs", counts: Optional[dict] = None) -> Iterable[bytes]:
    """``n`` seeded fuzz datagrams for the guard's ``side`` ("gcs" or "vehicle").

    Random bytes (half of them starting with a MAVLink marker), mutated valid frames
    (1-4 bytes changed), truncated frames, a wrong length byte or unknown incompat
    flags, frames signed with a random key, well-formed frames of foreign systems with
    NaN / inf / 1e38 values, several frames and junk in one datagram, and 64 KB
    datagrams.  No datagram holds a valid frame of the vehicle (sysid 1) or the GCS
    (255): those would be the trusted peer's own frames, which no link check can tell
    from the real ones (that is what signing is for).  ``counts`` collects the kinds.
    """
    from mavguard.protocol.frames import Frame, split

    rng = random.Random(seed)
    bases = _base_frames(side)
    kinds = [k for k, _ in FUZZ_KINDS]
    cum, acc = [], 0.0
    for _, w in FUZZ_KINDS:
        acc += w
        cum.append(acc)

    def pick() -> str:
        r = rng.random() * acc
        for k, c in zip(kinds, cum):
            if r < c:
                return k
        return kinds[-1]

    for _ in range(n):
        kind = pick()
        if kind == "random":
            data = bytearray(rng.randbytes(rng.randint(0, 300)))
            if data and rng.random() < 0.5:
                data[0] = rng.choice((0xFD, 0xFE))
        elif kind == "mutated":
            data = bytearray(rng.choice(bases))
            for _ in range(rng.randint(1, 4)):
                data[rng.randrange(len(data))] = rng.randrange(256)
        elif kind == "truncated":
            b = rng.choice(bases)
            data = bytearray(b[:rng.randrange(len(b))])
        elif kind == "header":
            data = bytearray(rng.choice(bases))
            if data[0] == 0xFD and rng.random() < 0.5:
                data[2] |= rng.randrange(2, 256) & 0xFE or 0x02  # unknown incompat flags
            else:
                data[1] = rng.randrange(256)  # length byte
        elif kind == "signed_wrong":
            data = bytearray(_signed(rng.choice([b for b in bases if b[0] == 0xFD]), rng))
            if rng.random() < 0.5:  # and a changed signature byte
                i = len(data) - 1 - rng.randrange(13)
                data[i] ^= 1 + rng.randrange(255)
        elif kind == "random_valid":
            data = bytearray(_random_valid(rng, side))
        elif kind == "concat":
            data = bytearray()
            for _ in range(rng.randint(2, 6)):
                data += rng.choice(bases) if rng.random() < 0.7 else rng.randbytes(rng.randint(1, 40))
        else:  # 64k
            if rng.random() < 0.5:
                data = bytearray(rng.randbytes(MAX_UDP))
            else:
                data = bytearray()
                while len(data) < MAX_UDP - 300:
                    data += rng.choice(bases)
                data += rng.randbytes(MAX_UDP - len(data))
        data = bytes(data)
        if any(type(it) is Frame and it.sysid in (1, 255) for it in split(data)):
            kind, data = "random", bytes(rng.randbytes(rng.randint(1, 100)))  # never the trusted peers' own
        if counts is not None:
            counts[kind] = counts.get(kind, 0) + 1
        yield data


# --------------------------------------------------------------------------------------
# socket queues (Linux): the fuzzer's pacing and the drop check
# --------------------------------------------------------------------------------------

def udp_queues(ports: Iterable[int]) -> dict:
    """{port: (rx_queue bytes, drops)} of the loopback UDP sockets bound to ``ports``
    (from /proc/net/udp; {} where it cannot be read)."""
    want = set(ports)
    out = {}
    try:
        with open("/proc/net/udp") as f:
            next(f)
            for line in f:
                parts = line.split()
                port = int(parts[1].rsplit(":", 1)[1], 16)
                if port in want:
                    rx = int(parts[4].split(":")[1], 16)
                    drops = int(parts[-1])
                    q, d = out.get(port, (0, 0))
                    out[port] = (max(q, rx), d + drops)
    except (OSError, ValueError, IndexError, StopIteration):
        return {}
    return out


def run_fuzz(sock, to: tuple, n: int, seed: int, side: str, watch: Sequence[int], queue_limit: int,
             max_seconds: float) -> dict:
    """Send ``n`` fuzz datagrams on ``sock`` to ``to``, pacing on the receive queues of
    ``watch`` (ports): while one holds more than ``queue_limit`` bytes, wait.  So the
    kernel never drops a datagram (every loss would be the guard's doing), and the
    telemetry never queues behind more than ``queue_limit`` of fuzz: 256 KB is ~500
    fuzz datagrams, ~0.13 s of the guard's work, which alone bunches the GCS's samples
    below 45 in a second; 64 KB (the default) is ~30 ms."""
    counts: dict = {}
    sent = waits = errors = 0
    max_q = 0
    t0 = time.monotonic()
    deadline = t0 + max_seconds
    watch = list(watch)
    sendto = sock.sendto
    for i, data in enumerate(fuzz_datagrams(n, seed, side, counts)):
        if watch and i % 16 == 0:
            while True:
                q = udp_queues(watch)
                worst = max((v[0] for v in q.values()), default=0)
                max_q = max(max_q, worst)
                if worst <= queue_limit or time.monotonic() > deadline:
                    break
                waits += 1
                time.sleep(0.0005)
        if time.monotonic() > deadline:
            break
        while True:
            try:
                sendto(data, to)
                sent += 1
                break
            except BlockingIOError:  # our own send buffer is full: wait for the kernel
                select.select((), (sock,), (), 0.01)
            except OSError:
                errors += 1
                break
    wall = time.monotonic() - t0
    return {"sent": sent, "errors": errors, "seconds": round(wall, 3),
            "per_second": round(sent / wall, 1) if wall > 0 else None, "waits": waits,
            "max_rx_queue": max_q, "kinds": counts, "side": side, "seed": seed}
