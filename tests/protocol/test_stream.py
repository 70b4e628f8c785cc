"""StreamFramer: a TCP/serial byte stream cut into whole MAVLink frames, resync on garbage."""

from __future__ import annotations

import random

from pymavlink.dialects.v20 import ardupilotmega as M

from mavguard.protocol import sign_frame
from mavguard.protocol.stream import MAX_FRAME, StreamFramer


def _frames(n=40, seed=1):
    rng = random.Random(seed)
    mav = M.MAVLink(None, 1, 1)
    out = []
    for i in range(n):
        kind = i % 4
        if kind == 0:
            m = M.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
        elif kind == 1:
            m = M.MAVLink_local_position_ned_message(i, rng.random(), rng.random(), -5.0, 0.1, 0.2, 0.3)
        elif kind == 2:
            m = M.MAVLink_statustext_message(6, bytes(rng.choice(b"abcxyz") for _ in range(40)))
        else:
            m = M.MAVLink_param_value_message(b"MPC_XY_P", 0.95, 9, 900, i)
        raw = m.pack(mav)
        if i % 5 == 0:
            raw = sign_frame(raw, b"\x42" * 32, 0, 1000 + i)
        out.append(raw)
    return out


def test_whole_frames_come_out_whatever_the_chunking():
    frames = _frames()
    stream = b"".join(frames)
    rng = random.Random(7)
    for trial in range(30):
        f = StreamFramer()
        got, pos = [], 0
        while pos < len(stream):
            step = 1 if trial == 0 else rng.randint(1, 97)
            got += f.feed(stream[pos:pos + step])
            pos += step
        assert got == frames, trial
        assert f.garbage_bytes == 0 and f.pending == 0 and f.frames == len(frames)


def test_resync_on_garbage_and_stray_markers():
    frames = _frames(20, seed=3)
    rng = random.Random(11)
    junk = [bytes(rng.randrange(256) for _ in range(rng.randint(1, 60))) for _ in frames]
    # stray markers that announce long frames: they must not swallow the frames behind them
    junk[3] = b"\xfd\xff\x00\x00" + junk[3]
    junk[7] = b"\xfe\xf0" + junk[7]
    stream = b"".join(j + fr for j, fr in zip(junk, frames))
    f = StreamFramer()
    got = []
    for i in range(0, len(stream), 13):
        got += f.feed(stream[i:i + 13])
    assert got == frames
    assert f.garbage_bytes == sum(map(len, junk))


def test_corrupted_frame_is_dropped_and_the_next_one_found():
    a, b, c = _frames(3, seed=5)
    bad = bytearray(b)
    bad[12] ^= 0xFF  # a payload byte: CRC no longer matches
    f = StreamFramer()
    assert f.feed(a + bytes(bad) + c) == [a, c]
    assert f.garbage_bytes == len(bad)


def test_a_cut_frame_is_held_at_most_one_frame_long():
    (a,) = _frames(1)
    f = StreamFramer()
    assert f.feed(a[:5]) == [] and f.pending == 5
    assert f.feed(a[5:]) == [a] and f.pending == 0
    f.feed(b"\x00" * 1000 + b"\xfd\xff")  # a marker announcing 255 bytes, then silence
    assert f.pending <= MAX_FRAME
